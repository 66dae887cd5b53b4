"""Generalisation without retraining (issue 12, docs/metrics.md 3.7): a trained run's policies
in scenarios, against evaders and with env parameters other than the ones it was
evaluated on, the switching agent beside its own pursuit policy on the same held-out keys,
paired by seed.

Conditions (`CONDITIONS`): `cylinders`, `mixed` at each curriculum level 0-3,
`dynamic` (moving obstacles), all against the flee evader; `spheres_paper` against every
evader of `envs.EVADERS`; and more obstacles than the curriculum's last level (16, every
slot) in `mixed` level 3, `cylinders` and `dynamic`. A condition may override any EnvParams
field (`mixed/flee/3/n_obstacles=16`). Each condition evaluates the method's paired
policies (`Method.paired`: MSMAR's switching agent and its pursuit policy) on the same
keys; intervals as everywhere (`evaluate_stats.summarise`: rates inside [0, 1];
`evaluate_stats.paired`: the paired difference by seed). A condition is **flagged** where
the safety layer makes things worse than the policy it protects (`flags`): a crash rate
above its pursuit policy's (the paired interval above 0) or more than `SUCCESS_LOSS` less
success (the paired mean). Written as `generalisation.md`, `.csv` and `.json`
(atomically)."""

from __future__ import annotations

import csv
import io
import pathlib
from typing import NamedTuple

import envs
from msmar_jax.runs import evaluate, evaluate_stats, run_io

SLOTS = 16  # the recovery policy's obstacle slots (max_obstacles): "every slot filled"


class Condition(NamedTuple):
    """A scenario, an evader, (for the curriculum's scenario) a level and EnvParams
    overrides ((field, value) pairs, applied after the level)."""

    scenario: str
    evader: str
    level: int | None = None
    env: tuple[tuple[str, float], ...] = ()

    @property
    def label(self) -> str:
        where = self.scenario if self.level is None else f"{self.scenario} level {self.level}"
        extra = "".join(f", {k}={v:g}" for k, v in self.env)
        return f"{where} / {self.evader}{extra}"


CONDITIONS = (
    Condition("cylinders", "flee"),
    *(Condition("mixed", "flee", lv) for lv in range(len(envs.CURRICULUM))),
    Condition("dynamic", "flee"),
    *(Condition("spheres_paper", e) for e in envs.EVADERS),
    Condition("mixed", "flee", len(envs.CURRICULUM) - 1, (("n_obstacles", SLOTS),)),
    Condition("cylinders", "flee", None, (("n_obstacles", SLOTS),)),
    Condition("dynamic", "flee", None, (("n_obstacles", SLOTS),)),
)
SUCCESS_LOSS = 0.10  # a flag: more than 10 points less success than the pursuit policy
TABLE_METRICS = ("success_rate", "zero_danger_rate", "reach_avoid_rate", "crash_rate")


def parse_condition(text: str) -> Condition:
    """`SCENARIO/EVADER[/LEVEL][/FIELD=VALUE ...]` (the --conditions option)."""
    parts = text.split("/")
    if len(parts) < 2 or not all(parts):
        raise ValueError(f"condition {text!r} must be SCENARIO/EVADER[/LEVEL][/FIELD=VALUE ...]")
    level, env = None, []
    for i, part in enumerate(parts[2:]):
        if "=" in part:
            key, _, value = part.partition("=")
            try:
                env.append((key, float(value)))
            except ValueError:
                raise ValueError(f"condition {text!r}: {key}={value!r} must be a number") from None
            continue
        if i > 0 or level is not None:
            raise ValueError(f"condition {text!r}: only the part after EVADER may be a level, "
                             f"the rest FIELD=VALUE")  # fmt: skip
        try:
            level = int(part)
        except ValueError:
            raise ValueError(f"condition {text!r}: level {part!r} must be an integer") from None
    return Condition(parts[0], parts[1], level, tuple(env))


def _overrides(c: Condition) -> dict:
    """The condition's EnvParams overrides, integer fields as ints."""
    return {k: int(v) if float(v).is_integer() else v for k, v in c.env}


def check_conditions(cfg, conditions) -> None:
    """One ValueError naming the condition where a scenario, evader, level or override
    is not allowed (before any evaluation)."""
    for c in conditions:
        if c.scenario not in envs.SCENARIOS:
            raise ValueError(f"--conditions {c.label}: scenario {c.scenario!r} must be one of "
                             f"{', '.join(envs.SCENARIOS)}")  # fmt: skip
        if c.evader not in envs.EVADERS:
            raise ValueError(f"--conditions {c.label}: evader {c.evader!r} must be one of "
                             f"{', '.join(envs.EVADERS)}")  # fmt: skip
        if c.level is not None and not 0 <= c.level < len(envs.CURRICULUM):
            raise ValueError(f"--conditions {c.label}: level must be in "
                             f"[0, {len(envs.CURRICULUM) - 1}]")  # fmt: skip
        env = cfg.eval_env(c.scenario, c.evader)
        params = env.params if c.level is None else envs.curriculum_params(env.params, c.level)
        try:
            envs.override_params(env.config, params, **_overrides(c))
        except ValueError as exc:
            raise ValueError(f"--conditions {c.label}: {exc}") from None


