"""The sweep's planning pieces (no training): grid and space parsing, reproducible random
points, which runs share a stage's training (identity) and a compiled call (signature),
the memory planner's slices, the intervals of rates (against scipy), the report's
files and figures."""

from __future__ import annotations

import math
import tomllib

import numpy as np
import pytest
import scipy.stats
from test_train_cli import TINY

from msmar_jax import methods
from msmar_jax.cli import sweep_plots
from msmar_jax.core import stats
from msmar_jax.runs import config, sweep, sweep_points, sweep_report, sweep_store
from msmar_jax.runs.config import ConfigError

METHOD = methods.get("msmar")


def _cfg(*sets):
    return config.resolve(tomllib.loads(TINY), "tiny", None, list(sets))


def test_grid_values_split_at_top_level_commas():
    got = sweep_points.parse_grid("recovery.bc_weight=0,0.4")
    assert got == ("recovery.bc_weight", ["0", "0.4"])
    key, values = sweep_points.parse_grid('pursuit.actor_hidden=[64, 64],[128],"a,b"')
    assert (key, values) == ("pursuit.actor_hidden", ["[64, 64]", "[128]", '"a,b"'])


@pytest.mark.parametrize("text, needle", [
    ("recovery.bc_weight", "expected KEY=..."),
    ("=1,2", "expected KEY=..."),
    ("a..b=1", "expected KEY=..."),
    ("seeds=1,2", "cannot be swept"),
    ("x=1,,2", "no empty value"),
    ("x=1,1", "repeated"),
])  # fmt: skip
def test_bad_grids_are_config_errors(text, needle):
    with pytest.raises(ConfigError, match=needle):
        sweep_points.parse_grid(text)


@pytest.mark.parametrize("text, needle", [
    ("disc.lr=exp:1:2", "expected KEY=log"),
    ("disc.lr=log:0:1", "0 < LO"),
    ("disc.lr=lin:2:1", "LO < HI"),
    ("disc.lr=lin:1", "two numbers"),
    ("disc.lr=lin:nan:1", "finite"),
    ("disc.encoder=choice:", "no empty choice"),
])  # fmt: skip
def test_bad_spaces_are_config_errors(text, needle):
    with pytest.raises(ConfigError, match=needle):
        sweep_points.parse_space(text)


def test_random_points_are_reproducible_and_inside_the_space():
    texts = ("disc.lr=log:1e-4:1e-2", "switch.epsilon=lin:-0.5:0", "disc.encoder=choice:none,mlp")
    spaces = [sweep_points.parse_space(t) for t in texts]
    a = sweep_points.grid_points([("recovery.bc_weight", ["0", "0.4"])], spaces, 5, sample_seed=3)
    assert a == sweep_points.grid_points([("recovery.bc_weight", ["0", "0.4"])], spaces, 5, 3)
    assert a != sweep_points.grid_points([("recovery.bc_weight", ["0", "0.4"])], spaces, 5, 4)
    assert len(a) == 10 and [p[0] for p in a] == [("recovery.bc_weight", "0")] * 5 + [
        ("recovery.bc_weight", "0.4")] * 5  # fmt: skip
    for p in a:
        d = dict(p)
        assert 1e-4 <= float(d["disc.lr"]) <= 1e-2
        assert -0.5 <= float(d["switch.epsilon"]) <= 0
        assert d["disc.encoder"] in ("none", "mlp")
    # the same draws whatever the grid: each grid point gets the same random points
    assert [p[1:] for p in a[:5]] == [p[1:] for p in a[5:]]


