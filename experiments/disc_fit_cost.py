"""The attention discriminator's fit step, side by side in one process: every slot
against `disc.slot_fraction` (the slot MLP on the valid slots only), on a real stage-2
dataset (the reproduction's stage-1 policy of seed 0 rolled out at every curriculum
level, as stage 2 collects it), one device.

    python experiments/disc_fit_cost.py [--steps 3000] [--fractions 0,0.4,0.25]

Prints the dataset's valid-slot fraction (and that of random 256-row batches), then per
variant the compile time, ms per Adam step and the last 100 steps' mean loss, twice
(the second round after every variant has warmed up). A profile, not a benchmark of a
whole stage: stage 2's wall also holds the rollouts and the held-out report.
"""

import msmar_jax  # noqa: F401  (first: its pinned XLA settings act only before JAX starts)

# isort: split
import argparse
import dataclasses
import functools
import time

import jax
import jax.numpy as jnp
import numpy as np

import envs
from envs.observation import EGO_SIZE, OBSTACLE_FEATURES
from msmar_jax.cli import DEFAULT_CONFIG
from msmar_jax.methods.msmar import discriminator as disc


def dataset(store: str, config: str):
    from msmar_jax.runs import reproduce

    cfg, params = reproduce.stored_entry(config, store, "msmar", 1)
    actor = jax.tree.map(lambda a: a[0], params["pursuit"])
    levels = envs.stack_params([cfg.level_params(lv) for lv in cfg.levels])
    collect = functools.partial(disc._collect, cfg.train_env(), cfg.disc, cfg.pursuit.actor(),
                                actor, False)  # fmt: skip
    keys = jax.random.split(jax.random.PRNGKey(1), len(cfg.levels))
    roll = jax.jit(jax.vmap(collect))(keys, levels)
    windows = jax.vmap(functools.partial(disc.make_dataset, n=cfg.disc.n_heads))(roll)
    return cfg, disc._flat_levels(windows)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--store", default="experiments/results/reproduce_full")
    ap.add_argument("--config", default=DEFAULT_CONFIG)
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--fractions", default="0,0.4,0.25")
    a = ap.parse_args()
    cfg, data = dataset(a.store, a.config)
    n = cfg.disc.max_obstacles
    mask = data.obs[:, EGO_SIZE + n * OBSTACLE_FEATURES :]
    idx = jax.random.randint(jax.random.PRNGKey(2), (2000, cfg.disc.batch_size), 0, mask.shape[0])
    per_batch = np.asarray(mask[idx].mean(axis=(1, 2)))
    print(f"rows {mask.shape[0]}, valid slots {float(mask.mean()):.3f}; per batch of "
          f"{cfg.disc.batch_size} rows mean {per_batch.mean():.3f}, "
          f"max {per_batch.max():.3f}")  # fmt: skip
    for round_ in (1, 2):
        for fraction in (float(f) for f in a.fractions.split(",")):
            dc = dataclasses.replace(cfg.disc, fit_steps=a.steps, slot_fraction=fraction)
            p0 = disc.init_discriminator(jax.random.PRNGKey(3), dc, data.obs.shape[1])
            fit = jax.jit(lambda k, d, p, dc=dc: disc.fit(k, dc, d, p, jnp.float32(dc.lr)))
            t0 = time.perf_counter()
            compiled = fit.lower(jax.random.PRNGKey(4), data, p0).compile()
            t1 = time.perf_counter()
            _, losses = jax.block_until_ready(compiled(jax.random.PRNGKey(4), data, p0))
            t2 = time.perf_counter()
            print(f"round {round_} slot_fraction {fraction:g}: compile {t1 - t0:.1f} s, "
                  f"{(t2 - t1) / a.steps * 1e3:.3f} ms per step, "
                  f"last loss {float(losses[-100:].mean()):.5f}", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
