"""The trained baselines' stage (docs/method.md 3.6): one DDPG policy that starts from the
stage-1 pursuit policy and is trained in the obstacle curriculum of MSMAR's stage 3, with
the same number of env steps as MSMAR's stages 2 and 3 together. `negative_reward` and
`primal_dual` are this stage with their own objective (a `Objective` of plain functions).

Starting from the pursuit policy: the baseline actor sees the obstacles (the recovery
learner's shapes: the attention encoder over the obstacle slots), the pursuit actor the
ego features only. `warm_start` copies the pursuit actor's layers into the baseline
actor and zeroes the first layer's weights on the encoder's features, so the baseline
acts exactly as the pursuit policy at its first step and learns to use the obstacles
from there (the encoder gets gradients through those rows). The critics start fresh.
The warm-up chunks act with that policy plus exploration noise and fill the replay.

Critic first (an option, off by default as in the spec): for the first
`baseline.critic_warmup_chunks` learning chunks only the critics learn (the actor's
learning rate is 0). It was meant to keep a fresh critic from wrecking the warm start
(with 0 the first learning chunks crash in nearly every episode); at 10 the collapse
only moved to where the actor starts (docs/method.md 3.6). The env steps stay MSMAR's.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable

import jax
import jax.numpy as jnp

from msmar_jax.core import checks, ddpg, rollout, traced
from msmar_jax.methods.base import Block, Policy
from msmar_jax.methods.msmar.config import MsmarConfig


@dataclasses.dataclass(frozen=True)
class BaselineConfig:
    """The baseline learner's static shapes: by default those of MSMAR's recovery learner
    (attention encoder, 16 envs, one update per env step). Its hidden widths must equal
    the pursuit actor's (the warm start copies its layers)."""

    ddpg: ddpg.DDPGConfig = ddpg.DDPGConfig(
        encoder="attention", updates_per_step=1, slot_fraction=0.4
    )
    critic_warmup_chunks: int = 0
    # Departure from docs/method.md 3.6 when > 0: the actor loss adds a behaviour-cloning
    # term toward the frozen stage-1 pursuit actor's action at each sampled state (the
    # policy the baseline starts from; `ddpg.with_bc`'s TD3+BC weighting). Traced; whether
    # the term exists is static (`uses_anchor`).
    anchor_weight: float = 0.0

    def __post_init__(self):
        checks.int_in(self, 0, checks.CHUNKS, "critic_warmup_chunks")
        checks.in_range(self, "anchor_weight", 0.0, 1e3)

    @property
    def uses_anchor(self) -> bool:
        """The static branch: the anchor term is in the actor's loss."""
        return self.anchor_weight > 0.0


# The discriminator's fields a baseline does not read (it reads rollout_envs and
# rollout_steps for its budget, max_obstacles through the recovery learner's slots).
DISC_FIT = ("n_heads", "hidden", "encoder", "loss", "rollout_noise", "batch_size",
            "fit_steps", "lr", "lr_decay", "target", "gamma_s", "td_tau", "td_refresh",
            "slot_context", "slot_fraction")  # fmt: skip


@dataclasses.dataclass(frozen=True)
class FromPursuitConfig(MsmarConfig):
    """MSMAR's config (whose stage 1 and budgets the baselines share) and the baseline
    learner: its shapes (`baseline`) and traced values (`baseline_hyper`). Each baseline's
    config extends this one with its objective's table."""

    baseline: BaselineConfig = BaselineConfig()
    baseline_hyper: ddpg.HyperConfig = ddpg.HyperConfig(actor_lr=1e-4)


def anchor_field():
    """A baseline hyper's traced anchor weight (`BaselineConfig.anchor_weight`)."""
    return traced.field("baseline.anchor_weight", gate="baseline.uses_anchor")


