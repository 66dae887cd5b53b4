"""The paper's claims judged on a reproduction's own tables (`claims.md`, `claims.json`):
each claim is a few checks, each check one paired difference by seed between two rows of
a table (or of the learning-speed measure of Figure 4, `reproduce.json`'s
`learning_speed`), with its 95% interval (`stats.paired_ci`: the seeds' differences,
percentile bootstrap from `stats.BOOTSTRAP_MIN_SEEDS` seeds on).

A check states the direction the paper claims (`sign` +1: the row is higher than the
other, -1: lower) and a `margin` >= 0 for "competitive" (non-inferiority): it **holds**
when the interval of sign * (row - other) lies above -margin, is **contradicted** when
it lies below -margin, and is **unclear** otherwise. A claim is *reproduced* when every
check holds, *not reproduced* when none does, *mixed* otherwise, and *not judged* when a
table it needs has not been built (or a row is missing). Nothing here is tuned: the checks
are the paper's sentences (§5.5-5.6), written down before the tables were read."""

from __future__ import annotations

import json
import math
import pathlib
from typing import NamedTuple

import numpy as np

from msmar_jax.core import stats
from msmar_jax.runs import run_io

COMPETITIVE = 0.05  # "competitive success": at most 5 points below, at 95%
SPEED = "learning_speed"  # a check on Figure 4's measure instead of a table


class Check(NamedTuple):
    """sign * (row - other) of `metric` in `table` (or `SPEED`) is > -margin."""

    table: str
    row: str
    other: str
    metric: str
    sign: int = 1
    margin: float = 0.0


class Claim(NamedTuple):
    key: str
    text: str  # the paper's claim, in a sentence
    checks: tuple[Check, ...]


def _versus(table, row, others, metric, sign=1, margin=0.0):
    return tuple(Check(table, row, o, metric, sign, margin) for o in others)


BASELINES = ("pursuit_only", "negative_reward", "primal_dual")
ENCODERS = ("mlp_n15", "lstm_n15", "rnn_n15")
CLAIMS = (
    Claim("msmar_safest", "MSMAR has the highest safe rate of the baselines, with "
          "competitive success (Table 2)",
          _versus("table2", "msmar", BASELINES, "safe_rate")
          + _versus("table2", "msmar", BASELINES, "success_rate", margin=COMPETITIVE)),
    Claim("negative_reward_trades", "negative reward trades capture for safety: less "
          "success, a higher safe rate than pursuit only (Table 2)",
          (Check("table2", "negative_reward", "pursuit_only", "success_rate", -1),
           Check("table2", "negative_reward", "pursuit_only", "safe_rate"))),
    Claim("primal_dual_safer_slower", "primal-dual is safer than pursuit only but slower "
          "to capture (Table 2)",
          (Check("table2", "primal_dual", "pursuit_only", "safe_rate"),
           Check("table2", "primal_dual", "pursuit_only", "success_time_s"))),
    Claim("multi_step", "the multi-step discriminator beats the single-step one on "
          "zero-danger, at a similar success (Table 1)",
          (Check("table1", "msmar", "attention_n1", "zero_danger_rate"),
           Check("table1", "mlp_n15", "mlp_n1", "zero_danger_rate"),
           Check("table1", "msmar", "attention_n1", "success_rate", margin=COMPETITIVE))),
    Claim("attention", "the attention encoder beats mlp, lstm and rnn on success and "
          "learns fastest (Table 1, Figure 4: less danger over stage 3's chunks)",
          _versus("table1", "msmar", ENCODERS, "success_rate")
          + _versus(SPEED, "msmar", ENCODERS, "auc_danger", sign=-1)),
    Claim("curriculum", "the curriculum helps: more success and zero-danger than training "
          "at the last level only (Table 1)",
          _versus("table1", "msmar", ("no_curriculum",), "success_rate")
          + _versus("table1", "msmar", ("no_curriculum",), "zero_danger_rate")),
)  # fmt: skip


def _per_seed(source: dict, table: str, name: str, metric: str):
    """Seed-aligned values of one row (NaN where the JSON has null), or None."""
    if table == SPEED:
        entry = source.get(SPEED, {}).get(name)
        values = None if entry is None else entry.get(metric)
    else:
        rows = {r["name"]: r for r in source.get(table, {}).get("rows", [])}
        values = None if name not in rows else [s.get(metric) for s in rows[name]["per_seed"]]
    if values is None:
        return None
    return np.asarray([math.nan if v is None else v for v in values], np.float64)


def _paper(source: dict, table: str, name: str, metric: str):
    rows = {r["name"]: r for r in source.get(table, {}).get("rows", [])}
    return rows.get(name, {}).get("paper", {}).get(metric)


