"""Figures of `msmar reproduce`: learning curves with t bands, 3D trajectories side by side,
curve summaries and atomic PNG saving, checked on the artists against hand computations."""

import numpy as np
import pytest
import scipy.stats
from matplotlib.collections import PolyCollection
from mpl_toolkits.mplot3d.art3d import Line3D, Line3DCollection, Poly3DCollection

from msmar_jax.cli.plotting import EpisodeTrace, ObstacleSet
from msmar_jax.cli.reproduce_plots import (
    BAND_NOTE,
    area_under_curve,
    curve_band,
    curves_figure,
    save,
    steps_to_reach,
    trajectory_figure,
)
from msmar_jax.core.stats import mean_ci

KM = 1e-3
ORANGE = np.array([1.0, 0.50, 0.05, 1.0])  # plotting._draw_3d's recovery colour

# column 3 has one run, column 4 none
RUNS = np.array([
    [1.0, 2.0, 3.0, np.nan, np.nan],
    [2.0, 4.0, 5.0, np.nan, np.nan],
    [4.0, 4.0, 4.0, 7.0, np.nan],
])  # fmt: skip


# ------------------------------------------------------------------ curve_band


@pytest.mark.parametrize("level", [0.95, 0.8])
def test_curve_band_is_student_t_per_column(level):
    mean, lo, hi = curve_band(RUNS, level=level)
    for j in range(3):
        col = RUNS[:, j]
        m, se = col.mean(), col.std(ddof=1) / np.sqrt(3)
        t_lo, t_hi = scipy.stats.t.interval(level, df=2, loc=m, scale=se)
        np.testing.assert_allclose([mean[j], lo[j], hi[j]], [m, t_lo, t_hi], rtol=1e-12)
        np.testing.assert_allclose([mean[j], lo[j], hi[j]], mean_ci(col, level), rtol=1e-12)
    # column 0 by hand: mean 7/3, sd sqrt(7/3), half = t_{0.975, 2} sd / sqrt(3)
    if level == 0.95:
        half = 4.302652729749 * np.sqrt(7 / 3) / np.sqrt(3)
        np.testing.assert_allclose([lo[0], hi[0]], [7 / 3 - half, 7 / 3 + half], rtol=1e-11)
    assert mean[3] == lo[3] == hi[3] == 7.0  # one run: no spread
    assert np.isnan([mean[4], lo[4], hi[4]]).all()  # no run


def test_curve_band_single_run_and_bad_input():
    mean, lo, hi = curve_band(np.array([[1.0, 3.0, np.nan]]))
    np.testing.assert_array_equal(mean[:2], [1.0, 3.0])
    np.testing.assert_array_equal(lo, mean)
    np.testing.assert_array_equal(hi, mean)
    with pytest.raises(ValueError, match="inf"):
        curve_band(np.array([[1.0, np.inf], [1.0, 2.0]]))
    with pytest.raises(ValueError, match=r"\[R, T\]"):
        curve_band(np.ones(4))
    with pytest.raises(ValueError, match="level"):
        curve_band(RUNS, level=1.0)


# ------------------------------------------------------------- curve summaries

X = np.array([0.0, 1.0, 3.0])
SUMMARY_RUNS = np.array([
    [0.0, 2.0, 2.0],
    [1.0, np.nan, 3.0],
    [0.0, 1.0, 1.5],
    [np.nan, 4.0, np.nan],
    [np.nan, np.nan, np.nan],
])  # fmt: skip


def test_area_under_curve_by_hand():
    auc = area_under_curve(X, SUMMARY_RUNS)
    expected = [
        (1 * (0 + 2) / 2 + 2 * (2 + 2) / 2) / 3,  # 5/3
        3 * (1 + 3) / 2 / 3,  # finite points x = 0, 3 only: 2
        (1 * (0 + 1) / 2 + 2 * (1 + 1.5) / 2) / 3,  # 1
        4.0,  # one point: its value
        np.nan,  # no point
    ]
    np.testing.assert_allclose(auc, expected, rtol=1e-12)
    # a run missing its tail is averaged over its own x range, not penalised
    np.testing.assert_allclose(area_under_curve(X, [[2.0, 4.0, np.nan]]), [3.0])
    with pytest.raises(ValueError, match="increasing"):
        area_under_curve([0.0, 2.0, 1.0], SUMMARY_RUNS)


