"""Across-seed statistics against scipy.stats and hand-fixed numbers."""

import math

import numpy as np
import pytest
import scipy.stats

from msmar_jax.core import stats
from msmar_jax.core.stats import mean_ci, paired_difference, success_time_summary


def test_mean_ci_hand_numbers():
    # x = 1..5: mean 3, sd = sqrt(2.5), sem = sqrt(0.5) = 0.70711,
    # t_{0.975, 4} = 2.776445 (table value), half width = 1.963243.
    mean, lo, hi = mean_ci([1.0, 2.0, 3.0, 4.0, 5.0])
    assert mean == 3.0
    np.testing.assert_allclose([lo, hi], [3.0 - 1.963243, 3.0 + 1.963243], atol=1e-6)


@pytest.mark.parametrize("level", [0.5, 0.9, 0.95, 0.99])
def test_mean_ci_matches_scipy(level):
    x = np.random.default_rng(3).normal(0.4, 0.2, 8)
    want = scipy.stats.ttest_1samp(x, 0.0).confidence_interval(level)
    mean, lo, hi = mean_ci(x, level)
    np.testing.assert_allclose(mean, x.mean(), rtol=1e-12)
    np.testing.assert_allclose([lo, hi], [want.low, want.high], rtol=1e-12)


def test_mean_ci_degenerate_cases():
    assert tuple(mean_ci([0.7])) == (0.7, 0.7, 0.7)  # one seed: no spread to estimate
    assert tuple(mean_ci([2.0, 2.0, 2.0])) == (2.0, 2.0, 2.0)  # zero spread
    assert tuple(mean_ci([1.0, math.inf, 2.0])) == (math.inf,) * 3
    assert tuple(mean_ci([-math.inf, 2.0])) == (-math.inf,) * 3
    with pytest.raises(ValueError, match=r"\+inf and -inf"):
        mean_ci([math.inf, -math.inf])
    with pytest.raises(ValueError, match="NaN"):
        mean_ci([1.0, math.nan, 2.0])
    # omit drops the NaN: same as the two finite values
    assert tuple(mean_ci([1.0, math.nan, 2.0], nan_policy="omit")) == tuple(mean_ci([1.0, 2.0]))
    with pytest.raises(ValueError, match="no values"):
        mean_ci([])
    with pytest.raises(ValueError, match="no values"):
        mean_ci([math.nan], nan_policy="omit")
    with pytest.raises(ValueError, match="level"):
        mean_ci([1.0, 2.0], level=1.0)
    with pytest.raises(ValueError, match="nan_policy"):
        mean_ci([1.0, 2.0], nan_policy="drop")
    with pytest.raises(ValueError, match="1-D"):
        mean_ci([[1.0, 2.0]])


def test_mean_ci_two_values_hand():
    # x = (1, 3): mean 2, sd = sqrt(2), sem = 1, t_{0.975, 1} = 12.706205.
    mean, lo, hi = mean_ci([1.0, 3.0])
    assert mean == 2.0
    np.testing.assert_allclose([lo, hi], [2.0 - 12.706205, 2.0 + 12.706205], atol=1e-6)


def test_paired_difference_matches_scipy():
    rng = np.random.default_rng(5)
    a = rng.normal(0.8, 0.1, 10)
    b = a - 0.05 + rng.normal(0.0, 0.02, 10)
    want = scipy.stats.ttest_rel(a, b).confidence_interval(0.95)
    mean, lo, hi = paired_difference(a, b)
    np.testing.assert_allclose(mean, np.mean(a - b), rtol=1e-12)
    np.testing.assert_allclose([lo, hi], [want.low, want.high], rtol=1e-12)
    # Pairing matters: the unpaired spread would give a much wider interval.
    assert hi - lo < 0.5 * (mean_ci(a).hi - mean_ci(a).lo)


def test_paired_difference_hand_and_errors():
    # a - b = (1, 1, 1): no spread.
    assert tuple(paired_difference([2.0, 3.0, 4.0], [1.0, 2.0, 3.0])) == (1.0, 1.0, 1.0)
    with pytest.raises(ValueError, match="equal shapes"):
        paired_difference([1.0, 2.0], [1.0])
    with pytest.raises(ValueError, match="NaN"):
        paired_difference([math.inf, 1.0], [math.inf, 0.0])  # inf - inf
    got = paired_difference([math.nan, 1.0, 3.0], [0.0, 0.0, 1.0], nan_policy="omit")
    assert tuple(got) == tuple(mean_ci([1.0, 2.0]))


