"""Across-seed statistics for evaluation tables (docs/metrics.md 3.7); host-side NumPy/SciPy.

`mean_ci`, `paired_difference` and `success_time_summary` give two-sided Student-t
confidence intervals over training seeds (one value per seed): mean +-
t_{(1+level)/2, S-1} * sd / sqrt(S), sd with ddof=1. Rates use `rate_ci` instead (an
interval inside [0, 1]: a percentile bootstrap over seeds from BOOTSTRAP_MIN_SEEDS
seeds on, else Wilson over the pooled episodes), and paired differences `paired_ci`
(bootstrap over the seeds' differences, or t below BOOTSTRAP_MIN_SEEDS), or, for episode
rates where both sides played the same episodes, `paired_episode_ci` (a bootstrap over
episodes stratified by seed: the interval of these trained policies, like Wilson's).

Non-finite values, explicitly:
- NaN: `nan_policy="raise"` (default) raises ValueError; `"omit"` drops NaNs
  before anything else (S counts the remaining values).
- +inf / -inf (after NaN handling): the mean is that infinity and the interval
  collapses to it, (inf, inf, inf); +inf mixed with -inf raises ValueError.
- S = 1, or zero spread: lo = hi = mean.
- No values (after omitting NaNs): ValueError.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import scipy.stats

__all__ = [
    "MeanCI",
    "RateCI",
    "bootstrap_ci",
    "paired_ci",
    "paired_episode_ci",
    "rate_ci",
    "wilson_ci",
    "SuccessTimeSummary",
    "mean_ci",
    "paired_difference",
    "success_time_summary",
]

_NAN_POLICIES = ("raise", "omit")


class MeanCI(NamedTuple):
    """Mean and two-sided Student-t confidence bounds, in the units of the values."""

    mean: float
    lo: float
    hi: float


class SuccessTimeSummary(NamedTuple):
    """Mean over seeds of per-seed mean success time [s], with its t interval.

    per_seed: each seed's mean success time [s], NaN for a seed without a success.
    mean = lo = hi = inf when no seed has a success.
    """

    mean: float
    lo: float
    hi: float
    n_seeds_with_success: int
    n_seeds_without_success: int
    per_seed: tuple[float, ...]


def _clean(values, nan_policy: str, what: str) -> np.ndarray:
    """1-D float64 array of `values` [S] after the NaN policy."""
    if nan_policy not in _NAN_POLICIES:
        raise ValueError(f"nan_policy must be one of {_NAN_POLICIES}, got {nan_policy!r}")
    x = np.asarray(values, dtype=np.float64)
    if x.ndim != 1:
        raise ValueError(f"{what} must be 1-D (one value per seed), got shape {x.shape}")
    nan = np.isnan(x)
    if nan.any():
        if nan_policy == "raise":
            raise ValueError(
                f"{what} has {int(nan.sum())} NaN of {x.size}; pass nan_policy='omit' to drop them"
            )
        x = x[~nan]
    if x.size == 0:
        raise ValueError(f"{what} has no values")
    return x


def _check_level(level: float) -> None:
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level}")


def _t_interval(x: np.ndarray, level: float) -> MeanCI:
    """Student-t interval of the mean of x [S] (finite or one-signed infinite)."""
    _check_level(level)
    pos_inf, neg_inf = np.isposinf(x).any(), np.isneginf(x).any()
    if pos_inf and neg_inf:
        raise ValueError("values hold both +inf and -inf; their mean is undefined")
    if pos_inf or neg_inf:
        m = math.inf if pos_inf else -math.inf
        return MeanCI(m, m, m)
    mean = float(np.mean(x))
    if x.size == 1:
        return MeanCI(mean, mean, mean)
    sem = float(np.std(x, ddof=1)) / math.sqrt(x.size)
    if sem == 0.0:
        return MeanCI(mean, mean, mean)
    half = float(scipy.stats.t.ppf(0.5 + level / 2.0, df=x.size - 1)) * sem
    return MeanCI(mean, mean - half, mean + half)


def mean_ci(values: Sequence[float], level: float = 0.95, *, nan_policy: str = "raise") -> MeanCI:
    """Mean over seeds of values [S] with its Student-t CI at `level` (see module notes)."""
    return _t_interval(_clean(values, nan_policy, "values"), level)


def paired_difference(
    a: Sequence[float], b: Sequence[float], level: float = 0.95, *, nan_policy: str = "raise"
) -> MeanCI:
    """Mean of the per-seed differences a - b [S] (paired by seed) with its t CI.

    a and b must have the same shape; a NaN in either (or inf - inf) is a NaN
    difference and follows `nan_policy` (the pair is dropped under "omit").
    """
    a_arr, b_arr = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a_arr.shape != b_arr.shape:
        raise ValueError(f"paired values need equal shapes, got {a_arr.shape} and {b_arr.shape}")
    with np.errstate(invalid="ignore"):
        diff = a_arr - b_arr
    return _t_interval(_clean(diff, nan_policy, "a - b"), level)


def success_time_summary(
    per_seed_times: Sequence[Sequence[float]],
    per_seed_successes: Sequence[Sequence[bool]],
    level: float = 0.95,
) -> SuccessTimeSummary:
    """Mean success time [s] over seeds, each seed averaged over its successful episodes.

    per_seed_times[s]: episode times [E_s] in seconds (values of unsuccessful
    episodes are ignored, so inf/NaN there is fine); per_seed_successes[s]: bool
    [E_s]. A seed without a success is left out of the mean and counted in
    n_seeds_without_success; when no seed succeeds, mean = lo = hi = inf. A
    non-finite time of a successful episode raises ValueError.
    """
    _check_level(level)
    if len(per_seed_times) != len(per_seed_successes):
        raise ValueError(
            f"got times for {len(per_seed_times)} seeds and successes for {len(per_seed_successes)}"
        )
    per_seed = []
    for s, (times, succ) in enumerate(zip(per_seed_times, per_seed_successes, strict=True)):
        t_arr = np.asarray(times, dtype=np.float64)
        ok = np.asarray(succ, dtype=bool)
        if t_arr.shape != ok.shape or t_arr.ndim != 1:
            raise ValueError(
                f"seed {s}: times {t_arr.shape} and successes {ok.shape} must be equal 1-D shapes"
            )
        if not np.isfinite(t_arr[ok]).all():
            raise ValueError(f"seed {s}: a successful episode has a non-finite time")
        per_seed.append(float(np.mean(t_arr[ok])) if ok.any() else math.nan)
    per_seed_arr = np.asarray(per_seed, dtype=np.float64)
    with_success = per_seed_arr[~np.isnan(per_seed_arr)]
    n_with = int(with_success.size)
    n_without = len(per_seed) - n_with
    if n_with == 0:
        ci = MeanCI(math.inf, math.inf, math.inf)
    else:
        ci = _t_interval(with_success, level)
    return SuccessTimeSummary(ci.mean, ci.lo, ci.hi, n_with, n_without, tuple(per_seed))


# ------------------------------------------------------------ intervals of rates


class RateCI(NamedTuple):
    """A rate's mean over seeds and an interval inside [0, 1], and which interval."""

    mean: float
    lo: float
    hi: float
    method: str