def test_steps_to_reach_by_hand():
    np.testing.assert_array_equal(
        steps_to_reach(X, SUMMARY_RUNS, 2.0), [1.0, 3.0, np.inf, 1.0, np.inf]
    )
    np.testing.assert_array_equal(
        steps_to_reach(X, SUMMARY_RUNS, 0.0), [0.0, 0.0, 0.0, 1.0, np.inf]
    )
    with pytest.raises(ValueError, match="shape"):
        steps_to_reach(X[:2], SUMMARY_RUNS, 1.0)


# ------------------------------------------------------------------ curves_figure


def _panels():
    x = np.array([0.0, 1e4, 2e4, 3e4, 4e4])
    b = np.array([[0.0, 1.0, 1.5, 2.0, np.nan], [0.5, 1.5, 2.5, 2.5, 3.0]])
    return [
        {
            "title": "(a) pursuit reward",
            "xlabel": "env steps per run",
            "ylabel": "episode return [reward units]",
            "series": {
                "msmar": {"x": x, "runs": RUNS},
                "no_attention": {"x": x[:5], "runs": b},
                "single": {"x": x[:3], "runs": np.array([[3.0, 2.0, 1.0]])},
            },
        },
        {
            "title": "(b) discriminator loss",
            "xlabel": "updates per run",
            "ylabel": "MSE loss [-]",
            "series": {"msmar": {"x": x[:4], "runs": np.arange(16.0).reshape(4, 4) ** 0.5}},
            "ylim": (0.0, 5.0),
        },
    ]


def _bands(ax):
    return [c for c in ax.collections if isinstance(c, PolyCollection)]


def test_curves_figure_lines_bands_legends_labels():
    panels = _panels()
    fig = curves_figure(panels, title="Figure 4: ablations")
    axes = fig.axes
    assert len(axes) == 2
    assert [len(ax.get_lines()) for ax in axes] == [3, 1]  # one mean line per series
    assert [len(_bands(ax)) for ax in axes] == [2, 1]  # no band for the single run
    assert [t.get_text() for t in axes[0].get_legend().get_texts()] == [
        "msmar (n=3)",
        "no_attention (n=2)",
        "single (n=1)",
    ]
    assert [t.get_text() for t in axes[1].get_legend().get_texts()] == ["msmar (n=4)"]
    for ax, p in zip(axes, panels, strict=True):
        assert ax.get_xlabel() == p["xlabel"] and ax.get_ylabel() == p["ylabel"]
        assert ax.get_title() == p["title"]
        assert any(g.get_visible() for g in ax.xaxis.get_gridlines())
    assert axes[1].get_ylim() == (0.0, 5.0)
    assert "Figure 4: ablations" in fig.get_suptitle() and BAND_NOTE in fig.get_suptitle()
    # one label keeps one colour across panels
    assert axes[0].get_lines()[0].get_color() == axes[1].get_lines()[0].get_color()
    assert axes[0].get_lines()[0].get_color() != axes[0].get_lines()[1].get_color()


def test_curves_figure_mean_line_and_band_are_curve_band():
    fig = curves_figure(_panels())
    ax = fig.axes[0]
    x = np.array([0.0, 1e4, 2e4, 3e4, 4e4])
    mean, lo, hi = curve_band(RUNS)
    line = ax.get_lines()[0]
    np.testing.assert_array_equal(line.get_xdata(), x)
    np.testing.assert_allclose(line.get_ydata(), mean, equal_nan=True)
    np.testing.assert_allclose(line.get_ydata()[:4], [7 / 3, 10 / 3, 4.0, 7.0])
    band = _bands(ax)[0]
    verts = np.concatenate([p.vertices for p in band.get_paths()])
    for j in range(4):  # the band's edge at each x is (lo, hi); x[4] has no run: no band
        ys = verts[np.isclose(verts[:, 0], x[j]), 1]
        np.testing.assert_allclose([ys.min(), ys.max()], [lo[j], hi[j]], rtol=1e-12)
    assert not np.isclose(verts[:, 0], x[4]).any()
    # the NaN point of no_attention is left out of its mean, not its band's x range
    np.testing.assert_allclose(ax.get_lines()[1].get_ydata(), [0.25, 1.25, 2.0, 2.25, 3.0])