def test_a_grid_product_in_order_and_duplicate_keys_refused():
    pts = sweep_points.grid_points([("a", ["1", "2"]), ("b", ["x", "y", "z"])], [], 0)
    assert pts == [
        (("a", "1"), ("b", "x")),
        (("a", "1"), ("b", "y")),
        (("a", "1"), ("b", "z")),
        (("a", "2"), ("b", "x")),
        (("a", "2"), ("b", "y")),
        (("a", "2"), ("b", "z")),
    ]
    with pytest.raises(ConfigError, match="given twice"):
        sweep_points.grid_points([("a", ["1"]), ("a", ["2"])], [], 0)
    with pytest.raises(ConfigError, match="needs --random"):
        sweep_points.grid_points([], [sweep_points.parse_space("a=lin:0:1")], 0)


def test_stage_sharing_follows_the_keys_each_stage_depends_on():
    base = _cfg()
    eps = _cfg("switch.epsilon=0.3")
    n1 = _cfg("disc.n_heads=1")
    lr = _cfg("pursuit_hyper.actor_lr=1e-3")
    ids = {name: [sweep_store.identity(METHOD, c, 0, i) for i in range(3)]
           for name, c in (("base", base), ("eps", eps), ("n1", n1), ("lr", lr))}  # fmt: skip
    # an epsilon grid shares stages 1 and 2, retrains stage 3 (it trains inside the switch)
    assert ids["eps"][:2] == ids["base"][:2] and ids["eps"][2] != ids["base"][2]
    # a discriminator-horizon grid shares stage 1 only
    assert ids["n1"][0] == ids["base"][0] and ids["n1"][1] != ids["base"][1]
    # a stage-1 learning rate changes every stage's training, but no compiled call
    assert all(a != b for a, b in zip(ids["lr"], ids["base"], strict=True))
    assert [sweep_store.signature(METHOD, lr, i) for i in range(3)] == [
        sweep_store.signature(METHOD, base, i) for i in range(3)]  # fmt: skip
    # another seed: another training, the same compiled call
    assert sweep_store.identity(METHOD, base, 1, 0) != ids["base"][0]
    # under "map" a seed's training does not depend on how many seeds share the call
    # (a run alone vs in a group: tests/test_runs_axis.py); under "vmap" it may
    wide = _cfg("seeds=5")
    assert [sweep_store.identity(METHOD, wide, 0, i) for i in range(3)] == ids["base"]
    vm, vm_wide = _cfg("runs_axis=vmap"), _cfg("runs_axis=vmap", "seeds=5")
    assert sweep_store.identity(METHOD, vm, 0, 0) != sweep_store.identity(METHOD, vm_wide, 0, 0)


def test_static_keys_and_static_facts_split_groups():
    base = _cfg()
    wide = _cfg("recovery.ddpg.actor_hidden=[32]")
    bc = _cfg("recovery.bc_weight=0.4")
    bc2 = _cfg("recovery.bc_weight=0.8")
    sig = lambda c, i: sweep_store.signature(METHOD, c, i)  # noqa: E731
    assert sig(wide, 1) == sig(base, 1) and sig(wide, 2) != sig(base, 2)
    # bc on / off is static (the loss has the term or not); its weight is traced
    assert sig(bc, 2) != sig(base, 2) and sig(bc, 2) == sig(bc2, 2)
    # the evaluation does not care whether training cloned the shield
    assert sweep_store.signature(METHOD, bc) == sweep_store.signature(METHOD, base)
    assert sweep_store.signature(METHOD, wide) != sweep_store.signature(METHOD, base)


def test_memory_slices_fit_the_limit_and_the_devices():
    assert sweep.memory_slices(8, 10, 1000, 1, "x") == [8]
    assert sweep.memory_slices(8, 10, 35, 1, "x") == [3, 3, 2]
    assert sweep.memory_slices(8, 10, 35, 2, "x") == [2, 2, 2, 2]  # multiples of 2 devices
    assert sweep.memory_slices(5, 10, 45, 2, "x") == [4, 1]
    assert sweep.memory_slices(1, 10, 10, 4, "x") == [1]
    with pytest.raises(ConfigError, match="stage recovery: one run needs .* more than the memory"):
        sweep.memory_slices(4, 2**30, 2**29, 1, "stage recovery")


