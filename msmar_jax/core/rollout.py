"""The one rollout library of the DDPG stages (DESIGN.md §3.5): a `Runner` (learner, E
auto-resetting envs, replay, key), env reset and step, transitions, episode metrics,
warm-up actions, and one generic chunk: `lax.scan` over K env steps of one run with its
updates. What differs between stages (how the action is chosen, which transitions are
stored and with what reward, extra metrics) is a `Step` of plain functions; the run axis
is added by the caller (`msmar_jax.runs.spec.over_runs`).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp
from brax.envs.base import State as EnvState
from flax import struct

import envs
from msmar_jax.core import ddpg, replay

COUNTS = ("episodes", "successes", "crashes")  # summed over a chunk; the rest averaged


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


def episode_metrics(stepped: EnvState) -> dict[str, jax.Array]:
    return {
        "episodes": jnp.sum(stepped.done),
        "successes": jnp.sum(stepped.metrics["success"]),
        "crashes": jnp.sum(stepped.metrics["crash"]),
        "reward": jnp.mean(stepped.reward),
    }


def init_runner(
    key: jax.Array, env: envs.PursuitEnv, cfg: ddpg.DDPGConfig, params: envs.EnvParams,
    make_transition: Callable = None,
) -> Runner:  # fmt: skip
    """A fresh runner of one run: learner, cfg.envs_per_seed envs reset with `params`, and
    an empty replay shaped like `make_transition(state, action, stepped)` of one env
    (default: the env's own transition)."""
    k_learner, k_env, k_run = jax.random.split(key, 3)
    learner = ddpg.init_ddpg(k_learner, cfg, env.observation_size)
    env_state = env_reset(env, k_env, cfg.envs_per_seed, params)
    one = jax.tree.map(lambda a: a[0], env_state)
    if make_transition is None:
        example = transition(one.obs, jnp.zeros((3,)), one)
    else:
        example = make_transition(one, jnp.zeros((3,)), one)
    buffer = replay.init_replay(example, cfg.buffer_capacity)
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
    make_transition(step, hyper, env_params, state, action, stepped) -> ddpg.Transition;
    learner_hyper(hyper) -> (ddpg.Hyper, bc_weight or None): what the updates read;
    averaged: names of the stepped env metrics also averaged over the chunk.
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


def step(spec: Step, frozen, hyper, env_params, runner: Runner, _):
    """One env step of every env of a run, the replay write and (learning) the updates."""
    key, k_act, k_update = jax.random.split(runner.key, 3)
    action, store, extra = spec.act(spec, runner, frozen, hyper, env_params, k_act)
    env_state, stepped = env_step(spec.env, runner.env_state, action, env_params)
    item = spec.make_transition(spec, hyper, env_params, runner.env_state, action, stepped)
    buf = replay.add(runner.buffer, item, store)
    learner, metrics = runner.learner, {}
    if spec.learn:
        ddpg_hyper, bc_weight = spec.learner_hyper(hyper)
        learner, metrics = ddpg.update_many(
            spec.ddpg, learner, buf, k_update, ddpg_hyper, bc_weight
        )
    averaged = {k: jnp.mean(stepped.metrics[k]) for k in spec.averaged}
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
    rates over all runs' finished episodes, every other metric averaged over runs."""
    m = jax.device_get(metrics)
    episodes = jnp.maximum(jnp.sum(m["episodes"]), 1)
    row = {"env_steps": int(runner.env_steps[0])}
    row["success"] = float(jnp.sum(m["successes"]) / episodes)
    row["crash"] = float(jnp.sum(m["crashes"]) / episodes)
    for k, v in m.items():
        if k not in COUNTS:
            row[k] = float(jnp.mean(v))
    return row


def runner_bytes(init: Callable, runs: int, cfg: ddpg.DDPGConfig) -> int:
    """Memory of a DDPG stage for `runs` runs: the runners exactly (`jax.eval_shape` of
    the one-run `init()`: replays, env states, params, optimiser states, keys), plus one
    update's batch and activations."""
    one = jax.eval_shape(init)
    item = replay.item_bytes(one.buffer)
    return runs * replay.tree_bytes(one) + ddpg.update_bytes(runs, cfg, item)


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
        return runner_bytes(init, runs, self.ddpg_config(cfg))
