"""The pursuit-evasion game as pure functions of (config, params, state): reset, step,
failure margin g and target margin l (DESIGN.md §2.4-2.5). One env per call; vmap
for a batch."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from envs import evader as evader_lib
from envs.dynamics import Aircraft, Control, action_to_control, euler_substep
from envs.obstacles import (
    PAPER_TRIES,
    Obstacles,
    deactivate_near,
    nearest_distance,
    paper_layout,
    random_layout,
)
from envs.observation import geometry, observe
from envs.params import EnvConfig, EnvParams


@struct.dataclass
class GameState:
    """Everything the game needs to continue: both aircraft, the evader's current
    manoeuvre index, the obstacles (positions at this step), the step count and the
    env's own key (for the random evader and fresh auto-reset starts)."""

    pursuer: Aircraft
    evader: Aircraft
    evader_index: jax.Array
    obstacles: Obstacles
    t: jax.Array
    key: jax.Array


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


def _draw_pursuer(key, params: EnvParams) -> Aircraft:
    k = jax.random.split(key, 5)
    deg = jnp.pi / 180.0
    u = jax.random.uniform
    return Aircraft(
        x=u(k[0], (), jnp.float32, -1000.0, 1000.0),
        y=u(k[1], (), jnp.float32, -3000.0, -2000.0),
        z=u(k[2], (), jnp.float32, 4500.0, 5500.0),
        v=jnp.float32(250.0) * params.speed_scale,
        gamma=u(k[3], (), jnp.float32, -30.0 * deg, 30.0 * deg),
        psi=u(k[4], (), jnp.float32, -jnp.pi, jnp.pi),
    )


def _draw_evader(key, params: EnvParams) -> Aircraft:
    k_z, k_psi = jax.random.split(key)
    return Aircraft(
        x=jnp.float32(0.0),
        y=jnp.float32(0.0),
        z=jax.random.uniform(k_z, (), jnp.float32, 4000.0, 6000.0),
        v=jnp.float32(150.0) * params.speed_scale,
        gamma=jnp.float32(0.0),
        psi=jax.random.uniform(k_psi, (), jnp.float32, -jnp.pi, jnp.pi),
    )


def _xyz(ac: Aircraft) -> tuple:
    return ac.x, ac.y, ac.z


def _paper_start(key, cfg: EnvConfig, params: EnvParams, e: Aircraft):
    """spheres_paper: place the spheres around the evader, then redraw the pursuer (fixed
    tries) until it is outside every danger zone; a sphere still holding it is dropped."""
    k_obs, k_p = jax.random.split(key)
    obs = paper_layout(k_obs, cfg, params, _xyz(e))
    tries = jax.vmap(lambda k: _draw_pursuer(k, params))(jax.random.split(k_p, PAPER_TRIES))
    d = nearest_distance(tries.x, tries.y, tries.z, obs)  # [tries]
    ok = d >= params.d_safe
    pick = jnp.where(jnp.any(ok), jnp.argmax(ok), PAPER_TRIES - 1)
    p = jax.tree.map(lambda a: a[pick], tries)
    return p, deactivate_near(obs, _xyz(p), params.d_safe)


def reset(cfg: EnvConfig, params: EnvParams, key: jax.Array) -> GameState:
    """A fresh start drawn from `key` (every draw per env)."""
    k_p, k_e, k_obs, k_state = jax.random.split(key, 4)
    e = _draw_evader(k_e, params)
    if cfg.scenario == "spheres_paper" and cfg.max_obstacles > 0:
        p, obs = _paper_start(k_obs, cfg, params, e)
    else:
        p = _draw_pursuer(k_p, params)
        obs = Obstacles.empty(cfg.max_obstacles)
        if cfg.has_obstacles:
            obs = random_layout(k_obs, cfg, params)
            obs = deactivate_near(obs, _xyz(p), params.d_safe)
            obs = deactivate_near(obs, _xyz(e), params.d_safe)
    return GameState(
        pursuer=p, evader=e, evader_index=jnp.int32(2), obstacles=obs, t=jnp.int32(0), key=k_state
    )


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