def flags(row: dict, difference: str) -> list[str]:
    """Where the switching agent is worse than its pursuit policy in a condition: its
    paired crash-rate interval above 0, or its mean success more than SUCCESS_LOSS lower."""
    d = row[difference]
    out = []
    if d["crash_rate"]["ci95"][0] > 0.0:
        out.append(f"crashes more ({d['crash_rate']['mean']:+.3f})")
    if d["success_rate"]["mean"] < -SUCCESS_LOSS:
        out.append(f"success {d['success_rate']['mean']:+.3f}")
    return out


def generalise(method, cfg, params, hyper, conditions=CONDITIONS, *, episodes=None,
               stream: str = "test") -> dict:  # fmt: skip
    """Every condition's records of the method's paired policies (`method.paired` = (a,
    b): MSMAR's switching agent and its pursuit policy) and their paired difference a - b,
    under their record names."""
    if method.paired is None:
        raise ValueError(f"method {method.name!r} has no pair of policies (`paired`): "
                         "the generalisation table compares the two")  # fmt: skip
    a, b = method.paired
    name_a, name_b = method.policies[a].record, method.policies[b].record
    difference = f"{name_a}_minus_{name_b}"
    episodes = episodes or cfg.eval_episodes
    rows = []
    for c in conditions:
        kw = {"episodes": episodes, "scenario": c.scenario, "evader": c.evader,
              "stream": stream, "level": c.level, "env_overrides": _overrides(c)}  # fmt: skip
        both = {p: evaluate.evaluate_policy(method, cfg, params, hyper, p, outcomes=True, **kw)
                for p in (b, a)}  # fmt: skip
        per = {p: r[0] for p, r in both.items()}
        row = {
            "condition": c.label, "scenario": c.scenario, "evader": c.evader, "level": c.level,
            "env": dict(c.env),
            name_b: evaluate_stats.summarise(per[b], episodes),
            name_a: evaluate_stats.summarise(per[a], episodes),
            difference: evaluate_stats.paired(per[a], per[b], both[a][1], both[b][1]),
            "per_seed": {name_b: per[b], name_a: per[a]},
        }  # fmt: skip
        rows.append({**row, "flags": flags(row, difference)})
    return {"seeds": cfg.seeds, "episodes": episodes, "stream": stream,
            "policies": [name_a, name_b], "difference": difference,
            "threshold": method.threshold_values(hyper), "conditions": rows}  # fmt: skip


def _cell(m: dict) -> str:
    lo, hi = m["ci95"]
    return f"{m['mean']:.3f} [{lo:.3f}, {hi:.3f}]"


def markdown(table: dict) -> str:
    a, b = table["policies"]
    diff_key = table["difference"]
    head = ["condition", "metric", b, a, f"{a} - {b} (paired)", "flag"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in table["conditions"]:
        flag = "**" + "; ".join(row["flags"]) + "**" if row["flags"] else ""
        for i, m in enumerate(TABLE_METRICS):
            lines.append(f"| {row['condition']} | {m} | {_cell(row[b][m])} | "
                         f"{_cell(row[a][m])} | {_cell(row[diff_key][m])} | "
                         f"{flag if i == 0 else ''} |")  # fmt: skip
    first = table["conditions"][0]
    how = sorted({first[a][m]["interval"] for m in TABLE_METRICS})
    paired = sorted({first[diff_key][m]["interval"] for m in TABLE_METRICS})
    flagged = sum(bool(r["flags"]) for r in table["conditions"])
    threshold = table["threshold"]
    switch = "" if threshold is None else f"; switch threshold {threshold}"
    lines += ["", f"{table['seeds']} seeds x {table['episodes']} held-out episodes "
              f"({table['stream']} keys) per condition, no retraining{switch}. "
              f"Intervals: {'; '.join(how)}; paired: {'; '.join(paired)}.", "",
              f"Flagged (worse than {b}: crash rate's paired interval above 0, or more "
              f"than {SUCCESS_LOSS:g} less success): {flagged} of {len(table['conditions'])} "
              "conditions."]  # fmt: skip
    return "\n".join(lines) + "\n"


def csv_text(table: dict) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["condition", "scenario", "evader", "level", "metric", "policy", "mean", "lo",
                "hi"])  # fmt: skip
    for row in table["conditions"]:
        for m in TABLE_METRICS:
            for policy in (*reversed(table["policies"]), table["difference"]):
                v = row[policy][m]
                w.writerow([row["condition"], row["scenario"], row["evader"],
                            "" if row["level"] is None else row["level"], m, policy,
                            v["mean"], *v["ci95"]])  # fmt: skip
    return buf.getvalue()


def write(table: dict, out_dir) -> list[pathlib.Path]:
    """generalisation.md / .csv / .json in out_dir, each written atomically."""
    out_dir = pathlib.Path(out_dir)
    paths = [out_dir / f"generalisation.{ext}" for ext in ("md", "csv", "json")]
    run_io.write_text_atomic(paths[0], markdown(table))
    run_io.write_text_atomic(paths[1], csv_text(table))
    run_io.write_json_atomic(paths[2], table)
    return paths
