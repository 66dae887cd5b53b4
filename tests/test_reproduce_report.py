"""The table writer of `msmar reproduce` (paper Tables 1 and 2): the paper's numbers, the
probability of improvement and the paired differences against scipy and hand
computations, and fixed hand-made aggregates turned into the expected Markdown, CSV and
JSON."""

from __future__ import annotations

import csv
import io
import json
import math

import numpy as np
import pytest
import scipy.stats

from msmar_jax.runs import evaluate_stats
from msmar_jax.runs import reproduce_report as rr

EPISODES = 20
NAN = math.nan
# per-seed aggregates [6 seeds] of three rows (rates are multiples of 1/EPISODES)
# fmt: off
MSMAR = {
    "success_rate":      [0.60, 0.65, 0.55, 0.70, 0.60, 0.50],
    "safe_rate":         [0.99, 0.98, 0.99, 0.97, 0.99, 0.98],
    "zero_danger_rate":  [0.80, 0.75, 0.85, 0.80, 0.70, 0.80],
    "success_time_s":    [80.0, 85.0, 90.0, 75.0, 95.0, 88.0],
    "crash_rate":        [0.05, 0.00, 0.05, 0.10, 0.00, 0.05],
    "reach_avoid_rate":  [0.50, 0.55, 0.45, 0.60, 0.50, 0.40],
    "recovery_fraction": [0.20, 0.25, 0.15, 0.20, 0.30, 0.20],
}
PURSUIT = {
    "success_rate":      [0.65, 0.70, 0.60, 0.75, 0.65, 0.55],  # MSMAR + 0.05 on every seed
    "safe_rate":         [0.86, 0.85, 0.88, 0.84, 0.87, 0.86],
    "zero_danger_rate":  [0.30] * 6,
    "success_time_s":    [50.0, 48.0, 52.0, 46.0, 47.0, 51.0],
    "crash_rate":        [0.30, 0.35, 0.25, 0.30, 0.40, 0.30],
    "reach_avoid_rate":  [0.25, 0.30, 0.20, 0.35, 0.25, 0.15],  # MSMAR - 0.25
    "recovery_fraction": [0.00] * 6,
}
NEGATIVE = {
    "success_rate": [0.0] * 6, "safe_rate": [1.0] * 6, "zero_danger_rate": [1.0] * 6,
    "success_time_s": [NAN] * 6, "crash_rate": [0.0] * 6, "reach_avoid_rate": [0.0] * 6,
    "recovery_fraction": [0.9] * 6,
}
# fmt: on
MSMAR_LABEL = "MSMAR (attention, n=15)"


def _per_seed(columns: dict, seeds: int = 6) -> list[dict]:
    return [{m: columns[m][s] for m in evaluate_stats.METRICS} for s in range(seeds)]


def _entry(name, label, columns, seeds=6, wall_s=1.0, **extra):
    return {"name": name, "label": label, "per_seed": _per_seed(columns, seeds),
            "episodes": EPISODES, "wall_s": wall_s, **extra}  # fmt: skip


def _table2():
    return rr.build_table("table2", _with_paper("table2", [
        _entry("msmar", MSMAR_LABEL, MSMAR, wall_s=12.3),
        _entry("pursuit_only", "Pursuit only", PURSUIT, wall_s=5.0, notes="no recovery"),
        _entry("negative_reward", "Negative reward", NEGATIVE, wall_s=6.0),
    ]))  # fmt: skip


def _table1_three_seeds():
    mlp = {**MSMAR, "success_rate": [0.65, 0.60, 0.65]}  # differences 0.05, -0.05, 0.10
    return rr.build_table("table1", _with_paper("table1", [
        _entry("msmar", MSMAR_LABEL, MSMAR, seeds=3),
        _entry("mlp_n15", "MLP, n=15", mlp, seeds=3),
        _entry("lstm", "LSTM, n=15", PURSUIT, seeds=3),
    ]))  # fmt: skip


def _with_paper(table: str, entries: list[dict]) -> list[dict]:
    """Each entry with the paper's numbers its method declares for `table`."""
    return [{**e, "paper": _paper()[table].get(e["name"], {})} for e in entries]


def _md_rows(md: str) -> dict[str, dict[str, str]]:
    """{row label: {column header: cell}} of the Markdown table."""
    lines = [line[2:-2].split(" | ") for line in md.splitlines() if line.startswith("| ")]
    head, body = lines[0], lines[1:]
    return {cells[0]: dict(zip(head, cells, strict=True)) for cells in body}