def pursuit_reward(params: EnvParams, gs: GameState, info: StepInfo) -> jax.Array:
    """r = w_dist / (1 + (R/1000)^2) + w_angle (1 - (ATA + AA)/pi) + w_bound b, plus the
    success bonus on capture and the crash penalty on a crash; b = -1 in the altitude band."""
    r, cos_ata, cos_aa = geometry(gs.pursuer, gs.evader)
    z = gs.pursuer.z
    band = (z < params.z_floor + params.h_alt) | (z > params.z_ceiling - params.h_alt)
    shaped = (
        params.w_dist / (1.0 + (r / 1000.0) ** 2)
        + params.w_angle * (1.0 - (jnp.arccos(cos_ata) + jnp.arccos(cos_aa)) / jnp.pi)
        - params.w_bound * band
    )
    return shaped + params.success_bonus * info.success + params.crash_penalty * info.crash


def advance(
    cfg: EnvConfig, params: EnvParams, gs: GameState, u_p: Control, u_e: Control
) -> tuple[GameState, jax.Array, jax.Array]:
    """Integrate both aircraft through the step's sub-steps, checking capture and crash at
    each; the state freezes at the first event. Returns (state, success, crash)."""
    h = params.dt / cfg.substeps
    s = params.speed_scale
    p, e = gs.pursuer, gs.evader
    done = success = crash = jnp.zeros((), bool)
    elapsed = jnp.float32(0.0)
    for k in range(cfg.substeps):
        p2 = euler_substep(p, u_p, h, params.v_min * s, params.v_max_pursuer * s)
        e2 = euler_substep(e, u_e, h, params.v_min * s, params.v_max_evader * s)
        obs_k = gs.obstacles.moved(h * (k + 1))
        d_obs = _d_obs(cfg, p2, obs_k)
        crash_k = _crashed(p2.z, d_obs, params)
        r2 = jnp.sqrt((e2.x - p2.x) ** 2 + (e2.y - p2.y) ** 2 + (e2.z - p2.z) ** 2)
        capture_k = r2 <= params.d_success
        live = ~done
        p = jax.tree.map(lambda new, old: jnp.where(live, new, old), p2, p)
        e = jax.tree.map(lambda new, old: jnp.where(live, new, old), e2, e)
        elapsed = jnp.where(live, h * (k + 1), elapsed)
        crash = crash | (live & crash_k)
        success = success | (live & capture_k & ~crash_k)
        done = done | crash_k | capture_k
    gs = gs.replace(pursuer=p, evader=e, obstacles=gs.obstacles.moved(elapsed), t=gs.t + 1)
    return gs, success, crash


def step(
    cfg: EnvConfig, params: EnvParams, gs: GameState, action: jax.Array
) -> tuple[GameState, jax.Array, jax.Array, StepInfo]:
    """One env step of dt seconds. Returns (next state, observation [OBS], reward, info)."""
    key, k_evader = jax.random.split(gs.key)
    n_x, n_z, mu = action_to_control(
        action, (params.nx_lo, params.nx_hi), (params.nz_lo, params.nz_hi), params.mu_max
    )
    u_p = Control.from_overloads(n_x, n_z, mu)
    u_e, index = evader_lib.evader_control(
        cfg, params, gs.pursuer, gs.evader, _obstacles(cfg, gs), gs.t, gs.evader_index, k_evader
    )
    gs, success, crash = advance(cfg, params, gs.replace(key=key, evader_index=index), u_p, u_e)
    info = outcome(cfg, params, gs, terminal=(success, crash))
    info = info.replace(truncated=(gs.t >= params.max_steps) & ~info.terminated)
    obs = observe(cfg, params, gs.pursuer, gs.evader, gs.obstacles)
    return gs, obs, pursuit_reward(params, gs, info), info


def initial_observation(cfg: EnvConfig, params: EnvParams, gs: GameState) -> jax.Array:
    return observe(cfg, params, gs.pursuer, gs.evader, gs.obstacles)
