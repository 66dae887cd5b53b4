"""The game as a brax `Env` (registered as `msmar_pursuit`) and msmar's own auto-reset.

brax's `AutoResetWrapper` returns every finished env to its *first* start (it caches
`first_pipeline_state`), so learners here use :func:`auto_reset_step`, which draws a
fresh start from a fresh key carried in the game state. All game state lives in
`State.pipeline_state` (a :class:`envs.core.GameState`).
"""

from __future__ import annotations

import contextlib
import io
import numbers

import jax
import jax.numpy as jnp

with contextlib.redirect_stdout(io.StringIO()):  # brax prints "Failed to import warp"
    from brax.envs import base as brax_base
    from brax.envs import register_environment
    from brax.envs.wrappers.training import Wrapper

from envs import core
from envs.observation import observation_size
from envs.params import DEFAULTS, EnvConfig, EnvParams, make_params, suggest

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
        """One step with `action` [..., 3] (the state's batch shape, then 3; clipped to
        [-1, 1]; another shape raises ValueError). A non-finite action is ended as a
        failure: done = 1, metrics["crash"] = 1, the crash penalty in the reward, a finite
        observation (see :func:`envs.core.step`).
        Every metrics key of `state` is kept (the env's own ones updated), so metrics a
        wrapper adds, like brax's `EvalWrapper`'s "reward", survive a `lax.scan`."""
        params = self.params if params is None else params
        gs, obs, reward, info = core.step(self.config, params, state.pipeline_state, action)
        done = (info.terminated | info.truncated).astype(jnp.float32)
        return state.replace(
            pipeline_state=gs,
            obs=obs,
            reward=reward,
            done=done,
            metrics={**state.metrics, **_metrics(info)},  # keys that wrappers add survive
            info={**state.info, **_info(info)},
        )


def _where_done(done: jax.Array, a: jax.Array, b: jax.Array) -> jax.Array:
    """a where `done` (shape [...]) else b, for leaves of shape [..., *rest]."""
    return jnp.where(jnp.reshape(done, done.shape + (1,) * (a.ndim - done.ndim)), a, b)


def _restart_done(
    env: PursuitEnv, stepped: brax_base.State, params: EnvParams | None
) -> brax_base.State:
    """`stepped` with each done env's game state, observation and metrics replaced by a
    fresh start drawn from a key split off that env's own key. Works for any batch shape
    [...] (that of `stepped.done`). The env's metrics describe the state to continue from
    (so `metrics["g"]` is always g of the current state, as learners need); reward, done,
    info (terminated / truncated) and any metrics a wrapper added stay those of the
    transition."""
    done = stepped.done > 0
    game_keys = stepped.pipeline_state.key
    flat = jnp.reshape(game_keys, (-1,) + game_keys.shape[done.ndim :])
    fresh = jax.vmap(lambda k: env.reset(jax.random.fold_in(k, 1), params))(flat)
    fresh = jax.tree.map(lambda a: jnp.reshape(a, done.shape + a.shape[1:]), fresh)
    return stepped.replace(
        pipeline_state=jax.tree.map(
            lambda a, b: _where_done(done, a, b), fresh.pipeline_state, stepped.pipeline_state
        ),
        obs=_where_done(done, fresh.obs, stepped.obs),
        metrics={
            **stepped.metrics,
            **{k: _where_done(done, a, stepped.metrics[k]) for k, a in fresh.metrics.items()},
        },
    )


def auto_reset_step(
    env: PursuitEnv, state: brax_base.State, action: jax.Array, params: EnvParams | None = None
) -> tuple[brax_base.State, brax_base.State]:
    """Step one env; where it is done, continue from a fresh start drawn from a key split
    off the env's own key. Returns (state to continue from, the stepped state itself).

    The stepped state holds the transition: terminal observation, reward, done, metrics
    and info. The state to continue from has the fresh start's game state, observation
    and metrics (unlike brax's `AutoResetWrapper`, which keeps the terminal metrics) but
    keeps the transition's reward, done and info (terminated / truncated)."""
    stepped = env.step(state, action, params)
    return _restart_done(env, stepped, params), stepped


