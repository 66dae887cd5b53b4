"""The three training stages and the evaluation, for many seeds at once (DESIGN.md §3.5).

Each stage runs jitted chunks `jax.vmap`ped over seeds; a thin Python loop between
chunks reports progress. Curriculum levels are traced env params, so moving between
levels does not recompile. Stages 1 and 2 are shared by every method that uses them.
"""

from __future__ import annotations

import dataclasses
import sys
import time

import jax
import jax.numpy as jnp

import envs
from envs import reference
from msmar_jax import ddpg, discriminator, evaluate, pursuit, recovery, replay


@dataclasses.dataclass(frozen=True)
class PipelineConfig:
    """Budgets are scan steps of all envs of a run (env steps = steps x envs_per_seed)."""

    seeds: int = 8
    chunk_steps: int = 250
    pursuit_evader: str = "flee"
    pursuit: ddpg.DDPGConfig = ddpg.DDPGConfig(max_obstacles=0, envs_per_seed=8, updates_per_step=4)
    pursuit_hyper: tuple = ()
    pursuit_warmup_chunks: int = 3
    pursuit_demo: str = (
        "lead"  # warm-up actions: "lead" (scripted lead pursuit + noise) or "random"
    )
    pursuit_chunks: int = 100
    train_scenario: str = "mixed"
    levels: tuple[int, ...] = (0, 1, 2, 3)
    disc: discriminator.DiscriminatorConfig = discriminator.DiscriminatorConfig()
    recovery: recovery.RecoveryConfig = recovery.RecoveryConfig()
    recovery_hyper: tuple = (("gamma", 0.95), ("epsilon", 0.0))
    recovery_warmup_chunks: int = 1
    recovery_chunks_per_level: int = 10
    eval_scenario: str = "spheres_paper"
    eval_evader: str = "flee"
    eval_episodes: int = 512

    def __post_init__(self):
        if self.pursuit_demo not in ("lead", "random"):
            raise ValueError(f"pursuit_demo={self.pursuit_demo!r} must be 'lead' or 'random'")
        for key in ("seeds", "chunk_steps", "eval_episodes"):
            if getattr(self, key) < 1:
                raise ValueError(f"{key}={getattr(self, key)!r} must be >= 1")
        bad = [lv for lv in self.levels if not 0 <= lv < len(envs.CURRICULUM)]
        if bad or not self.levels:
            raise ValueError(
                f"levels={self.levels!r}: each must be in [0, {len(envs.CURRICULUM) - 1}]"
            )


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def seed_keys(seeds: int, stage: int) -> jax.Array:
    """Training keys [seeds] of one stage: fold_in(PRNGKey(seed), stage)."""
    return jax.vmap(lambda s: jax.random.fold_in(jax.random.PRNGKey(s), stage))(jnp.arange(seeds))


def _rate(m, key):
    return jnp.sum(m[key]) / jnp.maximum(jnp.sum(m["episodes"]), 1)


def train_pursuit(cfg: PipelineConfig):
    """Stage 1: pursuit DDPG in `pursuit` without obstacles. Returns (learner [S], curve)."""
    env = envs.make("pursuit", evader=cfg.pursuit_evader, max_obstacles=0)
    hyper = ddpg.Hyper.make(**dict(cfg.pursuit_hyper)).stack(cfg.seeds)
    runner = jax.jit(jax.vmap(lambda k: pursuit.init_runner(k, env, cfg.pursuit, env.params)))(
        seed_keys(cfg.seeds, 1)
    )
    curve = []
    for learn, chunks in ((False, cfg.pursuit_warmup_chunks), (True, cfg.pursuit_chunks)):
        demo = reference.lead_pursuit if cfg.pursuit_demo == "lead" else None
        chunk = pursuit.make_chunk(env, cfg.pursuit, cfg.chunk_steps, learn, demo)
        fn = jax.jit(jax.vmap(chunk, in_axes=(0, 0, None)), donate_argnums=0)
        for i in range(chunks):
            t0 = time.perf_counter()
            runner, m = fn(runner, hyper, env.params)
            m = jax.device_get(m)
            row = {
                "stage": "pursuit", "chunk": i, "learn": learn,
                "env_steps": int(runner.env_steps[0]),
                "success": float(_rate(m, "successes")), "crash": float(_rate(m, "crashes")),
                "reward": float(jnp.mean(m["reward"])), "seconds": time.perf_counter() - t0,
            }  # fmt: skip
            curve.append(row)
            log(
                f"[pursuit] {row['env_steps']:>8} steps/run success {row['success']:.2f} "
                f"crash {row['crash']:.2f} reward {row['reward']:+.2f} ({row['seconds']:.1f}s)"
            )
    return runner.learner, curve


