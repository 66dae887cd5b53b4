"""Unit tests of MSMAR's pieces against independent oracles (hand computations, NumPy):
the switch rule, the recovery chunk's replay masking, the discriminator's window dataset
and fit, and `load_policy` against the trainer's evaluation policy."""

from __future__ import annotations

import dataclasses
import functools
import tomllib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_train_cli import TINY

import envs
import msmar_jax
from envs import reference
from msmar_jax import methods
from msmar_jax.core import replay, rollout
from msmar_jax.methods.msmar import discriminator, switch
from msmar_jax.runs import config, run_io

# test_train_cli's tiny config, smaller still: one level, 8 obstacle slots, tiny replays
# and discriminator budgets (every value these tests depend on is set here)
SMALLER = [
    "chunk_steps=3",
    "levels=[1]",
    "pursuit_chunks=0",
    "recovery_chunks_per_level=0",
    'pursuit_demo="random"',
    'recovery_demo="random"',
    "eval_pursuit_evaders=[]",
    "checkpoint_every=100",
    "pursuit.batch_size=8",
    "pursuit.buffer_capacity=64",
    "recovery.ddpg.batch_size=8",
    "recovery.ddpg.buffer_capacity=64",
    "recovery.ddpg.max_obstacles=8",
    "disc.max_obstacles=8",
    "disc.rollout_steps=10",
    "disc.batch_size=16",
    "disc.fit_steps=5",
    "switch.epsilon=0.35",  # the tests pass their own thresholds (test 4: the median risk)
]
CFG = config.resolve(tomllib.loads(TINY), "tiny", None, SMALLER)
METHOD = methods.get("msmar")


def _params(cfg, key) -> dict:
    """One run's {pursuit, disc, recovery} params, initialised as the stages do."""
    obs = cfg.train_env().observation_size
    k1, k2, k3 = jax.random.split(key, 3)
    return {
        "pursuit": cfg.pursuit.actor().init(k1, jnp.zeros((1, cfg.pursuit_env().observation_size))),
        "disc": discriminator.init_discriminator(k2, cfg.disc, obs),
        "recovery": cfg.recovery.ddpg.actor().init(k3, jnp.zeros((1, obs))),
    }


def _hyper(epsilon) -> dict:
    return {**METHOD.hyper(CFG), "switch": switch.SwitchHyper(jnp.float32(epsilon))}


# ---------------------------------------------------------------------- 1. the switch


def test_switch_fires_iff_risk_strictly_exceeds_epsilon():
    cfg, params = CFG, _params(CFG, jax.random.PRNGKey(0))
    obs = jax.random.normal(jax.random.PRNGKey(1), (8, cfg.train_env().observation_size))
    d = np.asarray(discriminator.predict(cfg.disc, params["disc"], obs))
    d_max = d.max(axis=-1)
    assert len(np.unique(d_max)) == 8  # distinct rows: the ranks below are well defined
    order = np.argsort(d_max)
    eps = np.float32(d_max[order[3]])  # a head exactly at epsilon on row order[3]
    # Rows by rank of max_k D_k: below epsilon (0-2), at it (3), above it (4-7).
    g_by_rank = np.array(
        [eps + 0.05, eps, -1.0, -1.0, -1.0, eps - 0.3, eps + 0.2, -1.0], np.float32
    )
    fires_by_rank = np.array([True, False, False, False, True, True, True, True])
    # g alone (rank 0), g exactly at epsilon (1), neither (2), head at epsilon (3),
    # head alone (4, 5, 7), both (6).
    g = np.empty(8, np.float32)
    g[order] = g_by_rank
    expected = np.empty(8, bool)
    expected[order] = fires_by_rank
    np.testing.assert_array_equal(np.maximum(g, d_max) > eps, expected)  # the hand case

    a_p = np.asarray(cfg.pursuit.actor().apply(params["pursuit"], obs))
    a_r = np.asarray(cfg.recovery.ddpg.actor().apply(params["recovery"], obs))
    assert np.all(np.abs(a_p - a_r).max(axis=-1) > 1e-3)  # the two branches differ per row

    hp, hr, fired = switch.heads(cfg, params, jnp.float32(eps), obs, jnp.asarray(g))
    np.testing.assert_array_equal(np.asarray(fired), expected)
    np.testing.assert_array_equal(np.asarray(hp), a_p)
    np.testing.assert_array_equal(np.asarray(hr), a_r)

    action, fired = switch.combined(cfg, params, _hyper(eps), obs, jnp.asarray(g))
    np.testing.assert_array_equal(np.asarray(fired), expected)
    np.testing.assert_array_equal(np.asarray(action), np.where(expected[:, None], a_r, a_p))

    # recovery.residual > 0: the recovery actor corrects the pursuit action
    res = dataclasses.replace(cfg, recovery=dataclasses.replace(cfg.recovery, residual=1.5))
    want = np.clip(a_p + np.float32(1.5) * a_r, -1.0, 1.0)
    _, hr, _ = switch.heads(res, params, jnp.float32(eps), obs, jnp.asarray(g))
    np.testing.assert_allclose(np.asarray(hr), want, rtol=0, atol=1e-7)
    assert np.any(np.abs(want) == 1.0) and np.any(np.abs(want) < 1.0)
    np.testing.assert_array_equal(
        np.asarray(switch.risk(cfg, params, obs, jnp.asarray(g))), np.maximum(g, d_max)
    )


