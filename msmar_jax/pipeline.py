"""The three training stages and the evaluation, for many seeds at once (DESIGN.md §3.5).

Each stage is built from jitted chunks mapped over seeds (`over_runs`: `jax.lax.map`
by default, `jax.vmap` with `runs_axis = "vmap"`) (`pursuit_chunk_fn`,
`recovery_chunk_fn`) and one jitted stage-2 call; `msmar_jax.trainer` runs them with
checkpoints, logs and progress between chunks. Curriculum levels are traced env params,
so moving between levels does not recompile. Stages 1 and 2 are shared by every method
that uses them (`msmar train --from`).
"""

from __future__ import annotations

import dataclasses
import sys

import jax
import jax.numpy as jnp
import numpy as np
import tqdm

import envs
from envs import reference
from msmar_jax import checks, ddpg, discriminator, evaluate, pursuit, recovery, replay

METHODS = ("msmar",)  # the baselines of DESIGN.md §3.6 are not implemented yet
PURSUIT_DEMOS = ("lead", "random")
RUNS_AXES = ("map", "vmap")
RECOVERY_DEMOS = ("shield", "random")


@dataclasses.dataclass(frozen=True)
class PipelineConfig:
    """One training run of every seed: the three stages, their budgets and the evaluation.
    Budgets are chunks of `chunk_steps` scan steps of all envs of a run (env steps per
    chunk = chunk_steps x envs_per_seed). Defaults are the 'full' profile of
    experiments/configs/msmar.toml.

    Departures from DESIGN.md, all switchable: the stage-1 warm-up fills the replay with
    the scripted lead pursuit's actions plus noise (`pursuit_demo="lead"`), and the
    stage-3 warm-up with the look-ahead shield's (`recovery_demo="shield"`, look-ahead
    `demo_horizon` steps); the spec's uniform random warm-up is `"random"`. The recovery
    actor's loss adds a behaviour-cloning term toward that shield's action at each
    stored state (`recovery.bc_weight`; 0 is the spec's DDPG loss). The shield needs the
    game state, so it is queried in training only; the learned actor acts alone at test
    time. Both scripted pursuers are also the references the learned policies are
    compared with.

    Bounds (`checks`): seeds <= 4096; chunk_steps <= 100_000; the chunk counts and
    checkpoint_every <= 100_000; eval_episodes <= 65_536; demo_horizon <= 1024; levels
    and eval_pursuit_evaders hold at most 64 entries."""

    method: str = "msmar"
    seeds: int = 8
    # How the seeds share a compiled call: "map" runs them one after another inside it
    # (lax.map), so a seed's numbers are bitwise those it gets alone, whatever the number
    # of seeds; "vmap" vectorises across seeds (faster where batching pays: a GPU, many
    # cores), but XLA's CPU reductions then depend on the number of seeds (DESIGN.md §6).
    runs_axis: str = "map"
    chunk_steps: int = 250
    checkpoint_every: int = 10  # chunks between checkpoints (stage ends always save)
    pursuit_evader: str = "flee"
    pursuit: ddpg.DDPGConfig = ddpg.DDPGConfig(max_obstacles=0, envs_per_seed=8, updates_per_step=4)
    pursuit_hyper: ddpg.HyperConfig = ddpg.HyperConfig()
    pursuit_warmup_chunks: int = 3
    pursuit_demo: str = "lead"  # warm-up actions: scripted lead pursuit + noise, or "random"
    pursuit_chunks: int = 130
    train_scenario: str = "mixed"
    levels: tuple[int, ...] = (0, 1, 2, 3)
    disc: discriminator.DiscriminatorConfig = discriminator.DiscriminatorConfig(n_heads=15)
    recovery: recovery.RecoveryConfig = recovery.RecoveryConfig(crash_penalty=-50.0, bc_weight=0.4)
    recovery_hyper: ddpg.HyperConfig = ddpg.HyperConfig(actor_lr=1e-4, gamma=0.95, epsilon=-0.1)
    recovery_warmup_chunks: int = 4
    recovery_demo: str = "shield"  # warm-up recovery actions: "shield" + noise, or "random"
    demo_horizon: int = 8  # look-ahead steps of the shield that demonstrates (warm-up, bc)
    recovery_chunks_per_level: int = 20
    eval_scenario: str = "spheres_paper"
    eval_evader: str = "flee"
    eval_episodes: int = 512
    eval_pursuit_evaders: tuple[str, ...] = ("straight", "flee", "advantage")

    def __post_init__(self):
        checks.one_of(self, "method", METHODS)
        checks.one_of(self, "runs_axis", RUNS_AXES)
        checks.one_of(self, "pursuit_demo", PURSUIT_DEMOS)
        checks.one_of(self, "recovery_demo", RECOVERY_DEMOS)
        checks.int_in(self, 1, checks.SEEDS, "seeds")
        checks.int_in(self, 1, checks.STEPS, "chunk_steps")
        checks.int_in(self, 1, checks.CHUNKS, "checkpoint_every")
        checks.int_in(self, 1, checks.CHUNKS, "pursuit_warmup_chunks", "recovery_warmup_chunks")
        checks.int_in(self, 0, checks.CHUNKS, "pursuit_chunks", "recovery_chunks_per_level")
        checks.int_in(self, 1, checks.ENVS, "eval_episodes")
        checks.int_in(self, 1, checks.HORIZON, "demo_horizon")
        checks.one_of(self, "pursuit_evader", envs.EVADERS)
        checks.one_of(self, "eval_evader", envs.EVADERS)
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
        if self.pursuit.max_obstacles != 0 or self.pursuit.encoder is not None:
            raise ValueError("pursuit.max_obstacles must be 0 and pursuit.encoder none "
                             "(the pursuit policy sees the ego features only)")  # fmt: skip
        if self.disc.max_obstacles != self.recovery.ddpg.max_obstacles:
            raise ValueError(
                f"disc.max_obstacles={self.disc.max_obstacles} must equal "
                f"recovery.ddpg.max_obstacles={self.recovery.ddpg.max_obstacles} (one env)"
            )

    @property
    def epsilon(self) -> float:
        return self.recovery_hyper.epsilon

    def pursuit_env(self) -> envs.PursuitEnv:
        return envs.make("pursuit", evader=self.pursuit_evader, max_obstacles=0)

    def train_env(self) -> envs.PursuitEnv:
        return envs.make(self.train_scenario, evader=self.eval_evader,
                         max_obstacles=self.recovery.ddpg.max_obstacles)  # fmt: skip

    def eval_env(self, scenario: str | None = None, evader: str | None = None):
        """The evaluation env (obstacle slots as in training, also where none are active,
        so every policy reads the same observation layout)."""
        return envs.make(scenario or self.eval_scenario, evader=evader or self.eval_evader,
                         max_obstacles=self.recovery.ddpg.max_obstacles)  # fmt: skip


