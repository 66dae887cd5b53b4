"""What a reproduction would cost at another profile and seed count, from a finished one.

    python experiments/reproduce_cost.py runs/reproduce [--profile full] [--seeds 8]

Reads the units of a `msmar reproduce` folder (each chunk's measured wall time in its
metrics rows, compile times in unit.json), takes each stage's time per chunk and run
(the median over its learning chunks; warm-up chunks separately), and multiplies by the
chunk counts of the target profile (same shapes: the quick and full profiles differ in
chunk counts and seeds only), plus each group's compile time once. Prints one line per
trained stage variant and the total, in seconds. A projection from measured chunk
times, not a run: it says what the 8-seed full reproduction needs on this machine.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import statistics
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from msmar_jax import methods  # noqa: E402
from msmar_jax.runs import config, reproduce  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("folder", type=pathlib.Path)
    ap.add_argument(
        "--config", type=pathlib.Path, default=pathlib.Path("experiments/configs/msmar.toml")
    )
    ap.add_argument("--profile", default="full")
    ap.add_argument("--seeds", type=int, default=8)
    args = ap.parse_args()
    total, lines = 0.0, []
    for f in sorted((args.folder / "units").glob("*/unit.json")):
        unit = json.loads(f.read_text())
        rows = [json.loads(x) for x in (f.parent / "metrics.jsonl").read_text().splitlines()]
        runs = len(unit["runs"])
        cfg = config.load(f.parent / "config.toml")
        stage = methods.get(cfg.method).stage(unit["stage"])
        mine = [r for r in rows if r["stage"] == unit["stage"]]
        learn = [r["wall_s"] / runs for r in mine if r["learn"]]
        warm = [r["wall_s"] / runs for r in mine if not r["learn"]]
        compile_s = sum(unit["compile_s"].values())
        base = config.load(args.config, args.profile)
        target = config.load(args.config, args.profile, [f"method={cfg.method}", *_sets(cfg, base)])
        blocks = stage.blocks(target)
        n_learn = sum(b.chunks for b in blocks if b.learn)
        n_warm = sum(b.chunks for b in blocks if not b.learn)
        per_learn = statistics.median(learn[1:] or learn) if learn else 0.0
        per_warm = statistics.median(warm[1:] or warm) if warm else 0.0
        run_s = n_learn * per_learn + n_warm * per_warm
        cost = args.seeds * run_s + compile_s
        total += cost
        lines.append(
            f"{unit['stage']:>16} {cfg.method:>16} {_variant(cfg):<28} {per_learn:7.2f} s/chunk "
            f"{n_learn + n_warm:4d} chunks {run_s:8.0f} s/run compile {compile_s:5.0f} s "
            f"-> {cost:8.0f} s"
        )
    print("\n".join(lines))
    print(f"total for {args.seeds} seeds at profile {args.profile}: {total:,.0f} s "
          f"({total / 3600:.1f} h), evaluation not included")  # fmt: skip
    return 0


def _sets(cfg, base) -> list[str]:
    """The entry's overrides that shape the stages (encoder, horizon, the curriculum)."""
    out = [f"recovery.ddpg.encoder={cfg.recovery.ddpg.encoder}", f"disc.n_heads={cfg.disc.n_heads}"]
    if len(cfg.levels) == 1:  # the no-curriculum entry, at the target's budget
        out += list(reproduce.entries(base)["no_curriculum"].sets)
    return out


def _variant(cfg) -> str:
    return f"{cfg.recovery.ddpg.encoder} n={cfg.disc.n_heads} levels={list(cfg.levels)}"


if __name__ == "__main__":
    sys.exit(main())