def test_shield_on_the_stored_rows_only_is_bitwise_the_every_env_shield():
    """Stage 3's demo actions, the shield computed on the switched envs gathered in a
    tier of rows (`rollout.on_stored_rows`): at every stored row the bits of the shield
    over all envs, zeros at the others, for switch counts in every tier."""
    cfg = CFG
    env, params = cfg.recovery_env(), cfg.level_params(cfg.levels[-1])
    n = 16

    @jax.jit
    def states(key):  # 20 random steps away from the start states
        def body(state, k):
            action = jax.random.uniform(k, (n, 3), minval=-1)
            return rollout.env_step(env, state, action, params)[0], None

        start = rollout.env_reset(env, key, n, params)
        return jax.lax.scan(body, start, jax.random.split(key, 20))[0]

    state = states(jax.random.PRNGKey(0))
    shield = jax.vmap(functools.partial(reference.shield_policy(cfg.demo_horizon),
                                        env.config, params))  # fmt: skip
    every = np.asarray(jax.jit(shield)(state.pipeline_state))
    assert len(np.unique(every, axis=0)) > 4 and np.any(np.abs(every) < 1)  # rows differ
    stored = jax.jit(lambda ps, m: rollout.on_stored_rows(shield, ps, m, (4, 8)))
    rng = np.random.default_rng(0)
    for count in (0, 1, 4, 5, 8, 9, 16):  # tiers 4 | 8 | every row
        mask = np.zeros(n, bool)
        mask[rng.choice(n, count, replace=False)] = True
        got = np.asarray(stored(state.pipeline_state, jnp.asarray(mask)))
        np.testing.assert_array_equal(got[mask], every[mask])
        np.testing.assert_array_equal(got[~mask], 0.0)


# ------------------------------------------------------- 2. recovery replay masking


@pytest.fixture(scope="module")
def recovery_chunk():
    """One run's stage-3 warm-up chunk (jitted, epsilon traced), one env step of the same
    spec (jitted), the run's initial runner, frozen params and env params."""
    cfg = CFG
    stage = METHOD.stage("recovery")
    fn = stage.chunk(cfg, learn=False)
    spec = fn.args[0]
    assert isinstance(spec, rollout.Step) and fn.args[1] == cfg.chunk_steps == 3
    params = _params(cfg, jax.random.PRNGKey(2))
    frozen = {"pursuit": params["pursuit"], "disc": params["disc"]}
    runner = jax.jit(functools.partial(stage.init, cfg))(jax.random.PRNGKey(3), METHOD.hyper(cfg))
    env_params = stage.env_params(cfg, cfg.levels[0])
    one_step = jax.jit(lambda r, f, h, p: rollout.step(spec, f, h, p, r, None))
    return jax.jit(fn), one_step, runner, frozen, env_params


def _replayed_switches(cfg, one_step, runner, frozen, hyper, env_params):
    """The switch decisions of every (step, env), replayed step by step with a NumPy
    threshold: (fired [K, E], the observations where it fired, in write order)."""
    eps = float(hyper["switch"].epsilon)
    fired, stored = [], []
    for _ in range(cfg.chunk_steps):
        obs = np.asarray(runner.env_state.obs)
        g = np.asarray(runner.env_state.metrics["g"])
        d = np.asarray(discriminator.predict(cfg.disc, frozen["disc"], obs))
        row = np.maximum(g, d.max(axis=-1)) > np.float32(eps)
        fired.append(row)
        stored.append(obs[row])
        runner, _ = one_step(runner, frozen, hyper, env_params)
    return np.stack(fired), np.concatenate(stored)