def train_discriminator(cfg: PipelineConfig, pursuit_actor_params):
    """Stage 2: rollouts of the frozen pursuit policy at every curriculum level, window
    targets, then the n-head regression. Returns (disc params [S], held-out scores)."""
    env = envs.make(cfg.train_scenario, evader=cfg.eval_evader)
    actor = cfg.pursuit.actor()
    dc = cfg.disc
    level_params = envs.stack_params([envs.curriculum_params(env.params, lv) for lv in cfg.levels])

    def one_seed(key, actor_params):
        k_data, k_init, k_fit, k_test = jax.random.split(key, 4)

        def collect(k, params):
            roll = discriminator.rollout_policy(
                env, params, lambda o: actor.apply(actor_params, o), k, dc.rollout_envs,
                dc.rollout_steps, dc.rollout_noise,
            )  # fmt: skip
            return discriminator.make_dataset(roll, dc.n_heads), roll.g

        n_levels = len(cfg.levels)
        data, _ = jax.vmap(collect)(jax.random.split(k_data, n_levels), level_params)
        data = jax.tree.map(lambda a: a.reshape((-1,) + a.shape[2:]), data)
        d_params = discriminator.init_discriminator(k_init, dc, env.observation_size)
        d_params, losses = discriminator.fit(k_fit, dc, data, d_params)
        test, g_test = jax.vmap(collect)(jax.random.split(k_test, n_levels), level_params)
        test = jax.tree.map(lambda a: a.reshape((-1,) + a.shape[2:]), test)
        g_rows = jnp.swapaxes(g_test, 1, 2).reshape(-1)
        return d_params, losses, test, g_rows

    t0 = time.perf_counter()
    d_params, losses, test, g_rows = jax.jit(jax.vmap(one_seed))(
        seed_keys(cfg.seeds, 2), pursuit_actor_params
    )
    jax.block_until_ready(losses)
    log(
        f"[discriminator] fit loss {float(losses[:, :100].mean()):.4f} -> "
        f"{float(losses[:, -100:].mean()):.4f} ({time.perf_counter() - t0:.1f}s)"
    )
    return d_params, {"losses": losses, "test": test, "g": g_rows}


def discriminator_scores(cfg: PipelineConfig, d_params, held_out, epsilon: float):
    fn = jax.vmap(lambda p, d, g: discriminator.switch_scores(cfg.disc, p, d, g, epsilon))
    return jax.device_get(fn(d_params, held_out["test"], held_out["g"]))


def train_recovery(cfg: PipelineConfig, pursuit_actor_params, d_params):
    """Stage 3: the recovery policy over the curriculum levels. Returns (learner [S], curve)."""
    env = envs.make(cfg.train_scenario, evader=cfg.eval_evader)
    rc = cfg.recovery
    hyper = ddpg.Hyper.make(**dict(cfg.recovery_hyper)).stack(cfg.seeds)
    frozen = recovery.Frozen(pursuit_actor_params, d_params)
    first = envs.curriculum_params(env.params, cfg.levels[0])
    need = (
        cfg.seeds
        * rc.ddpg.buffer_capacity
        * replay.item_bytes({"o": jnp.zeros(2 * env.observation_size + 6)})
    )
    log(f"[recovery] replay {need / 2**30:.2f} GiB for {cfg.seeds} runs")
    runner = jax.jit(jax.vmap(lambda k: recovery.init_recovery(k, env, rc, first)))(
        seed_keys(cfg.seeds, 3)
    )
    curve = []
    plan = [(False, cfg.levels[0], cfg.recovery_warmup_chunks)] + [
        (True, lv, cfg.recovery_chunks_per_level) for lv in cfg.levels
    ]
    fns = {}
    for learn, level, chunks in plan:
        if learn not in fns:
            chunk = recovery.make_recovery_chunk(
                env, rc, cfg.disc, cfg.pursuit, cfg.chunk_steps, learn
            )
            fns[learn] = jax.jit(jax.vmap(chunk, in_axes=(0, 0, 0, None)), donate_argnums=0)
        params = envs.curriculum_params(env.params, level)
        for i in range(chunks):
            t0 = time.perf_counter()
            runner, m = fns[learn](runner, frozen, hyper, params)
            m = jax.device_get(m)
            row = {
                "stage": "recovery", "level": level, "chunk": i, "learn": learn,
                "env_steps": int(runner.env_steps[0]),
                "success": float(_rate(m, "successes")), "crash": float(_rate(m, "crashes")),
                "switch": float(jnp.mean(m["switch_fraction"])),
                "danger": float(jnp.mean(m["danger"])), "seconds": time.perf_counter() - t0,
            }  # fmt: skip
            curve.append(row)
            log(
                f"[recovery L{level}] {row['env_steps']:>8} steps/run success "
                f"{row['success']:.2f} crash {row['crash']:.2f} switch {row['switch']:.2f} "
                f"danger-step {row['danger']:.3f} ({row['seconds']:.1f}s)"
            )
    return runner.learner, curve