def _row(table, name):
    return next(r for r in table["rows"] if r["name"] == name)


# ------------------------------------------------------------------ the paper's numbers


def _paper() -> dict:
    """The paper's numbers the methods declare, {table: {entry: metrics}}."""
    from msmar_jax.methods.msmar.config import MsmarConfig
    from msmar_jax.runs import reproduce

    out = {}
    for name, e in reproduce.entries(MsmarConfig()).items():
        for table, metrics in e.paper.items():
            out.setdefault(table, {})[name] = metrics
    return out


def test_paper_numbers_are_the_printed_tables_of_21_episodes():
    paper = _paper()
    assert list(paper["table1"]) == ["msmar", "mlp_n15", "attention_n1", "mlp_n1"]
    assert set(paper["table2"]) == {"msmar", "pursuit_only", "negative_reward", "primal_dual"}
    assert paper["table1"]["attention_n1"] == {
        "success_rate": 0.4762, "safe_rate": 0.9756, "zero_danger_rate": 0.3810}  # fmt: skip
    assert paper["table2"]["negative_reward"]["success_time_s"] == math.inf
    assert paper["table2"]["primal_dual"]["success_time_s"] == 124.0
    assert paper["table2"]["pursuit_only"]["safe_rate"] == 0.8633
    for rows in paper.values():
        for metrics in rows.values():
            assert set(metrics) <= set(evaluate_stats.METRICS)
            for m, v in metrics.items():
                if m in ("success_rate", "zero_danger_rate"):  # episode counts of 21
                    assert abs(v * 21 - round(v * 21)) < 0.003, (m, v)


# ------------------------------------------------------------ probability of improvement


def test_probability_of_improvement_is_mann_whitney_u_over_pairs():
    x = [0.5, 0.6, 0.6, 0.7, 0.8, 0.5]
    y = [0.6, 0.5, 0.4, 0.6, 0.9]
    u = scipy.stats.mannwhitneyu(x, y).statistic
    assert rr.probability_of_improvement(x, y) == pytest.approx(u / (6 * 5), abs=1e-12)
    assert rr.probability_of_improvement(x, y) + rr.probability_of_improvement(y, x) == (
        pytest.approx(1.0))  # fmt: skip
    # pairs (1,1) tie, (1,3) loss, (2,1) win, (2,3) loss: (1 + 0.5) / 4
    assert rr.probability_of_improvement([1.0, 2.0], [1.0, 3.0]) == 0.375
    with pytest.raises(ValueError, match="NaN"):
        rr.probability_of_improvement([0.5, NAN], [0.4])


def _poi_stat(x, y, axis=-1):
    x, y = np.moveaxis(x, axis, -1), np.moveaxis(y, axis, -1)
    pairs = x[..., :, None] - y[..., None, :]
    return (pairs > 0).mean(axis=(-2, -1)) + 0.5 * (pairs == 0).mean(axis=(-2, -1))


def test_probability_of_improvement_ci_is_an_independent_percentile_bootstrap():
    x = [0.62, 0.55, 0.71, 0.48, 0.66, 0.59, 0.60]
    y = [0.58, 0.57, 0.64, 0.50, 0.61, 0.52]
    lo, hi = rr.probability_of_improvement_ci(x, y)
    ref = scipy.stats.bootstrap((np.array(x), np.array(y)), _poi_stat, paired=False,
                                vectorized=True, method="percentile", n_resamples=10_000,
                                rng=np.random.default_rng(1)).confidence_interval  # fmt: skip
    assert lo == pytest.approx(ref.low, abs=0.03) and hi == pytest.approx(ref.high, abs=0.03)
    assert 0.0 <= lo < rr.probability_of_improvement(x, y) < hi <= 1.0
    assert rr.probability_of_improvement_ci(x, y) == (lo, hi)  # a fixed generator
    assert rr.probability_of_improvement_ci(x, y, seed=1) != (lo, hi)
    assert rr.probability_of_improvement_ci([0.9, 0.8], [0.1, 0.2, 0.3]) == (1.0, 1.0)


# ------------------------------------------------------------------ paired differences


def test_paired_ci_bootstraps_the_differences_from_five_seeds_on():
    a = np.array([0.62, 0.55, 0.71, 0.48, 0.66, 0.59])
    b = np.array([0.58, 0.57, 0.60, 0.50, 0.61, 0.52])
    d = a - b
    out = rr.paired_ci(a, b)
    ref = scipy.stats.bootstrap((d,), np.mean, method="percentile", n_resamples=10_000,
                                rng=np.random.default_rng(1)).confidence_interval  # fmt: skip
    assert out["mean"] == pytest.approx(d.mean(), abs=1e-15)
    np.testing.assert_allclose(out["ci95"], [ref.low, ref.high], atol=0.004)
    assert out["interval"] == "paired percentile bootstrap over 6 seeds"