def test_success_time_summary_hand_numbers():
    times = [
        [10.0, 20.0, 99.0],  # successes 10, 20 -> 15
        [30.0, math.inf],  # success 30 -> 30 (the failed episode's inf is ignored)
        [5.0, 6.0],  # no success: left out, counted
        [40.0, 50.0, 60.0],  # success 60 -> 60
    ]
    successes = [[True, True, False], [True, False], [False, False], [False, False, True]]
    out = success_time_summary(times, successes)
    assert out.n_seeds_with_success == 3 and out.n_seeds_without_success == 1
    assert out.per_seed[:2] == (15.0, 30.0) and math.isnan(out.per_seed[2])
    assert out.per_seed[3] == 60.0
    assert (out.mean, out.lo, out.hi) == tuple(mean_ci([15.0, 30.0, 60.0]))
    assert out.mean == 35.0


def test_success_time_summary_none_succeed_and_errors():
    out = success_time_summary([[1.0, 2.0], [3.0]], [[False, False], [False]])
    assert (out.mean, out.lo, out.hi) == (math.inf, math.inf, math.inf)
    assert out.n_seeds_with_success == 0 and out.n_seeds_without_success == 2
    out = success_time_summary(np.array([[4.0, 8.0]]), np.array([[True, True]]))  # one seed
    assert (out.mean, out.lo, out.hi) == (6.0, 6.0, 6.0)
    with pytest.raises(ValueError, match="non-finite"):
        success_time_summary([[math.nan]], [[True]])
    with pytest.raises(ValueError, match="seed 0"):
        success_time_summary([[1.0, 2.0]], [[True]])
    with pytest.raises(ValueError, match="seeds"):
        success_time_summary([[1.0]], [[True], [True]])


def test_paired_ci_of_rates_is_cut_to_the_possible_range():
    """Two seeds, differences 0.9 and 0.1: t(1) gives 0.5 +- 12.706 * 0.4 = [-4.58, 5.58];
    a difference of rates lies in [-1, 1], so the interval is cut there and says so. The
    same numbers as non-rates keep the whole t interval."""
    from msmar_jax.core.stats import paired_ci

    cut = paired_ci([1.0, 0.5], [0.1, 0.4], rates=True)
    whole = paired_ci([1.0, 0.5], [0.1, 0.4])
    half = scipy.stats.t.ppf(0.975, 1) * 0.4
    np.testing.assert_allclose(whole["ci95"], [0.5 - half, 0.5 + half], rtol=1e-12)
    assert cut["ci95"] == [-1.0, 1.0] and cut["mean"] == pytest.approx(0.5)
    assert cut["interval"] == "paired Student t over 2 seeds, cut to [-1, 1]"
    narrow = paired_ci([0.50, 0.52, 0.51], [0.50, 0.50, 0.50], rates=True)  # inside: unchanged
    assert narrow["interval"] == "paired Student t over 3 seeds" and -1 < narrow["ci95"][0]


