"""A sweep's table (`sweep.json`, `sweep.csv`, `sweep.md`): one row per point, every
docs/metrics.md 3.7 metric's mean over seeds with a 95% interval, sorted by the chosen metric on
VALIDATION keys, the best point marked, and the best point's metrics on the held-out
TEST keys (reported, never used to choose).

Intervals of rates stay in [0, 1] (`stats.rate_ci`: a percentile bootstrap over seeds
from 5 seeds on, else a Wilson interval of the pooled episodes); the success time
(seconds) is over the seeds with a success and stays >= 0 (`stats.duration_ci`)."""

from __future__ import annotations

import csv
import io
import math

import numpy as np

from msmar_jax.runs import evaluate_stats, run_io

EPISODE_RATES = evaluate_stats.EPISODE_RATES
LOWER_IS_BETTER = ("crash_rate", "success_time_s")


def summarise(per_seed: list[dict], episodes: int) -> dict:
    """{metric: {mean, ci95, interval}} over the seeds' aggregates (`evaluate_stats.summarise`)."""
    return evaluate_stats.summarise(per_seed, episodes)


def score(mean: float, metric: str) -> float:
    """Higher is better; a non-finite mean (no success time) is the worst."""
    if not math.isfinite(mean):
        return -math.inf
    return -mean if metric in LOWER_IS_BETTER else mean


def best_point(points, per_point: dict, metric: str) -> int:
    """The point with the best mean `metric` over seeds (validation keys); ties go to
    the earlier point."""
    scores = {}
    for p in points:
        values = [s[metric] for s in per_point[p.index] if math.isfinite(s[metric])]
        scores[p.index] = score(float(np.mean(values)) if values else math.nan, metric)
    return max(scores, key=lambda i: (scores[i], -i))


def build(sweep, per_point: dict, best: int, test: list[dict], wall_s: float) -> dict:
    metric = sweep.opt.metric
    rows = []
    for p in sweep.points:
        episodes = p.cfg.eval_episodes
        rows.append({
            "index": p.index, "label": p.label, "overrides": dict(p.overrides),
            "metrics": summarise(per_point[p.index], episodes),
            "per_seed": per_point[p.index], "best": p.index == best,
        })  # fmt: skip
    rows.sort(key=lambda r: (-score(r["metrics"][metric]["mean"], metric), r["index"]))
    point = sweep.points[best]
    shared = {
        name: {**s, "shared": s["trainings"] < s["runs"]} for name, s in sweep.sharing.items()
    }
    return {
        "method": sweep.method.name, "seeds": sweep.opt.seeds, "metric": metric,
        "direction": "lower is better" if metric in LOWER_IS_BETTER else "higher is better",
        "chosen_on": "validation keys", "points": rows,
        "best": {"index": best, "label": point.label, "overrides": dict(point.overrides),
                 "test": {"metrics": summarise(test, point.cfg.eval_episodes),
                          "per_seed": test, "episodes": point.cfg.eval_episodes}},
        "stages": shared, "units": sweep.units, "wall_s": round(wall_s, 2),
        "devices": sweep.opt.devices,
    }  # fmt: skip


def _cell(m: dict) -> str:
    mean, (lo, hi) = m["mean"], m["ci95"]
    if mean is None or not math.isfinite(mean):
        return "inf"
    d = 1 if abs(mean) >= 10 else 3
    return f"{mean:.{d}f} [{lo:.{d}f}, {hi:.{d}f}]"


def markdown(result: dict) -> str:
    names = evaluate_stats.METRICS
    lines = [
        f"# Sweep: {result['method']}, {len(result['points'])} points x {result['seeds']} seeds",
        "",
        f"Sorted by {result['metric']} ({result['direction']}) on validation keys; "
        "mean over seeds [95% interval].",
        "",
        "| rank | point | " + " | ".join(names) + " |",
        "|---|---|" + "---|" * len(names),
    ]
    for rank, r in enumerate(result["points"], 1):
        label = f"**{r['label']}** (best)" if r["best"] else r["label"]
        lines.append(f"| {rank} | {label} | " + " | ".join(_cell(r["metrics"][n]) for n in names)
                     + " |")  # fmt: skip
    b = result["best"]
    lines += [
        "",
        f"Best point on test keys ({b['test']['episodes']} held-out episodes x "
        f"{result['seeds']} seeds): {b['label']}",
        "",
        "| metric | test | interval |",
        "|---|---|---|",
    ]
    for n in names:
        m = b["test"]["metrics"][n]
        lines.append(f"| {n} | {_cell(m)} | {m['interval']} |")
    lines += ["", "Stages:", ""]
    for name, s in result["stages"].items():
        how = "shared" if s["shared"] else "not shared"
        lines.append(f"- {name}: {s['trainings']} trainings for {s['runs']} runs ({how})")
    lines += ["", "| unit | kind | stage | runs | wall s | compile s | resumed |",
              "|---|---|---|---|---|---|---|"]  # fmt: skip
    for u in result["units"]:
        lines.append(f"| {u['unit']} | {u['kind']} | {u['stage'] or ''} | {u['runs']} | "
                     f"{u['wall_s']} | {u['compile_s']} | {u['resumed']} |")  # fmt: skip
    lines.append("")
    lines.append(f"Wall time of this invocation: {result['wall_s']} s on "
                 f"{result['devices']} device(s).")  # fmt: skip
    return "\n".join(lines) + "\n"


def csv_text(result: dict) -> str:
    keys = list(dict.fromkeys(k for r in result["points"] for k in r["overrides"]))
    fields = ["rank", "index", "best", *keys]
    for n in evaluate_stats.METRICS:
        fields += [n, f"{n}_lo", f"{n}_hi"]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fields)
    w.writeheader()
    for rank, r in enumerate(result["points"], 1):
        row = {"rank": rank, "index": r["index"], "best": r["best"], **r["overrides"]}
        for n in evaluate_stats.METRICS:
            m = r["metrics"][n]
            row[n], (row[f"{n}_lo"], row[f"{n}_hi"]) = m["mean"], m["ci95"]
        w.writerow(row)
    return buf.getvalue()


def write(out, result: dict, points) -> None:
    run_io.write_json_atomic(out / "sweep.json", result)
    run_io.write_text_atomic(out / "sweep.csv", csv_text(result))
    run_io.write_text_atomic(out / "sweep.md", markdown(result))
