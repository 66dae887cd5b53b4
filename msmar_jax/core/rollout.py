"""The one rollout library of the DDPG stages (docs/method.md 3.5): a `Runner` (learner, E
auto-resetting envs, replay, key), env reset and step, transitions, episode metrics,
warm-up actions, and one generic chunk: `lax.scan` over K env steps of one run with its
updates. What differs between stages (how the action is chosen, which transitions are
stored and with what reward, extra metrics) is a `Step` of plain functions; the run axis
is added by the caller (`msmar_jax.runs.spec.over_runs`). A stage may keep its replay's
transitions packed (`TransitionCodec`: the env's observations without the obstacle slots
no observation of the stage fills, 0/1 features as bits), exactly: sampling decodes them
bitwise.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import State as EnvState
from flax import struct

import envs
from msmar_jax.core import ddpg, replay

COUNTS = ("episodes", "successes", "crashes")  # summed over a chunk; the rest averaged
BINARY_FEATURES = 2  # the last obstacle features, 0 or 1: one-hot sphere, cylinder


@struct.dataclass
class Runner:
    """Everything one run of a DDPG stage carries from step to step."""

    learner: ddpg.DDPGState
    env_state: EnvState
    buffer: replay.ReplayState
    key: jax.Array
    env_steps: jax.Array


def env_reset(env: envs.PursuitEnv, key: jax.Array, n: int, params: envs.EnvParams) -> EnvState:
    return jax.vmap(functools.partial(env.reset, params=params))(jax.random.split(key, n))


def _auto_reset_step(env, params, state, action):
    return envs.auto_reset_step(env, state, action, params)


def env_step(env: envs.PursuitEnv, state: EnvState, action: jax.Array, params: envs.EnvParams):
    """Auto-reset step of E envs: (continue-from state, stepped state)."""
    return jax.vmap(functools.partial(_auto_reset_step, env, params))(state, action)


def transition(obs: jax.Array, action: jax.Array, stepped: EnvState) -> ddpg.Transition:
    """The env's own reward and termination (the pursuit stage's transition)."""
    return ddpg.Transition(
        obs=obs,
        action=action,
        reward=stepped.reward,
        next_obs=stepped.obs,
        terminated=stepped.info["terminated"],
    )


def _binary(x: jax.Array) -> jax.Array:
    """x is exactly +0.0 or 1.0 (what a bit gives back)."""
    return (jax.lax.bitcast_convert_type(x, jnp.uint32) == 0) | (x == 1.0)


def _zero(x: jax.Array) -> jax.Array:
    """x is exactly +0.0."""
    return jax.lax.bitcast_convert_type(x, jnp.uint32) == 0


@dataclasses.dataclass(frozen=True)
class ObservationCodec:
    """The env's observation [..., OBS] (envs/observation.py) stored exactly in less: the
    ego features and the first `slots` obstacle slots' continuous features as float32,
    their one-hot features and mask entries as bools (`bits`), and nothing of the slots
    beyond `slots`, which are empty (all +0.0) where at most `slots` obstacles are active
    (observations sort filled slots first). `encode` also says per row whether it holds
    (every dropped entry +0.0, every bit entry +0.0 or 1.0); decoding such a row gives
    its observation back bitwise."""

    max_obstacles: int
    slots: int

    def __post_init__(self):
        if not 0 <= self.slots <= self.max_obstacles:
            raise ValueError(f"slots={self.slots} must be in [0, {self.max_obstacles}]")

    @property
    def bits(self) -> int:
        return self.slots * (BINARY_FEATURES + 1)

    def encode(self, obs: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        """(values f32 [..., E + slots x (F - 2)], bits bool [..., slots x 3], ok [...])."""
        ego, feats, mask = envs.split_observation(obs, self.max_obstacles)
        k, lead, cut = self.slots, obs.shape[:-1], BINARY_FEATURES
        kept = feats[..., :k, :]
        continuous = kept[..., :-cut].reshape(*lead, k * (envs.OBSTACLE_FEATURES - cut))
        binary = jnp.concatenate([kept[..., -cut:].reshape(*lead, k * cut), mask[..., :k]], -1)
        ok = (
            jnp.all(_binary(binary), axis=-1)
            & jnp.all(_zero(feats[..., k:, :]), axis=(-2, -1))
            & jnp.all(_zero(mask[..., k:]), axis=-1)
        )
        return jnp.concatenate([ego, continuous], -1), binary == 1.0, ok

    def decode(self, values: jax.Array, bits: jax.Array) -> jax.Array:
        """The observations [..., OBS] of `encode`'s values and bits."""
        k, n, f, cut = self.slots, self.max_obstacles, envs.OBSTACLE_FEATURES, BINARY_FEATURES
        lead, f32 = values.shape[:-1], jnp.float32
        continuous = values[..., envs.EGO_SIZE :].reshape(*lead, k, f - cut)
        onehot = bits[..., : k * cut].reshape(*lead, k, cut).astype(f32)
        return jnp.concatenate(
            [
                values[..., : envs.EGO_SIZE],
                jnp.concatenate([continuous, onehot], -1).reshape(*lead, k * f),
                jnp.zeros((*lead, (n - k) * f), f32),  # the slots no observation fills
                bits[..., k * cut :].astype(f32),  # the mask of the kept slots
                jnp.zeros((*lead, n - k), f32),
            ],
            axis=-1,
        )