def over_runs(fn, in_axes: tuple, how: str):
    """`fn` over the leading run (seed) axis of the arguments whose in_axes entry is 0
    (None: shared by every run). "vmap": jax.vmap. "map": jax.lax.map, one run after
    another in the same compiled call, so each run computes exactly what it computes
    alone (its result never depends on how many runs share the call)."""
    if how == "vmap":
        return jax.vmap(fn, in_axes=in_axes)

    def mapped(*args):
        def one(xs):
            it = iter(xs)
            return fn(*(next(it) if ax == 0 else a for a, ax in zip(args, in_axes, strict=True)))

        return jax.lax.map(one, tuple(a for a, ax in zip(args, in_axes, strict=True) if ax == 0))

    return mapped


def seed_keys(seeds: int, stage: int) -> jax.Array:
    """Training keys [seeds] of one stage: fold_in(PRNGKey(seed), stage)."""
    return jax.vmap(lambda s: jax.random.fold_in(jax.random.PRNGKey(s), stage))(jnp.arange(seeds))


def _rate(m, key):
    return jnp.sum(m[key]) / jnp.maximum(jnp.sum(m["episodes"]), 1)


def _chunk_row(m) -> dict:
    """Host-side summary of one chunk's metrics (means over seeds; losses kept)."""
    row = {"success": float(_rate(m, "successes")), "crash": float(_rate(m, "crashes"))}
    for k, v in m.items():
        if k not in ("episodes", "successes", "crashes"):
            row[k] = float(jnp.mean(v))
    return row


# ---------------------------------------------------------------- stage 1: pursuit


def init_pursuit(cfg: PipelineConfig):
    """Stage-1 runners [S] (learner, envs, replay, key) of every seed."""
    env = cfg.pursuit_env()
    init = jax.vmap(lambda k: pursuit.init_runner(k, env, cfg.pursuit, env.params))
    return jax.jit(init)(seed_keys(cfg.seeds, 1))


def pursuit_chunk_fn(cfg: PipelineConfig, learn: bool):
    """Jitted `fn(runner [S]) -> (runner, metrics)`: one stage-1 chunk of every seed (the
    runner is donated). learn=False is the warm-up."""
    env = cfg.pursuit_env()
    hyper = cfg.pursuit_hyper.make().stack(cfg.seeds)
    demo = reference.lead_pursuit if cfg.pursuit_demo == "lead" else None
    chunk = pursuit.make_chunk(env, cfg.pursuit, cfg.chunk_steps, learn, demo)
    fn = jax.jit(over_runs(chunk, (0, 0, None), cfg.runs_axis), donate_argnums=0)
    return lambda runner: fn(runner, hyper, env.params)


