"""The memory a run needs, estimated before anything is allocated (DESIGN.md §3.5, §6).

Every buffer that scales with the config is counted for all runs (seeds) of a config:
the stage-1 and stage-3 runners exactly (replay buffers, env states, learner params,
optimiser states, keys: `jax.eval_shape` of their initialisers, so the count is the
allocation), the update batches and the networks' activations, the discriminator's
rollouts and datasets, the evaluation's per-step rows, and the final params kept from
stage to stage. Stages run one after another and a stage's runner is dropped at its
end, so the need is the largest stage plus the params. Not counted: XLA's temporaries
inside a compiled step (a few batch-sized arrays) and the interpreter itself (~1 GB).
"""

from __future__ import annotations

import math
import os

import jax
import jax.numpy as jnp

from msmar_jax import pipeline

FRACTION = 0.8  # of the available memory that a run may plan to use
F32 = 4
EPISODE_RESULT_BYTES = 3 + 4 * F32  # evaluate.Episodes of one episode on the host


def tree_bytes(tree) -> int:
    """Bytes of every array (or ShapeDtypeStruct) leaf of a pytree."""
    return sum(math.prod(x.shape) * jnp.dtype(x.dtype).itemsize for x in jax.tree.leaves(tree))


def _update_bytes(seeds: int, ddpg_cfg, item: int) -> int:
    """One update's sampled batch and the forward/backward activations of the actor,
    critic and their targets (4 passes of batch x widths, f32), for all seeds."""
    widths = sum(ddpg_cfg.actor_hidden) + sum(ddpg_cfg.critic_hidden)
    return seeds * ddpg_cfg.batch_size * (item + 4 * widths * F32)


def _item_bytes(runner) -> int:
    """Bytes of one replay item of a runner [S, ...] (its buffers' per-slot size)."""
    items = runner.buffer.items
    capacity = jax.tree.leaves(items)[0].shape[1]
    return tree_bytes(items) // (jax.tree.leaves(items)[0].shape[0] * capacity)


def stage1_bytes(cfg: pipeline.PipelineConfig) -> int:
    runner = jax.eval_shape(lambda: pipeline.init_pursuit(cfg))
    return tree_bytes(runner) + _update_bytes(cfg.seeds, cfg.pursuit, _item_bytes(runner))


def stage3_bytes(cfg: pipeline.PipelineConfig) -> int:
    runner = jax.eval_shape(lambda: pipeline.init_recovery(cfg))
    ddpg_cfg = cfg.recovery.ddpg
    return tree_bytes(runner) + _update_bytes(cfg.seeds, ddpg_cfg, _item_bytes(runner))


def stage2_bytes(cfg: pipeline.PipelineConfig) -> int:
    """The training and held-out rollouts of every level (obs, g, g_next, flags; with the
    td target also next_obs), their window datasets (a copy of obs, targets and validity
    [M, n]) and one fitting batch with its activations, for all seeds."""
    dc = cfg.disc
    obs = cfg.train_env().observation_size * F32
    rows = len(cfg.levels) * dc.rollout_steps * dc.rollout_envs
    row = obs + 2 * F32 + 2  # obs, g, g_next, terminated, truncated
    train_row = row + (obs if dc.target == "td" else 0)
    dataset_row = obs + dc.n_heads * (F32 + 1)
    datasets = 1 if dc.target == "td" else 2  # held-out always; training with windows
    fit_batch = dc.batch_size * (dataset_row + 3 * sum(dc.hidden) * F32)
    return cfg.seeds * (rows * (train_row + row + datasets * dataset_row) + fit_batch)


def episode_bytes(env, max_steps: int) -> int:
    """One evaluation episode: its env state three times (carry, stepped, selected), the
    per-step rows (live, rec, danger: bool; l, g, d_obs: f32) and the reach-avoid pass
    over the l and g sequences (four f32 arrays of T + 1)."""
    state = tree_bytes(jax.eval_shape(env.reset, jax.random.PRNGKey(0)))
    return 3 * state + max_steps * (3 + 3 * F32) + 4 * (max_steps + 1) * F32


def evaluation_bytes(cfg: pipeline.PipelineConfig, episodes: int | None = None) -> int:
    """The largest evaluation call: all seeds x one block of episodes."""
    env = cfg.eval_env()
    block = min(episodes or cfg.eval_episodes, pipeline.EVAL_BLOCK)
    return cfg.seeds * block * episode_bytes(env, int(env.params.max_steps))


def estimate(cfg: pipeline.PipelineConfig) -> dict[str, int]:
    """Bytes of each stage's buffers, the params kept between stages, and `peak` (the
    largest stage plus the params) for all seeds of `cfg`."""
    from msmar_jax import run_io

    out = {
        "pursuit": stage1_bytes(cfg),
        "disc": stage2_bytes(cfg),
        "recovery": stage3_bytes(cfg),
        "evaluate": evaluation_bytes(cfg),
        "params": tree_bytes(run_io.abstract_params(cfg)),
    }
    out["peak"] = out["params"] + max(out[k] for k in ("pursuit", "disc", "recovery", "evaluate"))
    return out


def available_bytes() -> int | None:
    """MemAvailable of /proc/meminfo (what can be allocated without swapping), else the
    physical memory; None where neither is known."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError):
        return None


def gib(n: int) -> str:
    return f"{n / 2**30:.2f} GiB"


def check(need: dict[str, int], what: str, available: int | None = None) -> None:
    """Raise ValueError (one line) when `need["peak"]` exceeds FRACTION of the available
    memory, naming the need, its largest part and the limit."""
    have = available_bytes() if available is None else available
    if have is None:
        return
    limit = FRACTION * have
    if need["peak"] > limit:
        parts = {k: v for k, v in need.items() if k != "peak"}
        big = max(parts, key=parts.get)
        raise ValueError(
            f"{what} needs {gib(need['peak'])} ({big} {gib(parts[big])}), more than "
            f"{FRACTION:.0%} of the {gib(have)} available ({gib(int(limit))}); lower seeds "
            "or the buffer, env or episode counts"
        )