def test_curves_figure_refuses_mismatched_series():
    panels = _panels()
    panels[1]["series"]["msmar"]["x"] = np.arange(3.0)
    with pytest.raises(ValueError, match="discriminator loss.*msmar.*shape"):
        curves_figure(panels)
    with pytest.raises(ValueError, match="missing"):
        curves_figure([{"title": "t", "series": {}}])


# ------------------------------------------------------------- trajectory_figure

T, DT = 20, 0.5


def _obstacles() -> ObstacleSet:
    """A sphere, a ground cylinder, and an inactive sphere slot (must not be drawn)."""
    return ObstacleSet(
        kind=np.array([0, 1, 0]),
        centre=np.array([[2000.0, 4000.0, 5000.0], [-1500.0, 7000.0, 0.0], [0.0, 2000.0, 5000.0]]),
        radius=np.array([500.0, 400.0, 600.0]),
        top=np.array([0.0, 4000.0, 0.0]),
        velocity=np.zeros((3, 2)),
        active=np.array([True, True, False]),
    )


def _trace(kind: str) -> EpisodeTrace:
    """Hand-made episodes of T steps: 'crash' flies into the sphere, 'capture' weaves
    round it (recovery steps 5-9) to the evader, 'timeout' never closes in."""
    s = np.linspace(0.0, 1.0, T)[:, None]
    evader = np.array([0.0, 9000.0, 6000.0]) + s * np.array([500.0, 1000.0, 0.0])
    start = np.array([0.0, 0.0, 5000.0])
    recovery = None
    if kind == "crash":
        pursuer = start + s * (np.array([2000.0, 4000.0, 5000.0]) - start)
        g = np.linspace(-1.0, 1.0, T)
    elif kind == "capture":
        pursuer = start + s * (evader[-1] - [0.0, 200.0, 0.0] - start)
        pursuer[:, 0] -= 1500.0 * np.sin(np.pi * s[:, 0])
        g = np.full(T, -0.5)
        g[6:9] = 0.2
        recovery = np.zeros(T, bool)
        recovery[5:10] = True
    else:
        pursuer = start + s * np.array([-3000.0, 1000.0, 500.0])
        g = np.full(T, -0.8)
    range_m = np.linalg.norm(pursuer - evader, axis=1)
    return EpisodeTrace(pursuer, evader, range_m, g, DT, _obstacles(), recovery=recovery)


def _pursuer_collection(ax) -> Line3DCollection:
    (coll,) = [c for c in ax.collections if isinstance(c, Line3DCollection)]  # no moving obstacle
    return coll


def test_trajectory_figure_two_policies_side_by_side():
    traces = {"pursuit_only": _trace("crash"), "msmar": _trace("capture")}
    assert traces["msmar"].range_m[-1] <= 300.0 < traces["pursuit_only"].range_m[-1]
    fig = trajectory_figure(traces, "Figure 2: spheres_paper, episode 0")
    axes = fig.axes
    assert len(axes) == 2 and all(ax.name == "3d" for ax in axes)
    assert fig.get_suptitle() == "Figure 2: spheres_paper, episode 0"
    assert axes[0].get_title().startswith("pursuit_only\ncrash at 9.5 s")
    assert axes[1].get_title().startswith("msmar\ncapture at 9.5 s")
    assert "danger steps 3/19" in axes[1].get_title()
    assert "recovery steps 5" in axes[1].get_title()
    for ax, tr in zip(axes, traces.values(), strict=True):
        assert (ax.get_xlabel(), ax.get_ylabel(), ax.get_zlabel()) == (
            "x [km]",
            "y [km]",
            "altitude [km]",
        )
        # pursuer: T-1 segments between consecutive positions, in km
        coll = _pursuer_collection(ax)
        p = tr.pursuer * KM
        np.testing.assert_allclose(np.asarray(coll._segments3d), np.stack([p[:-1], p[1:]], 1))
        orange = np.all(np.isclose(coll.get_colors(), ORANGE), axis=1)
        rec = np.zeros(T, bool) if tr.recovery is None else tr.recovery
        np.testing.assert_array_equal(orange, rec[1:])
        # evader: one line, in km
        (evader,) = [ln for ln in ax.get_lines() if isinstance(ln, Line3D)]
        np.testing.assert_allclose(np.stack(evader.get_data_3d(), axis=1), tr.evader * KM)
        # 2 active obstacles x (body + danger zone) + the floor band at 1.5 km (the
        # cylinder's zone reaches z = 0; the ceiling band at 11.5 km is out of range)
        assert sum(isinstance(c, Poly3DCollection) for c in ax.collections) == 5
        # start markers of both aircraft and the end marker
        assert len([c for c in ax.collections if type(c).__name__ == "Path3DCollection"]) == 4
    # equal limits shared by the subplots, holding both episodes
    lims = [np.array([ax.get_xlim3d(), ax.get_ylim3d(), ax.get_zlim3d()]) for ax in axes]
    np.testing.assert_array_equal(lims[0], lims[1])
    pts = np.concatenate([np.concatenate([t.pursuer, t.evader]) for t in traces.values()]) * KM
    assert np.all(pts >= lims[0][:, 0]) and np.all(pts <= lims[0][:, 1])
    np.testing.assert_allclose(axes[0].get_box_aspect() / axes[0].get_box_aspect()[0],
                               np.diff(lims[0], axis=1)[:, 0] / np.diff(lims[0][0]))  # fmt: skip
    labels = [t.get_text() for t in fig.legends[0].get_texts()]
    for want in ("pursuer", "pursuer (recovery policy)", "evader", "obstacle", "crash", "capture"):
        assert want in labels
    assert len(labels) == len(set(labels))


