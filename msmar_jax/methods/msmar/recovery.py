"""Stage 3 of MSMAR: the recovery policy inside the combined switching agent
(docs/method.md 3.4, paper eq. 20), chunks of the generic rollout (`core.rollout`).

The frozen pursuit policy acts while the switch is off; when max(g(s), max_k D_k(s)) >
epsilon the recovery policy acts, and only those transitions go to its replay, with
reward -C(s') (C = g, or g_clamped) plus the crash penalty, and its own discount (0.95).
Its critic bootstraps with Q'(s', pi_rec(s')) even where control hands back at s'.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
from brax.envs.base import State as EnvState
from flax import struct

from envs import reference
from msmar_jax.core import checks, ddpg, rollout, traced
from msmar_jax.methods.base import STREAMS, Block
from msmar_jax.methods.msmar import switch

COSTS = ("g", "g_clamped")


@dataclasses.dataclass(frozen=True)
class RecoveryConfig:
    """Recovery settings: the learner's shapes (`ddpg`) and the cost are static; the
    crash penalty, closing weight and bc weight are traced (`RecoveryHyper`). Whether the
    behaviour-cloning term exists at all is static: `uses_bc` (bc_weight > 0)."""

    ddpg: ddpg.DDPGConfig = ddpg.DDPGConfig(
        encoder="attention", updates_per_step=1, slot_fraction=0.4
    )
    cost: str = "g"
    crash_penalty: float = -20.0
    # Departure from docs/method.md 3.4 when > 0: reward += closing_weight (R - R') / 1000 m,
    # the range closed in the step, so that escapes keep the evader in front.
    closing_weight: float = 0.0
    # Departure from docs/method.md 3.4 when > 0: the actor loss adds a behaviour-cloning term
    # toward the scripted look-ahead shield's action at each stored state (ddpg.actor_loss;
    # the shield is queried in training only, the learned actor acts alone at test time).
    bc_weight: float = 0.0
    # Departure from docs/method.md 3.4 when > 0: reward -= danger_weight [g(s') > 0], a step
    # cost for ending inside the failure set (-g alone changes by little across its edge).
    danger_weight: float = 0.0
    # Departure from docs/method.md 3.4 when > 0: reward += capture_bonus [capture at s'].
    # Capture ends the episode, so under -C(s') (about +1 per safe step) it cuts off the
    # critic's value of staying safe, up to 1 / (1 - gamma) = 20 at gamma 0.95: the spec's
    # recovery reward is worth less on capture than on flying on. A bonus near that value
    # makes capture at least as good as staying safe.
    capture_bonus: float = 0.0
    # Departure from docs/method.md 3.4 when > 0 (static): the recovery actor corrects the
    # frozen pursuit policy's action instead of replacing it: a_r = clip(a_p + residual
    # pi(s), -1, 1), pi the learned actor (tanh), in acting, in the critic's target and in
    # the actor's loss (`ddpg.Residual`). 0: a_r = pi(s), the spec's.
    residual: float = 0.0

    def __post_init__(self):
        checks.one_of(self, "cost", COSTS)
        checks.in_range(self, "crash_penalty", -1e6, 0.0)
        checks.in_range(self, "closing_weight", 0.0, 1e3)
        checks.in_range(self, "bc_weight", 0.0, 1e3)
        checks.in_range(self, "danger_weight", 0.0, 1e3)
        checks.in_range(self, "capture_bonus", 0.0, 1e3)
        checks.in_range(self, "residual", 0.0, 2.0)

    @property
    def uses_bc(self) -> bool:
        """The static branch: demo actions are stored and the bc term is in the loss."""
        return self.bc_weight > 0.0

    @property
    def uses_danger(self) -> bool:
        """The static branch: the danger step cost is in the reward."""
        return self.danger_weight > 0.0

    @property
    def uses_capture(self) -> bool:
        """The static branch: the capture bonus is in the reward."""
        return self.capture_bonus > 0.0

    @property
    def uses_residual(self) -> bool:
        """The static branch: the recovery actor is a residual on the pursuit policy."""
        return self.residual > 0.0


@struct.dataclass
class RecoveryHyper:
    """The recovery stage's traced values: its DDPG learner's, the reward's crash
    penalty, closing weight, danger weight and capture bonus, and the behaviour-cloning
    weight."""

    ddpg: ddpg.Hyper = traced.field("recovery_hyper")
    crash_penalty: jax.Array = traced.field("recovery.crash_penalty")
    closing_weight: jax.Array = traced.field("recovery.closing_weight")
    bc_weight: jax.Array = traced.field("recovery.bc_weight", gate="recovery.uses_bc")
    danger_weight: jax.Array = traced.field("recovery.danger_weight",
                                            gate="recovery.uses_danger")  # fmt: skip
    capture_bonus: jax.Array = traced.field("recovery.capture_bonus",
                                            gate="recovery.uses_capture")  # fmt: skip

    @staticmethod
    def of(cfg) -> RecoveryHyper:
        return traced.build(RecoveryHyper, cfg)


def recovery_transition(
    cfg: RecoveryConfig, hyper: RecoveryHyper, state: EnvState, action, stepped: EnvState,
    demo_action=None,
) -> ddpg.Transition:  # fmt: skip
    """The transition state -> stepped with the recovery reward -C(s') + crash penalty (+
    the closing term, - the danger term, + the capture bonus where on); `demo_action`: the
    demonstrator's action at state (bc only)."""
    cost = stepped.metrics["g"]
    if cfg.cost == "g_clamped":
        cost = jnp.maximum(cost, 0.0)
    reward = -cost + hyper.crash_penalty * stepped.metrics["crash"]
    closed = (state.metrics["range"] - stepped.metrics["range"]) / 1000.0
    reward = reward + hyper.closing_weight * closed
    if cfg.uses_danger:  # static: off, the reward's ops (and bits) are the spec's
        reward = reward - hyper.danger_weight * (stepped.metrics["g"] > 0.0)
    if cfg.uses_capture:  # static, likewise
        reward = reward + hyper.capture_bonus * stepped.metrics["success"]
    return ddpg.Transition(
        obs=state.obs, action=action, reward=reward, next_obs=stepped.obs,
        terminated=stepped.info["terminated"],
        demo_action=demo_action if cfg.uses_bc else None,
    )  # fmt: skip


