"""The paper's claims judged on a reproduction's tables (`runs.reproduce_claims`): each
check's verdict follows the side of its paired interval (hand-built per-seed numbers
whose differences are constant, so the interval is that constant), a claim's verdict
follows its checks, and a missing table leaves a claim not judged."""

from __future__ import annotations

import json

import numpy as np
import pytest

from msmar_jax.runs import reproduce_claims as rc

SEEDS = 8


def _table(rows: dict[str, dict[str, list[float]]]) -> dict:
    """A table JSON with only what the claims read: per-seed metric values per row."""
    return {"rows": [{"name": n, "paper": {}, "per_seed": [
        {m: v[s] for m, v in metrics.items()} for s in range(SEEDS)]}
        for n, metrics in rows.items()]}  # fmt: skip


def _base(level: float) -> list[float]:
    return list(level + 0.01 * np.arange(SEEDS))  # varies by seed, so diffs are exact


@pytest.mark.parametrize(("shift", "sign", "margin", "want"), [
    (+0.10, 1, 0.0, "holds"),            # row higher, as claimed
    (-0.10, 1, 0.0, "contradicted"),     # row lower than claimed
    (-0.10, -1, 0.0, "holds"),           # "lower" claimed
    (-0.03, 1, 0.05, "holds"),           # competitive: 3 points below, margin 5
    (-0.08, 1, 0.05, "contradicted"),    # 8 points below: not competitive
])  # fmt: skip
def test_a_check_follows_the_side_of_its_paired_interval(shift, sign, margin, want):
    source = {"table2": _table({"a": {"success_rate": [v + shift for v in _base(0.5)]},
                                "b": {"success_rate": _base(0.5)}})}  # fmt: skip
    got = rc.judge_check(rc.Check("table2", "a", "b", "success_rate", sign, margin), source)
    assert got["verdict"] == want
    # the differences are constant: the mean and both ends of the interval are the shift
    np.testing.assert_allclose([got["difference"]["mean"], *got["difference"]["ci95"]],
                               [shift] * 3, atol=1e-12)  # fmt: skip


def test_noise_around_zero_is_unclear():
    noise = [0.05, -0.05] * (SEEDS // 2)
    source = {"table1": _table({"a": {"zero_danger_rate": [0.5 + e for e in noise]},
                                "b": {"zero_danger_rate": [0.5] * SEEDS}})}  # fmt: skip
    check = rc.Check("table1", "a", "b", "zero_danger_rate")
    assert rc.judge_check(check, source)["verdict"] == "unclear"


def test_claim_verdicts_from_their_checks_and_missing_tables():
    base = _base(0.5)
    # Table 2 where every baseline is 0.1 less safe than MSMAR and as successful;
    # negative reward: less success (holds) but less safe too (contradicted) -> mixed
    rows = {"msmar": {"safe_rate": [v + 0.1 for v in base], "success_rate": base}}
    for name in rc.BASELINES:
        rows[name] = {"safe_rate": base, "success_rate": base}
    rows["negative_reward"] = {"safe_rate": [v - 0.2 for v in base],
                               "success_rate": [v - 0.1 for v in base]}  # fmt: skip
    got = {c["key"]: c["verdict"] for c in rc.judge({"table2": _table(rows)})}
    assert got["negative_reward_trades"] == "mixed"
    # MSMAR vs negative reward: safer (+0.3) and 0.1 more successful
    assert got["msmar_safest"] == "reproduced"
    for key in ("multi_step", "attention", "curriculum"):
        assert got[key] == "not judged"
    md = rc.markdown(rc.judge({"table2": _table(rows)}))
    assert "table1 not built" in md and "| **mixed** |" in md


def test_load_reads_tables_and_learning_speed(tmp_path):
    (tmp_path / "table1.json").write_text(json.dumps(_table({"msmar": {"x": [0.0] * SEEDS}})))
    speed = {"entries": {"msmar": {"auc_danger": [0.1] * SEEDS}}}
    (tmp_path / "reproduce.json").write_text(json.dumps({rc.SPEED: speed}))
    source = rc.load(tmp_path)
    assert set(source) == {"table1", rc.SPEED}
    assert source[rc.SPEED]["msmar"]["auc_danger"] == [0.1] * SEEDS
    paths = rc.write(tmp_path, rc.judge(source))
    assert [p.name for p in paths] == ["claims.md", "claims.json"]
    assert json.loads(paths[1].read_text())["competitive_margin"] == rc.COMPETITIVE
