"""Evader policies (docs/environment.md 2.2): one-step matrix games `flee` and `advantage` over
the 15-manoeuvre library with a safety filter, `straight`, `circle`, `random`, and `mix`
(each episode one of `EVADER_MIX`, drawn at reset)."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from envs.dynamics import N_MANOEUVRES, Aircraft, Control, arccos, euler_substep, library, sin_cos
from envs.obstacles import Obstacles, nearest_distance
from envs.params import EVADER_MIX, EnvConfig, EnvParams

CIRCLE_BANK = math.pi / 4


def _broadcast(ac: Aircraft, n: int) -> Aircraft:
    return jax.tree.map(lambda a: jnp.broadcast_to(a, (n,)), ac)


def candidate_states(ac: Aircraft, nx, nz, mu, dt, substeps: int, v_min, v_max) -> Aircraft:
    """The aircraft after one full step under each library manoeuvre: fields [15]. The
    first sub-step is peeled off the loop: all 15 start from the same state, so XLA
    computes its trigonometry once rather than 15 times."""
    u = Control.from_overloads(nx, nz, mu)
    h = dt / substeps
    first = euler_substep(_broadcast(ac, N_MANOEUVRES), u, h, v_min, v_max)
    return jax.lax.fori_loop(1, substeps, lambda _, a: euler_substep(a, u, h, v_min, v_max), first)


def clearance(e: Aircraft, obs_next: Obstacles | None, params: EnvParams) -> jax.Array:
    """Safety-filter clearance [m] of each candidate evader position [15]:
    min(d_obs - d_safe, z - evader_z_lo, evader_z_hi - z)."""
    c = jnp.minimum(e.z - params.evader_z_lo, params.evader_z_hi - e.z)
    if obs_next is not None:
        c = jnp.minimum(c, nearest_distance(e.x, e.y, e.z, obs_next) - params.d_safe)
    return c


def _game_states(cfg: EnvConfig, params: EnvParams, pursuer: Aircraft, evader: Aircraft):
    """(evader candidates, pursuer candidates) after one step under each manoeuvre [15]."""
    s = params.speed_scale
    nx, nz, mu = library()
    e = candidate_states(
        evader, nx, nz, mu, params.dt, cfg.substeps, params.v_min * s, params.v_max_evader * s
    )
    nx, nz, mu = library(params.mu_max)
    p = candidate_states(
        pursuer, nx, nz, mu, params.dt, cfg.substeps, params.v_min * s, params.v_max_pursuer * s
    )
    return e, p


def flee_scores(p: Aircraft, e: Aircraft) -> jax.Array:
    """min_j R(i, j) [m] for each evader manoeuvre i [15] (higher is better). The min runs
    over R^2, then one sqrt per i (monotone and correctly rounded: the same result)."""
    dx = e.x[:, None] - p.x[None, :]  # [i evader, j pursuer]
    dy = e.y[:, None] - p.y[None, :]
    dz = e.z[:, None] - p.z[None, :]
    return jnp.sqrt(jnp.min(dx**2 + dy**2 + dz**2, axis=1))


def _unit_velocity(ac: Aircraft) -> tuple[jax.Array, jax.Array, jax.Array]:
    sg, cg = sin_cos(ac.gamma)
    sp, cp = sin_cos(ac.psi)
    return cg * sp, cg * cp, sg


def advantage_scores(p: Aircraft, e: Aircraft) -> jax.Array:
    """-max_j S(i, j) for each evader manoeuvre i [15] (higher is better for the evader),
    S = (1 - (ATA + AA) / pi) (1 + 1 / (1 + (R / 1000)^2)); ATA and AA are the angles of
    the pursuer's and the evader's velocity (unit vectors) to the line of sight P->E.
    Uses the polynomial float32 arccos (XLA's costs ~30 ns an element on CPU)."""
    ux, uy, uz = _unit_velocity(p)
    wx, wy, wz = _unit_velocity(e)
    dx = e.x[:, None] - p.x[None, :]  # [i evader, j pursuer]
    dy = e.y[:, None] - p.y[None, :]
    dz = e.z[:, None] - p.z[None, :]
    r2 = dx**2 + dy**2 + dz**2
    inv_r = 1.0 / jnp.maximum(jnp.sqrt(r2), 1e-6)
    cos_ata = (ux[None, :] * dx + uy[None, :] * dy + uz[None, :] * dz) * inv_r
    cos_aa = (wx[:, None] * dx + wy[:, None] * dy + wz[:, None] * dz) * inv_r
    ata = arccos(jnp.clip(cos_ata, -1.0, 1.0))
    aa = arccos(jnp.clip(cos_aa, -1.0, 1.0))
    s = (1.0 - (ata + aa) * (1.0 / jnp.pi)) * (1.0 + 1.0 / (1.0 + r2 * 1e-6))
    return -jnp.max(s, axis=1)


def filtered_choice(scores: jax.Array, clear: jax.Array) -> jax.Array:
    """argmax of scores over manoeuvres with clearance >= 0; argmax clearance if none."""
    allowed = clear >= 0.0
    best = jnp.argmax(jnp.where(allowed, scores, -jnp.inf))
    return jnp.where(jnp.any(allowed), best, jnp.argmax(clear)).astype(jnp.int32)


def game_choice(
    cfg: EnvConfig, params: EnvParams, pursuer: Aircraft, evader: Aircraft, obs: Obstacles | None
) -> jax.Array:
    """The matrix-game evader's manoeuvre index (int32 scalar) for `cfg.evader`."""
    e, p = _game_states(cfg, params, pursuer, evader)
    score_fn = flee_scores if cfg.evader == "flee" else advantage_scores
    obs_next = None if obs is None else obs.moved(params.dt)
    return filtered_choice(score_fn(p, e), clearance(e, obs_next, params))


def _pick(kind_index: jax.Array, values) -> jax.Array:
    """values[kind_index], elementwise over any batch shape (a chain of selects)."""
    out = jnp.asarray(values[0])
    for k, v in enumerate(values[1:], start=1):
        out = jnp.where(kind_index == k, v, out)
    return out


def evader_control(
    cfg: EnvConfig,
    params: EnvParams,
    pursuer: Aircraft,
    evader: Aircraft,
    obs: Obstacles | None,
    t: jax.Array,
    index: jax.Array,
    key: jax.Array,
    kind_index: jax.Array | None = None,
) -> tuple[Control, jax.Array]:
    """The evader's control for this step and its (possibly new) manoeuvre index. Under
    `mix`, `kind_index` (the episode's, `GameState.evader_kind`) picks the kind of
    `EVADER_MIX`: every kind's control is computed and the episode's taken, so an
    episode acts bitwise as that kind's env would."""
    kind = cfg.evader
    if kind == "mix":
        outs = [evader_control(dataclasses.replace(cfg, evader=k), params, pursuer, evader,
                               obs, t, index, key) for k in EVADER_MIX]  # fmt: skip
        return jax.tree.map(lambda *xs: _pick(kind_index, xs), outs[0], *outs[1:])
    if kind == "straight":
        sg, cg = sin_cos(evader.gamma)
        return Control(n_x=sg, nz_cos=cg, nz_sin=0.0), index
    if kind == "circle":
        sg, cg = sin_cos(evader.gamma)
        return Control.from_overloads(sg, cg / math.cos(CIRCLE_BANK), CIRCLE_BANK), index
    if kind == "random":
        fresh = jax.random.randint(key, (), 0, N_MANOEUVRES, jnp.int32)
        index = jnp.where(t % cfg.evader_hold == 0, fresh, index)
    else:
        index = jnp.where(
            t % cfg.evader_every == 0, game_choice(cfg, params, pursuer, evader, obs), index
        )
    nx, nz, mu = library()
    return Control.from_overloads(nx[index], nz[index], mu[index]), index
