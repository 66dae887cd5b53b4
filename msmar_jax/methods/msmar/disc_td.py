"""The discriminator's second target, `disc.target = "td"` (docs/method.md 3.3): a
discounted safety value V fitted by policy evaluation along stored trajectories, with a
target network refreshed every `td_refresh` Adam steps. The window target's fit is
`discriminator.fit`; both start from `discriminator.init_discriminator`."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import optax
from flax import struct

from msmar_jax.core import targets
from msmar_jax.methods.msmar.disc_model import (
    DiscHyper,
    DiscriminatorConfig,
    Rollout,
    adam_step,
    step_lrs,
)


def _env_major(a, trailing: int = 0):
    """[..., T, E, *trailing] -> env-major sequences [M, T, *trailing]."""
    lead = a.ndim - 2 - trailing
    a = jnp.moveaxis(a, lead + 1, lead)
    return a.reshape((-1, a.shape[lead + 1]) + a.shape[lead + 2 :])


@struct.dataclass
class _TDRows:
    obs: jax.Array  # [M*T, OBS]
    next_obs: jax.Array
    g: jax.Array  # [M, T]
    g_next: jax.Array
    terminated: jax.Array
    truncated: jax.Array


def _td_loss(model, rows: _TDRows, w0, valid, idx, params):
    pred = model.apply(params, rows.obs[idx])[:, 0]
    w = valid[idx]
    return jnp.sum(w * (pred - w0[idx]) ** 2) / jnp.maximum(jnp.sum(w), 1.0)


def _td_sgd(cfg: DiscriminatorConfig, rows: _TDRows, w0, valid, carry, xs):
    params, opt_state = carry
    k, lr = xs
    idx = jax.random.randint(k, (cfg.batch_size,), 0, rows.obs.shape[0])
    loss = functools.partial(_td_loss, cfg.model(), rows, w0, valid, idx)
    value, grads = jax.value_and_grad(loss)(params)
    return adam_step(lr, params, opt_state, grads), value


def _td_refresh(cfg: DiscriminatorConfig, rows: _TDRows, hyper: DiscHyper, carry, xs):
    """Targets W_0 of all rows from the target network, td_refresh Adam steps on them
    (learning rates `lrs` [td_refresh]), then the target network's Polyak step."""
    params, target, opt_state = carry
    k, lrs = xs
    v_next = cfg.model().apply(target, rows.next_obs)[:, 0].reshape(rows.g.shape)
    w0, valid = targets.td_safety_target(
        rows.g, rows.g_next, v_next, rows.terminated, rows.truncated,
        gamma_s=hyper.gamma_s, n=cfg.n_heads,
    )  # fmt: skip
    w0, valid = w0.reshape(-1), valid.reshape(-1).astype(jnp.float32)
    sgd = functools.partial(_td_sgd, cfg, rows, w0, valid)
    (params, opt_state), losses = jax.lax.scan(
        sgd, (params, opt_state), (jax.random.split(k, cfg.td_refresh), lrs)
    )
    target = optax.incremental_update(params, target, hyper.td_tau)
    return (params, target, opt_state), losses


def fit_td(key: jax.Array, cfg: DiscriminatorConfig, roll: Rollout, d_params, hyper: DiscHyper):
    """Option target = "td" (docs/method.md 3.3): policy evaluation of the discounted safety
    value V by the n-step backup of `targets.td_safety_target` (n = cfg.n_heads) along
    the stored trajectories `roll` ([..., T, E] time-major, next_obs required). Every
    `td_refresh` Adam steps the targets W_0 of all rows are recomputed with the target
    network V', which then moves towards V by Polyak averaging (rate td_tau).
    Returns (params, per-step losses [fit_steps // td_refresh * td_refresh])."""
    size = roll.obs.shape[-1]
    rows = _TDRows(
        obs=_env_major(roll.obs, 1).reshape(-1, size),
        next_obs=_env_major(roll.next_obs, 1).reshape(-1, size),
        g=_env_major(roll.g), g_next=_env_major(roll.g_next),
        terminated=_env_major(roll.terminated), truncated=_env_major(roll.truncated),
    )  # fmt: skip
    n_refresh = max(1, cfg.fit_steps // cfg.td_refresh)
    body = functools.partial(_td_refresh, cfg, rows, hyper)
    init = (d_params, d_params, optax.scale_by_adam().init(d_params))
    lrs = step_lrs(cfg, hyper.lr, n_refresh * cfg.td_refresh).reshape(n_refresh, -1)
    xs = (jax.random.split(key, n_refresh), lrs)
    (d_params, _, _), losses = jax.lax.scan(body, init, xs)
    return d_params, losses.reshape(-1)