def test_recovery_chunk_stores_exactly_the_switched_transitions(recovery_chunk):
    cfg = CFG
    chunk, one_step, runner, frozen, env_params = recovery_chunk
    obs0 = np.asarray(runner.env_state.obs)
    d0 = np.asarray(discriminator.predict(cfg.disc, frozen["disc"], obs0)).max(axis=-1)
    risk0 = np.sort(np.maximum(np.asarray(runner.env_state.metrics["g"]), d0))
    assert risk0[1] < risk0[2]
    middle = float((risk0[1] + risk0[2]) / 2)  # two of the four envs switch at step 0
    envs_n, steps = cfg.recovery.ddpg.envs_per_seed, cfg.chunk_steps

    for eps, want in ((-10.0, steps * envs_n), (10.0, 0), (middle, None)):
        hyper = _hyper(eps)
        fired, stored_obs = _replayed_switches(cfg, one_step, runner, frozen, hyper, env_params)
        out, metrics = chunk(runner, frozen, hyper, env_params)
        count = int(fired.sum())
        if want is not None:
            assert count == want
        else:
            assert 0 < count < steps * envs_n and fired[0].sum() == 2
        buf = out.buffer
        assert int(buf.size) == count and int(buf.index) == count
        stored = replay.read(buf, jnp.arange(buf.items.obs.shape[0])).obs  # decoded
        np.testing.assert_allclose(np.asarray(stored[:count]), stored_obs, rtol=1e-6, atol=1e-6)
        np.testing.assert_array_equal(np.asarray(stored[count:]), 0.0)  # untouched
        assert float(metrics["switch_fraction"]) == pytest.approx(count / (steps * envs_n))


# ------------------------------------------------ 3. discriminator dataset and fit


def test_make_dataset_window_targets_by_hand():
    # Env 0: s1 -> s2 terminated at t=1 (windows clip there, valid); the reset state s2'
    # -> s3 truncated at t=2 (windows needing s4 masked); t=3 hits the array end.
    # Env 1: one episode throughout, only the array end masks.
    g = [[0.1, 0.5, 0.3, 0.6], [-0.5, -0.1, -0.3, -0.8]]
    g_next = [[0.5, 0.7, 0.9, 0.2], [-0.1, -0.3, -0.8, 0.4]]
    terminated = [[0, 1, 0, 0], [0, 0, 0, 0]]
    truncated = [[0, 0, 1, 0], [0, 0, 0, 0]]
    t_len, e_len = 4, 2
    obs = np.stack(np.meshgrid(np.arange(t_len), np.arange(e_len), indexing="ij"), -1)

    def time_major(a, dtype):
        return jnp.asarray(np.asarray(a, dtype).T)  # [E, T] -> [T, E]

    roll = discriminator.Rollout(
        obs=jnp.asarray(obs, jnp.float32),  # obs[t, e] = (t, e)
        g=time_major(g, np.float32), g_next=time_major(g_next, np.float32),
        terminated=time_major(terminated, bool), truncated=time_major(truncated, bool),
    )  # fmt: skip
    data = discriminator.make_dataset(roll, n=3)
    nan = np.nan  # entries that are masked: their y is not checked
    want_y = [
        [0.5, 0.7, 0.7], [0.7, 0.7, 0.7], [0.9, nan, nan], [0.6, nan, nan],  # env 0
        [-0.1, -0.1, -0.1], [-0.1, -0.1, 0.4], [-0.3, 0.4, nan], [0.4, nan, nan],  # env 1
    ]  # fmt: skip
    want_valid = np.array(
        [[1, 1, 1], [1, 1, 1], [1, 0, 0], [1, 0, 0], [1, 1, 1], [1, 1, 1], [1, 1, 0], [1, 0, 0]],
        bool,
    )
    np.testing.assert_array_equal(np.asarray(data.valid), want_valid)
    y = np.asarray(data.y)
    want_y = np.asarray(want_y, np.float32)
    np.testing.assert_allclose(y[want_valid], want_y[want_valid], rtol=0, atol=1e-7)
    assert np.all(np.isfinite(y))
    # Rows are env-major: row e * T + t holds obs (t, e).
    want_obs = [(t, e) for e in range(e_len) for t in range(t_len)]
    np.testing.assert_array_equal(np.asarray(data.obs), np.asarray(want_obs, np.float32))


