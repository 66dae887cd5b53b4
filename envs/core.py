"""The pursuit-evasion game as pure functions of (config, params, state): reset, step,
failure margin g and target margin l (docs/environment.md 2.4-2.5). One env per call; vmap
for a batch."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs import evader as evader_lib
from envs import prng
from envs.dynamics import Aircraft, Control, action_to_control, arccos, euler_substep
from envs.observation import geometry, observe
from envs.obstacles import (
    PAPER_TRIES,
    Obstacles,
    deactivate_near,
    nearest_distance,
    paper_layout,
    random_layout,
)
from envs.params import EVADER_MIX, PURSUER_START_Z, EnvConfig, EnvParams


@struct.dataclass
class GameState:
    """Everything the game needs to continue: both aircraft, the evader's current
    manoeuvre index, the obstacles (positions at this step), the step count, the env's
    own key (for the random evader and fresh auto-reset starts) and, for `evader =
    "mix"` only, the episode's evader kind (an index into `EVADER_MIX`; None otherwise)."""

    pursuer: Aircraft
    evader: Aircraft
    evader_index: jax.Array
    obstacles: Obstacles
    t: jax.Array
    key: jax.Array
    evader_kind: jax.Array | None = None


@struct.dataclass
class StepInfo:
    """Per-step outcome: terminated (capture or crash), truncated (step limit),
    success, crash, danger (g > 0 at the end state), g, l, range R [m], d_obs [m]."""

    terminated: jax.Array
    truncated: jax.Array
    success: jax.Array
    crash: jax.Array
    danger: jax.Array
    g: jax.Array
    l: jax.Array
    range: jax.Array
    d_obs: jax.Array


def failure_margin(z, d_obs, params: EnvParams) -> jax.Array:
    """g(s) = max(-1, (d_safe - d_obs)/d_safe, (z_floor + h_alt - z)/h_alt,
    (z - z_ceiling + h_alt)/h_alt): positive inside the failure set."""
    return jnp.maximum(
        jnp.maximum(-1.0, (params.d_safe - d_obs) / params.d_safe),
        jnp.maximum(
            (params.z_floor + params.h_alt - z) / params.h_alt,
            (z - params.z_ceiling + params.h_alt) / params.h_alt,
        ),
    )


def target_margin(r, params: EnvParams) -> jax.Array:
    """l(s) = tanh(log(R / d_success)); l <= 0 exactly when R <= d_success."""
    return jnp.tanh(jnp.log(jnp.maximum(r, 1e-3) / params.d_success))


def _obstacles(cfg: EnvConfig, gs: GameState) -> Obstacles | None:
    return gs.obstacles if cfg.has_obstacles else None


def _d_obs(cfg: EnvConfig, p: Aircraft, obs: Obstacles) -> jax.Array:
    return nearest_distance(p.x, p.y, p.z, obs) if cfg.has_obstacles else jnp.float32(1.0e9)


# Independent uniform streams of the reset key (envs.prng; obstacles use OBSTACLE_STREAM).
_EVADER_STREAM, _PURSUER_STREAM, _KIND_STREAM = 1, 2, 4  # obstacles: 3


def _draw_pursuer(key, params: EnvParams, tries: int | None = None) -> Aircraft:
    """The pursuer's start (fields scalars, or [tries] for `tries` independent draws)."""
    shape = (tries,) if tries else ()
    u = prng.uniform(key, 5 * (tries or 1), _PURSUER_STREAM).reshape((5,) + shape)
    deg = jnp.pi / 180.0
    return Aircraft(
        x=prng.scale(u[0], -1000.0, 1000.0),
        y=prng.scale(u[1], -3000.0, -2000.0),
        z=prng.scale(u[2], PURSUER_START_Z[0], PURSUER_START_Z[1]),
        v=jnp.full(u.shape[1:], 250.0, jnp.float32) * params.speed_scale,
        gamma=prng.scale(u[3], -30.0 * deg, 30.0 * deg),
        psi=prng.scale(u[4], -jnp.pi, jnp.pi),
    )


def _draw_evader(key, params: EnvParams) -> Aircraft:
    u = prng.uniform(key, 2, _EVADER_STREAM)
    return Aircraft(
        x=jnp.float32(0.0),
        y=jnp.float32(0.0),
        z=prng.scale(u[0], 4000.0, 6000.0),
        v=jnp.float32(150.0) * params.speed_scale,
        gamma=jnp.float32(0.0),
        psi=prng.scale(u[1], -jnp.pi, jnp.pi),
    )


def _xyz(ac: Aircraft) -> tuple:
    return ac.x, ac.y, ac.z


def _paper_start(key, cfg: EnvConfig, params: EnvParams, e: Aircraft):
    """spheres_paper: place the spheres around the evader, then redraw the pursuer (fixed
    tries) until it is outside every danger zone; a sphere still holding it is dropped."""
    obs = paper_layout(key, cfg, params, _xyz(e))
    tries = _draw_pursuer(key, params, PAPER_TRIES)
    d = nearest_distance(tries.x, tries.y, tries.z, obs)  # [tries]
    ok = d >= params.d_safe
    pick = jnp.where(jnp.any(ok), jnp.argmax(ok), PAPER_TRIES - 1)
    p = jax.tree.map(lambda a: a[pick], tries)
    return p, deactivate_near(obs, _xyz(p), params.d_safe)