@struct.dataclass
class PackedTransition:
    """A `ddpg.Transition` as a replay stores it with a `TransitionCodec`: both
    observations' values, and their bits with `terminated` packed 8 to a byte."""

    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    flags: jax.Array  # uint8 [ceil((2 x codec bits + 1) / 8)]
    demo_action: jax.Array | None = None


@dataclasses.dataclass(frozen=True)
class TransitionCodec:
    """`ddpg.Transition` rows [B] kept exactly as `PackedTransition`s (replay.Codec):
    obs and next_obs through `obs` (an `ObservationCodec`), terminated as a bit."""

    obs: ObservationCodec

    def encode(self, t: ddpg.Transition) -> tuple[PackedTransition, jax.Array]:
        obs, obs_bits, obs_ok = self.obs.encode(t.obs)
        nxt, nxt_bits, nxt_ok = self.obs.encode(t.next_obs)
        term = t.terminated[..., None]
        bits = jnp.concatenate([obs_bits, nxt_bits, term == 1.0], axis=-1)
        flags = jnp.packbits(bits, axis=-1)
        packed = PackedTransition(obs, t.action, t.reward, nxt, flags, t.demo_action)
        return packed, obs_ok & nxt_ok & _binary(t.terminated)

    def decode(self, p: PackedTransition) -> ddpg.Transition:
        n = self.obs.bits
        bits = jnp.unpackbits(p.flags, axis=-1, count=2 * n + 1).astype(bool)
        return ddpg.Transition(
            obs=self.obs.decode(p.obs, bits[..., :n]), action=p.action, reward=p.reward,
            next_obs=self.obs.decode(p.next_obs, bits[..., n : 2 * n]),
            terminated=bits[..., 2 * n].astype(jnp.float32), demo_action=p.demo_action,
        )  # fmt: skip


def on_stored_rows(fn: Callable, xs, store: jax.Array, tiers: tuple[int, ...]):
    """fn over the rows of `xs` (a pytree with leading axis E) where `store` [E] is true:
    [E, ...] with fn's rows there and zeros elsewhere. fn runs on the stored rows
    gathered, in the smallest of `tiers` rows that holds them (every row when more are
    stored; `lax.switch` over the tiers). Exactly fn over every row at the stored rows
    where fn's rows do not depend on how many rows share its call (a per-row function;
    tests/test_method_units.py checks the shield's)."""
    n = store.shape[0]
    tiers = tuple(sorted(t for t in set(tiers) if 0 < t < n))

    def every(xs):
        keep = lambda r: jnp.where(store.reshape((n,) + (1,) * (r.ndim - 1)), r, 0)  # noqa: E731
        return jax.tree.map(keep, fn(xs))

    if not tiers:
        return every(xs)

    def gathered(k):
        def branch(xs):
            idx = jnp.nonzero(store, size=k, fill_value=n)[0]  # n: past the stored rows
            rows = fn(jax.tree.map(lambda x: x[jnp.minimum(idx, n - 1)], xs))
            return jax.tree.map(
                lambda r: jnp.zeros((n, *r.shape[1:]), r.dtype).at[idx].set(r, mode="drop"),
                rows)  # fmt: skip

        return branch

    count = jnp.sum(store)
    which = jnp.sum(count > jnp.asarray(tiers))  # 0 .. len(tiers): the tier, or every row
    return jax.lax.switch(which, [*(gathered(k) for k in tiers), every], xs)


