"""The negative-reward baseline (docs/method.md 3.6): one DDPG policy from the stage-1 pursuit
policy, trained in MSMAR's obstacle curriculum with the reward r - kappa * g_clamped(s')
(r the env's pursuit reward, which already holds the crash penalty), for the env steps
of MSMAR's stages 2 and 3 (`methods.from_pursuit`). Stage 1 is MSMAR's, shared."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
from flax import struct

from msmar_jax.core import checks, ddpg, traced
from msmar_jax.methods import from_pursuit
from msmar_jax.methods.base import STREAMS, Entry, Method
from msmar_jax.methods.msmar.config import migrate
from msmar_jax.methods.msmar.pursuit import PursuitStage

NAME = "negative_reward"


@dataclasses.dataclass(frozen=True)
class NegativeRewardSettings:
    """kappa: the weight of the clamped failure margin g_clamped(s') = max(g(s'), 0)
    subtracted from the reward (traced)."""

    kappa: float = 1.0

    def __post_init__(self):
        checks.in_range(self, "kappa", 0.0, 1e6)


@dataclasses.dataclass(frozen=True)
class NegativeRewardConfig(from_pursuit.FromPursuitConfig):
    """MSMAR's config, the baseline learner's, and the negative reward's weight."""

    negative_reward: NegativeRewardSettings = NegativeRewardSettings()


@struct.dataclass
class NegativeRewardHyper:
    ddpg: ddpg.Hyper = traced.field("baseline_hyper")
    kappa: jax.Array = traced.field("negative_reward.kappa")
    anchor_weight: jax.Array = from_pursuit.anchor_field()


def reward(hyper: NegativeRewardHyper, stepped) -> jax.Array:
    """r - kappa * max(g(s'), 0)."""
    return stepped.reward - hyper.kappa * jnp.maximum(stepped.metrics["g"], 0.0)


def transition(cfg, hyper: NegativeRewardHyper, state, action, stepped) -> ddpg.Transition:
    return ddpg.Transition(obs=state.obs, action=action, reward=reward(hyper, stepped),
                           next_obs=stepped.obs, terminated=stepped.info["terminated"])  # fmt: skip


STAGE = from_pursuit.FromPursuitStage(
    name=NAME,
    stream=STREAMS[NAME],
    objective=from_pursuit.Objective(transition=transition),
    hyper_class=NegativeRewardHyper,
    keys=from_pursuit.stage_keys(NAME),
)


def entries(cfg) -> tuple[Entry, ...]:
    return (Entry(NAME, "negative reward", tables=("table2",),
                  notes="DDPG from the stage-1 policy, r - kappa g_clamped, MSMAR's stage-2+3 "
                        "env steps",
                  paper={"table2": {"success_rate": 0.0, "safe_rate": 1.0,
                                    "success_time_s": math.inf}}),)  # fmt: skip


METHOD = Method(
    name=NAME,
    config=NegativeRewardConfig,
    entries=entries,
    check=from_pursuit.check_config,
    stages=(PursuitStage(), STAGE),
    policies={"baseline": STAGE.policy(NAME)},
    policy_hyper=lambda cfg: {},
    migrate=migrate,
)
