"""Seconds of one stage-3 learning chunk with the reproduction's trained stages 1-2 (seed
0), one run on one device: how the shield's cost was measured (docs/performance.md 5.1).

    python experiments/stage3_chunk_time.py LEVEL REPEATS [KEY=VALUE ...]

Builds the recovery stage of `experiments/configs/msmar.toml` (full profile; $CONFIG
for another file, e.g. an older commit's), loads seed 0's pursuit and discriminator from
`experiments/results/reproduce_full/results/`, runs a warm-up chunk and two learning
chunks at LEVEL, then times REPEATS learning chunks; prints one JSON line (median and
least seconds, the last chunk's switch share). Run old and new code alternately, each in
a fresh process, nothing else running.
"""

import msmar_jax  # noqa: F401  (first: its pinned XLA settings act only before JAX starts)

# isort: split
import dataclasses
import json
import os
import pathlib
import sys
import time

import jax

from msmar_jax import methods
from msmar_jax.runs import config, spec, sweep_store

STORE = pathlib.Path("experiments/results/reproduce_full/results")


def main(level: int, repeats: int, sets: list[str]) -> dict:
    path = os.environ.get("CONFIG", "experiments/configs/msmar.toml")
    cfg = config.load(path, "full", (*sets, "seeds=1"))
    method = methods.get(cfg.method)
    runs = dataclasses.replace(spec.RunSpec.of(method, cfg), mesh=spec.runs_mesh(1))
    stage = method.stage("recovery")
    frozen = {}
    for i, read in enumerate(method.stages):
        if read.name in stage.reads:
            ident = sweep_store.identity(method, cfg, 0, i)
            one = sweep_store.load_tree(STORE / read.name / f"{ident}.msgpack",
                                        sweep_store.one_result(read, cfg))  # fmt: skip
            frozen[read.name] = runs.place(jax.tree.map(lambda x: x[None], one))
    runner = spec.init(stage, cfg, runs)
    times, metrics = [], None
    for learn, lv, untimed in ((False, cfg.levels[0], 1), (True, level, 2)):
        args = (frozen, runs.hyper, stage.env_params(cfg, lv))
        fn = spec.chunk_fn(stage, cfg, learn, cfg.runs_axis, runs.mesh)
        compiled = fn.lower(runner, *args).compile()
        for _ in range(untimed):
            runner, metrics = compiled(runner, *args)
            jax.block_until_ready(metrics)
        for _ in range(repeats if learn else 0):
            t = time.perf_counter()
            runner, metrics = compiled(runner, *args)
            jax.block_until_ready(metrics)
            times.append(time.perf_counter() - t)
    times.sort()
    return {"level": level, "median_s": round(times[len(times) // 2], 3),
            "min_s": round(times[0], 3),
            "switch": round(float(metrics["switch_fraction"].mean()), 3)}  # fmt: skip


if __name__ == "__main__":
    print(json.dumps(main(int(sys.argv[1]), int(sys.argv[2]), sys.argv[3:])))
