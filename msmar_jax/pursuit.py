"""Stage 1: the DDPG pursuit policy in the obstacle-free `pursuit` scenario (DESIGN.md
§3.5). One jitted chunk = `lax.scan` over K env steps of E envs with their updates;
vmap over runs trains many seeds in one compiled call."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from brax.envs.base import State as EnvState
from flax import struct

import envs
from msmar_jax import ddpg, replay


@struct.dataclass
class RunnerState:
    learner: ddpg.DDPGState
    env_state: EnvState
    buffer: replay.ReplayState
    key: jax.Array
    env_steps: jax.Array


def env_reset(env: envs.PursuitEnv, key: jax.Array, n: int, params: envs.EnvParams) -> EnvState:
    return jax.vmap(lambda k: env.reset(k, params))(jax.random.split(key, n))


def env_step(env: envs.PursuitEnv, state: EnvState, action: jax.Array, params: envs.EnvParams):
    """Auto-reset step of E envs: (continue-from state, stepped state)."""
    return jax.vmap(lambda s, a: envs.auto_reset_step(env, s, a, params))(state, action)


def transition(obs: jax.Array, action: jax.Array, stepped: EnvState) -> ddpg.Transition:
    return ddpg.Transition(
        obs=obs,
        action=action,
        reward=stepped.reward,
        next_obs=stepped.obs,
        terminated=stepped.info["terminated"],
    )


def episode_metrics(stepped: EnvState) -> dict[str, jax.Array]:
    done = stepped.done
    return {
        "episodes": jnp.sum(done),
        "successes": jnp.sum(stepped.metrics["success"]),
        "crashes": jnp.sum(stepped.metrics["crash"]),
        "reward": jnp.mean(stepped.reward),
    }


def init_runner(
    key: jax.Array, env: envs.PursuitEnv, cfg: ddpg.DDPGConfig, params: envs.EnvParams
) -> RunnerState:
    k_learner, k_env, k_run = jax.random.split(key, 3)
    learner = ddpg.init_ddpg(k_learner, cfg, env.observation_size)
    env_state = env_reset(env, k_env, cfg.envs_per_seed, params)
    example = transition(env_state.obs[0], jnp.zeros((3,)), jax.tree.map(lambda a: a[0], env_state))
    buffer = replay.init_replay(example, cfg.buffer_capacity)
    return RunnerState(learner, env_state, buffer, k_run, jnp.int32(0))


def make_chunk(
    env: envs.PursuitEnv, cfg: ddpg.DDPGConfig, steps: int, learn: bool, demo_policy=None
):
    """chunk(runner, hyper, env_params) -> (runner, metrics summed/averaged over the chunk).
    With learn=False nothing is updated (warm-up) and the actions are uniform random, or
    `demo_policy(env_config, env_params, game_state) -> action [3]` (e.g. the scripted
    lead pursuit of envs.reference) with the exploration noise, filling the replay with
    demonstrations."""
    actor = cfg.actor()

    def body(runner: RunnerState, _, hyper: ddpg.Hyper, params: envs.EnvParams):
        key, k_act, k_update = jax.random.split(runner.key, 3)
        obs = runner.env_state.obs
        if learn:
            action = actor.apply(runner.learner.actor_params, obs)
            action = ddpg.explore(k_act, action, hyper.noise_std)
        else:
            action = warmup_actions(env, params, runner.env_state, k_act, hyper, demo_policy)
        env_state, stepped = env_step(env, runner.env_state, action, params)
        buf = replay.add(runner.buffer, transition(obs, action, stepped))
        learner, metrics = runner.learner, {}
        if learn:
            learner, metrics = update_many(cfg, learner, buf, k_update, hyper)
        metrics = {**metrics, **episode_metrics(stepped)}
        runner = RunnerState(learner, env_state, buf, key, runner.env_steps + cfg.envs_per_seed)
        return runner, metrics

    def chunk(runner: RunnerState, hyper: ddpg.Hyper, params: envs.EnvParams):
        runner, metrics = jax.lax.scan(lambda r, x: body(r, x, hyper, params), runner, None, steps)
        return runner, summarise(metrics)

    return chunk


def warmup_actions(env, params, env_state: EnvState, key, hyper: ddpg.Hyper, demo_policy):
    """Warm-up actions [E, 3]: `demo_policy(env_config, env_params, game_state)` with the
    exploration noise, or (demo_policy None) uniform random in [-1, 1]."""
    if demo_policy is None:
        return jax.random.uniform(key, (env_state.obs.shape[0], 3), minval=-1.0, maxval=1.0)
    demo = jax.vmap(lambda s: demo_policy(env.config, params, s))(env_state.pipeline_state)
    return ddpg.explore(key, demo, hyper.noise_std)


def update_many(cfg, learner, buf, key, hyper, critic_loss_fn=ddpg.critic_loss, bc_weight=0.0):
    """cfg.updates_per_step DDPG updates on fresh samples; metrics averaged."""

    def one(learner, k):
        batch = replay.sample(buf, k, cfg.batch_size)
        return ddpg.update(cfg, learner, batch, hyper, critic_loss_fn, bc_weight)

    learner, metrics = jax.lax.scan(one, learner, jax.random.split(key, cfg.updates_per_step))
    return learner, jax.tree.map(jnp.mean, metrics)


def summarise(metrics: dict[str, jax.Array]) -> dict[str, jax.Array]:
    """Counts summed over the chunk's steps, everything else averaged."""
    counts = ("episodes", "successes", "crashes")
    return {k: jnp.sum(v) if k in counts else jnp.mean(v) for k, v in metrics.items()}
