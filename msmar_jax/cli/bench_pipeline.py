"""`msmar bench pipeline`: what `msmar reproduce TARGET` costs, stage variant by stage
variant, at the shapes of a profile (default: the full one), on 1 and N devices, and the
wall time projected from it (docs/performance.md 5.7).

The plan is the reproduction's own: its entries (`reproduce.needed`), their points
(`sweep_points.resolve_points`), and the trainings a sweep runs for them, one per
distinct `sweep_store.identity` (stage 1 shared by every method, stage 2 by the MSMAR
variants with the same horizon), grouped by static signature into compiled calls
(`Sweep.stage_units`' grouping). Each group is timed in a fresh process with D host
devices: its stage's chunks (the warm-up and the learning chunk, where it has both) are
compiled through `runs.spec.chunk_fn`, as `msmar train` does, for D runs (one per
device; the stages a stage reads are freshly initialised: the time does not depend on
what they learnt), and one chunk of each is timed after a first call. Under the default
runs axis ("map") a device runs its runs one after another, so a group of R runs costs
ceil(R / D) x (its chunks x the seconds of a chunk) plus its compiles. The evaluation is
not included (it is timed by `msmar reproduce` itself, reproduce.json).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pathlib
import subprocess
import sys
import time


def plan(config_path, profile: str, seeds: int, target: str, sets=()) -> list[dict]:
    """The trainings of `msmar reproduce TARGET`, grouped as a sweep groups them: per
    group its stage, the overrides of a member point, how many runs it trains, and its
    blocks (learn flag, chunks)."""
    from msmar_jax import methods
    from msmar_jax.runs import config, reproduce, sweep_points, sweep_store

    base = config.load(config_path, profile, tuple(sets))
    by_name = reproduce.entries(base)
    names = reproduce.needed(target, by_name)
    overrides = [tuple(tuple(s.split("=", 1)) for s in by_name[n].sets) for n in names]
    points = sweep_points.resolve_points(config_path, profile, tuple(sets), overrides, seeds)
    groups: dict[tuple, dict] = {}
    depth = max(len(methods.get(p.cfg.method).stages) for p in points)
    for i in range(depth):
        seen = set()
        for p in points:
            method = methods.get(p.cfg.method)
            if len(method.stages) <= i:
                continue
            stage = method.stages[i]
            key = (i, stage.name, sweep_store.signature(method, p.cfg, i))
            for seed in range(seeds):
                ident = sweep_store.identity(method, p.cfg, seed, i)
                if ident in seen:
                    continue
                seen.add(ident)
                g = groups.setdefault(key, {
                    "stage": stage.name, "index": i, "overrides": [list(o) for o in p.overrides],
                    "entries": [], "runs": 0,
                    "blocks": [[b.learn, b.chunks] for b in stage.blocks(p.cfg)],
                })  # fmt: skip
                g["runs"] += 1
            name = names[p.index]
            g = groups.get(key)
            if g is not None and name not in g["entries"]:
                g["entries"].append(name)
    return list(groups.values())


def worker(config_path: str, profile: str, group: dict, devices: int) -> dict:
    """Compile and time one group's chunks for `devices` runs on as many host devices."""
    import dataclasses

    import jax

    from msmar_jax import methods
    from msmar_jax.runs import config, spec

    sets = [f"{k}={v}" for k, v in group["overrides"]] + [f"seeds={devices}"]
    cfg = config.load(config_path, profile, tuple(sets))
    method = methods.get(cfg.method)
    runs = spec.RunSpec.of(method, cfg)
    runs = dataclasses.replace(runs, mesh=spec.runs_mesh(devices))
    st = method.stage(group["stage"])
    frozen = {n: runs.place(jax.vmap(method.stage(n).result)(spec.init(method.stage(n), cfg, runs)))
              for n in st.reads}  # fmt: skip
    runner = spec.init(st, cfg, runs)
    out = {}
    for learn in sorted({bool(b[0]) for b in group["blocks"]}):
        level = [b for b in st.blocks(cfg) if b.learn == learn][-1].level
        args = (frozen, runs.hyper, st.env_params(cfg, level))
        fn = spec.chunk_fn(st, cfg, learn, cfg.runs_axis, runs.mesh)
        t = time.perf_counter()
        compiled = fn.lower(runner, *args).compile()
        compile_s = time.perf_counter() - t
        runner, m = compiled(runner, *args)
        jax.block_until_ready(m)
        t = time.perf_counter()
        runner, m = compiled(runner, *args)
        jax.block_until_ready(m)
        out["learn" if learn else "warmup"] = {
            "compile_s": round(compile_s, 2), "chunk_s": round(time.perf_counter() - t, 3)
        }  # fmt: skip
    return out