# ---------------------------------------------------------- stage 2: discriminator


def train_discriminator(cfg: PipelineConfig, pursuit_actor_params):
    """Stage 2: rollouts of the frozen pursuit policy at every curriculum level, window
    targets, then the n-head regression. Returns (disc params [S], held-out data)."""
    env = cfg.train_env()
    actor = cfg.pursuit.actor()
    dc = cfg.disc
    level_params = envs.stack_params([envs.curriculum_params(env.params, lv) for lv in cfg.levels])

    td = dc.target == "td"

    def one_seed(key, actor_params):
        k_data, k_init, k_fit, k_test = jax.random.split(key, 4)

        def collect(k, params, next_obs=False):
            return discriminator.rollout_policy(
                env, params, lambda o: actor.apply(actor_params, o), k, dc.rollout_envs,
                dc.rollout_steps, dc.rollout_noise, next_obs,
            )  # fmt: skip

        def flat(d):
            return jax.tree.map(lambda a: a.reshape((-1,) + a.shape[2:]), d)

        n_levels = len(cfg.levels)
        roll = jax.vmap(lambda k, p: collect(k, p, td))(
            jax.random.split(k_data, n_levels), level_params
        )
        d_params = discriminator.init_discriminator(k_init, dc, env.observation_size)
        if td:
            d_params, losses = discriminator.fit_td(k_fit, dc, roll, d_params)
        else:
            data = flat(jax.vmap(lambda r: discriminator.make_dataset(r, dc.n_heads))(roll))
            d_params, losses = discriminator.fit(k_fit, dc, data, d_params)
        test_roll = jax.vmap(collect)(jax.random.split(k_test, n_levels), level_params)
        test = flat(jax.vmap(lambda r: discriminator.make_dataset(r, dc.n_heads))(test_roll))
        g_rows = jnp.swapaxes(test_roll.g, 1, 2).reshape(-1)
        return d_params, losses, test, g_rows

    d_params, losses, test, g_rows = jax.jit(over_runs(one_seed, (0, 0), cfg.runs_axis))(
        seed_keys(cfg.seeds, 2), pursuit_actor_params
    )
    return d_params, {"losses": losses, "test": test, "g": g_rows}


def discriminator_scores(cfg: PipelineConfig, d_params, held_out, epsilon: float):
    fn = over_runs(lambda p, d, g: discriminator.switch_scores(cfg.disc, p, d, g, epsilon),
                   (0, 0, 0), cfg.runs_axis)  # fmt: skip
    return jax.device_get(fn(d_params, held_out["test"], held_out["g"]))


# --------------------------------------------------------------- stage 3: recovery


def recovery_replay_bytes(cfg: PipelineConfig) -> int:
    """Bytes of the recovery replay buffers of all runs (DESIGN.md §3.5 estimate)."""
    obs, scalar = jnp.zeros(cfg.train_env().observation_size), jnp.zeros(())
    demo = jnp.zeros(3) if cfg.recovery.bc_weight > 0 else None
    example = ddpg.Transition(obs, jnp.zeros(3), scalar, obs, scalar, demo)
    item = replay.item_bytes(example)
    return cfg.seeds * cfg.recovery.ddpg.buffer_capacity * item


def init_recovery(cfg: PipelineConfig):
    """Stage-3 runners [S] of every seed, their envs at the first curriculum level."""
    env = cfg.train_env()
    first = envs.curriculum_params(env.params, cfg.levels[0])
    init = jax.vmap(lambda k: recovery.init_recovery(k, env, cfg.recovery, first))
    return jax.jit(init)(seed_keys(cfg.seeds, 3))


def recovery_chunk_fn(cfg: PipelineConfig, learn: bool):
    """Jitted `fn(runner [S], frozen [S], level) -> (runner, metrics)`; the curriculum
    level is a traced env param, so every level runs the same compiled chunk."""
    env = cfg.train_env()
    hyper = cfg.recovery_hyper.make().stack(cfg.seeds)
    shield = reference.shield_policy(cfg.demo_horizon)
    demo = shield if cfg.recovery_demo == "shield" else None
    chunk = recovery.make_recovery_chunk(
        env, cfg.recovery, cfg.disc, cfg.pursuit, cfg.chunk_steps, learn, demo, shield
    )
    fn = jax.jit(over_runs(chunk, (0, 0, 0, None), cfg.runs_axis), donate_argnums=0)
    return lambda runner, frozen, level: fn(
        runner, frozen, hyper, envs.curriculum_params(env.params, level)
    )


