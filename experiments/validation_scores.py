"""Validation-key scores of trained runs at several switch thresholds (256 episodes per
seed, `evaluate.STREAMS["validation"]`, disjoint from the test keys): success,
zero-danger, reach-avoid, crash (means over seeds) and the lowest seed's zero-danger.
How the variants of `experiments/results/variants.md` were compared.

    python experiments/validation_scores.py RUN_DIR [RUN_DIR ...] [--eps=-0.2,-0.1,0.0]
    python experiments/validation_scores.py --reproduce OUT ENTRY [ENTRY ...] [--seeds 8]
    python experiments/validation_scores.py --reproduce OUT ENTRY --generalisation DIR
    python experiments/validation_scores.py --reproduce OUT ENTRY --set KEY=VALUE  (a variant)
    python experiments/validation_scores.py --reproduce OUT ENTRY --breakdown  (danger onsets)

RUN_DIR: a `msmar train` folder. --reproduce: entries (table rows such as msmar,
lstm_n15) of a `msmar reproduce --profile full` store, read without training anything.
--generalisation DIR: instead, each entry's generalisation table (`msmar evaluate
--generalisation`'s conditions, 256 episodes per seed of --keys: validation to choose,
test to report) in DIR/ENTRY/. --breakdown: also, at each threshold, where the dangers
start (experiments/danger_breakdown.py).
"""

import argparse
import dataclasses
import pathlib

from msmar_jax import methods
from msmar_jax.runs import evaluate, evaluate_stats, reproduce, run_io, spec

EPISODES = 256


def scores(label, method, cfg, params, grid, breakdown=False):
    hyper = spec.RunSpec.of(method, cfg).hyper
    val = dataclasses.replace(cfg, eval_episodes=EPISODES)
    per = evaluate.evaluate_thresholds(method, val, params, hyper, grid, stream="validation")
    for eps, ms in zip(grid, per, strict=True):
        summ = evaluate_stats.summarise(ms, EPISODES)
        row = {
            k: summ[k]["mean"]
            for k in ("success_rate", "zero_danger_rate", "reach_avoid_rate", "crash_rate")
        }
        row["min_seed_zd"] = min(s["zero_danger_rate"] for s in ms)
        print(label, eps, {k: round(v, 3) for k, v in row.items()}, flush=True)
        if breakdown:
            import danger_breakdown

            onsets = danger_breakdown.breakdown(method, cfg, params, eps, EPISODES, "validation")
            print(label, eps, "danger onsets", onsets, flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="*")
    ap.add_argument("--reproduce", metavar="OUT")
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--config", default="experiments/configs/msmar.toml")
    ap.add_argument("--eps", default="-0.2,-0.1,0.0")
    ap.add_argument("--generalisation", metavar="DIR")
    ap.add_argument("--keys", choices=("validation", "test"), default="validation")
    ap.add_argument("--breakdown", action="store_true", help="also where dangers start")
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="with --reproduce: a config override for every entry (a variant)",
    )
    a = ap.parse_args()
    grid = [float(x) for x in a.eps.split(",")]
    if a.reproduce is None:
        for run in a.runs:
            cfg, params = run_io.load_run(run)
            scores(run, methods.get(cfg.method), cfg, params, grid, a.breakdown)
        return
    from msmar_jax.runs import sweep

    rep = reproduce.Reproduction(a.config, "full", a.seeds, a.reproduce, a.set, progress=False)
    points = rep.points(a.runs)
    s = sweep.Sweep(rep.out, points, sweep.SweepOptions(seeds=a.seeds, progress=False))
    for name, p in zip(a.runs, points, strict=True):
        params = s._params([(p, seed) for seed in range(a.seeds)])
        if a.generalisation is None:
            scores(name, s.methods[p.index], p.cfg, params, grid, a.breakdown)
            continue
        from msmar_jax.runs import generalise

        method = s.methods[p.index]
        table = generalise.generalise(method, p.cfg, params, spec.RunSpec.of(method, p.cfg).hyper,
                                      episodes=EPISODES, stream=a.keys)  # fmt: skip
        generalise.write(table, pathlib.Path(a.generalisation, name))
        print(name, generalise.markdown(table), flush=True)


if __name__ == "__main__":
    main()
