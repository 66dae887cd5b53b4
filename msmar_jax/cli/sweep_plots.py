"""A sweep's picture (`msmar sweep`): a line plot with 95% interval bands for a 1-D grid,
a heatmap of the chosen metric for a 2-D grid (validation keys, mean over seeds)."""

from __future__ import annotations

import math
import pathlib
import tomllib

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Rectangle

LINE_METRICS = ("reach_avoid_rate", "zero_danger_rate", "success_rate")


def _value(text: str):
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def _axis(values: list[str]) -> tuple[np.ndarray, list[str], bool]:
    """Positions of the grid values: the numbers themselves when all are numbers (log
    spaced when positive and spanning more than a factor 10), else 0, 1, 2, ..."""
    parsed = [_value(v) for v in values]
    numeric = all(isinstance(v, int | float) and not isinstance(v, bool) for v in parsed)
    if numeric:
        return np.asarray(parsed, float), values, True
    return np.arange(len(values), dtype=float), values, False


def line_figure(result: dict, key: str) -> Figure:
    rows = sorted(result["points"], key=lambda r: r["index"])
    x, labels, numeric = _axis([r["overrides"][key] for r in rows])
    order = np.argsort(x)
    fig = Figure(figsize=(6.4, 4.2))
    ax = fig.add_subplot()
    for name in dict.fromkeys((result["metric"], *LINE_METRICS)):
        m = [r["metrics"][name] for r in rows]
        mean = np.asarray([v["mean"] for v in m], float)[order]
        lo = np.asarray([v["ci95"][0] for v in m], float)[order]
        hi = np.asarray([v["ci95"][1] for v in m], float)[order]
        (line,) = ax.plot(x[order], mean, marker="o", label=name)
        ax.fill_between(x[order], lo, hi, color=line.get_color(), alpha=0.2)
    if numeric and np.all(x > 0) and x.max() / x.min() > 10:
        ax.set_xscale("log")
    if not numeric:
        ax.set_xticks(x, labels)
    ax.set_xlabel(key)
    rate = result["metric"] not in ("success_time_s",)
    ax.set_ylabel("rate (fraction of episodes)" if rate else "value")
    ax.set_title(f"{result['method']}: {len(rows)} points x {result['seeds']} seeds "
                 "(validation keys, mean and 95% interval)", fontsize=9)  # fmt: skip
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return fig


def heatmap_figure(result: dict, keys: list[str]) -> Figure:
    a, b = keys
    rows = result["points"]
    va = list(dict.fromkeys(r["overrides"][a] for r in sorted(rows, key=lambda r: r["index"])))
    vb = list(dict.fromkeys(r["overrides"][b] for r in sorted(rows, key=lambda r: r["index"])))
    grid = np.full((len(va), len(vb)), math.nan)
    for r in rows:
        grid[va.index(r["overrides"][a]), vb.index(r["overrides"][b])] = r["metrics"][
            result["metric"]]["mean"]  # fmt: skip
    fig = Figure(figsize=(6.4, 4.8))
    ax = fig.add_subplot()
    im = ax.imshow(grid, origin="lower", cmap="viridis", aspect="auto")
    ax.set_xticks(range(len(vb)), vb)
    ax.set_yticks(range(len(va)), va)
    ax.set_xlabel(b)
    ax.set_ylabel(a)
    for i in range(len(va)):
        for j in range(len(vb)):
            if math.isfinite(grid[i, j]):
                light = grid[i, j] > np.nanmin(grid) + 0.6 * (np.nanmax(grid) - np.nanmin(grid))
                ax.text(j, i, f"{grid[i, j]:.3f}", ha="center", va="center", fontsize=9,
                        color="k" if light else "w")  # fmt: skip
    fig.colorbar(im, ax=ax, label=f"{result['metric']} (mean over {result['seeds']} seeds)")
    best = result["best"]["overrides"]
    cell = Rectangle((vb.index(best[b]) - 0.5, va.index(best[a]) - 0.5), 1, 1, fill=False,
                     edgecolor="red", linewidth=3, label="best (validation)")  # fmt: skip
    ax.add_patch(cell)
    ax.legend(handles=[cell], loc="upper left", bbox_to_anchor=(0, 1.12), fontsize=8,
              frameon=False)  # fmt: skip
    ax.set_title(f"{result['method']}: {result['metric']} on validation keys", fontsize=9)
    return fig


def plot_sweep(result: dict, grid_keys: list[str], out) -> pathlib.Path | None:
    """sweep.png for a 1-D or 2-D grid without random points; None otherwise."""
    random = any(set(r["overrides"]) - set(grid_keys) for r in result["points"])
    if random or len(grid_keys) not in (1, 2):
        return None
    fig = line_figure(result, grid_keys[0]) if len(grid_keys) == 1 else heatmap_figure(
        result, grid_keys)  # fmt: skip
    fig.tight_layout()
    path = pathlib.Path(out) / "sweep.png"
    tmp = path.with_name(".sweep.png.tmp")
    FigureCanvasAgg(fig).print_png(str(tmp))
    tmp.replace(path)
    return path
