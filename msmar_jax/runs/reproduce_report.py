"""The tables of `msmar reproduce` (paper Tables 1 and 2: ablations and baselines):
`{table}.md`, `{table}.csv`, `{table}.json`, one row per method, seed-aligned (the same
held-out keys for every row, so differences are paired by seed):

- each docs/metrics.md 3.7 metric's mean over seeds with a 95% interval (`sweep_report.summarise`:
  rates stay in [0, 1]; the success time, over the seeds with a success, >= 0);
- the paired difference row - reference (MSMAR) per metric: a percentile bootstrap over
  the seeds' differences from `stats.BOOTSTRAP_MIN_SEEDS` seeds on, else Student t;
- the probability that the row beats the reference (rliable's probability of
  improvement for one task: P(X > Y) + 0.5 P(X = Y) over all pairs of seeds), with a
  percentile bootstrap that resamples the two rows' seeds independently;
- the paper's number, which has no interval (one seed x 21 episodes).

Non-finite numbers: Markdown and CSV write "inf" / "nan"; the JSON goes through
`run_io.write_json_atomic`, which writes null for every non-finite float. In these
tables a non-finite float is always a success time without a success: the inf mean
over seeds when no seed succeeds, a seed's NaN, the paper's infinity. Every file is
written atomically (temporary file, then rename)."""

from __future__ import annotations

import csv
import io
import math
import pathlib

import numpy as np

from msmar_jax.core import stats
from msmar_jax.runs import evaluate_stats, run_io, sweep_report

# The paper's tables rest on ONE training seed x 21 evaluation episodes and carry no
# interval; each method declares its rows' printed numbers (`methods.base.Entry.paper`).
PAPER_SEEDS, PAPER_EPISODES = 1, 21

TITLES = {
    "table1": "Table 1: ablations (multi-step discriminator, attention)",
    "table2": "Table 2: baselines",
}
HEADLINE = ("success_rate", "zero_danger_rate", "reach_avoid_rate")
# P(improve) of every metric but the success time (its seeds without a success have none)
IMPROVE_METRICS = tuple(m for m in evaluate_stats.METRICS if m != "success_time_s")
SHORT = {
    "success_rate": "success", "safe_rate": "safe", "zero_danger_rate": "zero-danger",
    "success_time_s": "time", "crash_rate": "crash", "reach_avoid_rate": "reach-avoid",
    "recovery_fraction": "recovery",
}  # fmt: skip
_CHUNK = 1024  # bootstrap resamples per block of pairwise comparisons (bounds memory)


# ------------------------------------------------------------ probability of improvement


def _scores(values, what: str) -> np.ndarray:
    x = np.asarray(values, np.float64)
    if x.ndim != 1 or x.size == 0:
        raise ValueError(f"{what} must be a non-empty 1-D list of per-seed scores, got {x.shape}")
    if np.isnan(x).any():
        raise ValueError(f"{what} has NaN scores")
    return x


def _check_level(level: float) -> None:
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level}")


