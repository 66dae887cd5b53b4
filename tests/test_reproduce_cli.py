"""`msmar reproduce` end to end on the tiny config: Table 2's five methods (msmar,
msmar_spec, negative_reward, primal_dual, pursuit_only) train with shared stages, are
evaluated on the same test keys and tabulated; an interrupted reproduction re-invoked
trains only what is missing, and a finished one re-invoked trains nothing and writes the
same table; the figures are drawn from its records."""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from msmar_jax.runs import engines, evaluate_stats, reproduce

# 4-6 minutes of compiles on 2 cores: outside `make test` (15-minute budget), run by
# `make test-slow`
pytestmark = pytest.mark.slow

ENTRIES = ["msmar", "msmar_spec", "negative_reward", "primal_dual", "pursuit_only"]


def _reproduce(work, out, *extra, **popen):
    root, env = work
    cmd = [sys.executable, "-m", "msmar_jax", "reproduce", "table2", str(root / "tiny.toml"),
           "--out", str(out), *extra]  # fmt: skip
    return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, **popen)  # fmt: skip


def _finish(proc, timeout=900):
    out, err = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, err
    return out, err


@pytest.fixture(scope="module")
def reproduced(work, tmp_path_factory):
    """A tiny Table 2 reproduction, killed (-9) once stage 1 is stored, then re-invoked
    to the end: (folder, stderr of the second call)."""
    out = tmp_path_factory.mktemp("reproduce") / "rep"
    proc = _reproduce(work, out)
    deadline = time.time() + 600
    while len(list((out / "results" / "pursuit").glob("*.msgpack"))) < 2:
        assert proc.poll() is None, proc.communicate()[1]
        assert time.time() < deadline
        time.sleep(0.2)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (out / "table2.json").exists()
    _, second = _finish(_reproduce(work, out))
    return out, second


def test_table2_rows_are_every_method_on_the_same_keys(reproduced):
    out, _ = reproduced
    table = json.loads((out / "table2.json").read_text())
    assert [r["name"] for r in table["rows"]] == ENTRIES
    assert table["seeds"] == 2 and table["episodes"] == 4
    for row in table["rows"]:
        assert len(row["per_seed"]) == 2
        for name, m in row["metrics"].items():
            if name == "success_time_s":
                continue
            assert 0.0 <= m["mean"] <= 1.0, (row["name"], name, m)
            assert 0.0 <= m["ci95"][0] <= m["mean"] <= m["ci95"][1] <= 1.0, (row["name"], name)
        for seed in row["per_seed"]:
            assert set(evaluate_stats.METRICS) <= set(seed)
        if row["name"] == "msmar":
            assert row["paired"] is None
            continue
        for name, p in row["p_improve"].items():
            assert 0.0 <= p["ci95"][0] <= p["mean"] <= p["ci95"][1] <= 1.0, (row["name"], name)
        ref = next(r for r in table["rows"] if r["name"] == "msmar")
        for name, d in row["paired"].items():  # paired by seed: the mean of the differences
            want = np.mean([a[name] - b[name] for a, b in zip(row["per_seed"], ref["per_seed"],
                                                               strict=True)])  # fmt: skip
            assert math.isclose(d["mean"], want, abs_tol=1e-12), (row["name"], name)
    # pursuit_only is MSMAR's own stage-1 policy: MSMAR's pursuit policy never switches
    pursuit = next(r for r in table["rows"] if r["name"] == "pursuit_only")
    assert all(s["recovery_fraction"] == 0.0 for s in pursuit["per_seed"])
    md = (out / "table2.md").read_text()
    for label in ("negative reward", "primal-dual", "pursuit only", "msmar_spec"):
        assert label in md
    assert len((out / "table2.csv").read_text().splitlines()) == 1 + len(ENTRIES)
    claims = {c["key"]: c for c in json.loads((out / "claims.json").read_text())["claims"]}
    assert claims["multi_step"]["verdict"] == "not judged"  # Table 1 was not built
    # Table 2's rates are defined at any budget (a capture time needs a capture: primal-dual's
    # claim may stay not judged on the tiny budget)
    for key in ("msmar_safest", "negative_reward_trades"):
        assert claims[key]["verdict"] != "not judged", claims[key]


def test_stages_are_shared_across_methods(reproduced):
    out, _ = reproduced
    record = json.loads((out / reproduce.RECORD).read_text())
    share = record["sharing"]
    assert share["pursuit"] == {"runs": 10, "trainings": 2}  # five methods, one stage 1
    # msmar_spec's stage 2 is on the spec's curriculum (level_obstacles = []): its own
    assert share["disc"] == {"runs": 4, "trainings": 4}
    assert share["recovery"] == {"runs": 4, "trainings": 4}
    assert share["negative_reward"] == share["primal_dual"] == {"runs": 2, "trainings": 2}
    for name in ENTRIES:
        entry = record["entries"][name]
        assert entry["wall_s"] > 0 and "pursuit" in entry["stage_wall_s"]


def test_an_interrupted_reproduction_does_not_retrain_finished_runs(reproduced):
    _, second = reproduced
    assert "stage pursuit: 2 trainings for 10 runs, 0 units to run" in second
    assert "stage disc: 4 trainings for 4 runs" in second  # none stored before the kill
    assert "stage disc: 4 trainings for 4 runs, 0 units to run" not in second


