"""Plot curves.json of train_eval.py: plot_curves.py CURVES_JSON OUT_PNG."""

import json
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

d = json.load(open(sys.argv[1]))
fig, ax = plt.subplots(1, 2, figsize=(11, 4))
p = [r for r in d["pursuit"] if r["learn"]]
ax[0].plot(
    [r["env_steps"] for r in p], [r["success"] for r in p], label="capture rate (with noise)"
)
ax[0].plot([r["env_steps"] for r in p], [r["crash"] for r in p], label="crash rate")
ax[0].set_title("stage 1: pursuit (flee), mean of 8 seeds")
ax[0].set_xlabel("env steps per run")
ax[0].legend()
r = [x for x in d["recovery"] if x["learn"]]
xs = list(range(len(r)))
ax[1].plot(xs, [x["danger"] for x in r], label="danger-step fraction")
ax[1].plot(xs, [x["switch"] for x in r], label="switch fraction")
ax[1].plot(xs, [x["success"] for x in r], label="capture rate")
ax[1].plot(xs, [x["crash"] for x in r], label="crash rate")
for i in range(1, 4):
    ax[1].axvline(12 * i - 0.5, color="grey", lw=0.5)
ax[1].set_title("stage 3: recovery over curriculum levels 0-3 (mixed)")
ax[1].set_xlabel("chunk (4000 env steps per run)")
ax[1].legend(fontsize=8)
fig.tight_layout()
fig.savefig(sys.argv[2], dpi=80)