BOOTSTRAP_MIN_SEEDS = 5  # below this a bootstrap over seeds is too coarse: Wilson instead
BOOTSTRAP_RESAMPLES = 10_000


def wilson_ci(successes: float, n: float, level: float = 0.95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (successes of n trials)."""
    _check_level(level)
    if n <= 0:
        raise ValueError("wilson_ci needs n > 0 trials")
    z = float(scipy.stats.norm.ppf(0.5 + level / 2.0))
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def bootstrap_ci(values, level: float = 0.95, resamples: int = BOOTSTRAP_RESAMPLES,
                 seed: int = 0) -> tuple[float, float]:  # fmt: skip
    """Percentile bootstrap interval of the mean of values [S] (resampling seeds with
    replacement, a fixed generator): it lies inside [min, max] of the values."""
    _check_level(level)
    x = _clean(values, "raise", "values")
    rng = np.random.default_rng(seed)
    means = x[rng.integers(0, x.size, (resamples, x.size))].mean(axis=1)
    lo, hi = np.quantile(means, [0.5 - level / 2.0, 0.5 + level / 2.0])
    return float(lo), float(hi)


def rate_ci(per_seed, episodes: int | None = None, level: float = 0.95) -> RateCI:
    """Mean over seeds of a rate in [0, 1] with an interval that stays in [0, 1]: with
    at least BOOTSTRAP_MIN_SEEDS seeds the percentile bootstrap over seeds; with fewer,
    where `episodes` (per seed) says the rate is a count of episodes, the Wilson interval
    of the pooled episodes (it ignores the spread between seeds: it is the interval of
    these trained policies, not of the training procedure)."""
    x = _clean(per_seed, "raise", "per_seed")
    if np.any((x < 0) | (x > 1)):
        raise ValueError("rate_ci needs rates in [0, 1]")
    mean = float(x.mean())
    if x.size >= BOOTSTRAP_MIN_SEEDS or episodes is None:
        lo, hi = bootstrap_ci(x, level)
        return RateCI(mean, lo, hi, f"percentile bootstrap over {x.size} seeds")
    n = episodes * x.size
    lo, hi = wilson_ci(float(np.round(x * episodes).sum()), n, level)
    return RateCI(mean, lo, hi, f"Wilson over {n} pooled episodes ({x.size} seeds)")


def duration_ci(values, level: float = 0.95) -> RateCI:
    """Mean over seeds of a duration (>= 0, finite) with an interval that stays >= 0:
    the percentile bootstrap over seeds from BOOTSTRAP_MIN_SEEDS seeds on (inside [min,
    max] of the values); below, the Student t interval with its lower end cut at 0,
    which only removes impossible values, and the method says so."""
    x = _clean(values, "raise", "values")
    if np.any(x < 0) or not np.all(np.isfinite(x)):
        raise ValueError("duration_ci needs finite durations >= 0")
    seeds = f"{x.size} seed" + ("s" if x.size != 1 else "")
    if x.size >= BOOTSTRAP_MIN_SEEDS:
        lo, hi = bootstrap_ci(x, level)
        return RateCI(float(x.mean()), lo, hi, f"percentile bootstrap over {seeds}")
    if x.size == 1:
        return RateCI(float(x[0]), float(x[0]), float(x[0]), "one seed: its value, no interval")
    ci = _t_interval(x, level)
    how = f"Student t over {seeds}"
    if ci.lo < 0.0:
        how += ", cut at 0"
    return RateCI(ci.mean, max(ci.lo, 0.0), ci.hi, how)


# ------------------------------------------------------------------ paired differences


def paired_ci(a, b, level: float = 0.95, *, rates: bool = False) -> dict:
    """Mean per-seed difference a - b (seed-aligned [S]) with a 95% interval: {"mean",
    "ci95": [lo, hi], "interval"}. Seeds where either value is non-finite are dropped
    (and counted in "interval"); the interval is the percentile bootstrap over the
    differences from `BOOTSTRAP_MIN_SEEDS` seeds on, else Student t on them.

    `rates`: a and b are rates in [0, 1], so the difference lies in [-1, 1]; a t
    interval reaching past that (few seeds) is cut to [-1, 1], which only removes
    impossible values (coverage is unchanged), and "interval" says so."""
    _check_level(level)
    a_arr, b_arr = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a_arr.ndim != 1 or a_arr.shape != b_arr.shape:
        raise ValueError(f"paired values need equal 1-D shapes, got {a_arr.shape}, {b_arr.shape}")
    keep = np.isfinite(a_arr) & np.isfinite(b_arr)
    n, dropped = int(keep.sum()), int((~keep).sum())
    if n == 0:
        raise ValueError(f"no seed of {a_arr.size} has finite values on both sides")
    diff = a_arr[keep] - b_arr[keep]
    seeds = f"{n} seed" + ("s" if n != 1 else "")
    if n >= BOOTSTRAP_MIN_SEEDS:
        lo, hi = bootstrap_ci(diff, level)
        how = f"paired percentile bootstrap over {seeds}"
    else:
        ci = paired_difference(a_arr[keep], b_arr[keep], level)
        lo, hi = ci.lo, ci.hi
        how = f"paired Student t over {seeds}"
        if rates and (lo < -1.0 or hi > 1.0):
            lo, hi = max(lo, -1.0), min(hi, 1.0)
            how += ", cut to [-1, 1]"
    if dropped:
        how += f" ({dropped} of {a_arr.size} seeds dropped: non-finite)"
    return {"mean": float(diff.mean()), "ci95": [float(lo), float(hi)], "interval": how}


def paired_episode_ci(a, b, level: float = 0.95, resamples: int = BOOTSTRAP_RESAMPLES,
                      seed: int = 0) -> dict:  # fmt: skip
    """Paired difference of an episode rate, a - b: a[s], b[s] are seed s's per-episode
    outcomes (0/1, the same episode keys on both sides, in the same order). The mean
    over seeds of each seed's mean difference, with the percentile interval of the
    bootstrap stratified by seed (rliable's StratifiedBootstrap with seeds as tasks and
    episodes as runs): each resample draws every seed's episodes with replacement, the
    SAME episodes for both sides, so the pairing is kept. Drawn exactly as counts: a
    seed's resampled difference is (n+ - n-) / N with (n+, n-, n0) multinomial over its
    episodes that a won, lost and tied. The interval lies in [-1, 1]. Like the Wilson
    interval of pooled episodes, it is the interval of these trained policies (episode
    noise), not of the training procedure (seed spread)."""
    _check_level(level)
    if len(a) != len(b) or len(a) == 0:
        raise ValueError(
            f"paired episodes need the same seeds on both sides, got {len(a)}, {len(b)}"
        )
    rng = np.random.default_rng(seed)
    means, total = [], np.zeros(resamples)
    for s, (x, y) in enumerate(zip(a, b, strict=True)):
        x, y = np.asarray(x, np.int64), np.asarray(y, np.int64)
        if x.shape != y.shape or x.ndim != 1 or x.size == 0:
            raise ValueError(
                f"seed {s}: paired episodes need equal 1-D shapes, got {x.shape}, {y.shape}"
            )
        if np.any((x != 0) & (x != 1)) or np.any((y != 0) & (y != 1)):
            raise ValueError(f"seed {s}: episode outcomes must be 0 or 1")
        d = x - y
        p = np.array([np.mean(d == 1), np.mean(d == -1), np.mean(d == 0)])
        counts = rng.multinomial(d.size, p / p.sum(), size=resamples)
        total += (counts[:, 0] - counts[:, 1]) / d.size
        means.append(float(d.mean()))
    total /= len(a)
    lo, hi = np.quantile(total, [0.5 - level / 2.0, 0.5 + level / 2.0])
    n = sum(len(x) for x in a)
    how = f"paired bootstrap over {n} episodes stratified by seed ({len(a)} seeds)"
    return {"mean": float(np.mean(means)), "ci95": [float(lo), float(hi)], "interval": how}
