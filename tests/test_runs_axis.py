"""DESIGN.md §6: a run's result depends only on its seed (and config), never on how many
runs share its compiled call. With `runs_axis = "map"` (the default) seed 0 trained alone
and inside a group of 3 agree bitwise through every stage: two stage-1 chunks (warm-up
and learning), the discriminator and its held-out data, two stage-3 learning chunks at
two curriculum levels. (Under "vmap" 73 of these 209 leaves differ on this CPU.)"""

from __future__ import annotations

import tomllib

import jax
import numpy as np
from test_train_cli import TINY

from msmar_jax import config, pipeline, recovery


def _seed0(seeds: int, runs_axis: str) -> dict:
    cfg = config.resolve(
        tomllib.loads(TINY), "tiny", None, [f"seeds={seeds}", f'runs_axis="{runs_axis}"']
    )
    runner = pipeline.init_pursuit(cfg)
    runner, _ = pipeline.pursuit_chunk_fn(cfg, learn=False)(runner)
    runner, _ = pipeline.pursuit_chunk_fn(cfg, learn=True)(runner)
    actor = runner.learner.actor_params
    disc, held_out = pipeline.train_discriminator(cfg, actor)
    frozen = recovery.Frozen(actor, disc)
    rec = pipeline.init_recovery(cfg)
    learn = pipeline.recovery_chunk_fn(cfg, learn=True)
    rec, _ = learn(rec, frozen, 0)
    rec, _ = learn(rec, frozen, 1)
    out = {"pursuit": runner, "disc": disc, "held_out": held_out, "recovery": rec}
    return jax.device_get(jax.tree.map(lambda a: a[0], out))


def test_a_seed_alone_equals_the_seed_in_a_group_bitwise():
    alone, grouped = _seed0(1, "map"), _seed0(3, "map")
    paths = jax.tree_util.tree_flatten_with_path(alone)[0]
    others = jax.tree.leaves(grouped)
    assert len(paths) == len(others) > 100
    differ = [
        jax.tree_util.keystr(p) for (p, a), b in zip(paths, others, strict=True)
        if not np.array_equal(np.asarray(a), np.asarray(b), equal_nan=True)
    ]  # fmt: skip
    assert differ == []