def episode_metrics(stepped: EnvState) -> dict[str, jax.Array]:
    return {
        "episodes": jnp.sum(stepped.done),
        "successes": jnp.sum(stepped.metrics["success"]),
        "crashes": jnp.sum(stepped.metrics["crash"]),
        "reward": jnp.mean(stepped.reward),
    }


def init_runner(
    key: jax.Array, env: envs.PursuitEnv, cfg: ddpg.DDPGConfig, params: envs.EnvParams,
    make_transition: Callable = None, codec: replay.Codec | None = None,
) -> Runner:  # fmt: skip
    """A fresh runner of one run: learner, cfg.envs_per_seed envs reset with `params`, and
    an empty replay shaped like `make_transition(state, action, stepped)` of one env
    (default: the env's own transition), stored through `codec` (None: as it is)."""
    k_learner, k_env, k_run = jax.random.split(key, 3)
    learner = ddpg.init_ddpg(k_learner, cfg, env.observation_size)
    env_state = env_reset(env, k_env, cfg.envs_per_seed, params)
    one = jax.tree.map(lambda a: a[0], env_state)
    if make_transition is None:
        example = transition(one.obs, jnp.zeros((3,)), one)
    else:
        example = make_transition(one, jnp.zeros((3,)), one)
    buffer = replay.init_replay(example, cfg.buffer_capacity, codec)
    return Runner(learner, env_state, buffer, k_run, jnp.int32(0))


def warmup_actions(env, params, env_state: EnvState, key, noise_std, demo_policy):
    """Warm-up actions [E, 3]: `demo_policy(env_config, env_params, game_state)` with the
    exploration noise, or (demo_policy None) uniform random in [-1, 1]."""
    if demo_policy is None:
        return jax.random.uniform(key, (env_state.obs.shape[0], 3), minval=-1.0, maxval=1.0)
    demo = jax.vmap(functools.partial(demo_policy, env.config, params))(env_state.pipeline_state)
    return ddpg.explore(key, demo, noise_std)


@dataclasses.dataclass(frozen=True)
class Step:
    """The static description of one env step of a DDPG stage (`chunk`).

    act(step, runner, frozen, hyper, env_params, key) -> (action [E, 3], store [E] or None
        (which transitions enter the replay; None: all), extra metrics {name: scalar});
    make_transition(step, hyper, env_params, state, action, stepped, store) ->
        ddpg.Transition (only the rows where `store` is true enter the replay);
    learner_hyper(hyper) -> (ddpg.Hyper, bc_weight or None): what the updates read;
    averaged: names of the stepped env metrics also averaged over the chunk;
    observe(step, state, store, stepped) -> {name: scalar} (or None): metrics of the
    transition that need both states and the act's `store` (averaged over the chunk).
    `frozen` is what the stage reads but never changes (earlier stages' params); `hyper`
    is the run's traced hyper values; both reach the functions unchanged."""

    env: envs.PursuitEnv
    ddpg: ddpg.DDPGConfig
    learn: bool
    act: Callable
    make_transition: Callable
    learner_hyper: Callable
    options: object = None  # stage-specific static values (policies, networks, configs)
    averaged: tuple[str, ...] = ()  # env metrics of the stepped state averaged per chunk
    # update(step, learner, buf, key, hyper, state, stepped, frozen) -> (learner, metrics):
    # the learning of one step; None: `ddpg.update_many` with `learner_hyper(hyper)`
    update: Callable | None = None
    observe: Callable | None = None


def step(spec: Step, frozen, hyper, env_params, runner: Runner, _):
    """One env step of every env of a run, the replay write and (learning) the updates."""
    key, k_act, k_update = jax.random.split(runner.key, 3)
    action, store, extra = spec.act(spec, runner, frozen, hyper, env_params, k_act)
    env_state, stepped = env_step(spec.env, runner.env_state, action, env_params)
    item = spec.make_transition(spec, hyper, env_params, runner.env_state, action, stepped,
                                store)  # fmt: skip
    buf = replay.add(runner.buffer, item, store)
    learner, metrics = runner.learner, {}
    if spec.learn and spec.update is not None:
        learner, metrics = spec.update(spec, learner, buf, k_update, hyper, runner.env_state,
                                       stepped, frozen)  # fmt: skip
    elif spec.learn:
        ddpg_hyper, bc_weight = spec.learner_hyper(hyper)
        learner, metrics = ddpg.update_many(
            spec.ddpg, learner, buf, k_update, ddpg_hyper, bc_weight
        )
    averaged = {k: jnp.mean(stepped.metrics[k]) for k in spec.averaged}
    if spec.observe is not None:
        averaged.update(spec.observe(spec, runner.env_state, store, stepped))
    metrics = {**metrics, **episode_metrics(stepped), **extra, **averaged}
    n = runner.env_state.obs.shape[0]
    return Runner(learner, env_state, buf, key, runner.env_steps + n), metrics