@dataclasses.dataclass(frozen=True)
class Options:
    """Static parts of a stage-3 step: the whole config, the warm-up demonstrator and the
    demonstrator whose actions the bc term clones (both None when unused)."""

    cfg: object
    demo: object
    bc: object


def act(spec, runner, frozen: dict, hyper: dict, env_params, key):
    """The switch decides per env: the frozen pursuit policy, or the recovery policy with
    exploration noise (warm-up: the demonstrator's actions or uniform random). Only the
    switched transitions are stored."""
    cfg = spec.options.cfg
    obs, g = runner.env_state.obs, runner.env_state.metrics["g"]
    params = {**frozen, "recovery": runner.learner.actor_params}
    a_p, a_r, switched = switch.heads(cfg, params, hyper["switch"].epsilon, obs, g)
    noise = hyper["recovery"].ddpg.noise_std
    if spec.learn:
        a_r = ddpg.explore(key, a_r, noise)
    else:
        a_r = rollout.warmup_actions(spec.env, env_params, runner.env_state, key, noise,
                                     spec.options.demo)  # fmt: skip
    action = jnp.where(switched[:, None], a_r, a_p)
    return action, switched, {"switch_fraction": jnp.mean(switched)}


def observe(spec, state, switched, stepped) -> dict:
    """Danger onsets (an env in danger after the step, not before it; a fresh start is
    never in danger) per env step, by the policy that acted: pursuit (`onset_pursuit`) or
    recovery (`onset_recovery`); their sum is the combined agent's onset rate."""
    onset = (stepped.metrics["danger"] > 0) & (state.metrics["danger"] <= 0)
    return {"onset_pursuit": jnp.mean(onset & ~switched),
            "onset_recovery": jnp.mean(onset & switched)}  # fmt: skip


# Of E envs a step, the shield is computed on E / 4 or E / 2 gathered rows where at most
# that many switched, else on every env (`rollout.on_stored_rows`; stage 3 switches in
# 11-44% of its steps).
DEMO_TIERS = (4, 2)


