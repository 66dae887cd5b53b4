"""Training curves of a run directory (its metrics.jsonl): stage-1 capture and crash
rates, stage-3 danger, switch, capture and crash rates over the curriculum levels.

    python experiments/plot_curves.py runs/full2 [OUT_PNG]   (default RUN_DIR/curves.png)
"""

import json
import pathlib
import sys

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure


def main(argv) -> int:
    if not 1 <= len(argv) <= 2:
        print(__doc__.strip().splitlines()[-1], file=sys.stderr)
        return 2
    run = pathlib.Path(argv[0])
    out = pathlib.Path(argv[1]) if len(argv) == 2 else run / "curves.png"
    try:
        rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    except (OSError, ValueError) as exc:
        print(f"plot_curves: error: {run / 'metrics.jsonl'}: {exc}", file=sys.stderr)
        return 2
    fig = Figure(figsize=(11, 4))
    FigureCanvasAgg(fig)
    ax = fig.subplots(1, 2)
    p = [r for r in rows if r["stage"] == "pursuit" and r["learn"]]
    steps = [r["env_steps"] for r in p]
    ax[0].plot(steps, [r["success"] for r in p], label="capture rate (with noise)")
    ax[0].plot(steps, [r["crash"] for r in p], label="crash rate")
    ax[0].set_title("stage 1: pursuit, mean over seeds")
    ax[0].set_xlabel("env steps per run")
    ax[0].legend()
    r = [x for x in rows if x["stage"] == "recovery" and x["learn"]]
    xs = [x["env_steps"] for x in r]
    for key, label in (("danger", "danger-step fraction"), ("switch_fraction", "switch fraction"),
                       ("success", "capture rate"), ("crash", "crash rate")):  # fmt: skip
        ax[1].plot(xs, [x[key] for x in r], label=label)
    for a, b in zip(r, r[1:], strict=False):
        if a["level"] != b["level"]:
            ax[1].axvline(b["env_steps"], color="grey", lw=0.5)
    ax[1].set_title("stage 3: recovery over the curriculum levels")
    ax[1].set_xlabel("env steps per run")
    ax[1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=80)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
