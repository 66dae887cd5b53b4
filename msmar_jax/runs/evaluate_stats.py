"""Statistics of an evaluation (docs/metrics.md 3.7.3-3.7.5): per-seed aggregates of the
episodes, means over seeds with 95% intervals (rates inside [0, 1], see `summarise`),
paired differences between methods, the evaluation's records, and where danger starts."""

from __future__ import annotations

import jax
import numpy as np

from msmar_jax.core import stats

METRICS = (
    "success_rate", "safe_rate", "zero_danger_rate", "success_time_s", "crash_rate",
    "reach_avoid_rate", "recovery_fraction",
)  # fmt: skip


def seed_aggregates(ep, dt: float) -> dict[str, float]:
    """Aggregates of one seed's episodes (`evaluate.Episodes` [E], paper §5.3);
    success_time_s is NaN without a success."""
    ep = jax.tree.map(np.asarray, ep)
    steps = ep.steps.astype(np.float64)
    total = max(steps.sum(), 1.0)
    ok = ep.success
    return {
        "success_rate": float(ok.mean()),
        "safe_rate": float(1.0 - ep.danger_steps.sum() / total),
        "zero_danger_rate": float((ep.danger_steps == 0).mean()),
        "success_time_s": float((steps[ok] * dt).mean()) if ok.any() else float("nan"),
        "crash_rate": float(ep.crash.mean()),
        "reach_avoid_rate": float(ep.reach_avoid.mean()),
        "recovery_fraction": float(ep.recovery_steps.sum() / total),
    }


# rates that count episodes (a Wilson interval of the pooled episodes applies below
# stats.BOOTSTRAP_MIN_SEEDS seeds); safe_rate and recovery_fraction count steps
EPISODE_RATES = ("success_rate", "zero_danger_rate", "crash_rate", "reach_avoid_rate")


def seed_outcomes(ep) -> dict[str, np.ndarray]:
    """One seed's per-episode outcomes [E] (bool, from its `evaluate.Episodes`) behind
    each episode rate, in episode (key) order: what a paired interval over episodes
    resamples."""
    ep = jax.tree.map(np.asarray, ep)
    return {"success_rate": ep.success, "zero_danger_rate": ep.danger_steps == 0,
            "crash_rate": ep.crash, "reach_avoid_rate": ep.reach_avoid}  # fmt: skip


def summarise(per_seed: list[dict[str, float]], episodes: int | None = None) -> dict[str, dict]:
    """{metric: {mean, ci95, interval}} over the seeds' aggregates. Rates keep their
    interval inside [0, 1] (`stats.rate_ci`: a percentile bootstrap over seeds from
    stats.BOOTSTRAP_MIN_SEEDS seeds on; below, the Wilson interval of the pooled
    `episodes` per seed for the episode rates, the bootstrap for the step fractions).
    The success time (seconds) is over the seeds with a success (those without are left
    out and counted; inf when none succeeds), `stats.duration_ci`: a percentile
    bootstrap from stats.BOOTSTRAP_MIN_SEEDS seeds on, else Student t cut at 0."""
    out = {}
    for name in METRICS:
        values = np.asarray([s[name] for s in per_seed], np.float64)
        if name == "success_time_s":
            finite = values[np.isfinite(values)]
            if finite.size == 0:
                out[name] = {"mean": float("inf"), "ci95": [float("inf"), float("inf")],
                             "interval": "no seed with a success"}  # fmt: skip
            else:
                ci = stats.duration_ci(finite)
                how = ci.method.replace("seeds", "seeds with a success", 1).replace(
                    "one seed:", "one seed with a success:"
                )
                out[name] = {"mean": ci.mean, "ci95": [ci.lo, ci.hi], "interval": how}
            out[name]["seeds_without_success"] = int(values.size - finite.size)
            continue
        ci = stats.rate_ci(values, episodes if name in EPISODE_RATES else None)
        out[name] = {"mean": ci.mean, "ci95": [ci.lo, ci.hi], "interval": ci.method}
    return out


