"""MSMAR's config (docs/method.md 3.5, docs/interfaces.md): the three stages, their
budgets, the switch and the evaluation, for many seeds at once. The other methods'
configs extend it (they share stage 1, and MSMAR's budgets set the trained baselines'),
each in its own folder with its own tables. experiments/configs/msmar.toml is this
dataclass as TOML, with every method's tables (`msmar_jax.runs.config` gives each
method the tables of its own config class)."""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp

import envs
from msmar_jax.core import checks, ddpg
from msmar_jax.methods.msmar import discriminator, recovery

PURSUIT_DEMOS = ("lead", "random")
RUNS_AXES = ("map", "vmap")
RECOVERY_DEMOS = ("shield", "random")


@dataclasses.dataclass(frozen=True)
class SwitchConfig:
    """The combined agent's switch (paper eq. 20): the recovery policy acts when
    max(g(s), max_k D_k(s)) > epsilon. Traced: a sweep or `evaluate` may vary it per run
    without recompiling."""

    epsilon: float = -0.1

    def __post_init__(self):
        checks.in_range(self, "epsilon", -1.0, 1.0)


@dataclasses.dataclass(frozen=True)
class MsmarConfig:
    """One training run of every seed: the three stages, their budgets and the evaluation.
    Budgets are chunks of `chunk_steps` scan steps of all envs of a run (env steps per
    chunk = chunk_steps x envs_per_seed). Defaults are the 'full' profile of
    experiments/configs/msmar.toml.

    Departures from the spec (docs/method.md), all switchable: the stage-1 warm-up fills
    the replay with the scripted lead pursuit's actions plus noise
    (`pursuit_demo="lead"`), and the stage-3 warm-up with the look-ahead shield's
    (`recovery_demo="shield"`, look-ahead `demo_horizon` steps); the spec's uniform
    random warm-up is `"random"`. The recovery actor's loss adds a behaviour-cloning
    term toward that shield's action at each stored state (`recovery.bc_weight`; 0 is
    the spec's DDPG loss), and the pursuit actor's toward the lead pursuit's
    (`pursuit_bc_weight`; 0 is the spec's). The shield needs the game state, so it is
    queried in training only; the learned actor acts alone at test time. Both scripted
    pursuers are also the references the learned policies are compared with.

    Bounds (`checks`): seeds <= 4096; chunk_steps <= 100_000; the chunk counts and
    checkpoint_every <= 100_000; eval_episodes <= 65_536; demo_horizon <= 1024; levels
    and eval_pursuit_evaders hold at most 64 entries."""

    method: str = "msmar"
    seeds: int = 8
    # How the seeds share a compiled call: "map" runs them one after another inside it
    # (lax.map), so a seed's numbers are bitwise those it gets alone, whatever the number
    # of seeds; "vmap" vectorises across seeds (faster where batching pays: a GPU, many
    # cores), but XLA's CPU reductions then depend on the number of seeds (docs/reliability.md).
    runs_axis: str = "map"
    chunk_steps: int = 250
    checkpoint_every: int = 10  # chunks between checkpoints (stage ends always save)
    pursuit_evader: str = "flee"
    pursuit: ddpg.DDPGConfig = ddpg.DDPGConfig(max_obstacles=0, envs_per_seed=8, updates_per_step=4)
    pursuit_hyper: ddpg.HyperConfig = ddpg.HyperConfig()
    pursuit_warmup_chunks: int = 3
    pursuit_demo: str = "lead"  # warm-up actions: scripted lead pursuit + noise, or "random"
    pursuit_chunks: int = 60
    # Departure from docs/method.md 3.5 when > 0: the stage-1 actor loss adds a
    # behaviour-cloning term toward the scripted lead pursuit (see `pursuit`); 0: the spec's
    pursuit_bc_weight: float = 0.4
    train_scenario: str = "mixed"
    # the evader of stages 2 and 3 (and the baselines' training): "eval" (eval_evader, the
    # spec), any of envs.EVADERS, or "mix" (each episode one of envs.EVADER_MIX; a departure)
    train_evader: str = "eval"
    # stage 3's evader alone: "train" (train_evader's, the spec), any of envs.EVADERS, or
    # "mix" (the discriminator keeps train_evader's; a departure; docs/method.md 3.3)
    recovery_evader: str = "mix"
    # with recovery_evader = "mix": the weights of envs.EVADER_MIX's kinds (flee, advantage,
    # straight, random) at each reset of stage 3 (empty: uniform; set to empty where stage 3
    # has no mix, so `--set recovery_evader=train` is the spec's stage 3). The default's flee-heavy
    # mix is a departure (docs/method.md 3.3; variants.md)
    recovery_evader_weights: tuple[float, ...] = (0.7, 0.1, 0.1, 0.1)
    levels: tuple[int, ...] = (0, 1, 2, 3)
    # the obstacle count of each curriculum level of stages 2-3 and the baselines' training
    # (empty: envs.CURRICULUM's 2, 4, 8, 12, the spec; the default [2, 4, 8, 16] trains the
    # last level at the slot limit, a departure: docs/method.md 3.3)
    level_obstacles: tuple[int, ...] = (2, 4, 8, 16)
    # the attention encoder over the obstacle slots (a departure: the spec's D is an MLP
    # over the flat observation, disc.encoder = none; docs/method.md 3.3), its slot MLP on
    # the valid slots only (speed, docs/performance.md 5.1)
    disc: discriminator.DiscriminatorConfig = discriminator.DiscriminatorConfig(
        n_heads=15, fit_steps=48000, encoder="attention", slot_fraction=0.4
    )
    recovery: recovery.RecoveryConfig = recovery.RecoveryConfig(
        crash_penalty=-50.0, bc_weight=0.4, danger_weight=1.0
    )
    recovery_hyper: ddpg.HyperConfig = ddpg.HyperConfig(actor_lr=1e-4, gamma=0.95)
    switch: SwitchConfig = SwitchConfig()
    recovery_warmup_chunks: int = 4
    recovery_demo: str = "shield"  # warm-up recovery actions: "shield" + noise, or "random"
    demo_horizon: int = 8  # look-ahead steps of the shield that demonstrates (warm-up, bc)
    recovery_chunks_per_level: int = 20
    eval_scenario: str = "spheres_paper"
    eval_evader: str = "flee"
    eval_episodes: int = 512
    eval_pursuit_evaders: tuple[str, ...] = ("straight", "flee", "advantage")

    def __post_init__(self):
        from msmar_jax import methods

        checks.one_of(self, "method", methods.NAMES)
        checks.one_of(self, "runs_axis", RUNS_AXES)
        checks.one_of(self, "pursuit_demo", PURSUIT_DEMOS)
        checks.one_of(self, "recovery_demo", RECOVERY_DEMOS)
        checks.int_in(self, 1, checks.SEEDS, "seeds")
        checks.int_in(self, 1, checks.STEPS, "chunk_steps")
        checks.int_in(self, 1, checks.CHUNKS, "checkpoint_every")
        checks.int_in(self, 1, checks.CHUNKS, "pursuit_warmup_chunks", "recovery_warmup_chunks")
        checks.int_in(self, 0, checks.CHUNKS, "pursuit_chunks", "recovery_chunks_per_level")
        checks.int_in(self, 1, checks.ENVS, "eval_episodes")
        checks.in_range(self, "pursuit_bc_weight", 0.0, 1e3)
        checks.int_in(self, 1, checks.HORIZON, "demo_horizon")
        checks.one_of(self, "pursuit_evader", envs.EVADERS)
        checks.one_of(self, "eval_evader", envs.EVADERS)
        checks.one_of(self, "train_evader", ("eval", *envs.EVADERS, "mix"))
        checks.one_of(self, "recovery_evader", ("train", *envs.EVADERS, "mix"))
        if self.recovery_evader != "mix":  # the weights are the mix's: without it, none
            object.__setattr__(self, "recovery_evader_weights", ())
        w = self.recovery_evader_weights
        if w and (len(w) != len(envs.EVADER_MIX) or not all(0 <= x <= 1e3 for x in w)
                  or sum(w) <= 0):  # fmt: skip
            raise ValueError(f"recovery_evader_weights={checks.show(w)} must be empty or "
                             f"{len(envs.EVADER_MIX)} weights in [0, 1000] (one per kind of "
                             f"{', '.join(envs.EVADER_MIX)}) with a positive sum")  # fmt: skip
        checks.one_of(self, "eval_scenario", envs.SCENARIOS)
        checks.one_of(self, "train_scenario", tuple(s for s in envs.SCENARIOS if s != "pursuit"))
        if len(self.eval_pursuit_evaders) > checks.LISTS:
            raise ValueError(f"eval_pursuit_evaders must have at most {checks.LISTS} entries")
        for e in self.eval_pursuit_evaders:
            if e not in envs.EVADERS:
                raise ValueError(
                    f"eval_pursuit_evaders: {checks.show(e)} must be one of {envs.EVADERS}"
                )
        checks.int_in(self, 0, len(envs.CURRICULUM) - 1, "levels", max_len=checks.LISTS)
        if self.level_obstacles:
            checks.int_in(self, 0, checks.OBSTACLES, "level_obstacles", max_len=checks.LISTS)
        if self.level_obstacles and len(self.level_obstacles) != len(envs.CURRICULUM):
            raise ValueError(f"level_obstacles must be empty or hold {len(envs.CURRICULUM)} "
                             f"counts (one per curriculum level), not "
                             f"{len(self.level_obstacles)}")  # fmt: skip
        if self.pursuit.max_obstacles != 0 or self.pursuit.encoder is not None:
            raise ValueError("pursuit.max_obstacles must be 0 and pursuit.encoder none "
                             "(the pursuit policy sees the ego features only)")  # fmt: skip
        if self.disc.max_obstacles != self.recovery.ddpg.max_obstacles:
            raise ValueError(
                f"disc.max_obstacles={self.disc.max_obstacles} must equal "
                f"recovery.ddpg.max_obstacles={self.recovery.ddpg.max_obstacles} (one env)"
            )
        self._check_slots()
        method = methods.get(self.method)
        if not isinstance(self, method.config):
            raise ValueError(f"method={self.method!r} needs its own config class "
                             f"{method.config.__name__}, not {type(self).__name__}")  # fmt: skip
        if method.check is not None:
            method.check(self)

    def _check_slots(self) -> None:
        """Enough obstacle slots for both scenarios and every curriculum level (found
        here, not later inside the env: a level's obstacles beyond the slots would be
        dropped)."""
        slots = self.recovery.ddpg.max_obstacles
        for key in ("train_scenario", "eval_scenario"):
            scenario = getattr(self, key)
            try:
                envs.make(scenario, max_obstacles=slots)
            except ValueError as exc:
                raise ValueError(f"recovery.ddpg.max_obstacles={slots}: too few obstacle slots "
                                 f"for {key}={scenario!r} ({exc})") from None  # fmt: skip
        top = max(self.level_count(lv) for lv in self.levels)
        if top > slots:
            raise ValueError(
                f"recovery.ddpg.max_obstacles={slots}: too few obstacle slots for levels="
                f"{list(self.levels)} (up to {top} obstacles); raise it with disc.max_obstacles"
            )

    def level_count(self, level: int) -> int:
        """The obstacle count of training curriculum level `level`."""
        return self.level_obstacles[level] if self.level_obstacles else envs.CURRICULUM[level][0]

    def level_params(self, level: int) -> envs.EnvParams:
        """The training env's params at curriculum level `level` (envs.curriculum_params,
        its obstacle count from `level_obstacles` where set)."""
        params = envs.curriculum_params(self.train_env().params, level)
        if not self.level_obstacles:
            return params
        return params.replace(n_obstacles=jnp.asarray(self.level_count(level), jnp.int32))

    def pursuit_env(self) -> envs.PursuitEnv:
        return envs.make("pursuit", evader=self.pursuit_evader, max_obstacles=0)

    def train_env(self) -> envs.PursuitEnv:
        evader = self.eval_evader if self.train_evader == "eval" else self.train_evader
        return envs.make(self.train_scenario, evader=evader,
                         max_obstacles=self.recovery.ddpg.max_obstacles)  # fmt: skip

    def recovery_env(self) -> envs.PursuitEnv:
        """Stage 3's training env: `train_env` with `recovery_evader` where that is set."""
        if self.recovery_evader == "train":
            return self.train_env()
        return envs.make(self.train_scenario, evader=self.recovery_evader,
                         mix_weights=tuple(self.recovery_evader_weights),
                         max_obstacles=self.recovery.ddpg.max_obstacles)  # fmt: skip

    def eval_env(self, scenario: str | None = None, evader: str | None = None):
        """The evaluation env (obstacle slots as in training, also where none are active,
        so every policy reads the same observation layout)."""
        return envs.make(scenario or self.eval_scenario, evader=evader or self.eval_evader,
                         max_obstacles=self.recovery.ddpg.max_obstacles)  # fmt: skip


def migrate(data: dict) -> dict:
    """Tables written before the switch owned epsilon (run directories of earlier
    versions, where every learner's hyper table had one) read as today's: the recovery
    learner's `recovery_hyper.epsilon` is `switch.epsilon`; the pursuit learner's, which
    nothing read, is dropped."""
    if "switch" in data:
        return data
    data = dict(data)
    for key in ("pursuit_hyper", "recovery_hyper"):
        if isinstance(data.get(key), dict) and "epsilon" in data[key]:
            data[key] = dict(data[key])
            eps = data[key].pop("epsilon")
            if key == "recovery_hyper":
                data["switch"] = {"epsilon": eps}
    return data