def recovery_plan(cfg: PipelineConfig) -> list[tuple[bool, int, int]]:
    """(learn, level, chunks) blocks of stage 3: the warm-up, then each level."""
    return [(False, cfg.levels[0], cfg.recovery_warmup_chunks)] + [
        (True, lv, cfg.recovery_chunks_per_level) for lv in cfg.levels
    ]


POLICIES = ("combined", "pursuit")
EVAL_BLOCK = 512  # evaluation episodes per compiled call (counted by msmar_jax.memory)


def policy_fn(cfg: PipelineConfig, policy: str, params: dict, epsilon: float):
    """`act(obs [E, OBS], g [E]) -> (action [E, 3], recovery acted [E])` of one seed's
    params {pursuit, disc, recovery}: "pursuit" (pursuit_only) or "combined" (MSMAR)."""
    p_actor, r_actor = cfg.pursuit.actor(), cfg.recovery.ddpg.actor()
    if policy == "pursuit":
        return lambda obs, g: (p_actor.apply(params["pursuit"], obs), jnp.zeros(obs.shape[0], bool))
    frozen = recovery.Frozen(params["pursuit"], params["disc"])

    def act(obs, g):
        a_p, a_r, switch = recovery.combined_action(
            p_actor, r_actor, cfg.disc, frozen, params["recovery"], obs, g, epsilon
        )
        return jnp.where(switch[:, None], a_r, a_p), switch

    return act


def evaluate_policy(
    cfg: PipelineConfig, params: dict, policy: str, *, epsilon: float | None = None,
    episodes: int | None = None, scenario: str | None = None, evader: str | None = None,
    block: int = 0,
) -> list[dict]:  # fmt: skip
    """Per-seed aggregates of `policy` over `episodes` held-out episodes (key block 0 is
    the test stream, shared by every method). `params` has a leading seed axis."""
    if policy not in POLICIES:
        raise ValueError(f"policy={policy!r} must be one of {', '.join(POLICIES)}")
    env = cfg.eval_env(scenario, evader)
    keys = evaluate.eval_keys(episodes or cfg.eval_episodes, block)
    eps = cfg.epsilon if epsilon is None else epsilon
    max_steps = int(env.params.max_steps)

    def one(p, k):
        return evaluate.run_episodes(env, env.params, policy_fn(cfg, policy, p, eps), k,
                                     max_steps)  # fmt: skip

    # blocks of EVAL_BLOCK episodes bound the memory (msmar_jax.memory); a bar when many
    run = jax.jit(over_runs(one, (0, None), cfg.runs_axis))
    starts = range(0, keys.shape[0], EVAL_BLOCK)
    bar = tqdm.tqdm(starts, desc=f"evaluate {policy}", unit="block", file=sys.stderr,
                    disable=len(starts) < 2, leave=False)  # fmt: skip
    parts = [jax.device_get(run(params, keys[i : i + EVAL_BLOCK])) for i in bar]
    result = jax.tree.map(lambda *a: np.concatenate(a, axis=1), *parts)
    dt = float(env.params.dt)
    seeds = jax.tree.leaves(params)[0].shape[0]
    return [evaluate.seed_aggregates(e, dt) for e in _per_seed(result, seeds)]


def evaluate_methods(
    cfg: PipelineConfig,
    params: dict,
    epsilon: float | None = None,
    scenario: str | None = None,
    evader: str | None = None,
    block: int = 0,
):
    """Per-seed aggregates of pursuit_only and msmar on the same held-out keys."""
    kw = {"epsilon": epsilon, "scenario": scenario, "evader": evader, "block": block}
    return (evaluate_policy(cfg, params, "pursuit", **kw),
            evaluate_policy(cfg, params, "combined", **kw))  # fmt: skip


def _per_seed(tree, seeds: int) -> list:
    """Split a pytree with a leading seed axis into one pytree per seed."""
    return [jax.tree.map(lambda a, i=i: a[i], tree) for i in range(seeds)]


def evaluate_pursuit(cfg: PipelineConfig, pursuit_actor_params, evader: str):
    """Stage-1 policy in `pursuit` (no obstacles) against `evader`, per seed, and the
    scripted lead-pursuit reference on the same held-out keys."""
    learned = evaluate_policy(cfg, {"pursuit": pursuit_actor_params}, "pursuit",
                              scenario="pursuit", evader=evader, block=1)  # fmt: skip
    env = cfg.eval_env("pursuit", evader)
    keys = evaluate.eval_keys(cfg.eval_episodes, block=1)
    max_steps = int(env.params.max_steps)
    ref = reference.rollout(env.config, env.params, reference.lead_pursuit, keys, max_steps)
    return learned, {
        "success_rate": float(jnp.mean(ref.success)),
        "crash_rate": float(jnp.mean(ref.crash)),
    }