def paired(per_seed_a: list[dict], per_seed_b: list[dict], outcomes_a: list[dict] | None = None,
           outcomes_b: list[dict] | None = None) -> dict[str, dict]:  # fmt: skip
    """Paired differences a - b (by seed) of each metric except time, with 95% intervals
    (`stats.paired_ci`: a bootstrap over the seeds' differences, or t below
    stats.BOOTSTRAP_MIN_SEEDS seeds, cut to [-1, 1]). Below BOOTSTRAP_MIN_SEEDS seeds,
    given both sides' per-episode outcomes (`seed_outcomes`, the same keys), the episode
    rates get the paired bootstrap over episodes stratified by seed instead
    (`stats.paired_episode_ci`: the paired counterpart of the Wilson interval the rates
    themselves get there)."""
    few = len(per_seed_a) < stats.BOOTSTRAP_MIN_SEEDS
    out = {}
    for name in METRICS:
        if name == "success_time_s":
            continue
        if few and outcomes_a is not None and outcomes_b is not None and name in EPISODE_RATES:
            out[name] = stats.paired_episode_ci([o[name] for o in outcomes_a],
                                                [o[name] for o in outcomes_b])  # fmt: skip
            continue
        out[name] = stats.paired_ci([s[name] for s in per_seed_a],
                                    [s[name] for s in per_seed_b], rates=True)  # fmt: skip
    return out


def method_record(method: str, per_seed: list[dict], episodes: int) -> dict:
    """One method's evaluation: the docs/interfaces.md object (method, seeds, episodes, metrics
    as mean and ci95) plus each seed's aggregates under per_seed."""
    return {"method": method, "seeds": len(per_seed), "episodes": episodes,
            "metrics": summarise(per_seed, episodes), "per_seed": per_seed}  # fmt: skip


def schema_record(record: dict) -> dict:
    """Exactly the docs/interfaces.md `evaluate --json` object: method, seeds, episodes
    and, per metric, {"mean", "ci95"} (a success time with no success anywhere is null:
    JSON has no inf)."""
    metrics = {
        name: {"mean": record["metrics"][name]["mean"], "ci95": record["metrics"][name]["ci95"]}
        for name in METRICS
    }
    return {"method": record["method"], "seeds": record["seeds"],
            "episodes": record["episodes"], "metrics": metrics}  # fmt: skip


def danger_onsets(rows: dict, d_safe: float, max_lead: int = 20, window: int = 10) -> dict:
    """Where each episode's first danger step comes from, from `evaluate.run_episodes(
    ..., return_rows=True)` rows [T, E] (host arrays): episodes with danger; of their first
    danger steps, how many the recovery policy took, how many were an obstacle's danger
    zone (d_obs < d_safe) rather than the altitude band; the histogram of the switch's
    lead, the consecutive recovery steps up to and including that step (0: the switch
    was off; the last bin counts leads >= max_lead); and the histogram of the hand-backs
    (a recovery step followed by a pursuit step) in the `window` steps up to it (an
    oscillating switch hands back often; the last bin counts >= 5)."""
    danger, rec = np.asarray(rows["danger"], bool), np.asarray(rows["rec"], bool)
    d_obs = np.asarray(rows["d_obs"])
    hit = danger.any(axis=0)
    first = np.argmax(danger, axis=0)
    lead = np.zeros(danger.shape[1], int)
    for e in np.flatnonzero(hit):
        t = first[e]
        while t >= 0 and rec[t, e]:
            lead[e] += 1
            t -= 1
    cols = np.flatnonzero(hit)
    back = np.zeros_like(rec)
    back[1:] = rec[:-1] & ~rec[1:]  # step t is a pursuit step right after a recovery step
    steps = np.arange(danger.shape[0])[:, None]
    recent = (steps <= first) & (steps > first - window)
    backs = (back & recent).sum(axis=0)
    return {
        "episodes": int(danger.shape[1]),
        "with_danger": int(hit.sum()),
        "first_during_recovery": int(rec[first[cols], cols].sum()),
        "first_at_obstacle": int((d_obs[first[cols], cols] < d_safe).sum()),
        "lead_histogram": np.bincount(np.minimum(lead[cols], max_lead), minlength=max_lead + 1)
        .astype(int)
        .tolist(),
        "hand_backs_histogram": np.bincount(np.minimum(backs[cols], 5), minlength=6)
        .astype(int)
        .tolist(),
    }