def test_the_primal_dual_multiplier_moves_within_its_bounds(reproduced):
    out, _ = reproduced
    rows = []
    for unit in (out / "units").glob("train-primal_dual-*"):
        rows += [json.loads(x) for x in (unit / "metrics.jsonl").read_text().splitlines()]
    lam = np.asarray([r["per_run"]["lambda"] for r in rows if r["learn"]])
    assert lam.shape[1] == 2 and np.all((lam >= 0.0) & (lam <= 100.0))
    assert not np.all(lam == np.float32(0.95))  # the dual ascent acted


def test_a_finished_reproduction_reruns_nothing_and_draws_its_figures(reproduced, work, capsys):
    from msmar_jax.cli import reproduce_figures

    out, _ = reproduced
    root, _ = work
    before = (out / "table2.json").read_text()
    rep = reproduce.Reproduction(root / "tiny.toml", None, None, out)
    rep.run("table2", engines.LocalEngine(progress=False))
    said = capsys.readouterr().err
    for stage in ("pursuit", "disc", "recovery", "negative_reward", "primal_dual"):
        line = next(x for x in said.splitlines() if f"stage {stage}: " in x)
        assert line.endswith("0 units to run"), line
    assert "unit 1/" not in said  # nothing trained or evaluated again
    assert (out / "table2.json").read_text() == before
    fig = reproduce_figures.training_figure(rep)
    axes = [a for a in fig.axes if a.get_title()]
    assert len(axes) == 5
    msmar = rep.by_name["msmar"]
    for ax, (stage, metric) in zip(axes, [("pursuit", "reward"), ("pursuit", "success"),
                                          (None, None), ("recovery", "reward"),
                                          ("recovery", "danger")], strict=True):  # fmt: skip
        if stage is None:  # the discriminator's loss curves
            _, runs = rep.disc_curves(rep.sweep, msmar)
        else:
            _, runs = rep.curves(rep.sweep, msmar, stage, metric)
        if np.isnan(runs).all():  # no episode ended in the tiny budget: no band to draw
            assert not ax.collections
            continue
        assert len(ax.get_lines()) == 1 and len(ax.collections) == 1  # mean and its band
        np.testing.assert_allclose(ax.get_lines()[0].get_ydata(), np.nanmean(runs, 0))
    # the baselines' own curves: each panel's lines are the seeds' mean per chunk of
    # each method's last stage, primal-dual's lambda last
    fig = reproduce_figures.baselines_figure(rep)
    axes = [a for a in fig.axes if a.get_title()]
    stages = {"msmar": "recovery", "negative_reward": "negative_reward",
              "primal_dual": "primal_dual"}  # fmt: skip
    panels = [*reproduce_figures.BASELINE_METRICS, ("lambda", "")]
    for ax, (metric, _) in zip(axes, panels, strict=True):
        names = ["primal_dual"] if metric == "lambda" else list(stages)
        lines = {line.get_label().rsplit(" (n=", 1)[0]: line for line in ax.get_lines()}
        assert sorted(lines) == sorted(rep.entries[n].label for n in names)
        for n in names:
            _, runs = rep.curves(rep.sweep, rep.by_name[n], stages[n], metric)
            np.testing.assert_allclose(lines[rep.entries[n].label].get_ydata(),
                                       np.nanmean(runs, 0))  # fmt: skip
    figs = reproduce_figures.write_all(rep)
    names = sorted(p.name for p in figs["files"])
    assert names == ["fig2_cylinders.png", "fig2_spheres_paper.png", "fig3_training.png",
                     "fig4_ablation.png", "fig5_baselines.png"]  # fmt: skip
    for p in figs["files"]:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    speed = figs["learning_speed"]["entries"]
    assert list(speed) == ["msmar"] and len(speed["msmar"]["auc_danger"]) == 2


class _Spy(engines.LocalEngine):
    """The local engine, recording every unit it is given."""

    def __init__(self):
        super().__init__(progress=False)
        self.tasks = []

    def map(self, tasks):
        self.tasks += tasks
        return super().map(tasks)


def test_a_committed_store_copied_to_a_fresh_folder_trains_only_what_is_missing(
    reproduced, work, tmp_path
):  # fmt: skip
    """What git keeps of a reproduction (.gitignore: no checkpoints, no event files) is
    enough: a fresh folder holding it retrains only a removed training, bitwise the
    stored one, evaluates nothing again and writes the same table."""
    import shutil

    out, _ = reproduced
    root, _ = work
    fresh = tmp_path / "clone" / "reproduce_full"
    shutil.copytree(out, fresh, ignore=shutil.ignore_patterns("checkpoints", "tb"))
    assert not list(fresh.glob("units/*/checkpoints"))
    removed = sorted((fresh / "results" / "negative_reward").glob("*.msgpack"))[0]
    stored = removed.read_bytes()
    removed.unlink()
    spy = _Spy()
    rep = reproduce.Reproduction(root / "tiny.toml", None, None, fresh, progress=False)
    rep.run("table2", spy)
    assert [(t["kind"], t["stage"], [r["id"] for r in t["runs"]]) for t in spy.tasks] == [
        ("train", "negative_reward", [removed.stem])
    ]
    assert removed.read_bytes() == stored  # the same training, bitwise
    want, got = (json.loads((d / "table2.json").read_text()) for d in (out, fresh))
    for row_want, row_got in zip(want["rows"], got["rows"], strict=True):
        assert row_got["name"] == row_want["name"]
        assert row_got["per_seed"] == row_want["per_seed"]
    record = json.loads((fresh / "reproduce.json").read_text())
    calls = record["invocations"]
    assert calls[-1]["units_run"] == 1 and len(calls) >= 2
    assert record["total_wall_s"] == pytest.approx(sum(c["wall_s"] for c in calls), abs=0.2)