def run_group(config_path, profile: str, group: dict, devices: int) -> dict:
    """`worker` in a fresh interpreter with `devices` host devices."""
    from msmar_jax import xla_setup

    env = xla_setup.child_devices(dict(os.environ), devices)
    cmd = [sys.executable, "-m", "msmar_jax.cli.bench_pipeline", str(config_path), profile,
           json.dumps(group), str(devices)]  # fmt: skip
    done = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
    if done.returncode != 0:
        raise RuntimeError(f"bench pipeline: group {group['stage']} {group['overrides']} "
                           f"failed:\n{done.stderr[-2000:]}")  # fmt: skip
    return json.loads(done.stdout.strip().splitlines()[-1])


def project(group: dict, timed: dict, devices: int) -> dict:
    """A group's projected seconds: ceil(runs / devices) x its chunks' seconds, plus its
    compiles (one per chunk kind)."""
    rounds = math.ceil(group["runs"] / devices)
    kind = {True: "learn", False: "warmup"}
    per_run = sum(n * timed[kind[bool(learn)]]["chunk_s"] for learn, n in group["blocks"])
    compile_s = sum(t["compile_s"] for t in timed.values())
    train_s = rounds * per_run  # a device runs its runs one after another
    return {
        "per_run_s": round(per_run, 1),
        "train_s": round(train_s, 1),
        "compile_s": round(compile_s, 1),
        "total_s": round(train_s + compile_s, 1),
    }


def bench_pipeline(config_path, profile="full", seeds=8, target="all", devices=(1, 2),
                   log=print) -> dict:  # fmt: skip
    import jax

    from msmar_jax.cli.machine import machine_info

    groups = plan(config_path, profile, seeds, target)
    rows = []
    for g in groups:
        for d in devices:
            t0 = time.perf_counter()
            timed = run_group(config_path, profile, g, d)
            row = {**g, "devices": d, "timed": timed, **project(g, timed, d),
                   "bench_wall_s": round(time.perf_counter() - t0, 1)}  # fmt: skip
            log(f"{g['stage']:>14} {' '.join('='.join(o) for o in g['overrides'])[:60]:<60} "
                f"runs {g['runs']:>3} dev {d}: {row['per_run_s']:>7.1f} s/run, "
                f"{row['total_s']:>8.1f} s")  # fmt: skip
            rows.append(row)
    totals = {str(d): round(sum(r["total_s"] for r in rows if r["devices"] == d), 1)
              for d in devices}  # fmt: skip
    return {"machine": machine_info(jax), "config": str(config_path), "profile": profile,
            "seeds": seeds, "target": target, "groups": rows, "projected_s": totals}  # fmt: skip


def print_table(report: dict) -> None:
    print(f"msmar reproduce {report['target']} --profile {report['profile']} --seeds "
          f"{report['seeds']}: {len(report['groups'])} (group, devices) cells")  # fmt: skip
    for r in report["groups"]:
        t = "  ".join(f"{k} {v['chunk_s']:.2f} s/chunk (compile {v['compile_s']:.0f} s)"
                      for k, v in r["timed"].items())  # fmt: skip
        print(f"  {r['stage']:>14} x{r['runs']:<3} dev {r['devices']}  {r['total_s']:>8.1f} s  "
              f"[{', '.join(r['entries'])[:70]}]  {t}")  # fmt: skip
    for d, s in report["projected_s"].items():
        print(f"projected training wall time on {d} device(s): {s:.0f} s ({s / 3600:.2f} h), "
              "evaluation not included")  # fmt: skip


def _main(argv) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("config")
    ap.add_argument("profile")
    ap.add_argument("group")
    ap.add_argument("devices", type=int)
    a = ap.parse_args(argv)
    import msmar_jax  # noqa: F401  (XLA settings before JAX starts)

    print(json.dumps(worker(pathlib.Path(a.config), a.profile, json.loads(a.group), a.devices)))
    return 0


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))
