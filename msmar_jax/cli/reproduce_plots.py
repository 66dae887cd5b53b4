"""The figures of `msmar reproduce` (paper Figures 2-4): 3D trajectories of one episode
side by side (pursuit only vs MSMAR), and learning curves over seeds with 95% Student-t
bands (the three training stages, the ablations), plus two summaries of a curve.

NumPy + matplotlib only (private ``Figure`` objects, no pyplot state). Curves are arrays
runs [R, T] over x [T] (e.g. env steps per run); NaN marks a run without that point.
"""

from __future__ import annotations

import math
import pathlib

import numpy as np
import scipy.stats
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from msmar_jax.cli.plotting import EpisodeTrace, ObstacleSet, _draw_3d, _outcome, save_png

__all__ = [
    "BAND_NOTE",
    "area_under_curve",
    "curve_band",
    "curves_figure",
    "save",
    "steps_to_reach",
    "trajectory_figure",
]

BAND_NOTE = "mean and 95% t band over seeds"
_OUTCOME = {"captured": "capture", "crashed": "crash", "not captured": "timeout"}
_KM = 1e-3


def _runs(runs, what: str) -> np.ndarray:
    """runs [R, T] (finite or NaN) as float64, shape-checked."""
    runs = np.asarray(runs, dtype=np.float64)
    if runs.ndim != 2 or runs.shape[0] < 1:
        raise ValueError(f"{what}: runs must have shape [R, T] with R >= 1, got {runs.shape}")
    if np.isinf(runs).any():
        raise ValueError(f"{what}: runs must be finite or NaN (a missing point), got inf")
    return runs


def _curves(x, runs, what: str) -> tuple[np.ndarray, np.ndarray]:
    """x [T] (finite) and runs [R, T] (finite or NaN) as float64, shape-checked."""
    runs = _runs(runs, what)
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 1 or x.shape[0] != runs.shape[1]:
        raise ValueError(f"{what}: x must have shape [{runs.shape[1]}] (runs' T), got {x.shape}")
    if not np.isfinite(x).all():
        raise ValueError(f"{what}: x must be finite")
    return x, runs


def _increasing(x: np.ndarray, what: str) -> None:
    if np.any(np.diff(x) <= 0):
        raise ValueError(f"{what}: x must be strictly increasing")