def warm_start(pursuit_actor, actor):
    """`actor` (params of an actor with an obstacle encoder) acting exactly as
    `pursuit_actor` (params of the same widths without one): its MLP layers are the
    pursuit actor's, the first layer's rows for the encoder's features are zero; the
    encoder's own params are kept."""
    mine, theirs = actor["params"]["MLP_0"], pursuit_actor["params"]["MLP_0"]
    layers = dict(theirs)
    first = mine["Dense_0"]["kernel"]
    ego = theirs["Dense_0"]["kernel"]
    kernel = jnp.zeros_like(first).at[: ego.shape[0]].set(ego)
    layers["Dense_0"] = {"kernel": kernel, "bias": theirs["Dense_0"]["bias"]}
    return {"params": {**actor["params"], "MLP_0": layers}}


def budget_chunks(cfg, envs_per_seed: int) -> int:
    """Chunks of the baseline (warm-up included) for the env steps of MSMAR's stages 2
    (the discriminator's training rollouts: levels x rollout_envs x rollout_steps) and 3
    (its warm-up and learning chunks), rounded up to whole chunks."""
    disc = len(cfg.levels) * cfg.disc.rollout_envs * cfg.disc.rollout_steps
    recovery_chunks = cfg.recovery_warmup_chunks + len(cfg.levels) * cfg.recovery_chunks_per_level
    recovery = recovery_chunks * cfg.chunk_steps * cfg.recovery.ddpg.envs_per_seed
    return math.ceil((disc + recovery) / (cfg.chunk_steps * envs_per_seed))