def evaluate_methods(
    cfg: PipelineConfig,
    pursuit_actor_params,
    d_params,
    rec_actor_params,
    epsilon: float,
    scenario: str | None = None,
    evader: str | None = None,
    block: int = 0,
):
    """Per-seed aggregates of pursuit_only and msmar on the same held-out keys."""
    env = envs.make(scenario or cfg.eval_scenario, evader=evader or cfg.eval_evader)
    p_actor, r_actor = cfg.pursuit.actor(), cfg.recovery.ddpg.actor()
    keys = evaluate.eval_keys(cfg.eval_episodes, block)  # block 0: the held-out test keys
    max_steps = int(env.params.max_steps)

    def pursuit_only(p_params):
        def act(obs, g):
            return p_actor.apply(p_params, obs), jnp.zeros(obs.shape[0], bool)

        return evaluate.run_episodes(env, env.params, act, keys, max_steps)

    def msmar(p_params, dp, rp):
        def act(obs, g):
            a_p, a_r, switch = recovery.combined_action(
                p_actor, r_actor, cfg.disc, recovery.Frozen(p_params, dp), rp, obs, g, epsilon
            )
            return jnp.where(switch[:, None], a_r, a_p), switch

        return evaluate.run_episodes(env, env.params, act, keys, max_steps)

    dt = float(env.params.dt)
    po = jax.device_get(jax.jit(jax.vmap(pursuit_only))(pursuit_actor_params))
    ms = jax.device_get(jax.jit(jax.vmap(msmar))(pursuit_actor_params, d_params, rec_actor_params))
    return (
        [evaluate.seed_aggregates(e, dt) for e in _per_seed(po, cfg.seeds)],
        [evaluate.seed_aggregates(e, dt) for e in _per_seed(ms, cfg.seeds)],
    )


def _per_seed(tree, seeds: int) -> list:
    """Split a pytree with a leading seed axis into one pytree per seed."""
    return [jax.tree.map(lambda a, i=i: a[i], tree) for i in range(seeds)]


def evaluate_pursuit(cfg: PipelineConfig, pursuit_actor_params, evader: str):
    """Stage-1 policy in `pursuit` (no obstacles) against `evader`, per seed, and the
    scripted lead-pursuit reference on the same held-out keys."""
    env = envs.make("pursuit", evader=evader)
    actor = cfg.pursuit.actor()
    keys = evaluate.eval_keys(cfg.eval_episodes, block=1)
    max_steps = int(env.params.max_steps)

    def one(p_params):
        def act(obs, g):
            return actor.apply(p_params, obs), jnp.zeros(obs.shape[0], bool)

        return evaluate.run_episodes(env, env.params, act, keys, max_steps)

    eps = jax.device_get(jax.jit(jax.vmap(one))(pursuit_actor_params))
    dt = float(env.params.dt)
    learned = [evaluate.seed_aggregates(e, dt) for e in _per_seed(eps, cfg.seeds)]
    ref = reference.rollout(env.config, env.params, reference.lead_pursuit, keys, max_steps)
    return learned, {
        "success_rate": float(jnp.mean(ref.success)),
        "crash_rate": float(jnp.mean(ref.crash)),
    }