def test_fit_regresses_to_a_constant_and_lr_zero_changes_nothing():
    dc = discriminator.DiscriminatorConfig(
        n_heads=3, hidden=(16,), batch_size=32, fit_steps=300, max_obstacles=0
    )
    m, size, c = 64, 4, 0.8
    x = jax.random.normal(jax.random.PRNGKey(4), (m, size))
    valid = np.ones((m, 3), bool)
    valid[::4, 1] = False  # masked entries with a wrong target: the loss must ignore them
    y = np.where(valid, c, 50.0).astype(np.float32)
    data = discriminator.Dataset(obs=x, y=jnp.asarray(y), valid=jnp.asarray(valid))
    d0 = discriminator.init_discriminator(jax.random.PRNGKey(5), dc, size)
    fit = jax.jit(discriminator.fit, static_argnums=1)
    key = jax.random.PRNGKey(6)

    params, losses = fit(key, dc, data, d0, jnp.float32(1e-2))
    losses = np.asarray(losses)
    # The first loss: NumPy's masked MSE of the initial params on the first minibatch.
    idx = np.asarray(jax.random.randint(jax.random.split(key, dc.fit_steps)[0], (32,), 0, m))
    pred0 = np.asarray(discriminator.predict(dc, d0, x[idx]), np.float64)
    w = valid[idx]
    first = np.sum(w * (pred0 - y[idx]) ** 2) / np.sum(w)
    assert losses[0] == pytest.approx(first, rel=1e-5)
    assert losses[-10:].mean() < 0.1 * losses[0]
    pred = np.asarray(discriminator.predict(dc, params, x))
    assert np.abs(pred - c).max() < 0.1 < np.abs(pred0 - c).max()

    same, _ = fit(key, dc, data, d0, jnp.float32(0.0))
    jax.tree.map(np.testing.assert_array_equal, same, d0)

    # lr_decay = "cosine": the closed form lr (1 + cos(pi t / T)) / 2, the same first
    # step (lr at t = 0: the first two losses agree), then smaller steps.
    cos = dataclasses.replace(dc, lr_decay="cosine")
    t = np.arange(dc.fit_steps)
    want = 1e-2 * (1 + np.cos(np.pi * t / dc.fit_steps)) / 2
    np.testing.assert_allclose(
        discriminator.step_lrs(cos, 1e-2, dc.fit_steps), want, rtol=1e-5, atol=1e-9
    )
    np.testing.assert_array_equal(discriminator.step_lrs(dc, 1e-2, 3), np.full(3, np.float32(1e-2)))
    decayed, cos_losses = fit(key, cos, data, d0, jnp.float32(1e-2))
    assert np.asarray(cos_losses)[0] == losses[0] and np.asarray(cos_losses)[2] != losses[2]
    pred_cos = np.asarray(discriminator.predict(dc, decayed, x))
    assert np.abs(pred_cos - c).max() < 0.25 * np.abs(pred0 - c).max()


# ------------------------------------------- 4. load_policy vs the trainer's policy


def _observations(cfg):
    env = cfg.train_env()
    reset = jax.jit(functools.partial(rollout.env_reset, env), static_argnums=1)
    levels = [envs.curriculum_params(env.params, lv) for lv in range(len(envs.CURRICULUM))]
    states = [reset(jax.random.PRNGKey(10 + i), 16, p) for i, p in enumerate(levels)]
    obs = jnp.concatenate([s.obs for s in states])
    return env, obs, jnp.concatenate([s.metrics["g"] for s in states])


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    """A run directory with two seeds' stage-initialised params (what `msmar train`
    writes; the trained case is tests/test_train_cli.py's), its epsilon the median risk
    of the observations, so both branches of the switch act."""
    params = jax.vmap(functools.partial(_params, CFG))(jax.random.split(jax.random.PRNGKey(5), 2))
    _, obs, g = _observations(CFG)
    seed1 = jax.tree.map(lambda a: a[1], params)
    eps = float(np.median(np.asarray(switch.risk(CFG, seed1, obs, g))))
    cfg = config.resolve(tomllib.loads(TINY), "tiny", None, [*SMALLER, f"switch.epsilon={eps!r}"])
    run_dir = tmp_path_factory.mktemp("saved_run")
    run_io.save_run(run_dir, cfg, params)
    return run_dir