def budget_blocks(cfg, envs_per_seed: int) -> list[Block]:
    """The warm-up chunks of stage 3 at the first level, then the rest of the budget
    spread over the curriculum levels (earlier levels get the remainder)."""
    warm = cfg.recovery_warmup_chunks
    learn = max(budget_chunks(cfg, envs_per_seed) - warm, 0)
    n = len(cfg.levels)
    per = [learn // n + (1 if i < learn % n else 0) for i in range(n)]
    return [Block(False, warm, cfg.levels[0])] + [
        Block(True, k, lv) for k, lv in zip(per, cfg.levels, strict=True) if k
    ]


@dataclasses.dataclass(frozen=True)
class Objective:
    """What a baseline changes: `transition(cfg, hyper, state, action, stepped)` -> the
    stored `ddpg.Transition` (its reward, maybe a cost); `update(step, learner, buf, key,
    hyper, state, stepped)` the learning of one env step (None: DDPG on the reward);
    `init_learner(cfg, key, ddpg_state)` wraps a fresh DDPG state (None: as it is);
    `actor_of(learner)` / `with_actor(learner, params)` reach the actor inside it."""

    transition: Callable
    update: Callable | None = None
    init_learner: Callable | None = None
    actor_of: Callable = lambda learner: learner.actor_params
    updates_of: Callable = lambda learner: learner.updates
    with_actor: Callable = lambda learner, p: learner.replace(actor_params=p,
                                                               target_actor_params=p)  # fmt: skip
    report: Callable | None = None  # extra per-run row fields (learner [R]) -> dict


def act(spec, runner, frozen, hyper, env_params, key):
    """The baseline's actor with exploration noise (warm-up too: it starts as the pursuit
    policy, so its warm-up fills the replay with the pursuit policy's noisy actions)."""
    stage, cfg = spec.options
    actor = stage.objective.actor_of(runner.learner)
    action = cfg.baseline.ddpg.actor().apply(actor, runner.env_state.obs)
    return ddpg.explore(key, action, hyper[stage.name].ddpg.noise_std), None, {}


def make_transition(spec, hyper, env_params, state, action, stepped, store=None):
    stage, cfg = spec.options
    return stage.objective.transition(cfg, hyper[stage.name], state, action, stepped)


def critic_first(stage, cfg, spec, learner, buf, key, hyper, state, stepped, frozen):
    """One env step's learning with the actor's learning rate set to 0 until the learner
    has made `critic_warmup_chunks` chunks of updates (traced: one compiled chunk), then
    the objective's update (None: DDPG on the reward); with the anchor (`uses_anchor`),
    its weight and the frozen pursuit actor as the demonstrator of the sampled states."""
    b = cfg.baseline
    start = b.critic_warmup_chunks * cfg.chunk_steps * b.ddpg.updates_per_step
    on = (stage.objective.updates_of(learner) >= start).astype(jnp.float32)
    h = hyper[stage.name]
    h = h.replace(ddpg=h.ddpg.replace(actor_lr=h.ddpg.actor_lr * on))
    hyper = {**hyper, stage.name: h}
    weight, demo = None, None
    if b.uses_anchor:
        weight = h.anchor_weight
        demo = functools.partial(cfg.pursuit.actor().apply, frozen["pursuit"])
    if stage.objective.update is not None:
        return stage.objective.update(spec, learner, buf, key, hyper, state, stepped, weight,
                                      demo)  # fmt: skip
    return ddpg.update_many(spec.ddpg, learner, buf, key, h.ddpg, weight, demo)


def _warm_then_chunk(stage, spec, steps, runner, frozen, hyper, env_params):
    """A warm-up chunk: first set the actor (and its target) to the warm start from the
    frozen pursuit policy (idempotent: nothing learns in warm-up), then the chunk."""
    obj = stage.objective
    start = warm_start(frozen["pursuit"], obj.actor_of(runner.learner))
    runner = runner.replace(learner=obj.with_actor(runner.learner, start))
    return rollout.chunk(spec, steps, runner, frozen, hyper, env_params)


@dataclasses.dataclass(frozen=True)
class FromPursuitStage(rollout.DDPGStage):
    """A baseline's one trained stage: reads the pursuit policy, trains in `train_scenario`
    over the curriculum `levels` for MSMAR's stage-2+3 env steps (`budget_blocks`)."""

    name: str
    stream: int
    objective: Objective
    hyper_class: type  # the stage's traced values (`core.traced` fields; a `.ddpg` Hyper)
    keys: tuple[str, ...]
    # the recovery table sets its budget only (the envs); of the reward terms it does not
    # read, the ones added after baselines were stored are left out (the older ones stay in
    # the identity, so the committed trainings keep theirs). Of the disc table only the
    # rollouts' size (the budget) and the obstacle slots are read: a change to how the
    # discriminator is fitted does not retrain a baseline (`DISC_FIT`; the committed
    # trainings were renamed to this rule by experiments/migrate_store_ids.py --rule disc,
    # and to recovery.ddpg.slot_fraction's by --rule slot)
    ignores: tuple[str, ...] = (
        "recovery.danger_weight",
        "recovery.capture_bonus",
        "recovery.residual",
        "recovery.ddpg.slot_fraction",  # the baseline's own is baseline.ddpg.slot_fraction
        *(f"disc.{k}" for k in DISC_FIT),
    )
    reads: tuple[str, ...] = ("pursuit",)
    summary_key: str | None = None
    progress: tuple[str, ...] = ("success", "crash", "danger")

    def blocks(self, cfg) -> list[Block]:
        return budget_blocks(cfg, cfg.baseline.ddpg.envs_per_seed)

    @property
    def traced(self) -> tuple[str, ...]:
        return traced.sources(self.hyper_class)

    def static(self, cfg) -> tuple:
        """Whether the anchor term exists (its weight is traced); nothing without it (so
        the identities of trainings stored before the anchor existed stay valid)."""
        return (("baseline.uses_anchor", True),) if cfg.baseline.uses_anchor else ()

    def hyper(self, cfg):
        return traced.build(self.hyper_class, cfg)

    def init(self, cfg, key, hyper) -> rollout.Runner:
        env = cfg.train_env()
        first = cfg.level_params(cfg.levels[0])
        k_init, k_learner = jax.random.split(key)
        example = functools.partial(self._example, cfg)
        runner = rollout.init_runner(k_init, env, cfg.baseline.ddpg, first, example)
        if self.objective.init_learner is not None:
            runner = runner.replace(
                learner=self.objective.init_learner(cfg, k_learner, runner.learner)
            )
        return runner

    def _example(self, cfg, state, action, stepped):
        return self.objective.transition(cfg, self.hyper(cfg), state, action, stepped)

    def chunk(self, cfg, learn: bool):
        spec = rollout.Step(cfg.train_env(), cfg.baseline.ddpg, learn, act, make_transition,
                            self._learner_hyper, options=(self, cfg), averaged=("danger",),
                            update=functools.partial(critic_first, self, cfg))  # fmt: skip
        if learn:
            return functools.partial(rollout.chunk, spec, cfg.chunk_steps)
        return functools.partial(_warm_then_chunk, self, spec, cfg.chunk_steps)

    def _learner_hyper(self, hyper):
        return hyper[self.name].ddpg, None

    def env_params(self, cfg, level):
        return cfg.level_params(level)

    def ddpg_config(self, cfg) -> ddpg.DDPGConfig:
        return cfg.baseline.ddpg

    def result(self, runner: rollout.Runner):
        return self.objective.actor_of(runner.learner)

    def watched(self, runner: rollout.Runner):
        return runner.learner

    def report(self, cfg, runner, metrics, hyper):
        row = rollout.chunk_row(runner, metrics)
        if self.objective.report is not None:
            extra = self.objective.report(runner.learner)
            row.update({k: float(jnp.mean(v)) for k, v in extra.items()})
            row["per_run"].update({k: [float(x) for x in v] for k, v in extra.items()})
        return row, None

    def policy(self, record: str) -> Policy:
        """How the method acts at evaluation: the trained actor alone."""
        return Policy(record, functools.partial(_act_alone, self.name), ("pursuit", self.name))


def _act_alone(stage_name: str, cfg, params: dict, hyper: dict, obs, g):
    action = cfg.baseline.ddpg.actor().apply(params[stage_name], obs)
    return action, jnp.zeros(obs.shape[:-1], bool)


def stage_keys(table: str) -> tuple[str, ...]:
    """The config keys a baseline stage's result depends on, with its own `table` (disc
    and recovery: their budgets set the baseline's)."""
    return ("train_scenario", "train_evader", "levels", "level_obstacles", "eval_evader",
            "disc", "recovery", "recovery_warmup_chunks", "recovery_chunks_per_level", "baseline",
            "baseline_hyper", table)  # fmt: skip


def check_config(cfg) -> None:
    """The baseline learner must see the same obstacle slots as the env and have the
    pursuit actor's widths (the warm start)."""
    b = cfg.baseline.ddpg
    if b.encoder is None:
        raise ValueError("baseline.ddpg.encoder must be one of attention, lstm, mlp, rnn "
                         "(the baseline policy must see the obstacles)")  # fmt: skip
    if b.max_obstacles != cfg.recovery.ddpg.max_obstacles:
        raise ValueError(
            f"baseline.ddpg.max_obstacles={b.max_obstacles} must equal "
            f"recovery.ddpg.max_obstacles={cfg.recovery.ddpg.max_obstacles} (one env)"
        )
    if tuple(b.actor_hidden) != tuple(cfg.pursuit.actor_hidden):
        raise ValueError(
            f"baseline.ddpg.actor_hidden={list(b.actor_hidden)} must equal "
            f"pursuit.actor_hidden={list(cfg.pursuit.actor_hidden)} (it starts from that actor)"
        )
    checks.int_in(b, 1, checks.ENVS, "envs_per_seed")
    learn = budget_chunks(cfg, b.envs_per_seed) - cfg.recovery_warmup_chunks
    if cfg.baseline.critic_warmup_chunks >= max(learn, 1):
        raise ValueError(
            f"baseline.critic_warmup_chunks={cfg.baseline.critic_warmup_chunks} must be below "
            f"the baseline's {learn} learning chunks (the actor would never learn)"
        )