def batch_auto_reset_step(
    env: PursuitEnv, state: brax_base.State, action: jax.Array, params: EnvParams | None = None,
    slots: int | None = None,
) -> tuple[brax_base.State, brax_base.State]:  # fmt: skip
    """:func:`auto_reset_step` of a batch [B] of envs, with fresh starts built only for
    the envs that finished: up to `slots` of them per step (their indices gathered,
    `slots` starts drawn, scattered back); a step where more than `slots` finish takes
    the path that resets every env. Bitwise the same states as vmapping
    :func:`auto_reset_step` (the same keys, the same per-env arithmetic), for any
    `slots`; `slots` None: B // 16 + 1.

    Worth it where the step is cheap next to a reset (the `straight` evader) and the
    batch is not vmapped again from outside: under an outer `jax.vmap` the `lax.cond`
    becomes a select that runs both paths."""
    params = env.params if params is None else params
    stepped = jax.vmap(lambda s, a: env.step(s, a, params))(state, action)
    b = stepped.done.shape[0]
    k = min(b, b // 16 + 1 if slots is None else slots)
    done = stepped.done > 0

    def every(st):
        return _restart_done(env, st, params)

    def few(st):
        idx = jnp.nonzero(done, size=k, fill_value=b)[0]  # b: no env (dropped below)
        keys = st.pipeline_state.key[jnp.minimum(idx, b - 1)]
        fresh = jax.vmap(lambda key: env.reset(jax.random.fold_in(key, 1), params))(keys)

        def put(old, new):
            return old.at[idx].set(new, mode="drop")

        return st.replace(
            pipeline_state=jax.tree.map(put, st.pipeline_state, fresh.pipeline_state),
            obs=put(st.obs, fresh.obs),
            metrics={**st.metrics, **{n: put(st.metrics[n], a) for n, a in fresh.metrics.items()}},
        )

    if k >= b:
        return every(stepped), stepped
    return jax.lax.cond(jnp.sum(done) <= k, few, every, stepped), stepped


class FreshAutoResetWrapper(Wrapper):
    """brax-style auto-reset with fresh starts: like brax's `AutoResetWrapper`, but a done
    env restarts from a newly drawn start. Steps through the wrappers it wraps (e.g.
    brax's `EpisodeWrapper` and `VmapWrapper`, whose step counter restarts with the
    episode) and works on batched states of any batch shape."""

    def reset(self, rng: jax.Array) -> brax_base.State:
        return self.env.reset(rng)

    def step(self, state: brax_base.State, action: jax.Array) -> brax_base.State:
        if "steps" in state.info:  # brax's EpisodeWrapper counter starts again after a done
            steps = jnp.where(
                state.done > 0, jnp.zeros_like(state.info["steps"]), state.info["steps"]
            )
            state = state.replace(info={**state.info, "steps": steps})
        stepped = self.env.step(state.replace(done=jnp.zeros_like(state.done)), action)
        return _restart_done(self.env.unwrapped, stepped, None)


def make(scenario: str = "pursuit", **overrides) -> PursuitEnv:
    """Build the env: `scenario` and static settings (evader, max_obstacles, substeps,
    evader_every, evader_hold) plus any EnvParams field as keyword overrides."""
    static_keys = tuple(k for k in EnvConfig.__dataclass_fields__ if k != "scenario")
    known = static_keys + tuple(DEFAULTS)
    unknown = [k for k in overrides if k not in known]
    if unknown:
        raise ValueError(f"unknown env parameter {unknown[0]!r}{suggest(unknown[0], known)}")
    static = {k: overrides.pop(k) for k in list(overrides) if k in static_keys}
    static = {  # NumPy integers (np.arange grids) become the Python ints EnvConfig holds
        k: int(v) if isinstance(v, numbers.Integral) and not isinstance(v, bool) else v
        for k, v in static.items()
    }
    config = EnvConfig(scenario=scenario, **static)
    return PursuitEnv(config, make_params(config, **overrides))


register_environment("msmar_pursuit", make)