def _improvement(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """P(X > Y) + 0.5 P(X = Y) of each resample: x [R, N], y [R, M] -> [R]."""
    gt = (x[:, :, None] > y[:, None, :]).mean(axis=(1, 2))
    eq = (x[:, :, None] == y[:, None, :]).mean(axis=(1, 2))
    return gt + 0.5 * eq


def probability_of_improvement(x, y) -> float:
    """rliable's probability of improvement of X over Y for one task: P(X > Y) +
    0.5 P(X = Y) over all N x M pairs of runs, x [N] and y [M] per-seed scores (higher
    is better) = the Mann-Whitney U of x over y / (N M)."""
    x, y = _scores(x, "x"), _scores(y, "y")
    return float(_improvement(x[None], y[None])[0])


def probability_of_improvement_ci(
    x, y, level: float = 0.95, resamples: int = stats.BOOTSTRAP_RESAMPLES, seed: int = 0
) -> tuple[float, float]:
    """Percentile bootstrap interval of `probability_of_improvement(x, y)`, x and y
    resampled independently (rliable's StratifiedIndependentBootstrap, one task); a
    fixed generator per seed; inside [0, 1]."""
    _check_level(level)
    x, y = _scores(x, "x"), _scores(y, "y")
    rng = np.random.default_rng(seed)
    ix = rng.integers(0, x.size, (resamples, x.size))
    iy = rng.integers(0, y.size, (resamples, y.size))
    p = np.concatenate([
        _improvement(x[ix[i:i + _CHUNK]], y[iy[i:i + _CHUNK]])
        for i in range(0, resamples, _CHUNK)
    ])  # fmt: skip
    lo, hi = np.quantile(p, [0.5 - level / 2.0, 0.5 + level / 2.0])
    return float(lo), float(hi)


# ------------------------------------------------------------------ paired differences


paired_ci = stats.paired_ci  # (it moved to stats: evaluate's tables use it too)


# ------------------------------------------------------------------------- the table


def _values(per_seed: list[dict], metric: str) -> np.ndarray:
    return np.asarray([s[metric] for s in per_seed], np.float64)


def _check_entries(entries: list[dict], reference: str) -> None:
    if not entries:
        raise ValueError("a table needs at least one entry")
    for i, e in enumerate(entries):
        missing = [k for k in ("name", "label", "per_seed", "episodes", "wall_s") if k not in e]
        if missing:
            raise ValueError(f"entry {i} ({e.get('name', '?')}) lacks {', '.join(missing)}")
        if not e["per_seed"]:
            raise ValueError(f"entry {e['name']} has no seeds")
        for s, agg in enumerate(e["per_seed"]):
            lacks = [m for m in evaluate_stats.METRICS if m not in agg]
            if lacks:
                raise ValueError(f"entry {e['name']}, seed {s}: no {', '.join(lacks)}")
    names = [e["name"] for e in entries]
    if len(set(names)) != len(names):
        raise ValueError(f"entry names repeat: {names}")
    if reference not in names:
        raise ValueError(f"reference row {reference!r} missing: the entries are {names}")
    seeds = {e["name"]: len(e["per_seed"]) for e in entries}
    if len(set(seeds.values())) > 1:
        raise ValueError(f"entries disagree on the number of seeds (seed-aligned rows): {seeds}")
    episodes = {e["name"]: e["episodes"] for e in entries}
    if len(set(episodes.values())) > 1:
        raise ValueError(f"entries disagree on the episodes per seed: {episodes}")


def _paired(row: list[dict], ref: list[dict]) -> dict:
    """{metric: paired_ci(row - ref)}; the success time only where at least 2 seeds have
    a success on both sides (else the metric is left out)."""
    out = {}
    for m in evaluate_stats.METRICS:
        a, b = _values(row, m), _values(ref, m)
        if m == "success_time_s" and int((np.isfinite(a) & np.isfinite(b)).sum()) < 2:
            continue
        out[m] = paired_ci(a, b, rates=m != "success_time_s")
    return out


def _p_improve(row: list[dict], ref: list[dict]) -> dict:
    """{metric: {mean, ci95}}: P(row better than reference), signs flipped where lower
    is better."""
    out = {}
    for m in IMPROVE_METRICS:
        sign = -1.0 if m in sweep_report.LOWER_IS_BETTER else 1.0
        x, y = sign * _values(row, m), sign * _values(ref, m)
        lo, hi = probability_of_improvement_ci(x, y)
        out[m] = {"mean": probability_of_improvement(x, y), "ci95": [lo, hi]}
    return out


def build_table(name: str, entries: list[dict], reference: str = "msmar") -> dict:
    """The table `name` ("table1", "table2") of seed-aligned entries [{name, label,
    per_seed: [aggregates of `evaluate_stats.seed_aggregates`], episodes (per seed), wall_s
    (training wall time [s]), notes and paper (the paper's {metric: value}; both
    optional)}]: per row the metrics' summaries, the
    paired differences and P(improve) against the `reference` row (None on that row),
    the paper's numbers (an empty dict for a row or table the paper lacks)."""
    _check_entries(entries, reference)
    ref = next(e for e in entries if e["name"] == reference)["per_seed"]
    rows = []
    for e in entries:
        is_ref = e["name"] == reference
        rows.append({
            "name": e["name"], "label": e["label"],
            "metrics": sweep_report.summarise(e["per_seed"], e["episodes"]),
            "paired": None if is_ref else _paired(e["per_seed"], ref),
            "p_improve": None if is_ref else _p_improve(e["per_seed"], ref),
            "paper": dict(e.get("paper", {})),
            "per_seed": e["per_seed"], "wall_s": float(e["wall_s"]),
            "notes": e.get("notes", ""),
        })  # fmt: skip
    return {"table": name, "reference": reference, "seeds": len(ref),
            "episodes": int(entries[0]["episodes"]), "metrics": list(evaluate_stats.METRICS),
            "rows": rows}  # fmt: skip


# ---------------------------------------------------------------------------- Markdown


def _digits(metric: str) -> int:
    return 1 if metric == "success_time_s" else 3  # seconds; rates in [0, 1]


def _num(v: float, digits: int, sign: str = "") -> str:
    if math.isnan(v):
        return "nan"
    if math.isinf(v):
        return "inf" if v > 0 else "-inf"
    return f"{v:{sign}.{digits}f}"


def _interval_cell(m: dict | None, digits: int, sign: str = "") -> str:
    if m is None:
        return "-"
    mean, (lo, hi) = m["mean"], m["ci95"]
    if not math.isfinite(mean):
        return _num(mean, digits)
    return f"{_num(mean, digits, sign)} [{_num(lo, digits)}, {_num(hi, digits)}]"


def _paper_cell(paper: dict) -> str:
    if not paper:
        return "-"
    parts = []
    for m in evaluate_stats.METRICS:
        if m in paper:
            v = paper[m]
            text = f"{v:.1f} s" if m == "success_time_s" and math.isfinite(v) else _num(v, 4)
            parts.append(f"{SHORT[m]} {text}")
    return ", ".join(parts)


def _methods(rows: list[dict], key: str, metrics) -> list[str]:
    """Lines '- metrics: interval method(s)', metrics with the same description grouped;
    a metric whose method differs between rows names the rows."""
    groups: dict[str, list[str]] = {}
    for m in metrics:
        seen: dict[str, list[str]] = {}
        for r in rows:
            if r[key] is not None and m in r[key]:
                seen.setdefault(r[key][m]["interval"], []).append(r["label"])
        if not seen:
            continue
        if len(seen) == 1:
            desc = next(iter(seen))
        else:
            desc = "; ".join(f"{how} ({', '.join(labels)})" for how, labels in seen.items())
        groups.setdefault(desc, []).append(m)
    return [f"- {', '.join(ms)}: {desc}" for desc, ms in groups.items()]


def markdown(table: dict) -> str:
    """The table as Markdown: one row per entry (metrics, the headline metrics' paired
    differences and P(improve) against the reference, the paper's numbers), then the
    interval methods, seeds x episodes and the reference row."""
    names = table["metrics"]
    rows = table["rows"]
    ref = next(r for r in rows if r["name"] == table["reference"])
    head = ["row", *names]
    for m in HEADLINE:
        head += [f"diff {SHORT[m]}", f"P(improve) {SHORT[m]}"]
    head.append(f"paper ({PAPER_SEEDS} seed x {PAPER_EPISODES} episodes)")
    lines = [
        f"# {TITLES.get(table['table'], table['table'])}",
        "",
        f"{table['seeds']} seeds x {table['episodes']} episodes per seed, the same held-out "
        "keys for every row (differences paired by seed); mean over seeds [95% interval]. "
        f"Differences and P(improve) are row vs the reference row: {ref['label']} "
        f"(`{ref['name']}`).",
        "",
        "| " + " | ".join(head) + " |",
        "|---" * len(head) + "|",
    ]
    for r in rows:
        is_ref = r["paired"] is None
        cells = [f"**{r['label']}** (reference)" if is_ref else r["label"]]
        cells += [_interval_cell(r["metrics"][m], _digits(m)) for m in names]
        for m in HEADLINE:
            if is_ref:
                cells += ["-", "-"]
                continue
            cells.append(_interval_cell(r["paired"].get(m), _digits(m), "+"))
            cells.append(_interval_cell(r["p_improve"].get(m), 2))
        cells.append(_paper_cell(r["paper"]))
        lines.append("| " + " | ".join(cells) + " |")
    lower = ", ".join(m for m in sweep_report.LOWER_IS_BETTER if m in IMPROVE_METRICS)
    lines += [
        "",
        f"Reference row: {ref['label']} (`{ref['name']}`). Seeds x episodes: "
        f"{table['seeds']} x {table['episodes']}.",
        "",
        "Intervals (95%) of the means:",
        *_methods(rows, "metrics", names),
        "",
        "Intervals (95%) of the paired differences (row - reference):",
        *_methods(rows, "paired", HEADLINE),
        "",
        "P(improve): P(row seed better than reference seed) + 0.5 P(tie) over all pairs of "
        "seeds (rliable's probability of improvement, one task; lower is better for "
        f"{lower}); 95% percentile bootstrap, {stats.BOOTSTRAP_RESAMPLES} resamples, the "
        "seeds of the row and of the reference resampled independently.",
        "",
        f"Paper: {PAPER_SEEDS} seed x {PAPER_EPISODES} episodes, no interval.",
        "",
        "Training wall time: "
        + ", ".join(f"{r['label']} {r['wall_s']:.1f} s" for r in rows) + ".",
    ]  # fmt: skip
    notes = [f"- {r['label']}: {r['notes']}" for r in rows if r.get("notes")]
    if notes:
        lines += ["", "Notes:", *notes]
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------------- CSV


def csv_fields(table: dict) -> list[str]:
    names = table["metrics"]
    fields = ["name", "label"]
    fields += [f"{m}_{k}" for m in names for k in ("mean", "lo", "hi")]
    fields += [f"diff_{m}_{k}" for m in names for k in ("mean", "lo", "hi")]
    fields += [f"p_improve_{m}_{k}" for m in names if m in IMPROVE_METRICS
               for k in ("mean", "lo", "hi")]  # fmt: skip
    fields += [f"paper_{m}" for m in names]
    return [*fields, "wall_s"]


def csv_text(table: dict) -> str:
    """One row per entry: name, label, each metric's mean/lo/hi, the paired difference
    and P(improve) against the reference (empty on the reference row, and for a success
    time not compared), the paper's value (empty where the paper has none), wall_s."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, csv_fields(table), restval="", lineterminator="\n")
    w.writeheader()
    for r in table["rows"]:
        row = {"name": r["name"], "label": r["label"], "wall_s": r["wall_s"]}
        for prefix, block in (("", r["metrics"]), ("diff_", r["paired"]),
                              ("p_improve_", r["p_improve"])):  # fmt: skip
            for m, v in (block or {}).items():
                lo, hi = v["ci95"]
                row.update({f"{prefix}{m}_mean": v["mean"], f"{prefix}{m}_lo": lo,
                            f"{prefix}{m}_hi": hi})  # fmt: skip
        row.update({f"paper_{m}": v for m, v in r["paper"].items()})
        w.writerow(row)
    return buf.getvalue()


def write(out_dir, table: dict) -> list[pathlib.Path]:
    """`{table}.md`, `{table}.csv`, `{table}.json` in out_dir, each atomically; the JSON
    has null for every non-finite float (see the module notes)."""
    out = pathlib.Path(out_dir)
    md, csv_path, js = (out / f"{table['table']}.{ext}" for ext in ("md", "csv", "json"))
    run_io.write_text_atomic(md, markdown(table))
    run_io.write_text_atomic(csv_path, csv_text(table))
    run_io.write_json_atomic(js, table)
    return [md, csv_path, js]