def test_load_policy_matches_the_evaluation_policy(saved):
    cfg, params = run_io.load_run(saved)
    env, obs, g = _observations(cfg)
    seen = run_io.observed_g(obs, env.config.max_obstacles, env.params)
    np.testing.assert_allclose(np.asarray(seen), np.asarray(g), rtol=0, atol=1e-4)

    policy = msmar_jax.load_policy(saved, seed=1, policy="combined")
    got = np.asarray(policy(obs))
    act = METHOD.policies["combined"].act
    assert act is switch.combined
    seed1 = jax.tree.map(lambda a: a[1], params)
    want, fired = switch.combined(cfg, seed1, METHOD.hyper(cfg), obs, g)
    fired = np.asarray(fired)
    assert 0 < fired.sum() < fired.size  # both branches act on this batch
    np.testing.assert_array_equal(got, np.asarray(want))

    seed0 = jax.tree.map(lambda a: a[0], params)
    other, _ = switch.combined(cfg, seed0, METHOD.hyper(cfg), obs, g)
    assert not np.allclose(np.asarray(other), got)  # seed 1's params, not seed 0's


# ------------------------------------------- stage 1's behaviour cloning (lead pursuit)


def _stage1(bc_weight: float):
    """The tiny config's stage 1 with `pursuit_bc_weight`: (cfg, stage, hyper, runner,
    env params, jitted warm-up chunk, jitted learning chunk), chunks of 3 steps."""
    cfg = config.resolve(tomllib.loads(TINY), "tiny", None,
                         [*SMALLER, f"pursuit_bc_weight={bc_weight!r}"])  # fmt: skip
    stage, hyper = METHOD.stage("pursuit"), METHOD.hyper(cfg)
    runner = jax.jit(functools.partial(stage.init, cfg))(jax.random.PRNGKey(4), hyper)
    warm, learn = jax.jit(stage.chunk(cfg, False)), jax.jit(stage.chunk(cfg, True))
    return cfg, stage, hyper, runner, stage.env_params(cfg, None), warm, learn


def test_stage1_bc_stores_the_lead_pursuit_action_of_each_stored_state():
    """With pursuit_bc_weight > 0 each stage-1 replay item carries the scripted lead
    pursuit's action at the item's own state (computed here from the game state before
    the step, not from the step's result); with 0 (the spec's loss) no demonstrator
    actions are stored."""
    from envs import reference

    cfg, _, hyper, runner, params, warm, _ = _stage1(0.4)
    env, before = cfg.pursuit_env(), runner.env_state
    lead = jax.vmap(functools.partial(reference.lead_pursuit, env.config, params))(
        before.pipeline_state
    )
    after, _ = warm(runner, {}, hyper, params)
    e = cfg.pursuit.envs_per_seed
    np.testing.assert_array_equal(np.asarray(after.buffer.items.obs[:e]), np.asarray(before.obs))
    # (to 1 ulp: the jitted chunk fuses the lead pursuit's arithmetic differently)
    np.testing.assert_allclose(np.asarray(after.buffer.items.demo_action[:e]),
                               np.asarray(lead), rtol=1e-6, atol=1e-6)  # fmt: skip
    stepped = after.buffer.items.demo_action[e : 2 * e]  # the next step's states differ
    assert float(jnp.max(jnp.abs(stepped - lead))) > 1e-3
    assert _stage1(0.0)[3].buffer.items.demo_action is None


def test_stage1_bc_weight_is_traced_into_the_update():
    """One compiled learning chunk, two traced bc weights: different actors (the weight
    reaches the actor loss), the same critic after the first update's critic step."""
    cfg, _, hyper, runner, params, warm, learn = _stage1(0.4)
    runner, _ = warm(runner, {}, hyper, params)
    other = {**hyper, "pursuit": hyper["pursuit"].replace(bc_weight=jnp.float32(4.0))}
    a, m_a = learn(runner, {}, hyper, params)
    b, m_b = learn(runner, {}, other, params)
    assert learn._cache_size() == 1
    a_b = (jax.tree.leaves(a.learner.actor_params), jax.tree.leaves(b.learner.actor_params))
    leaves = zip(*a_b, strict=True)
    assert any(not np.array_equal(x, y) for x, y in leaves)
    assert float(m_a["bc_loss"]) > 0.0 and np.isfinite(float(m_b["bc_loss"]))