def judge_check(check: Check, source: dict) -> dict:
    """One check's paired difference row - other and its verdict (see the module)."""
    a = _per_seed(source, check.table, check.row, check.metric)
    b = _per_seed(source, check.table, check.other, check.metric)
    paper = [_paper(source, check.table, n, check.metric) for n in (check.row, check.other)]
    out = {**check._asdict(), "paper": paper}
    if a is None or b is None:
        missing = check.row if a is None else check.other
        why = (f"{check.table} not built" if check.table not in source
               else f"no {missing} in {check.table}")  # fmt: skip
        return {**out, "verdict": "not judged", "why": why}
    if int((np.isfinite(a) & np.isfinite(b)).sum()) < 2:
        return {**out, "verdict": "not judged", "why": "fewer than 2 seeds with both values"}
    d = stats.paired_ci(a, b, rates=check.metric.endswith("_rate"))
    lo, hi = (check.sign * v for v in d["ci95"])
    lo, hi = min(lo, hi), max(lo, hi)
    verdict = ("holds" if lo > -check.margin else
               "contradicted" if hi < -check.margin else "unclear")  # fmt: skip
    return {**out, "difference": d, "verdict": verdict}


def judge(source: dict) -> list[dict]:
    """Every claim's checks and verdict; `source`: {"table1": table JSON, "table2": ...,
    "learning_speed": {entry: {"auc_danger": [per seed]}}}, parts possibly absent."""
    out = []
    for claim in CLAIMS:
        checks = [judge_check(c, source) for c in claim.checks]
        verdicts = [c["verdict"] for c in checks]
        if "not judged" in verdicts:
            verdict = "not judged"
        elif all(v == "holds" for v in verdicts):
            verdict = "reproduced"
        elif "holds" in verdicts:
            verdict = "mixed"
        else:
            verdict = "not reproduced"
        out.append({"key": claim.key, "claim": claim.text, "verdict": verdict,
                    "checks": checks})  # fmt: skip
    return out


def load(out_dir) -> dict:
    """The judged sources of a reproduction folder: its tables and learning speed."""
    out_dir = pathlib.Path(out_dir)
    source = {}
    for table in ("table1", "table2"):
        path = out_dir / f"{table}.json"
        if path.is_file():
            source[table] = json.loads(path.read_text())
    record = out_dir / "reproduce.json"
    if record.is_file():
        speed = json.loads(record.read_text()).get(SPEED)
        if speed:
            source[SPEED] = speed.get("entries", {})
    return source


def _num(v, metric: str) -> str:
    if v is None or not math.isfinite(v):
        return "inf" if v is not None else "-"
    return f"{v:.1f}" if metric == "success_time_s" else f"{v:.3f}"


def _check_line(c: dict) -> str:
    rel = ">" if c["sign"] > 0 else "<"
    margin = f" - {c['margin']:g}" if c["margin"] else ""
    what = "Figure 4's danger area" if c["table"] == SPEED else f"{c['table']} {c['metric']}"
    head = f"{c['row']} {rel} {c['other']}{margin} ({what})"
    if "difference" not in c:
        return f"- {head}: **not judged** ({c['why']})"
    d = c["difference"]
    lo, hi = d["ci95"]
    cell = f"{d['mean']:+.3f} [{lo:+.3f}, {hi:+.3f}]"
    paper = c["paper"]
    seen = ""
    if paper[0] is not None and paper[1] is not None:
        seen = f"; paper {_num(paper[0], c['metric'])} vs {_num(paper[1], c['metric'])}"
    return f"- {head}: difference {cell}, {c['verdict']}{seen}"


def markdown(claims: list[dict]) -> str:
    lines = ["# The paper's claims, judged on these tables", "",
             "Each check is a paired difference by seed (row - other, 95% interval: "
             "`stats.paired_ci`); it holds when the interval lies on the claimed side "
             f"(for 'competitive', above -{COMPETITIVE:g}). A claim is reproduced when every "
             "check holds, not reproduced when none does, mixed otherwise "
             "(msmar_jax/runs/reproduce_claims.py).", "",
             "| claim | verdict |", "|---|---|"]  # fmt: skip
    lines += [f"| {c['claim']} | **{c['verdict']}** |" for c in claims]
    for c in claims:
        lines += ["", f"## {c['claim']}: {c['verdict']}", ""]
        lines += [_check_line(k) for k in c["checks"]]
    return "\n".join(lines) + "\n"


def write(out_dir, claims: list[dict]) -> list[pathlib.Path]:
    """claims.md and claims.json in out_dir, each written atomically."""
    out_dir = pathlib.Path(out_dir)
    paths = [out_dir / "claims.md", out_dir / "claims.json"]
    run_io.write_text_atomic(paths[0], markdown(claims))
    run_io.write_json_atomic(paths[1], {"competitive_margin": COMPETITIVE, "claims": claims})
    return paths