def test_evaluate_summary_keeps_rates_in_the_unit_interval():
    """`msmar train/evaluate`'s table with 2 seeds x 128 episodes (the quick profile): the
    episode rates get the Wilson interval of the 256 pooled episodes (by hand: 95 of 256
    successes -> centre (p + z^2/2n)/(1 + z^2/n), half z sqrt(p(1-p)/n + z^2/4n^2)/(1 +
    z^2/n)), the step fractions the bootstrap over seeds (inside [min, max] of the
    seeds), the success time a t interval; `interval` names each."""
    from msmar_jax.runs import evaluate_format, evaluate_stats

    seeds = [
        {"success_rate": 48 / 128, "safe_rate": 0.99, "zero_danger_rate": 1.0,
         "success_time_s": 20.0, "crash_rate": 0.0, "reach_avoid_rate": 0.0,
         "recovery_fraction": 0.9},
        {"success_rate": 47 / 128, "safe_rate": 0.5, "zero_danger_rate": 0.98,
         "success_time_s": float("nan"), "crash_rate": 0.01, "reach_avoid_rate": 0.0,
         "recovery_fraction": 0.1},
    ]  # fmt: skip
    out = evaluate_stats.summarise(seeds, episodes=128)
    n, p, z = 256, 95 / 256, scipy.stats.norm.ppf(0.975)
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    np.testing.assert_allclose(out["success_rate"]["ci95"], [centre - half, centre + half])
    assert out["success_rate"]["interval"] == "Wilson over 256 pooled episodes (2 seeds)"
    lo, hi = out["recovery_fraction"]["ci95"]
    assert 0.1 <= lo <= 0.5 <= hi <= 0.9  # a t interval would be [-4.58, 5.58]
    assert out["recovery_fraction"]["interval"] == "percentile bootstrap over 2 seeds"
    assert out["zero_danger_rate"]["ci95"][1] <= 1.0
    assert out["success_time_s"]["ci95"] == [20.0, 20.0]
    assert out["success_time_s"]["seeds_without_success"] == 1
    table = evaluate_format.format_table([evaluate_stats.method_record("msmar", seeds, 128)])
    assert "Wilson over 256 pooled episodes (2 seeds): success_rate, zero_danger_rate" in table


def test_table_names_a_columns_own_interval_where_columns_differ():
    """pursuit_only has a success on both seeds, msmar on one: the success time's
    interval line names each column's (one seed: its value, no interval)."""
    from msmar_jax.runs import evaluate_format, evaluate_stats

    a = [{"success_rate": 0.5, "safe_rate": 0.9, "zero_danger_rate": 0.5, "success_time_s": 20.0,
          "crash_rate": 0.0, "reach_avoid_rate": 0.1, "recovery_fraction": 0.1}] * 2  # fmt: skip
    b = [dict(a[0]), dict(a[0], success_time_s=float("nan"))]
    records = [
        evaluate_stats.method_record("pursuit_only", a, 128),
        evaluate_stats.method_record("msmar", b, 128),
    ]
    notes = evaluate_format.interval_notes(records)
    assert "Student t over 2 seeds with a success: success_time_s (pursuit_only)" in notes
    assert "one seed with a success: its value, no interval: success_time_s (msmar)" in notes
    assert "percentile bootstrap over 2 seeds: safe_rate, recovery_fraction" in notes


# ------------------------------------------- paired difference over episodes (seeds < 5)


def _brute_stratified(a, b, resamples=20_000, seed=1):
    """An independent stratified bootstrap: resample episode indices within each seed
    (the same indices for both sides), the mean over seeds of the mean differences."""
    rng = np.random.default_rng(seed)
    total = np.zeros(resamples)
    for x, y in zip(a, b, strict=True):
        idx = rng.integers(0, len(x), (resamples, len(x)))
        total += (np.asarray(x, float)[idx] - np.asarray(y, float)[idx]).mean(axis=1)
    return np.quantile(total / len(a), [0.025, 0.975])


def test_paired_episode_ci_matches_an_index_bootstrap_and_the_normal_approximation():
    rng = np.random.default_rng(0)
    a = [rng.random(300) < 0.7, rng.random(200) < 0.5]
    b = [(x & (rng.random(x.size) < 0.6)) | (rng.random(x.size) < 0.1) for x in a]
    got = stats.paired_episode_ci(a, b)
    d = [np.asarray(x, float) - np.asarray(y, float) for x, y in zip(a, b, strict=True)]
    assert got["mean"] == pytest.approx(np.mean([x.mean() for x in d]))
    np.testing.assert_allclose(got["ci95"], _brute_stratified(a, b), atol=0.006)
    sd = np.sqrt(sum(x.var() / x.size for x in d)) / len(d)
    np.testing.assert_allclose(got["ci95"], [got["mean"] - 1.96 * sd, got["mean"] + 1.96 * sd],
                               atol=0.01)  # fmt: skip
    assert "stratified by seed (2 seeds)" in got["interval"] and "500 episodes" in got["interval"]