def chunk(spec: Step, steps: int, runner: Runner, frozen, hyper, env_params):
    """`steps` env steps of one run: (runner, metrics summed or averaged over the chunk)."""
    body = functools.partial(step, spec, frozen, hyper, env_params)
    runner, metrics = jax.lax.scan(body, runner, None, steps)
    return runner, summarise(metrics)


def summarise(metrics: dict[str, jax.Array]) -> dict[str, jax.Array]:
    """Counts summed over the chunk's steps, everything else averaged."""
    return {k: jnp.sum(v) if k in COUNTS else jnp.mean(v) for k, v in metrics.items()}


def chunk_row(runner: Runner, metrics) -> dict:
    """Host-side row of one chunk of runners [R]: env steps per run, success and crash
    rates over all runs' finished episodes, every other metric averaged over runs. A
    replay that met an item its codec cannot store exactly stops the run here."""
    if not bool(jnp.all(runner.buffer.exact)):
        raise RuntimeError(
            "replay: an item could not be stored exactly by its codec "
            f"({runner.buffer.codec}); the observation layout broke the codec's assumption"
        )
    m = jax.device_get(metrics)
    episodes = jnp.maximum(jnp.sum(m["episodes"]), 1)
    row = {"env_steps": int(runner.env_steps[0])}
    row["success"] = float(jnp.sum(m["successes"]) / episodes)
    row["crash"] = float(jnp.sum(m["crashes"]) / episodes)
    for k, v in m.items():
        if k not in COUNTS:
            row[k] = float(jnp.mean(v))
    row["per_run"] = per_run_values(m)
    return row


def per_run_values(m: dict) -> dict[str, list[float]]:
    """Each run's own numbers of a chunk (the curves' bands over seeds): its success and
    crash rates over its finished episodes (NaN where none finished) and every averaged
    metric."""
    ep = np.asarray(m["episodes"], np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = {"success": np.where(ep > 0, np.asarray(m["successes"]) / ep, np.nan),
               "crash": np.where(ep > 0, np.asarray(m["crashes"]) / ep, np.nan)}  # fmt: skip
    out.update({k: np.asarray(v, np.float64) for k, v in m.items() if k not in COUNTS})
    return {k: [float(x) for x in np.ravel(v)] for k, v in out.items()}


def runner_bytes(
    init: Callable, runs: int, cfg: ddpg.DDPGConfig, at_once: int | None = None
) -> int:
    """Memory of a DDPG stage for `runs` runs: the runners exactly (`jax.eval_shape` of
    the one-run `init()`: replays, env states, params, optimiser states, keys), plus one
    update's batch and activations for the `at_once` runs computed together (all of them
    under vmap; one under the runs axis "map", which updates the runners in place)."""
    one = jax.eval_shape(init)
    item = replay.item_bytes(one.buffer)
    at_once = runs if at_once is None else at_once
    return runs * replay.tree_bytes(one) + ddpg.update_bytes(at_once, cfg, item)


class DDPGStage:
    """What every DDPG stage built on this module shares (its runner is a `Runner`):
    a subclass gives `ddpg_config(cfg)` and `init`, the rest of the Stage protocol's
    bookkeeping is here."""

    def ddpg_config(self, cfg) -> ddpg.DDPGConfig:
        raise NotImplementedError

    def env_steps(self, cfg) -> int:
        return cfg.chunk_steps * self.ddpg_config(cfg).envs_per_seed

    def static(self, cfg) -> tuple:
        return ()

    def result(self, runner: Runner):
        return runner.learner.actor_params

    def watched(self, runner: Runner):
        return runner.learner.actor_params, runner.learner.critic_params

    def report(self, cfg, runner, metrics, hyper):
        return chunk_row(runner, metrics), None

    def memory(self, cfg, runs: int) -> int:
        init = functools.partial(self.init, cfg, jax.random.PRNGKey(0), None)
        at_once = 1 if cfg.runs_axis == "map" else runs
        return runner_bytes(init, runs, self.ddpg_config(cfg), at_once)