def curve_band(runs, level: float = 0.95) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean over runs [R, T] per column and its two-sided Student-t band at `level`.

    Per column, NaN entries are left out and n counts the rest: mean +- t_{(1+level)/2,
    n-1} sd / sqrt(n) (sd with ddof=1) as in core.stats.mean_ci; n = 1 gives
    lo = hi = mean; n = 0 gives NaN. Returns (mean, lo, hi), each [T].
    """
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level}")
    runs = _runs(runs, "curve_band")
    have = ~np.isnan(runs)
    n = have.sum(axis=0)
    filled = np.where(have, runs, 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(n > 0, filled.sum(axis=0) / n, np.nan)
        dev = np.where(have, runs - mean, 0.0)
        sem = np.sqrt((dev**2).sum(axis=0) / (n - 1) / n)
    t = scipy.stats.t.ppf(0.5 + level / 2.0, df=np.maximum(n - 1, 1))
    half = np.where(n >= 2, t * sem, 0.0)
    return mean, mean - half, mean + half


def area_under_curve(x, runs) -> np.ndarray:
    """Each run's mean level over training [R]: its trapezoidal area under the curve over
    its own finite points, divided by their x range. One finite point gives that value,
    none gives NaN. x [T] strictly increasing; runs [R, T]."""
    x, runs = _curves(x, runs, "area_under_curve")
    _increasing(x, "area_under_curve")
    out = np.full(runs.shape[0], np.nan)
    for r, y in enumerate(runs):
        ok = ~np.isnan(y)
        xs, ys = x[ok], y[ok]
        if xs.size == 1:
            out[r] = ys[0]
        elif xs.size > 1:
            out[r] = np.sum(np.diff(xs) * (ys[1:] + ys[:-1]) / 2.0) / (xs[-1] - xs[0])
    return out


def steps_to_reach(x, runs, level: float) -> np.ndarray:
    """Per run [R], the first x at which its curve is >= level (np.inf where never;
    NaN points never count). x [T] strictly increasing; runs [R, T]."""
    x, runs = _curves(x, runs, "steps_to_reach")
    _increasing(x, "steps_to_reach")
    with np.errstate(invalid="ignore"):
        hit = runs >= level
    first = np.argmax(hit, axis=1)
    return np.where(hit.any(axis=1), x[first], np.inf)


def _series_colours(panels: list[dict]) -> dict[str, str]:
    """One colour per series label across all panels, in order of first appearance."""
    labels = list(dict.fromkeys(label for p in panels for label in p["series"]))
    return {label: f"C{i % 10}" for i, label in enumerate(labels)}


def curves_figure(panels: list[dict], title: str | None = None) -> Figure:
    """Learning curves, one subplot per panel (up to 3 in a row, 4 as 2 x 2).

    panel: {"title": str, "xlabel": str, "ylabel": str (both with units), "series":
    {label: {"x": [T], "runs": [R, T], optional "color"}}, optional "ylim": (lo, hi),
    optional "bounds": (lo, hi)}. Each series: its mean line (legend "label (n=R)", R the
    runs with any finite point) and, when R >= 2, a translucent 95% t band (`curve_band`),
    cut to "bounds" where given (a rate's band stays in (0, 1): the cut only removes
    impossible values). A series label keeps one colour across panels unless "color" is
    given.
    """
    if not panels:
        raise ValueError("curves_figure needs at least one panel")
    for k, p in enumerate(panels):
        missing = {"title", "xlabel", "ylabel", "series"} - set(p)
        if missing:
            raise ValueError(f"panel {k}: missing key(s) {sorted(missing)}")
        if not p["series"]:
            raise ValueError(f"panel {k} ({p['title']!r}): no series")
    n = len(panels)
    ncols = 2 if n == 4 else min(n, 3)
    nrows = math.ceil(n / ncols)
    fig = Figure(figsize=(5.2 * ncols, 3.9 * nrows + 0.5), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    colours = _series_colours(panels)
    for k, p in enumerate(panels):
        ax = fig.add_subplot(nrows, ncols, k + 1)
        for label, s in p["series"].items():
            x, runs = _curves(s["x"], s["runs"], f"panel {p['title']!r}, series {label!r}")
            r = int((~np.isnan(runs)).any(axis=1).sum())
            mean, lo, hi = curve_band(runs)
            if "bounds" in p:
                lo, hi = np.clip(lo, *p["bounds"]), np.clip(hi, *p["bounds"])
            colour = s.get("color", colours[label])
            ax.plot(x, mean, color=colour, linewidth=1.6, label=f"{label} (n={r})")
            if r >= 2:
                ax.fill_between(x, lo, hi, color=colour, alpha=0.2, linewidth=0)
        if "ylim" in p:
            ax.set_ylim(*p["ylim"])
        ax.set_title(p["title"], fontsize=10)
        ax.set_xlabel(p["xlabel"])
        ax.set_ylabel(p["ylabel"])
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"{title}\n({BAND_NOTE})" if title else f"({BAND_NOTE})", fontsize=11)
    return fig


def _same_obstacles(a: ObstacleSet, b: ObstacleSet) -> bool:
    fields = ("kind", "centre", "radius", "top", "velocity", "active")
    return all(np.array_equal(getattr(a, f), getattr(b, f)) for f in fields)


def _trace_summary(label: str, trace: EpisodeTrace) -> str:
    """Subplot title: label, outcome (capture / crash / timeout) and its time [s], counts."""
    t_len = trace.pursuer.shape[0]
    outcome = _OUTCOME[_outcome(trace)[0]]
    parts = [f"{outcome} at {(t_len - 1) * trace.dt:.1f} s",
             f"danger steps {int((trace.g[1:] > 0).sum())}/{t_len - 1}"]  # fmt: skip
    if trace.recovery is not None:
        parts.append(f"recovery steps {int(trace.recovery[1:].sum())}")
    return f"{label}\n" + "  ·  ".join(parts)


def trajectory_figure(
    traces: dict[str, EpisodeTrace],
    title: str,
    d_safe: float = 1000.0,
    *,
    z_floor: float = 1000.0,
    z_ceiling: float = 12000.0,
    h_alt: float = 500.0,
) -> Figure:
    """One 3D subplot per label, side by side, of one episode (same key, so the same
    obstacles at t = 0) under each policy: pursuer (orange where the recovery policy
    acted), evader, starts, the end marker, active obstacles and their d_safe [m] danger
    zones (plotting._draw_3d), in [km] on limits shared by all subplots. The limits
    z_floor, z_ceiling, h_alt [m] place the altitude bands (plotting.env_limits).
    """
    if not traces:
        raise ValueError("trajectory_figure needs at least one trace")
    items = list(traces.items())
    for label, tr in items:
        if not isinstance(tr, EpisodeTrace):
            raise ValueError(f"traces[{label!r}] must be an EpisodeTrace, got {type(tr).__name__}")
        if not _same_obstacles(tr.obstacles, items[0][1].obstacles):
            raise ValueError(
                f"traces[{label!r}] has other obstacles than traces[{items[0][0]!r}]: "
                "the traces must be of one episode (same key)"
            )
    n = len(items)
    fig = Figure(figsize=(6.4 * n, 7.0), dpi=100)
    FigureCanvasAgg(fig)
    fig.subplots_adjust(left=0.0, right=1.0, bottom=0.1, top=0.86, wspace=0.0)
    axes, handles = [], {}
    for k, (label, tr) in enumerate(items):
        ax = fig.add_subplot(1, n, k + 1, projection="3d")
        for h in _draw_3d(ax, tr, d_safe, z_floor, z_ceiling, h_alt):
            handles.setdefault(h.get_label(), h)
        ax.set_title(_trace_summary(label, tr), fontsize=10)
        ax.set_xlabel("x [km]", labelpad=6)
        ax.set_ylabel("y [km]", labelpad=6)
        ax.set_zlabel("altitude [km]", labelpad=4)
        axes.append(ax)
    lims = np.array([[ax.get_xlim3d(), ax.get_ylim3d(), ax.get_zlim3d()] for ax in axes])
    lo, hi = lims[:, :, 0].min(axis=0), lims[:, :, 1].max(axis=0)
    for ax in axes:  # the union of the subplots' equal-scale boxes, on one scale
        ax.set_xlim3d(lo[0], hi[0])
        ax.set_ylim3d(lo[1], hi[1])
        ax.set_zlim3d(lo[2], hi[2])
        ax.set_box_aspect(tuple(hi - lo), zoom=1.0)
    fig.legend(handles=list(handles.values()), loc="lower center", ncol=min(len(handles), 5),
               fontsize=8, framealpha=0.85)  # fmt: skip
    fig.suptitle(title, fontsize=12)
    return fig


def save(fig: Figure, path) -> pathlib.Path:
    """Write fig as a PNG to path atomically (`plotting.save_png`); return the path."""
    return save_png(fig, path)