def test_trajectory_figure_timeout_and_refusals():
    fig = trajectory_figure({"pursuit_only": _trace("timeout")}, "one")
    assert fig.axes[0].get_title().startswith("pursuit_only\ntimeout at 9.5 s")
    other = _trace("capture")
    moved = ObstacleSet(**{**other.obstacles.__dict__, "radius": np.array([500.0, 450.0, 600.0])})
    stray = EpisodeTrace(other.pursuer, other.evader, other.range_m, other.g, DT, moved)
    with pytest.raises(ValueError, match="one episode"):
        trajectory_figure({"pursuit_only": _trace("crash"), "msmar": stray}, "t")
    with pytest.raises(ValueError, match="at least one"):
        trajectory_figure({}, "t")


# --------------------------------------------------------------------------- save


def test_save_writes_png_atomically(tmp_path):
    out = tmp_path / "figures" / "nested"
    a = save(curves_figure(_panels()[1:]), out / "curves.png")
    b = save(trajectory_figure({"msmar": _trace("capture")}, "t"), out / "trajectory.png")
    assert (a, b) == (out / "curves.png", out / "trajectory.png")
    for f in (a, b):
        assert f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(p.name for p in out.iterdir()) == ["curves.png", "trajectory.png"]

    before = a.read_bytes()
    fig = curves_figure(_panels()[1:])

    def broken(f, **kw):
        f.write(b"partial")
        raise RuntimeError("disk full")

    fig.savefig = broken
    with pytest.raises(RuntimeError, match="disk full"):
        save(fig, a)
    assert a.read_bytes() == before  # the old file is kept whole, no temp file is left
    assert sorted(p.name for p in out.iterdir()) == ["curves.png", "trajectory.png"]


def test_a_rate_panels_band_is_cut_to_its_bounds():
    """Two runs of a capture rate, (0.0, 0.9) then (0.95, 1.0): the t(1) band at x0 is
    0.45 +- 12.706 * 0.45 (far outside [0, 1]); with bounds (0, 1) its edges are 0 and 1
    (at x1 0.975 +- 12.706 * 0.025 -> [0.657, 1]), the mean line unchanged."""
    runs = np.array([[0.0, 0.95], [0.9, 1.0]])
    panel = {"title": "capture", "xlabel": "env steps [-]", "ylabel": "rate [-]",
             "series": {"m": {"x": [0.0, 1.0], "runs": runs}}, "bounds": (0.0, 1.0)}  # fmt: skip
    ax = curves_figure([panel]).axes[0]
    verts = np.concatenate([p.vertices for p in _bands(ax)[0].get_paths()])
    at0 = verts[np.isclose(verts[:, 0], 0.0), 1]
    at1 = verts[np.isclose(verts[:, 0], 1.0), 1]
    half = scipy.stats.t.ppf(0.975, 1) * 0.025
    np.testing.assert_allclose([at0.min(), at0.max()], [0.0, 1.0])
    np.testing.assert_allclose([at1.min(), at1.max()], [0.975 - half, 1.0])
    np.testing.assert_allclose(ax.get_lines()[0].get_ydata(), [0.45, 0.975])