def test_paired_ci_uses_student_t_below_five_seeds_and_drops_non_finite_seeds():
    a, b = [0.62, 0.55, 0.71], [0.58, 0.57, 0.60]
    out = rr.paired_ci(a, b)
    ci = scipy.stats.ttest_rel(a, b).confidence_interval(0.95)
    np.testing.assert_allclose(out["ci95"], [ci.low, ci.high], rtol=1e-12)
    assert out["interval"] == "paired Student t over 3 seeds"
    # seeds 1 (NaN) and 3 (inf) dropped: differences [1, 2], sd/sqrt(2) = 0.5, df = 1
    out = rr.paired_ci([1.0, NAN, 3.0, 4.0], [0.0, 1.0, 1.0, math.inf])
    half = scipy.stats.t.ppf(0.975, 1) * 0.5
    assert out["mean"] == 1.5
    np.testing.assert_allclose(out["ci95"], [1.5 - half, 1.5 + half], rtol=1e-12)
    assert out["interval"] == "paired Student t over 2 seeds (2 of 4 seeds dropped: non-finite)"
    with pytest.raises(ValueError, match="no seed"):
        rr.paired_ci([NAN], [0.0])


# -------------------------------------------------------------------------- the table


def test_table_rows_hold_summaries_paired_differences_and_p_improve():
    t = _table2()
    assert (t["table"], t["reference"], t["seeds"], t["episodes"]) == ("table2", "msmar", 6, 20)
    ref, pursuit, neg = (_row(t, n) for n in ("msmar", "pursuit_only", "negative_reward"))
    assert ref["paired"] is None and ref["p_improve"] is None
    assert ref["metrics"]["success_rate"]["mean"] == pytest.approx(0.6)
    assert pursuit["paired"]["success_rate"]["mean"] == pytest.approx(0.05)
    np.testing.assert_allclose(pursuit["paired"]["success_rate"]["ci95"], [0.05, 0.05])
    d = np.subtract(PURSUIT["success_time_s"], MSMAR["success_time_s"])
    assert pursuit["paired"]["success_time_s"]["mean"] == pytest.approx(d.mean())
    assert "success_time_s" not in neg["paired"]  # no seed with a success on both sides
    assert "success_time_s" not in neg["p_improve"]
    # lower is better: crash 0 against [0.05, 0, 0.05, 0.1, 0, 0.05]: 4 wins, 2 ties of 6
    assert neg["p_improve"]["crash_rate"]["mean"] == pytest.approx(5 / 6)
    assert pursuit["p_improve"]["crash_rate"] == {"mean": 0.0, "ci95": [0.0, 0.0]}
    u = scipy.stats.mannwhitneyu(PURSUIT["success_rate"], MSMAR["success_rate"]).statistic
    assert pursuit["p_improve"]["success_rate"]["mean"] == pytest.approx(u / 36)
    assert neg["paper"] == _paper()["table2"]["negative_reward"]
    assert pursuit["notes"] == "no recovery" and ref["wall_s"] == 12.3