def test_key_streams_come_from_the_one_table_and_differ_between_trainings():
    """Every stage of every method takes its key stream from methods.base.STREAMS; a
    stage shared between methods (same name) is the same training with the same stream,
    and different trainings never share one (they would draw the same random numbers).
    The ids are those the recorded runs were made with (tests/fixtures/tiny_record.json)."""
    from msmar_jax.methods.base import STREAMS

    seen = {}
    for name in methods.NAMES:
        for stage in methods.get(name).stages:
            assert stage.stream == STREAMS[stage.name], (name, stage.name)
            seen.setdefault(stage.name, set()).add(stage.stream)
    assert set(seen) == set(STREAMS) and all(len(v) == 1 for v in seen.values())
    assert len(set(STREAMS.values())) == len(STREAMS)
    assert STREAMS == {"pursuit": 1, "disc": 2, "recovery": 3, "negative_reward": 4,
                       "primal_dual": 5}  # fmt: skip


def test_traced_values_are_declared_once_on_the_hyper_dataclass():
    """core.traced by hand on a toy config: a field's value is its key's (float32, or a
    table's make()), the sources list the keys in field order, a gate is the static fact
    "> 0"; every stage's `traced` is its hyper class's sources, and the registry holds
    exactly the method folders, the default first."""
    import dataclasses
    import pathlib

    from flax import struct

    from msmar_jax.core import traced

    @dataclasses.dataclass(frozen=True)
    class Table:
        lr: float = 0.5

        def make(self):
            return {"lr": jnp.float32(self.lr * 2)}

    @dataclasses.dataclass(frozen=True)
    class Sub:
        w: float = 0.0

    @dataclasses.dataclass(frozen=True)
    class Cfg:
        opt: Table = Table()
        sub: Sub = Sub(w=0.25)
        eps: float = -0.1

    @struct.dataclass
    class Hyper:
        opt: dict = traced.field("opt")
        w: jax.Array = traced.field("sub.w", gate="sub.on")
        eps: jax.Array = traced.field("eps")

    h = traced.build(Hyper, Cfg())
    assert h.opt == {"lr": np.float32(1.0)} and h.eps.dtype == jnp.float32
    assert float(h.w) == 0.25 and float(h.eps) == float(np.float32(-0.1))
    assert traced.sources(Hyper) == ("opt", "sub.w", "eps")
    assert traced.gates(Hyper, Cfg()) == (("sub.on", True),)
    assert traced.gates(Hyper, Cfg(sub=Sub(w=0.0))) == (("sub.on", False),)
    for name in methods.NAMES:
        for stage in methods.get(name).stages:
            hyper = stage.hyper(config.load(config_path(), sets=[f"method={name}"]))
            assert stage.traced == traced.sources(type(hyper)), (name, stage.name)
    folders = sorted(p.parent.name for p in
                     pathlib.Path(methods.__file__).parent.glob("*/__init__.py"))  # fmt: skip
    assert methods.NAMES[0] == methods.DEFAULT and sorted(methods.NAMES) == folders


def config_path():
    from msmar_jax.cli import DEFAULT_CONFIG

    return DEFAULT_CONFIG


def test_danger_onsets_are_counted_by_the_policy_that_acted():
    """Stage 3's log fields (`recovery.observe`): an onset is danger after the step and
    not before; each is charged to the policy that acted (hand-built four envs)."""
    from types import SimpleNamespace

    from msmar_jax.methods.msmar import recovery

    def state(danger):
        return SimpleNamespace(metrics={"danger": jnp.asarray(danger, jnp.float32)})

    before, after = state([0, 0, 1, 0]), state([1, 1, 1, 0])  # envs 0, 1 enter danger
    switched = jnp.asarray([True, False, True, False])  # env 0 recovery, env 1 pursuit
    got = recovery.observe(None, before, switched, after)
    assert float(got["onset_pursuit"]) == 0.25 and float(got["onset_recovery"]) == 0.25
    got = recovery.observe(None, before, ~switched, state([0, 1, 0, 1]))
    assert float(got["onset_pursuit"]) == 0.0 and float(got["onset_recovery"]) == 0.5