def test_paired_episode_ci_keeps_the_pairing_and_stays_in_range():
    """Two policies that differ on 5 of 200 episodes per seed: a narrow interval above
    0 (an unpaired view of two ~0.5 rates would span about +-0.1); identical sides give
    exactly 0; a side that always wins gives exactly +1."""
    rng = np.random.default_rng(3)
    b = [rng.random(200) < 0.5 for _ in range(2)]
    a = [x.copy() for x in b]
    for x in a:
        x[np.flatnonzero(~x)[:5]] = True
    got = stats.paired_episode_ci(a, b)
    assert got["mean"] == pytest.approx(0.025)
    assert 0.0 <= got["ci95"][0] < 0.025 < got["ci95"][1] < 0.05
    same = stats.paired_episode_ci(b, b)
    assert same["mean"] == 0.0 and same["ci95"] == [0.0, 0.0]
    ones, zeros = [np.ones(10, bool)], [np.zeros(10, bool)]
    assert stats.paired_episode_ci(ones, zeros)["ci95"] == [1.0, 1.0]
    assert stats.paired_episode_ci(zeros, ones)["ci95"] == [-1.0, -1.0]


def test_paired_episode_ci_refuses_unpaired_input():
    with pytest.raises(ValueError, match="same seeds"):
        stats.paired_episode_ci([np.ones(3)], [np.ones(3), np.ones(3)])
    with pytest.raises(ValueError, match="seed 0: paired episodes need equal"):
        stats.paired_episode_ci([np.ones(3)], [np.ones(4)])
    with pytest.raises(ValueError, match="0 or 1"):
        stats.paired_episode_ci([np.full(3, 2)], [np.ones(3)])


def test_evaluate_paired_uses_episodes_below_five_seeds_and_seeds_from_five():
    from msmar_jax.runs import evaluate_stats

    rng = np.random.default_rng(5)

    def side(p, seeds):
        outs = [{m: rng.random(64) < p for m in evaluate_stats.EPISODE_RATES} for _ in range(seeds)]
        aggs = [{**{m: float(o[m].mean()) for m in evaluate_stats.EPISODE_RATES},
                 "safe_rate": 0.9, "recovery_fraction": 0.1} for o in outs]  # fmt: skip
        return aggs, outs

    (a2, oa2), (b2, ob2) = side(0.7, 2), side(0.4, 2)
    few = evaluate_stats.paired(a2, b2, oa2, ob2)
    want = stats.paired_episode_ci([o["success_rate"] for o in oa2],
                                   [o["success_rate"] for o in ob2])  # fmt: skip
    assert few["success_rate"] == want
    assert few["safe_rate"]["interval"].startswith("paired Student t over 2 seeds")
    assert evaluate_stats.paired(a2, b2)["success_rate"]["interval"].startswith("paired Student t")
    (a5, oa5), (b5, ob5) = side(0.7, 5), side(0.4, 5)
    many = evaluate_stats.paired(a5, b5, oa5, ob5)
    assert many["success_rate"]["interval"] == "paired percentile bootstrap over 5 seeds"


def test_duration_ci_stays_non_negative():
    from msmar_jax.core.stats import duration_ci

    # two seeds far apart: Student t reaches below 0 and is cut there (hand numbers)
    few = duration_ci([1.0, 200.0])
    half = scipy.stats.t.ppf(0.975, 1) * np.std([1.0, 200.0], ddof=1) / math.sqrt(2)
    assert few.mean == 100.5 and few.lo == 0.0 and few.hi == pytest.approx(100.5 + half)
    assert few.method == "Student t over 2 seeds, cut at 0" and half > 100.5
    narrow = duration_ci([40.0, 42.0, 44.0])
    assert narrow.method == "Student t over 3 seeds" and narrow.lo > 0
    one = duration_ci([7.0])
    assert (one.lo, one.hi) == (7.0, 7.0) and one.method == "one seed: its value, no interval"
    # from 5 seeds on a percentile bootstrap: inside [min, max], even for a skewed spread
    x = [0.5, 0.7, 0.6, 300.0, 0.4, 0.8, 0.5, 0.9]
    boot = duration_ci(x)
    assert boot.method == "percentile bootstrap over 8 seeds"
    assert 0.4 <= boot.lo < boot.mean < boot.hi <= 300.0
    with pytest.raises(ValueError, match="durations >= 0"):
        duration_ci([1.0, -2.0])
