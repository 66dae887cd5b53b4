"""The replay's compact item form (issue 10): `rollout.ObservationCodec` gives the env's
observations back bitwise, a masked ring buffer with `rollout.TransitionCodec` returns
exactly what a NumPy ring storing every field (next_obs included) returns, the recovery
stage trains bitwise as with a plain replay, and its memory estimate counts the packed
items."""

from __future__ import annotations

import dataclasses
import functools
import math
import tomllib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_train_cli import TINY

import envs
from msmar_jax import methods
from msmar_jax.core import ddpg, replay, rollout
from msmar_jax.methods.msmar import discriminator, recovery, switch
from msmar_jax.methods.msmar.config import MsmarConfig
from msmar_jax.runs import config, spec

METHOD = methods.get("msmar")
N, F, E = 16, envs.OBSTACLE_FEATURES, envs.EGO_SIZE
OBS = envs.observation_size(N)


def _bits(x) -> np.ndarray:
    """float32 bit patterns: equal iff bitwise equal (-0.0 and NaN payloads included)."""
    return np.asarray(x, np.float32).view(np.uint32)


def assert_bitwise(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        x, y = np.asarray(x), np.asarray(y)
        assert x.shape == y.shape and x.dtype == y.dtype
        if x.dtype == np.float32:
            np.testing.assert_array_equal(_bits(x), _bits(y))
        else:
            np.testing.assert_array_equal(x, y)


# ------------------------------------------------------------ observations of the env


def _rollout_obs(scenario: str, levels: tuple[int, ...], envs_n=32, steps=25) -> list:
    """Observations [steps + 1, envs_n, OBS] of random actions with auto-reset, per
    curriculum level (one compiled rollout: the level is a traced env param)."""
    env = envs.make(scenario, max_obstacles=N)

    @jax.jit
    def roll(key, params):
        state = rollout.env_reset(env, key, envs_n, params)

        def body(state, k):
            action = jax.random.uniform(k, (envs_n, 3), minval=-1.0, maxval=1.0)
            state, stepped = rollout.env_step(env, state, action, params)
            return state, (state.obs, stepped.obs)

        _, (cont, stepped) = jax.lax.scan(body, state, jax.random.split(key, steps))
        return jnp.concatenate([state.obs[None], cont, stepped])

    out = []
    for lv in levels:
        params = envs.curriculum_params(env.params, lv).replace(max_steps=jnp.int32(9))
        out.append((envs.CURRICULUM[lv][0], np.asarray(roll(jax.random.PRNGKey(lv), params))))
    return out


@pytest.mark.parametrize(
    "scenario, levels",
    [
        ("mixed", (0, 1, 2, 3)),
        pytest.param("dynamic", (3,), marks=pytest.mark.slow),  # make test-slow: suite time
        pytest.param("spheres_paper", (2,), marks=pytest.mark.slow),
    ],
)
def test_observation_codec_gives_the_envs_observations_back_bitwise(scenario, levels):
    for n_obstacles, obs in _rollout_obs(scenario, levels):
        _, feats, mask = envs.split_observation(obs, N)
        assert mask.max() == 1.0 or scenario == "spheres_paper"  # slots were filled
        assert np.all(mask[..., n_obstacles:] == 0)  # what the codec relies on
        for slots in sorted({n_obstacles, N}):
            codec = rollout.ObservationCodec(N, slots)
            values, bits, ok = jax.jit(codec.encode)(obs)
            assert values.shape == (*obs.shape[:-1], E + slots * (F - 2))
            assert bits.shape == (*obs.shape[:-1], slots * 3) and bits.dtype == bool
            assert bool(jnp.all(ok))
            np.testing.assert_array_equal(_bits(jax.jit(codec.decode)(values, bits)), _bits(obs))


def _valid_obs(rng, shape, slots) -> np.ndarray:
    """Random observations of the env's layout with at most `slots` filled slots (filled
    first, padding +0.0, one-hots and mask 0/1), some of them -0.0 and huge or tiny."""
    ego = rng.normal(size=(*shape, E)).astype(np.float32)
    feats = rng.normal(size=(*shape, N, F)).astype(np.float32)
    feats[..., :3] *= np.float32(1e-30)  # subnormal-ish and tiny values survive too
    feats[..., 3] = -0.0
    kind = rng.integers(0, 2, size=(*shape, N))
    feats[..., 7], feats[..., 8] = kind == 0, kind == 1
    filled = rng.integers(0, slots + 1, size=shape)
    mask = (np.arange(N) < filled[..., None]).astype(np.float32)
    feats = np.where(mask[..., None] > 0, feats, np.float32(0.0))
    return np.concatenate([ego, feats.reshape(*shape, N * F), mask], -1).astype(np.float32)


def test_observation_codec_says_which_rows_it_cannot_store():
    rng = np.random.default_rng(0)
    codec = rollout.ObservationCodec(N, 5)
    obs = _valid_obs(rng, (6,), 5)
    assert np.any(_bits(obs) == 0x80000000)  # a -0.0 among the continuous features
    bad = obs.copy()
    bad[1, E + 5 * F + 2] = 1e-38  # a feature of a dropped slot
    bad[2, E + N * F + 7] = 1.0  # the mask of a dropped slot
    bad[3, E + 2 * F + 7] = 0.5  # a one-hot that is not 0 or 1
    bad[4, E + N * F + 1] = -0.0  # a mask entry -0.0 (a bit gives +0.0 back)
    _, _, ok = codec.encode(jnp.asarray(bad))
    np.testing.assert_array_equal(np.asarray(ok), [True, False, False, False, False, True])
    with pytest.raises(ValueError, match="slots=17"):
        rollout.ObservationCodec(N, 17)
    empty = rollout.ObservationCodec(N, 0)  # no obstacle slot kept: the ego block only
    values, bits, ok = empty.encode(jnp.asarray(_valid_obs(rng, (3,), 0)))
    assert values.shape == (3, E) and bits.shape == (3, 0) and bool(jnp.all(ok))


# ---------------------------------------------------- the ring buffer against NumPy


class NumpyRing:
    """The masked ring buffer of every field as it is (the oracle)."""

    def __init__(self, capacity: int):
        self.capacity, self.rows, self.index, self.size = capacity, [None] * capacity, 0, 0

    def add(self, batch: dict, mask: np.ndarray):
        for b in np.flatnonzero(mask):
            self.rows[self.index] = {k: v[b] for k, v in batch.items()}
            self.index = (self.index + 1) % self.capacity
            self.size = min(self.size + 1, self.capacity)

    def read(self, idx) -> dict:
        return {k: np.stack([self.rows[i][k] for i in idx]) for k in self.rows[0]}


@pytest.mark.parametrize("bc", [False, True])
def test_masked_replay_with_the_codec_returns_what_a_ring_of_next_obs_returns(bc):
    """E envs step T times; each step stores a random subset (some steps none, some
    all), episodes end at random (terminated or truncated: next_obs is then not the
    following obs), the ring wraps several times. After every add, every stored item
    and a sampled batch equal the NumPy ring's and a plain (codec-less) replay's."""
    rng = np.random.default_rng(1)
    cap, e_n, steps, slots = 13, 4, 30, 6
    codec = rollout.TransitionCodec(rollout.ObservationCodec(N, slots))
    example = ddpg.Transition(
        obs=jnp.zeros(OBS), action=jnp.zeros(3), reward=jnp.zeros(()), next_obs=jnp.zeros(OBS),
        terminated=jnp.zeros(()), demo_action=jnp.zeros(3) if bc else None,
    )  # fmt: skip
    packed = replay.init_replay(example, cap, codec)
    plain = replay.init_replay(example, cap)
    ring = NumpyRing(cap)
    add = jax.jit(replay.add)
    sample = jax.jit(replay.sample, static_argnums=2)
    obs = _valid_obs(rng, (e_n,), slots)
    for t in range(steps):
        stepped = _valid_obs(rng, (e_n,), slots)  # the stepped obs (before any reset)
        ended = rng.random(e_n) < 0.2
        terminated = ended & (rng.random(e_n) < 0.5)
        batch = {
            "obs": obs, "action": rng.uniform(-1, 1, (e_n, 3)).astype(np.float32),
            "reward": rng.normal(size=e_n).astype(np.float32), "next_obs": stepped,
            "terminated": terminated.astype(np.float32),
        }  # fmt: skip
        if bc:
            batch["demo_action"] = rng.uniform(-1, 1, (e_n, 3)).astype(np.float32)
        mask = [np.zeros(e_n, bool), np.ones(e_n, bool)][t] if t < 2 else rng.random(e_n) < 0.5
        item = ddpg.Transition(**{k: jnp.asarray(v) for k, v in batch.items()})
        packed = add(packed, item, jnp.asarray(mask))
        plain = add(plain, item, jnp.asarray(mask))
        ring.add(batch, mask)
        assert int(packed.index) == ring.index and int(packed.size) == ring.size
        assert bool(packed.exact)
        if ring.size:
            idx = np.arange(ring.size)
            got = replay.read(packed, jnp.asarray(idx))
            want = ring.read(idx)
            assert_bitwise([getattr(got, k) for k in want], list(want.values()))
            key = jax.random.PRNGKey(t)
            assert_bitwise(sample(packed, key, 32), sample(plain, key, 32))
        # the next step continues from the stepped obs, or from a fresh start
        obs = np.where(ended[:, None], _valid_obs(rng, (e_n,), slots), stepped)
    assert replay.item_bytes(packed) == 4 * (2 * (E + slots * 7) + 3 + 1 + (3 if bc else 0)) + (
        math.ceil((2 * 3 * slots + 1) / 8)
    )
    # an item the codec cannot store clears `exact` (masked-out rows do not count)
    bad = jax.tree.map(lambda a: a[:2], item).replace(terminated=jnp.asarray([0.5, 1.0]))
    assert bool(add(packed, bad, jnp.asarray([False, True])).exact)
    assert not bool(add(packed, bad, jnp.asarray([True, False])).exact)


def test_a_replay_that_lost_an_item_stops_the_chunk_report():
    codec = rollout.TransitionCodec(rollout.ObservationCodec(N, 1))
    example = ddpg.Transition(jnp.zeros(OBS), jnp.zeros(3), jnp.zeros(()), jnp.zeros(OBS),
                              jnp.zeros(()))  # fmt: skip
    buf = replay.init_replay(example, 4, codec)
    runner = rollout.Runner(None, None, buf.replace(exact=jnp.asarray([True, False])), None,
                            jnp.asarray([8, 8]))  # fmt: skip
    metrics = {k: jnp.zeros(2) for k in rollout.COUNTS}
    with pytest.raises(RuntimeError, match="could not be stored exactly"):
        rollout.chunk_row(runner, metrics)
    runner = runner.replace(buffer=buf.replace(exact=jnp.asarray([True, True])))
    assert rollout.chunk_row(runner, metrics)["env_steps"] == 8


# --------------------------------------------------------------- the recovery stage

# one level with 12 of 16 slots fillable (the spec's level 3), episodes of at most 5
# steps, a replay that wraps within the test, about half the steps switched
SETS = [
    "chunk_steps=6", "levels=[3]", "level_obstacles=[]", 'recovery_demo="random"',
    "recovery.ddpg.envs_per_seed=4", "recovery.ddpg.batch_size=8",
    "recovery.ddpg.buffer_capacity=24", "disc.rollout_steps=10",
]  # fmt: skip
CFG = config.resolve(tomllib.loads(TINY), "tiny", None, SETS)


def test_obstacle_slots_are_the_most_any_level_fills():
    assert recovery.obstacle_slots(CFG) == 12
    default = MsmarConfig()
    assert recovery.obstacle_slots(default) == 16 and default.levels == (0, 1, 2, 3)
    spec = dataclasses.replace(default, level_obstacles=())
    assert recovery.obstacle_slots(spec) == 12
    assert recovery.obstacle_slots(dataclasses.replace(default, levels=(0, 1))) == 4
    assert recovery.obstacle_slots(dataclasses.replace(default, levels=(0, 2))) == 8
    sets = ["recovery.ddpg.max_obstacles=8", "disc.max_obstacles=8"]
    small = config.resolve(tomllib.loads(TINY), "tiny", None, [*sets, "levels=[1, 2]"])
    assert recovery.obstacle_slots(small) == 8


def _frozen(cfg, key):
    k1, k2 = jax.random.split(key)
    obs = cfg.train_env().observation_size
    return {
        "pursuit": cfg.pursuit.actor().init(k1, jnp.zeros((1, cfg.pursuit_env().observation_size))),
        "disc": discriminator.init_discriminator(k2, cfg.disc, obs),
    }


def _train(cfg, codec: bool, monkeypatch):
    """Learning chunks of one run's stage 3 from a fresh runner, with or without the
    codec (the first updates sample the buffer's zero slot 0, as they do without)."""
    stage = METHOD.stage("recovery")
    with monkeypatch.context() as m:
        if not codec:
            m.setattr(recovery, "replay_codec", lambda cfg: None)
        frozen = _frozen(cfg, jax.random.PRNGKey(7))
        env_params = stage.env_params(cfg, 3).replace(max_steps=jnp.int32(5))
        runner = jax.jit(functools.partial(stage.init, cfg))(jax.random.PRNGKey(3), None)
        s = runner.env_state
        risk = switch.risk(cfg, frozen, s.obs, s.metrics["g"])  # half the envs switch
        hyper = {**METHOD.hyper(cfg), "switch": switch.SwitchHyper(jnp.median(risk))}
        learn = jax.jit(stage.chunk(cfg, True))
        rows = []
        for _ in range(4):
            runner, metrics = learn(runner, frozen, hyper, env_params)
            rows.append(jax.device_get(metrics))
    return runner, rows


@pytest.mark.slow  # about 60 s; make test-slow (the codec's round trip stays in make test)
def test_recovery_stage_trains_bitwise_as_with_a_plain_replay(monkeypatch):
    packed, rows = _train(CFG, True, monkeypatch)
    plain, plain_rows = _train(CFG, False, monkeypatch)
    assert packed.buffer.codec == recovery.replay_codec(CFG) and plain.buffer.codec is None
    cap = CFG.recovery.ddpg.buffer_capacity
    assert int(plain.buffer.size) == cap and int(plain.buffer.index) > 0  # the ring wrapped
    assert 0.2 < float(np.mean([r["switch_fraction"] for r in rows])) < 0.8
    assert sum(float(r["episodes"]) for r in rows) > 0  # episode ends were stored
    assert bool(packed.buffer.exact)
    assert_bitwise(packed.learner, plain.learner)
    assert_bitwise(rows, plain_rows)
    assert_bitwise(packed.env_state, plain.env_state)
    every = jnp.arange(cap)
    assert_bitwise(replay.read(packed.buffer, every), plain.buffer.items)
    term = np.asarray(plain.buffer.items.terminated)
    nxt, obs = np.asarray(plain.buffer.items.next_obs), np.asarray(plain.buffer.items.obs)
    assert not np.array_equal(nxt[:-1], obs[1:])  # next_obs is not simply the next slot's
    assert set(np.unique(term)) <= {0.0, 1.0}


def test_recovery_estimate_counts_the_packed_items():
    """Stage.memory is the runners' allocated bytes (packed replays included) plus one
    update's; a packed item by hand: both observations' E + K (F - 2) floats, action,
    reward (and the demonstrator's action with bc), the bits of 2 x 3K flags and
    terminated."""
    stage = METHOD.stage("recovery")
    for bc in (0.0, 0.4):
        rec = dataclasses.replace(CFG.recovery, bc_weight=bc)
        cfg = dataclasses.replace(CFG, recovery=rec)
        k = recovery.obstacle_slots(cfg)
        item = 4 * (2 * (E + k * (F - 2)) + 3 + 1 + (3 if bc else 0)) + math.ceil((6 * k + 1) / 8)
        runner = spec.abstract_runner(stage, cfg, cfg.seeds)
        assert replay.item_bytes(runner.buffer) == item
        assert replay.tree_bytes(runner.buffer.items) == cfg.seeds * 24 * item
        widths = sum(rec.ddpg.actor_hidden) + sum(rec.ddpg.critic_hidden)
        at_once = 1 if cfg.runs_axis == "map" else cfg.seeds  # map: one run's update at a time
        update = at_once * rec.ddpg.batch_size * (item + 16 * widths)
        assert stage.memory(cfg, cfg.seeds) == replay.tree_bytes(runner) + update
    real = spec.init(stage, CFG, spec.RunSpec.of(METHOD, CFG))
    assert sum(np.asarray(x).nbytes for x in jax.tree.leaves(real)) == replay.tree_bytes(
        spec.abstract_runner(stage, CFG, CFG.seeds)
    )
    # the default config: 1,113 bytes an item (16 slots filled at level 3); the spec's
    # curriculum (12 of 16) 886 (1,488 before the codec: two 182-float observations)
    one = spec.abstract_runner(stage, MsmarConfig(), 1)
    assert replay.item_bytes(one.buffer) == 1113
    spec_curriculum = MsmarConfig(level_obstacles=())
    assert replay.item_bytes(spec.abstract_runner(stage, spec_curriculum, 1).buffer) == 886