def test_markdown_cells_of_six_seeds():
    t = _table2()
    md = rr.markdown(t)
    rows = _md_rows(md)
    ref, pursuit, neg = (rows[k] for k in (f"**{MSMAR_LABEL}** (reference)", "Pursuit only",
                                           "Negative reward"))  # fmt: skip
    lo, hi = _row(t, "msmar")["metrics"]["success_rate"]["ci95"]
    assert 0.5 <= lo < 0.6 < hi <= 0.7
    assert ref["success_rate"] == f"0.600 [{lo:.3f}, {hi:.3f}]"
    assert ref["diff success"] == "-" and ref["P(improve) success"] == "-"
    assert ref["paper (1 seed x 21 episodes)"] == "success 0.6191, safe 0.9902, time 87.0 s"
    # success time of Pursuit only: percentile bootstrap over 6 seeds of [50, 48, 52, 46, 47,
    # 51]; scipy's (another generator) agrees to resampling noise
    boot = scipy.stats.bootstrap((PURSUIT["success_time_s"],), np.mean, n_resamples=10**4,
                                 method="percentile", random_state=0)  # fmt: skip
    boot = boot.confidence_interval
    t_lo, t_hi = _row(t, "pursuit_only")["metrics"]["success_time_s"]["ci95"]
    assert abs(t_lo - boot.low) < 0.15 and abs(t_hi - boot.high) < 0.15
    assert 46.0 <= t_lo < 49.0 < t_hi <= 52.0
    assert pursuit["success_time_s"] == f"49.0 [{t_lo:.1f}, {t_hi:.1f}]"
    assert pursuit["diff success"] == "+0.050 [0.050, 0.050]"
    assert pursuit["diff reach-avoid"] == "-0.250 [-0.250, -0.250]"
    assert pursuit["P(improve) reach-avoid"] == "0.00 [0.00, 0.00]"
    u = scipy.stats.mannwhitneyu(PURSUIT["success_rate"], MSMAR["success_rate"]).statistic
    assert pursuit["P(improve) success"].startswith(f"{u / 36:.2f} [")
    assert neg["success_time_s"] == "inf" and neg["success_rate"] == "0.000 [0.000, 0.000]"
    assert neg["P(improve) zero-danger"] == "1.00 [1.00, 1.00]"
    assert neg["paper (1 seed x 21 episodes)"] == "success 0.0000, safe 1.0000, time inf"
    assert f"Reference row: {MSMAR_LABEL} (`msmar`). Seeds x episodes: 6 x 20." in md
    assert "percentile bootstrap over 6 seeds" in md
    assert "- success_rate, zero_danger_rate, reach_avoid_rate: paired percentile bootstrap " \
        "over 6 seeds" in md  # fmt: skip
    assert "no seed with a success (Negative reward)" in md
    assert "- Pursuit only: no recovery" in md


def test_markdown_of_three_seeds_says_wilson_and_student_t():
    t = _table1_three_seeds()
    md = rr.markdown(t)
    rows = _md_rows(md)
    ref, mlp, lstm = (rows[k] for k in (f"**{MSMAR_LABEL}** (reference)", "MLP, n=15",
                                        "LSTM, n=15"))  # fmt: skip
    # MSMAR success over 3 x 20 pooled episodes: 12 + 13 + 11 = 36 of 60
    w = scipy.stats.binomtest(36, 60).proportion_ci(0.95, method="wilson")
    assert ref["success_rate"] == f"0.600 [{w.low:.3f}, {w.high:.3f}]"
    ci = scipy.stats.ttest_rel([0.65, 0.60, 0.65], MSMAR["success_rate"][:3]).confidence_interval()
    assert mlp["diff success"] == f"+0.033 [{ci.low:.3f}, {ci.high:.3f}]"
    assert ref["paper (1 seed x 21 episodes)"] == (
        "success 0.6191, safe 0.9902, zero-danger 0.8095")  # fmt: skip
    assert mlp["paper (1 seed x 21 episodes)"].startswith("success 0.5714, ")
    assert lstm["paper (1 seed x 21 episodes)"] == "-"
    assert "Wilson over 60 pooled episodes (3 seeds)" in md
    assert "paired Student t over 3 seeds" in md and "Seeds x episodes: 3 x 20." in md
    assert md.startswith("# Table 1: ablations")


def test_csv_has_one_row_per_entry_with_the_numbers():
    t = _table2()
    reader = csv.DictReader(io.StringIO(rr.csv_text(t)))
    rows = {r["name"]: r for r in reader}
    head = reader.fieldnames
    assert head[:5] == ["name", "label", "success_rate_mean", "success_rate_lo", "success_rate_hi"]
    assert head[-1] == "wall_s" and len(head) == 2 + 3 * 7 + 3 * 7 + 3 * 6 + 7 + 1
    assert "p_improve_success_time_s_mean" not in head
    assert list(rows) == ["msmar", "pursuit_only", "negative_reward"]
    ref, pursuit, neg = rows.values()
    assert ref["label"] == MSMAR_LABEL and float(ref["wall_s"]) == 12.3
    assert float(ref["success_rate_mean"]) == pytest.approx(0.6)
    assert float(ref["success_time_s_mean"]) == pytest.approx(np.mean(MSMAR["success_time_s"]))
    assert ref["diff_success_rate_mean"] == "" and ref["p_improve_crash_rate_mean"] == ""
    assert float(pursuit["diff_reach_avoid_rate_mean"]) == pytest.approx(-0.25)
    assert float(pursuit["diff_reach_avoid_rate_hi"]) == pytest.approx(-0.25)
    assert float(neg["p_improve_crash_rate_mean"]) == pytest.approx(5 / 6)
    assert neg["success_time_s_mean"] == "inf" and neg["diff_success_time_s_mean"] == ""
    assert neg["paper_success_time_s"] == "inf" and neg["paper_crash_rate"] == ""
    assert float(pursuit["paper_safe_rate"]) == 0.8633


