"""The combined switching agent of MSMAR (paper eq. 20), defined once: the trainer's
stage 3, its evaluation, `load_policy` and `render` all act through `heads`.

The recovery policy acts when max(g(s), max_k D_k(s)) > epsilon; epsilon is the
switch's traced value (`SwitchHyper`), not the learner's.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from msmar_jax.core import ddpg, traced
from msmar_jax.methods.msmar import discriminator


@struct.dataclass
class SwitchHyper:
    epsilon: jax.Array = traced.field("switch.epsilon")

    @staticmethod
    def of(cfg) -> SwitchHyper:
        return traced.build(SwitchHyper, cfg)


def policy_hyper(cfg) -> dict:
    """The traced values of MSMAR's policies: {"switch": SwitchHyper}."""
    return {"switch": SwitchHyper.of(cfg)}


def heads(cfg, params: dict, epsilon, obs, g):
    """(pursuit action, recovery action, switch) for obs [..., OBS] and g [...], with
    params {pursuit, disc, recovery} of one run; a residual recovery actor
    (`recovery.residual` > 0) corrects the pursuit action."""
    a_p = cfg.pursuit.actor().apply(params["pursuit"], obs)
    a_r = cfg.recovery.ddpg.actor().apply(params["recovery"], obs)
    if cfg.recovery.uses_residual:
        a_r = ddpg.residual_action(a_r, a_p, cfg.recovery.residual)
    switch = discriminator.risk(cfg.disc, params["disc"], obs, g) > epsilon
    return a_p, a_r, switch


def combined(cfg, params: dict, hyper: dict, obs, g):
    """MSMAR's action [..., 3] and whether the recovery policy took it [...]."""
    a_p, a_r, switch = heads(cfg, params, hyper["switch"].epsilon, obs, g)
    return jnp.where(switch[..., None], a_r, a_p), switch


def pursuit_only(cfg, params: dict, hyper: dict, obs, g):
    """The stage-1 pursuit policy alone (the pursuit_only baseline)."""
    return cfg.pursuit.actor().apply(params["pursuit"], obs), jnp.zeros(obs.shape[:-1], bool)


def risk(cfg, params: dict, obs, g):
    """The switch statistic max(g(s), max_k D_k(s)) [...]."""
    return discriminator.risk(cfg.disc, params["disc"], obs, g)