def test_point_errors_name_the_key_and_the_point(tmp_path):
    path = tmp_path / "tiny.toml"
    path.write_text(TINY)
    with pytest.raises(ConfigError, match="recovery.bc_wieght.*did you mean 'bc_weight'.*point 0"):
        sweep_points.resolve_points(path, None, [], [(("recovery.bc_wieght", "0"),)], 2)
    with pytest.raises(ConfigError, match="disc.lr=2.0.*point 1"):
        sweep_points.resolve_points(
            path, None, [], [(("disc.lr", "1e-3"),), (("disc.lr", "2.0"),)], 2
        )
    pts = sweep_points.resolve_points(path, None, [], [(("disc.lr", "1e-3"),)], 3)
    assert pts[0].cfg.seeds == 3 and pts[0].cfg.disc.lr == 1e-3


def test_a_sweep_planned_before_a_neutral_option_existed_resumes(tmp_path, monkeypatch):
    """--resume checks the points' configs under the store's rule: a key added later at
    its neutral value (sweep_store.NEUTRAL) leaves the plan as it was, another value not."""
    path = tmp_path / "tiny.toml"
    path.write_text(TINY)

    def planned(*overrides):
        pts = sweep_points.resolve_points(path, None, ["method=negative_reward"],
                                          [tuple(overrides)], 2)  # fmt: skip
        return sweep.Sweep(tmp_path / "out", pts, sweep.SweepOptions(seeds=2, devices=1))

    (tmp_path / "out").mkdir()
    real = config.to_dict

    def before_the_option(cfg):  # the code before baseline.anchor_weight existed
        d = real(cfg)  # (to_dict recurses through this hook: only the top level has it)
        d.get("baseline", {}).pop("anchor_weight", None)
        return d

    with monkeypatch.context() as m:
        m.setattr(config, "to_dict", before_the_option)
        planned(("disc.lr", "1e-3")).check_plan(resume=False)
    planned(("disc.lr", "1e-3")).check_plan(resume=True)  # today's code: the same sweep
    for other in [("disc.lr", "2e-3")], [("disc.lr", "1e-3"), ("baseline.anchor_weight", "0.5")]:
        with pytest.raises(ConfigError, match="--resume with other points"):
            planned(*other).check_plan(resume=True)


# -------------------------------------------------------------- intervals of rates


def test_wilson_interval_matches_scipy():
    for k, n in ((0, 8), (3, 8), (8, 8), (37, 512), (500, 512)):
        want = scipy.stats.binomtest(k, n).proportion_ci(0.95, method="wilson")
        lo, hi = stats.wilson_ci(k, n)
        assert lo == pytest.approx(want.low, abs=1e-12) and hi == pytest.approx(
            want.high, abs=1e-12
        )


def test_bootstrap_interval_matches_scipy_and_stays_inside_the_values():
    x = np.asarray([0.55, 0.62, 0.71, 0.48, 0.90, 0.66, 0.59, 0.73])
    lo, hi = stats.bootstrap_ci(x)
    ref = scipy.stats.bootstrap(
        (x,),
        np.mean,
        method="percentile",
        n_resamples=20_000,
        random_state=np.random.default_rng(1),
    ).confidence_interval
    assert lo == pytest.approx(ref.low, abs=0.01) and hi == pytest.approx(ref.high, abs=0.01)
    assert x.min() <= lo < x.mean() < hi <= x.max()


def test_rate_intervals_stay_in_the_unit_interval():
    few = stats.rate_ci([1.0, 0.98], episodes=128)  # a t interval would exceed 1
    assert few.method.startswith("Wilson") and 0 <= few.lo <= few.mean <= few.hi <= 1
    t = stats.mean_ci([1.0, 0.9])
    assert t.hi > 1  # the interval this replaces
    many = stats.rate_ci([0.0, 0.0, 0.0, 0.0, 0.25])
    assert many.method.startswith("percentile bootstrap") and many.lo == 0.0 and many.hi <= 0.25
    with pytest.raises(ValueError, match="rates in"):
        stats.rate_ci([1.2, 0.5], episodes=8)