def reset(cfg: EnvConfig, params: EnvParams, key: jax.Array) -> GameState:
    """A fresh start drawn from `key` (every draw per env). The aircraft and the obstacles
    draw from separate uniform streams of `key` (envs.prng: one unrolled threefry hash per
    two numbers); the state's own key is ``jax.random.split(key)[0]``."""
    k_state = prng.split(key, 1)[0]
    e = _draw_evader(key, params)
    if cfg.scenario == "spheres_paper" and cfg.max_obstacles > 0:
        p, obs = _paper_start(key, cfg, params, e)
    else:
        p = _draw_pursuer(key, params)
        obs = Obstacles.empty(cfg.max_obstacles)
        if cfg.has_obstacles:
            obs = random_layout(key, cfg, params)
            obs = deactivate_near(obs, _xyz(p), params.d_safe)
            obs = deactivate_near(obs, _xyz(e), params.d_safe)
    kind = None
    if cfg.evader == "mix":  # its own stream: every other draw is as without the mix
        u = prng.uniform(key, 1, _KIND_STREAM)[0]
        kind = _mix_kind(u, cfg.mix_weights)
    return GameState(
        pursuer=p, evader=e, evader_index=jnp.int32(2), obstacles=obs, t=jnp.int32(0),
        key=k_state, evader_kind=kind,
    )  # fmt: skip


def _mix_kind(u: jax.Array, weights: tuple[float, ...]) -> jax.Array:
    """The kind (an index into EVADER_MIX) of a uniform draw u in [0, 1): u's interval of the
    weights' normalised cumulative sums (float64 constants rounded to float32 once), or
    floor(4 u) where no weights are set (uniform, as before the weights existed)."""
    if not weights:
        return jnp.minimum((u * len(EVADER_MIX)).astype(jnp.int32), len(EVADER_MIX) - 1)
    edges = np.cumsum(np.asarray(weights, np.float64))[:-1] / math.fsum(weights)
    return jnp.sum(u >= jnp.asarray(edges, jnp.float32)).astype(jnp.int32)


def _crashed(z, d_obs, params: EnvParams):
    return (d_obs < 0.0) | (z < params.z_floor) | (z > params.z_ceiling)


def outcome(cfg: EnvConfig, params: EnvParams, gs: GameState, terminal=None) -> StepInfo:
    """g, l, danger, range and d_obs of a state; success/crash from `terminal` if given."""
    p = gs.pursuer
    d_obs = _d_obs(cfg, p, gs.obstacles)
    r, _, _ = geometry(p, gs.evader)
    g = failure_margin(p.z, d_obs, params)
    crash = _crashed(p.z, d_obs, params) if terminal is None else terminal[1]
    success = (r <= params.d_success) & ~crash if terminal is None else terminal[0]
    false = jnp.zeros((), bool)
    return StepInfo(
        terminated=success | crash, truncated=false, success=success, crash=crash,
        danger=g > 0.0, g=g, l=target_margin(r, params), range=r, d_obs=d_obs,
    )  # fmt: skip


def pursuit_reward(
    params: EnvParams, gs: GameState, info: StepInfo, r_prev: jax.Array
) -> jax.Array:
    """r = w_dist / (1 + (R/1000)^2) + w_angle (1 - (ATA + AA)/pi) + w_bound b, plus the
    success bonus on capture and the crash penalty on a crash; b = -1 in the altitude band.

    Departure from docs/environment.md 2.5: a potential-based shaping term w_range (R_prev -
    shaping_gamma R) / 1000 m (potential -R / 1000 m; Ng et al. 1999, so the optimal policy
    is unchanged when shaping_gamma equals the learner's gamma) rewards closing the range;
    the spec's terms alone saturate at long range and DDPG learned capture too slowly.
    Set w_range = 0 for the spec's reward exactly."""
    r, cos_ata, cos_aa = geometry(gs.pursuer, gs.evader)
    z = gs.pursuer.z
    band = (z < params.z_floor + params.h_alt) | (z > params.z_ceiling - params.h_alt)
    shaped = (
        params.w_dist / (1.0 + (r / 1000.0) ** 2)
        + params.w_angle * (1.0 - (arccos(cos_ata) + arccos(cos_aa)) / jnp.pi)
        - params.w_bound * band
    )
    shaped = shaped + params.w_range * (r_prev - params.shaping_gamma * r) / 1000.0
    return shaped + params.success_bonus * info.success + params.crash_penalty * info.crash


@struct.dataclass
class _Advance:
    """Carry of the sub-step loop: both aircraft, seconds into the step of the last live
    sub-step, and whether an event ended the step (success / crash)."""

    pursuer: Aircraft
    evader: Aircraft
    elapsed: jax.Array
    done: jax.Array
    success: jax.Array
    crash: jax.Array


