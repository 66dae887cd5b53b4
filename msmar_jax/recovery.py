"""Stage 3: the recovery policy inside the combined switching agent (DESIGN.md §3.4,
paper eq. 20).

The frozen pursuit policy acts while the switch is off; when max(g(s), max_k D_k(s)) >
epsilon the recovery policy acts, and only those transitions go to its replay, with
reward -C(s') (C = g, or g_clamped) plus the crash penalty, and its own discount (0.95).
Its critic bootstraps with Q'(s', pi_rec(s')) even where control hands back at s'.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from brax.envs.base import State as EnvState
from flax import struct

import envs
from msmar_jax import checks, ddpg, discriminator, replay
from msmar_jax.pursuit import (
    env_reset,
    env_step,
    episode_metrics,
    summarise,
    update_many,
    warmup_actions,
)

COSTS = ("g", "g_clamped")


@dataclasses.dataclass(frozen=True)
class RecoveryConfig:
    """Static recovery settings (the learner's shapes live in `ddpg`)."""

    ddpg: ddpg.DDPGConfig = ddpg.DDPGConfig(encoder="attention", updates_per_step=1)
    cost: str = "g"
    crash_penalty: float = -20.0
    # Departure from DESIGN.md §3.4 when > 0: reward += closing_weight (R - R') / 1000 m,
    # the range closed in the step, so that escapes keep the evader in front.
    closing_weight: float = 0.0
    # Departure from DESIGN.md §3.4 when > 0: the actor loss adds a behaviour-cloning term
    # toward the scripted look-ahead shield's action at each stored state (ddpg.actor_loss;
    # the shield is queried in training only, the learned actor acts alone at test time).
    bc_weight: float = 0.0

    def __post_init__(self):
        checks.one_of(self, "cost", COSTS)
        checks.in_range(self, "crash_penalty", -1e6, 0.0)
        checks.in_range(self, "closing_weight", 0.0, 1e3)
        checks.in_range(self, "bc_weight", 0.0, 1e3)


@struct.dataclass
class Frozen:
    """What the recovery stage reads but never changes."""

    pursuit_actor_params: object
    disc_params: object


@struct.dataclass
class RecoveryRunner:
    learner: ddpg.DDPGState
    env_state: EnvState
    buffer: replay.ReplayState
    key: jax.Array
    env_steps: jax.Array


def combined_action(
    pursuit_actor, rec_actor, disc_cfg, frozen: Frozen, rec_params, obs, g, epsilon
):
    """(pursuit action, recovery action, switch) for obs [E, OBS] and g [E]."""
    a_p = pursuit_actor.apply(frozen.pursuit_actor_params, obs)
    a_r = rec_actor.apply(rec_params, obs)
    switch = discriminator.risk(disc_cfg, frozen.disc_params, obs, g) > epsilon
    return a_p, a_r, switch


def recovery_transition(
    cfg: RecoveryConfig, state: EnvState, action, stepped: EnvState, demo_action=None
) -> ddpg.Transition:
    """The transition state -> stepped with the recovery reward -C(s') + crash penalty (+
    the closing term); `demo_action`: the demonstrator's action at state (bc only)."""
    cost = stepped.metrics["g"]
    if cfg.cost == "g_clamped":
        cost = jnp.maximum(cost, 0.0)
    reward = -cost + cfg.crash_penalty * stepped.metrics["crash"]
    closed = (state.metrics["range"] - stepped.metrics["range"]) / 1000.0
    reward = reward + cfg.closing_weight * closed
    obs = state.obs
    return ddpg.Transition(
        obs=obs, action=action, reward=reward, next_obs=stepped.obs,
        terminated=stepped.info["terminated"],
        demo_action=demo_action if cfg.bc_weight > 0.0 else None,
    )  # fmt: skip


def init_recovery(
    key: jax.Array, env: envs.PursuitEnv, cfg: RecoveryConfig, params: envs.EnvParams
) -> RecoveryRunner:
    k_learner, k_env, k_run = jax.random.split(key, 3)
    learner = ddpg.init_ddpg(k_learner, cfg.ddpg, env.observation_size)
    env_state = env_reset(env, k_env, cfg.ddpg.envs_per_seed, params)
    one = jax.tree.map(lambda a: a[0], env_state)
    example = recovery_transition(cfg, one, jnp.zeros((3,)), one, jnp.zeros((3,)))
    buffer = replay.init_replay(example, cfg.ddpg.buffer_capacity)
    return RecoveryRunner(learner, env_state, buffer, k_run, jnp.int32(0))


def make_recovery_chunk(
    env: envs.PursuitEnv, cfg: RecoveryConfig, disc_cfg, pursuit_cfg: ddpg.DDPGConfig,
    steps: int, learn: bool, demo_policy=None, bc_policy=None,
):  # fmt: skip
    """chunk(runner, frozen, hyper, env_params) -> (runner, metrics). With learn=False
    nothing is updated (warm-up) and the recovery actions are uniform random, or
    `demo_policy(env_config, env_params, game_state) -> action [3]` (e.g. the look-ahead
    shield of envs.reference) with the exploration noise, filling the replay with
    demonstrations of escapes. With cfg.bc_weight > 0, `bc_policy` (same signature) gives
    the demonstrator's action stored with every recovery transition."""
    if cfg.bc_weight > 0.0 and bc_policy is None:
        raise ValueError("recovery.bc_weight > 0 needs a bc_policy (the demonstrator)")
    pursuit_actor, rec_actor = pursuit_cfg.actor(), cfg.ddpg.actor()
    n = cfg.ddpg.envs_per_seed

    def demonstrate(params, env_state):
        if cfg.bc_weight == 0.0:
            return None
        return jax.vmap(lambda s: bc_policy(env.config, params, s))(env_state.pipeline_state)

    def body(runner: RecoveryRunner, _, frozen: Frozen, hyper: ddpg.Hyper, params):
        key, k_act, k_update = jax.random.split(runner.key, 3)
        obs, g = runner.env_state.obs, runner.env_state.metrics["g"]
        a_p, a_r, switch = combined_action(
            pursuit_actor, rec_actor, disc_cfg, frozen, runner.learner.actor_params, obs, g,
            hyper.epsilon,
        )  # fmt: skip
        if learn:
            a_r = ddpg.explore(k_act, a_r, hyper.noise_std)
        else:
            a_r = warmup_actions(env, params, runner.env_state, k_act, hyper, demo_policy)
        action = jnp.where(switch[:, None], a_r, a_p)
        env_state, stepped = env_step(env, runner.env_state, action, params)
        demo = demonstrate(params, runner.env_state)
        transition = recovery_transition(cfg, runner.env_state, action, stepped, demo)
        buf = replay.add(runner.buffer, transition, switch)
        learner, metrics = runner.learner, {}
        if learn:
            learner, metrics = update_many(
                cfg.ddpg, learner, buf, k_update, hyper, bc_weight=cfg.bc_weight
            )
        metrics = {
            **metrics, **episode_metrics(stepped),
            "switch_fraction": jnp.mean(switch), "danger": jnp.mean(stepped.metrics["danger"]),
        }  # fmt: skip
        return RecoveryRunner(learner, env_state, buf, key, runner.env_steps + n), metrics

    def chunk(runner: RecoveryRunner, frozen: Frozen, hyper: ddpg.Hyper, params):
        runner, metrics = jax.lax.scan(
            lambda r, x: body(r, x, frozen, hyper, params), runner, None, steps
        )
        return runner, summarise(metrics)

    return chunk