# ------------------------------------------------------------------- the report


def _result():
    def metrics(ra):
        m = {n: {"mean": 0.5, "ci95": [0.4, 0.6], "interval": "x"} for n in sweep_report_metrics()}
        m["reach_avoid_rate"] = {"mean": ra, "ci95": [max(0, ra - 0.1), min(1, ra + 0.1)],
                                 "interval": "x"}  # fmt: skip
        return m

    values = {(a, b): 0.1 * (i + 1) for i, (a, b) in enumerate(
        [(a, b) for a in ("-0.2", "0.0") for b in ("0", "0.4", "1")])}  # fmt: skip
    points = [{"index": i, "label": f"e={a}, b={b}", "overrides": {"e": a, "b": b},
               "metrics": metrics(v), "per_seed": [], "best": i == 5}
              for i, ((a, b), v) in enumerate(values.items())]  # fmt: skip
    return {"method": "msmar", "seeds": 2, "metric": "reach_avoid_rate",
            "direction": "higher is better", "points": points[::-1],
            "best": {"index": 5, "label": "e=0.0, b=1", "overrides": {"e": "0.0", "b": "1"},
                     "test": {"metrics": metrics(0.55), "per_seed": [], "episodes": 4}},
            "stages": {"pursuit": {"runs": 12, "trainings": 2, "shared": True}},
            "units": [], "wall_s": 1.0, "devices": 1}  # fmt: skip


def sweep_report_metrics():
    from msmar_jax.runs.evaluate_stats import METRICS

    return METRICS


def test_table_files_hold_every_point_sorted_with_the_best_marked():
    r = _result()
    md = sweep_report.markdown(r)
    lines = [line for line in md.splitlines() if line.startswith("| ") and "(best)" in line]
    assert lines == [lines[0]] and "**e=0.0, b=1** (best)" in lines[0]
    assert "0.600 [0.500, 0.700]" in lines[0]
    csv_rows = sweep_report.csv_text(r).splitlines()
    assert len(csv_rows) == 7 and csv_rows[0].startswith("rank,index,best,e,b,success_rate")
    assert "- pursuit: 2 trainings for 12 runs (shared)" in md


def test_best_point_is_chosen_by_the_metric_and_its_direction():
    pts = [sweep_points.Point(i, (), None) for i in range(3)]
    per = {0: [{"crash_rate": 0.2, "success_time_s": math.nan}],
           1: [{"crash_rate": 0.1, "success_time_s": 30.0}],
           2: [{"crash_rate": 0.1, "success_time_s": 20.0}]}  # fmt: skip
    assert sweep_report.best_point(pts, per, "crash_rate") == 1  # lower; ties: earlier
    assert sweep_report.best_point(pts, per, "success_time_s") == 2  # NaN (no success) worst


def test_plots_draw_one_band_per_metric_and_a_cell_per_point():
    r = _result()
    fig = sweep_plots.heatmap_figure(r, ["e", "b"])
    ax = fig.axes[0]
    (image,) = ax.get_images()
    assert image.get_array().shape == (2, 3)
    assert float(image.get_array()[1, 2]) == pytest.approx(0.6)  # e=0.0, b=1
    assert len(ax.texts) == 6
    one = dict(r, points=[p for p in r["points"] if p["overrides"]["b"] == "0"])
    fig = sweep_plots.line_figure(one, "e")
    ax = fig.axes[0]
    assert len(ax.lines) == 3 and len(ax.collections) == 3  # reach-avoid, zero-danger, success
    assert ax.get_xlabel() == "e" and "rate" in ax.get_ylabel()