def test_write_puts_three_files_atomically_and_json_has_null_for_non_finite(tmp_path):
    t = _table2()
    paths = rr.write(tmp_path / "out", t)
    assert [p.name for p in paths] == ["table2.md", "table2.csv", "table2.json"]
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == sorted(p.name for p in paths)
    assert paths[0].read_text() == rr.markdown(t) and paths[1].read_text() == rr.csv_text(t)
    data = json.loads(paths[2].read_text())
    assert (data["table"], data["seeds"], data["episodes"]) == ("table2", 6, 20)
    assert data["metrics"] == list(evaluate_stats.METRICS)
    rows = {r["name"]: r for r in data["rows"]}
    neg = rows["negative_reward"]
    assert neg["metrics"]["success_time_s"]["mean"] is None
    assert neg["metrics"]["success_time_s"]["ci95"] == [None, None]
    assert neg["per_seed"][0]["success_time_s"] is None and neg["paper"]["success_time_s"] is None
    assert rows["msmar"]["paired"] is None
    assert rows["pursuit_only"]["paired"]["success_rate"]["mean"] == pytest.approx(0.05)
    assert rows["pursuit_only"]["per_seed"][3]["success_time_s"] == 46.0


def test_entries_must_agree_on_seeds_and_hold_the_reference():
    good = [_entry("msmar", MSMAR_LABEL, MSMAR), _entry("pursuit_only", "P", PURSUIT)]
    with pytest.raises(ValueError, match="number of seeds"):
        rr.build_table("table2", [good[0], _entry("pursuit_only", "P", PURSUIT, seeds=5)])
    with pytest.raises(ValueError, match="reference row 'primal_dual' missing"):
        rr.build_table("table2", good, reference="primal_dual")
    with pytest.raises(ValueError, match="episodes per seed"):
        rr.build_table("table2", [good[0], {**good[1], "episodes": 10}])


@pytest.mark.parametrize("path,ignored", [
    ("units/train-pursuit-0123/checkpoints/1/replay", True),
    ("units/train-pursuit-0123/tb/events.out", True),
    ("units/train-pursuit-0123/unit.json", False),
    ("units/train-pursuit-0123/metrics.jsonl", False),
    ("results/pursuit/0123.msgpack", False),
    ("results/test/0123.json", False),
])  # fmt: skip
def test_git_keeps_a_reproduction_store_without_its_checkpoints(path, ignored):
    """experiments/results/reproduce_full/ is committed as the store a clean clone
    resumes from (the slow test copies it with the same rule): results and unit records
    kept, checkpoints (replays) and event files ignored."""
    import pathlib
    import shutil
    import subprocess

    root = pathlib.Path(__file__).resolve().parents[1]
    if not (root / ".git").exists() or shutil.which("git") is None:
        pytest.skip("not a git checkout")
    full = f"experiments/results/reproduce_full/{path}"
    done = subprocess.run(["git", "check-ignore", "-q", full], cwd=root, check=False)
    assert done.returncode == (0 if ignored else 1), full


def test_reproduce_json_keeps_every_invocation(tmp_path):
    """A resumed or re-run reproduction appends its call: the wall time of the calls
    that trained is not overwritten by a re-run that only redraws the tables."""
    import json
    import pathlib

    from msmar_jax.runs import reproduce

    config = pathlib.Path(__file__).resolve().parents[1] / "experiments/configs/msmar.toml"
    rep = reproduce.Reproduction(config, "quick", 2, tmp_path, progress=False)
    assert rep.previous_invocations() == []
    (tmp_path / reproduce.RECORD).write_text("{not json")
    assert rep.previous_invocations() == []
    legacy = {"target": "table2", "wall_s": 5000.0, "units": [{}, {}, {}]}
    (tmp_path / reproduce.RECORD).write_text(json.dumps(legacy))
    assert rep.previous_invocations() == [
        {"command": None, "target": "table2", "wall_s": 5000.0, "units_run": 3, "date": None}
    ]
    calls = [{"command": "msmar reproduce table2", "wall_s": 1.5}, {"command": "x", "wall_s": 2}]
    (tmp_path / reproduce.RECORD).write_text(json.dumps({"invocations": calls, "wall_s": 2}))
    assert rep.previous_invocations() == calls
