"""The primal-dual baseline (docs/method.md 3.6): DDPG-Lagrangian from the stage-1 pursuit
policy, trained in MSMAR's obstacle curriculum for the env steps of MSMAR's stages 2 and 3
(`methods.from_pursuit`): a reward critic on the env's reward, a cost critic on c = [g(s')
> 0], the actor maximising (Q_r - lambda Q_c) / (1 + lambda), lambda by dual ascent on
(episode cost - cost_limit) clipped to [0, lambda_max] (`core.lagrangian`). lambda's lr,
the cost limit and lambda_max are traced, so a sweep can tune them in one compile."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct

from msmar_jax.core import checks, ddpg, lagrangian, traced
from msmar_jax.methods import from_pursuit
from msmar_jax.methods.base import STREAMS, Entry, Method
from msmar_jax.methods.msmar.config import migrate
from msmar_jax.methods.msmar.pursuit import PursuitStage

NAME = "primal_dual"


@dataclasses.dataclass(frozen=True)
class PrimalDualSettings:
    """The dual variable (authors' values): lambda starts at lambda_init, moves by
    lambda_lr x (episode cost - cost_limit) at each step where episodes end (their mean
    cost, in danger steps per episode), clipped to [0, lambda_max]; cost_gamma discounts
    the cost critic. All but lambda_init are traced."""

    lambda_init: float = 0.95
    lambda_lr: float = 1e-3
    cost_limit: float = 0.5
    lambda_max: float = 100.0
    cost_gamma: float = 0.99

    def __post_init__(self):
        checks.in_range(self, "lambda_init", 0.0, 1e6)
        checks.in_range(self, "lambda_lr", 0.0, checks.LR, lo_open=True)
        checks.in_range(self, "cost_limit", 0.0, 1e6)
        checks.in_range(self, "lambda_max", 0.0, 1e6)
        checks.in_range(self, "cost_gamma", 0.0, 1.0, hi_open=True)
        if self.lambda_init > self.lambda_max:
            raise ValueError(f"primal_dual.lambda_init={self.lambda_init} must be <= "
                             f"primal_dual.lambda_max={self.lambda_max}")  # fmt: skip


@dataclasses.dataclass(frozen=True)
class PrimalDualConfig(from_pursuit.FromPursuitConfig):
    """MSMAR's config, the baseline learner's, and the dual variable's settings."""

    primal_dual: PrimalDualSettings = PrimalDualSettings()


@struct.dataclass
class PrimalDualHyper(lagrangian.LagrangianHyper):
    """The DDPG-Lagrangian's traced values, each from its config key (lambda_init is
    static: the dual variable's start)."""

    ddpg: ddpg.Hyper = traced.field("baseline_hyper")
    lambda_lr: jax.Array = traced.field("primal_dual.lambda_lr")
    cost_limit: jax.Array = traced.field("primal_dual.cost_limit")
    lambda_max: jax.Array = traced.field("primal_dual.lambda_max")
    cost_gamma: jax.Array = traced.field("primal_dual.cost_gamma")
    anchor_weight: jax.Array = from_pursuit.anchor_field()


def cost(stepped) -> jax.Array:
    """c = [g(s') > 0]: the step ends in danger."""
    return (stepped.metrics["g"] > 0.0).astype(jnp.float32)


def transition(cfg, hyper, state, action, stepped) -> ddpg.Transition:
    return ddpg.Transition(obs=state.obs, action=action, reward=stepped.reward,
                           next_obs=stepped.obs, terminated=stepped.info["terminated"],
                           cost=cost(stepped))  # fmt: skip


def update(spec, learner, buf, key, hyper, state, stepped, bc_weight=None, demo=None):
    """The dual step on this env step's costs and finished episodes, then the updates
    (`bc_weight`, `demo`: the anchor, `from_pursuit.critic_first`)."""
    h = hyper[NAME]
    learner = lagrangian.dual_step(learner, cost(stepped), stepped.done, h)
    return lagrangian.update_many(spec.ddpg, learner, buf, key, h, bc_weight, demo)


def init_learner(cfg, key, state: ddpg.DDPGState) -> lagrangian.LagrangianState:
    env = cfg.train_env()
    b = cfg.baseline.ddpg
    return lagrangian.from_ddpg(state, key, b, env.observation_size, b.envs_per_seed,
                                cfg.primal_dual.lambda_init)  # fmt: skip


def _with_actor(learner, params):
    return learner.replace(ddpg=learner.ddpg.replace(actor_params=params,
                                                     target_actor_params=params))  # fmt: skip


def _report(learner) -> dict:
    return {"lambda": learner.lam, "episode_cost": learner.last_episode_cost}


STAGE = from_pursuit.FromPursuitStage(
    name=NAME,
    stream=STREAMS[NAME],
    objective=from_pursuit.Objective(
        transition=transition,
        update=update,
        init_learner=init_learner,
        actor_of=lambda learner: learner.ddpg.actor_params,
        updates_of=lambda learner: learner.ddpg.updates,
        with_actor=_with_actor,
        report=_report,
    ),  # fmt: skip
    hyper_class=PrimalDualHyper,
    keys=from_pursuit.stage_keys(NAME),
)


def entries(cfg) -> tuple[Entry, ...]:
    return (Entry(NAME, "primal-dual (DDPG-Lagrangian)", tables=("table2",),
                  notes="DDPG-Lagrangian from the stage-1 policy, MSMAR's stage-2+3 env steps",
                  paper={"table2": {"success_rate": 0.4762, "safe_rate": 0.9785,
                                    "success_time_s": 124.0}}),)  # fmt: skip


METHOD = Method(
    name=NAME,
    config=PrimalDualConfig,
    entries=entries,
    check=from_pursuit.check_config,
    stages=(PursuitStage(), STAGE),
    policies={"baseline": STAGE.policy(NAME)},
    policy_hyper=lambda cfg: {},
    migrate=migrate,
)
