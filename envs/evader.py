"""Evader policies (DESIGN.md §2.2): one-step matrix games `flee` and `advantage` over
the 15-manoeuvre library with a safety filter, and `straight`, `circle`, `random`."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from envs.dynamics import N_MANOEUVRES, Aircraft, Control, integrate, library
from envs.obstacles import Obstacles, nearest_distance
from envs.params import EnvConfig, EnvParams

CIRCLE_BANK = math.pi / 4


def _broadcast(ac: Aircraft, n: int) -> Aircraft:
    return jax.tree.map(lambda a: jnp.broadcast_to(a, (n,)), ac)


def candidate_states(
    ac: Aircraft, nx, nz, mu, dt, substeps: int, v_min, v_max
) -> Aircraft:
    """The aircraft after one full step under each library manoeuvre: fields [15]."""
    return integrate(
        _broadcast(ac, N_MANOEUVRES), Control.from_overloads(nx, nz, mu), dt, substeps,
        v_min, v_max,
    )  # fmt: skip


def clearance(e: Aircraft, obs_next: Obstacles | None, params: EnvParams) -> jax.Array:
    """Safety-filter clearance [m] of each candidate evader position [15]:
    min(d_obs - d_safe, z - evader_z_lo, evader_z_hi - z)."""
    c = jnp.minimum(e.z - params.evader_z_lo, params.evader_z_hi - e.z)
    if obs_next is not None:
        c = jnp.minimum(c, nearest_distance(e.x, e.y, e.z, obs_next) - params.d_safe)
    return c


def _game_states(cfg: EnvConfig, params: EnvParams, pursuer: Aircraft, evader: Aircraft):
    s = params.speed_scale
    nx, nz, mu = library()
    e = candidate_states(
        evader, nx, nz, mu, params.dt, cfg.substeps, params.v_min * s, params.v_max_evader * s
    )
    nx, nz, mu = library(params.mu_max)
    p = candidate_states(
        pursuer, nx, nz, mu, params.dt, cfg.substeps, params.v_min * s, params.v_max_pursuer * s
    )
    dx = e.x[:, None] - p.x[None, :]  # [i evader, j pursuer]
    dy = e.y[:, None] - p.y[None, :]
    dz = e.z[:, None] - p.z[None, :]
    return e, p, (dx, dy, dz)


def flee_scores(p: Aircraft, e: Aircraft, los) -> jax.Array:
    """min_j R(i, j) [m] for each evader manoeuvre i [15] (higher is better)."""
    dx, dy, dz = los
    return jnp.min(jnp.sqrt(dx**2 + dy**2 + dz**2), axis=1)


def advantage_scores(p: Aircraft, e: Aircraft, los) -> jax.Array:
    """-max_j S(i, j) for each evader manoeuvre i [15] (higher is better for the evader),
    S = (1 - (ATA + AA) / pi) (1 + 1 / (1 + (R / 1000)^2))."""
    dx, dy, dz = los
    r = jnp.sqrt(dx**2 + dy**2 + dz**2)
    inv_r = 1.0 / jnp.maximum(r, 1e-6)
    pvx, pvy, pvz = p.velocity()
    evx, evy, evz = e.velocity()
    cos_ata = (pvx[None, :] * dx + pvy[None, :] * dy + pvz[None, :] * dz) * inv_r / p.v[None, :]
    cos_aa = (evx[:, None] * dx + evy[:, None] * dy + evz[:, None] * dz) * inv_r / e.v[:, None]
    ata = jnp.arccos(jnp.clip(cos_ata, -1.0, 1.0))
    aa = jnp.arccos(jnp.clip(cos_aa, -1.0, 1.0))
    s = (1.0 - (ata + aa) / jnp.pi) * (1.0 + 1.0 / (1.0 + (r / 1000.0) ** 2))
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
    e, p, los = _game_states(cfg, params, pursuer, evader)
    score_fn = flee_scores if cfg.evader == "flee" else advantage_scores
    obs_next = None if obs is None else obs.moved(params.dt)
    return filtered_choice(score_fn(p, e, los), clearance(e, obs_next, params))


def evader_control(
    cfg: EnvConfig,
    params: EnvParams,
    pursuer: Aircraft,
    evader: Aircraft,
    obs: Obstacles | None,
    t: jax.Array,
    index: jax.Array,
    key: jax.Array,
) -> tuple[Control, jax.Array]:
    """The evader's control for this step and its (possibly new) manoeuvre index."""
    kind = cfg.evader
    if kind == "straight":
        return Control(n_x=jnp.sin(evader.gamma), nz_cos=jnp.cos(evader.gamma), nz_sin=0.0), index
    if kind == "circle":
        nz = jnp.cos(evader.gamma) / math.cos(CIRCLE_BANK)
        return Control.from_overloads(jnp.sin(evader.gamma), nz, CIRCLE_BANK), index
    if kind == "random":
        fresh = jax.random.randint(key, (), 0, N_MANOEUVRES, jnp.int32)
        index = jnp.where(t % cfg.evader_hold == 0, fresh, index)
    else:
        index = jnp.where(
            t % cfg.evader_every == 0, game_choice(cfg, params, pursuer, evader, obs), index
        )
    nx, nz, mu = library()
    return Control.from_overloads(nx[index], nz[index], mu[index]), index