def demo_actions(spec, env_params, state, store):
    """The shield's action [E, 3] at each switched env's state (the stored transitions);
    0 at the others, which never enter the replay. Under runs_axis "vmap" the tiers'
    `lax.switch` would run every branch: there every env's is computed."""
    cfg = spec.options.cfg
    shield = jax.vmap(functools.partial(spec.options.bc, spec.env.config, env_params))
    if cfg.runs_axis == "vmap":
        return shield(state.pipeline_state)
    n = store.shape[0]
    return rollout.on_stored_rows(shield, state.pipeline_state, store,
                                  tuple(n // d for d in DEMO_TIERS))  # fmt: skip


def make_transition(spec, hyper: dict, env_params, state, action, stepped, store):
    cfg = spec.options.cfg
    demo = demo_actions(spec, env_params, state, store) if cfg.recovery.uses_bc else None
    return recovery_transition(cfg.recovery, hyper["recovery"], state, action, stepped, demo)


def learner_hyper(hyper: dict):
    h = hyper["recovery"]
    return h.ddpg, h.bc_weight


def residual_update(spec, learner, buf, key, hyper, state, stepped, frozen):
    """One env step's updates of a residual recovery actor (`recovery.residual` > 0): the
    frozen pursuit actor gives the base actions at the sampled states."""
    cfg = spec.options.cfg
    ddpg_hyper, bc_weight = learner_hyper(hyper)
    base = functools.partial(cfg.pursuit.actor().apply, frozen["pursuit"])
    return ddpg.update_many(spec.ddpg, learner, buf, key, ddpg_hyper, bc_weight,
                            residual=ddpg.Residual(base, cfg.recovery.residual))  # fmt: skip


def obstacle_slots(cfg) -> int:
    """The obstacle slots a stage-3 observation can fill: the most obstacles active at any
    of its curriculum levels (`level_count`; the slots beyond stay empty)."""
    most = max(cfg.level_count(level) for level in cfg.levels)
    return min(cfg.recovery.ddpg.max_obstacles, most)


def replay_codec(cfg) -> rollout.TransitionCodec:
    """How stage 3's replay stores a transition (exactly, in about 60% of its bytes by
    default): both observations without the slots no level fills, one-hots, masks and
    terminated as bits (`rollout.TransitionCodec`)."""
    n = cfg.recovery.ddpg.max_obstacles
    return rollout.TransitionCodec(rollout.ObservationCodec(n, obstacle_slots(cfg)))


def _init_transition(cfg, state, action, stepped):
    hyper = RecoveryHyper.of(cfg)
    return recovery_transition(cfg.recovery, hyper, state, action, stepped, jnp.zeros((3,)))


@dataclasses.dataclass(frozen=True)
class RecoveryStage(rollout.DDPGStage):
    """Stage 3: the recovery policy trained inside the combined agent, a warm-up block
    at the first curriculum level, then `recovery_chunks_per_level` chunks per level
    (levels are traced env params: one compiled chunk for all)."""

    name: str = "recovery"
    stream: int = STREAMS["recovery"]
    keys: tuple[str, ...] = (
        "recovery", "recovery_hyper", "switch", "recovery_warmup_chunks", "recovery_demo",
        "demo_horizon", "recovery_chunks_per_level", "recovery_evader", "recovery_evader_weights",
    )  # fmt: skip
    ignores: tuple[str, ...] = ()
    reads: tuple[str, ...] = ("pursuit", "disc")
    summary_key: str | None = None
    progress: tuple[str, ...] = (
        "success", "crash", "danger", "switch_fraction", "onset_pursuit", "onset_recovery",
    )  # fmt: skip

    @property
    def traced(self) -> tuple[str, ...]:
        return traced.sources(RecoveryHyper)

    def static(self, cfg) -> tuple:
        """Whether the behaviour-cloning term exists is static (its weight is traced)."""
        return traced.gates(RecoveryHyper, cfg)

    def blocks(self, cfg) -> list[Block]:
        return [Block(False, cfg.recovery_warmup_chunks, cfg.levels[0])] + [
            Block(True, cfg.recovery_chunks_per_level, lv) for lv in cfg.levels
        ]

    def hyper(self, cfg) -> RecoveryHyper:
        return RecoveryHyper.of(cfg)

    def init(self, cfg, key, hyper) -> rollout.Runner:
        env = cfg.recovery_env()
        first = cfg.level_params(cfg.levels[0])
        return rollout.init_runner(key, env, cfg.recovery.ddpg, first,
                                   functools.partial(_init_transition, cfg),
                                   replay_codec(cfg))  # fmt: skip

    def chunk(self, cfg, learn: bool):
        shield = reference.shield_policy(cfg.demo_horizon)
        demo = shield if cfg.recovery_demo == "shield" else None
        options = Options(cfg, demo, shield if cfg.recovery.uses_bc else None)
        update = residual_update if cfg.recovery.uses_residual else None
        spec = rollout.Step(cfg.recovery_env(), cfg.recovery.ddpg, learn, act, make_transition,
                            learner_hyper, options, averaged=("danger",), update=update,
                            observe=observe)  # fmt: skip
        return functools.partial(rollout.chunk, spec, cfg.chunk_steps)

    def env_params(self, cfg, level):
        return cfg.level_params(level)

    def ddpg_config(self, cfg) -> ddpg.DDPGConfig:
        return cfg.recovery.ddpg