def _where_aircraft(mask: jax.Array, new: Aircraft, old: Aircraft) -> Aircraft:
    return jax.tree.map(lambda a, b: jnp.where(mask, a, b), new, old)


def advance(
    cfg: EnvConfig, params: EnvParams, gs: GameState, u_p: Control, u_e: Control
) -> tuple[GameState, jax.Array, jax.Array]:
    """Integrate both aircraft through the step's sub-steps, checking capture and crash at
    each; the state freezes at the first event. Returns (state, success, crash).

    The sub-steps run as a `lax.fori_loop`, which materialises the state between them: an
    unrolled chain is duplicated by XLA's CPU fusion into every consumer of the end
    state (each observation feature, each auto-reset select), about 2x slower overall."""
    h = params.dt / cfg.substeps
    s = params.speed_scale

    def substep(k, carry: _Advance) -> _Advance:
        t_k = h * (k + 1).astype(jnp.float32)  # time into the step at the sub-step's end
        p2 = euler_substep(carry.pursuer, u_p, h, params.v_min * s, params.v_max_pursuer * s)
        e2 = euler_substep(carry.evader, u_e, h, params.v_min * s, params.v_max_evader * s)
        d_obs = _d_obs(cfg, p2, gs.obstacles.moved(t_k))
        crash_k = _crashed(p2.z, d_obs, params)
        r2 = jnp.sqrt((e2.x - p2.x) ** 2 + (e2.y - p2.y) ** 2 + (e2.z - p2.z) ** 2)
        capture_k = r2 <= params.d_success
        live = ~carry.done
        return _Advance(
            pursuer=_where_aircraft(live, p2, carry.pursuer),
            evader=_where_aircraft(live, e2, carry.evader),
            elapsed=jnp.where(live, t_k, carry.elapsed),
            done=carry.done | crash_k | capture_k,
            success=carry.success | (live & capture_k & ~crash_k),
            crash=carry.crash | (live & crash_k),
        )

    false = jnp.zeros((), bool)
    start = _Advance(gs.pursuer, gs.evader, jnp.float32(0.0), false, false, false)
    end = jax.lax.fori_loop(0, cfg.substeps, substep, start)
    gs = gs.replace(
        pursuer=end.pursuer, evader=end.evader, obstacles=gs.obstacles.moved(end.elapsed),
        t=gs.t + 1,
    )  # fmt: skip
    return gs, end.success, end.crash


ACTION_SIZE = 3


def check_action(action, batch_shape: tuple) -> None:
    """Raise ValueError unless `action` has shape batch_shape + (3,). Shapes are static,
    so this Python check also holds under jit and vmap (at trace time)."""
    shape = tuple(jnp.shape(action))
    want = tuple(batch_shape) + (ACTION_SIZE,)
    if shape != want:
        raise ValueError(
            f"action has shape {shape}; expected {want} (the state's batch shape "
            f"{tuple(batch_shape)} then the {ACTION_SIZE} pursuer controls in [-1, 1])"
        )


def step(
    cfg: EnvConfig, params: EnvParams, gs: GameState, action: jax.Array
) -> tuple[GameState, jax.Array, jax.Array, StepInfo]:
    """One env step of dt seconds. Returns (next state, observation [OBS], reward, info).

    `action` [..., 3] (the state's batch shape, then 3) is clipped to [-1, 1]; another
    shape raises ValueError. A non-finite action (any NaN or +-inf component) is ended
    as a failure: the step runs with the zero action instead, and the transition is
    terminated and counted as a crash (info.crash, so the reward includes the crash
    penalty), with a finite observation and reward."""
    check_action(action, gs.t.shape)
    bad = ~jnp.all(jnp.isfinite(action), axis=-1)
    action = jnp.where(bad[..., None], jnp.zeros_like(action), action)
    key, k_evader = prng.split(gs.key, 2)
    r_prev, _, _ = geometry(gs.pursuer, gs.evader)
    n_x, n_z, mu = action_to_control(
        action, (params.nx_lo, params.nx_hi), (params.nz_lo, params.nz_hi), params.mu_max
    )
    u_p = Control.from_overloads(n_x, n_z, mu)
    p, e, i, kind = gs.pursuer, gs.evader, gs.evader_index, gs.evader_kind
    u_e, index = evader_lib.evader_control(cfg, params, p, e, _obstacles(cfg, gs), gs.t, i,
                                           k_evader, kind)  # fmt: skip
    gs, success, crash = advance(cfg, params, gs.replace(key=key, evader_index=index), u_p, u_e)
    info = outcome(cfg, params, gs, terminal=(success & ~bad, crash | bad))
    info = info.replace(truncated=(gs.t >= params.max_steps) & ~info.terminated)
    obs = observe(cfg, params, gs.pursuer, gs.evader, gs.obstacles)
    return gs, obs, pursuit_reward(params, gs, info, r_prev), info


def initial_observation(cfg: EnvConfig, params: EnvParams, gs: GameState) -> jax.Array:
    return observe(cfg, params, gs.pursuer, gs.evader, gs.obstacles)
