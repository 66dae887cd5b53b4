"""The game as a brax `Env` (registered as `msmar_pursuit`) and msmar's own auto-reset.

brax's `AutoResetWrapper` returns every finished env to its *first* start (it caches
`first_pipeline_state`), so learners here use :func:`auto_reset_step`, which draws a
fresh start from a fresh key carried in the game state. All game state lives in
`State.pipeline_state` (a :class:`envs.core.GameState`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from brax.envs import base as brax_base
from brax.envs import register_environment
from brax.envs.wrappers.training import Wrapper

from envs import core
from envs.observation import observation_size
from envs.params import EnvConfig, EnvParams, make_params

METRIC_KEYS = ("success", "crash", "danger", "g", "l", "range", "d_obs")


def _metrics(info: core.StepInfo) -> dict[str, jax.Array]:
    return {k: jnp.asarray(getattr(info, k), jnp.float32) for k in METRIC_KEYS}


def _info(info: core.StepInfo) -> dict[str, jax.Array]:
    return {
        "terminated": info.terminated.astype(jnp.float32),
        "truncated": info.truncated.astype(jnp.float32),
    }


class PursuitEnv(brax_base.Env):
    """UAV pursuit-evasion env. `reset(key)` / `step(state, action)` use the env's own
    params; pass `params=` to use traced ones (curriculum levels, sweeps)."""

    def __init__(self, config: EnvConfig, params: EnvParams):
        self.config = config
        self.params = params

    @property
    def observation_size(self) -> int:
        return observation_size(self.config.max_obstacles)

    @property
    def action_size(self) -> int:
        return 3

    @property
    def backend(self) -> str:
        return "jax"

    def reset(self, rng: jax.Array, params: EnvParams | None = None) -> brax_base.State:
        params = self.params if params is None else params
        gs = core.reset(self.config, params, rng)
        info = core.outcome(self.config, params, gs)
        zero = jnp.zeros((), jnp.float32)
        return brax_base.State(
            pipeline_state=gs,
            obs=core.initial_observation(self.config, params, gs),
            reward=zero,
            done=zero,
            metrics=_metrics(info),
            info=_info(info.replace(terminated=jnp.zeros((), bool))),
        )

    def step(
        self, state: brax_base.State, action: jax.Array, params: EnvParams | None = None
    ) -> brax_base.State:
        params = self.params if params is None else params
        gs, obs, reward, info = core.step(self.config, params, state.pipeline_state, action)
        done = (info.terminated | info.truncated).astype(jnp.float32)
        return state.replace(
            pipeline_state=gs,
            obs=obs,
            reward=reward,
            done=done,
            metrics=_metrics(info),
            info={**state.info, **_info(info)},
        )


def auto_reset_step(
    env: PursuitEnv, state: brax_base.State, action: jax.Array, params: EnvParams | None = None
) -> tuple[brax_base.State, brax_base.State]:
    """Step one env; where it is done, continue from a fresh start drawn from a key split
    off the env's own key. Returns (state to continue from, the stepped state itself,
    which holds the transition's terminal observation, reward, done and info)."""
    stepped = env.step(state, action, params)
    key_reset = jax.random.fold_in(stepped.pipeline_state.key, 1)
    fresh = env.reset(key_reset, params)
    done = stepped.done > 0
    nxt = jax.tree.map(lambda a, b: jnp.where(done, a, b), fresh, stepped)
    return nxt.replace(reward=stepped.reward, done=stepped.done), stepped


class FreshAutoResetWrapper(Wrapper):
    """brax-style auto-reset with fresh starts: like brax's `AutoResetWrapper`, but a done
    env restarts from a newly drawn start. Works on batched (vmapped) states."""

    def reset(self, rng: jax.Array) -> brax_base.State:
        return self.env.reset(rng)

    def step(self, state: brax_base.State, action: jax.Array) -> brax_base.State:
        base = self.env.unwrapped
        if state.obs.ndim > 1:
            nxt, _ = jax.vmap(lambda s, a: auto_reset_step(base, s, a))(state, action)
        else:
            nxt, _ = auto_reset_step(base, state, action)
        return nxt


def make(scenario: str = "pursuit", **overrides) -> PursuitEnv:
    """Build the env: `scenario` and static settings (evader, max_obstacles, substeps,
    evader_every, evader_hold) plus any EnvParams field as keyword overrides."""
    static = {k: overrides.pop(k) for k in list(overrides) if k in EnvConfig.__dataclass_fields__}
    config = EnvConfig(scenario=scenario, **static)
    return PursuitEnv(config, make_params(config, **overrides))


register_environment("msmar_pursuit", make)
