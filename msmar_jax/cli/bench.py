"""`msmar bench`: the command line of every benchmark (env, train, sweep, peers,
scaling). Each benchmark lives in its own module (`bench_env`, `bench_train`,
`bench_sweep`, `bench_peers`, `bench_scaling`); this one parses the flags and runs one.
docs/performance.md says what each measures and how.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys

from msmar_jax.cli import bench_env
from msmar_jax.cli.bench_env import EVADERS, _log
from msmar_jax.xla_setup import DEVICE_FLAG


def _positive_ints(text: str) -> tuple[int, ...]:
    try:
        values = tuple(int(v) for v in text.split(","))
    except ValueError:
        msg = f"{text!r} is not a comma-separated list of ints"
        raise argparse.ArgumentTypeError(msg) from None
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: every batch size must be >= 1")
    return values


def _choices(what: str, allowed: tuple[str, ...]):
    def parse(text: str) -> tuple[str, ...]:
        values = tuple(text.split(","))
        bad = [v for v in values if v not in allowed]
        if bad:
            msg = f"{what} {bad[0]!r} is not one of {', '.join(allowed)}"
            raise argparse.ArgumentTypeError(msg)
        return values

    return parse


def _layouts(text: str) -> tuple[tuple[int, str, int], ...]:
    """`SEEDS:AXIS:DEVICES,...` (e.g. 8:map:2) for `bench train --layouts`."""
    out = []
    for item in text.split(","):
        parts = item.split(":")
        ok = len(parts) == 3 and parts[0].isdigit() and parts[2].isdigit()
        if not ok or parts[1] not in ("map", "vmap") or int(parts[0]) < 1 or int(parts[2]) < 1:
            raise argparse.ArgumentTypeError(
                f"layout {item!r}: want SEEDS:AXIS:DEVICES, AXIS map or vmap, counts >= 1"
            )
        out.append((int(parts[0]), parts[1], int(parts[2])))
    return tuple(out)


def _evaders(text: str) -> tuple[str, ...]:
    values = tuple(text.split(","))
    bad = [v for v in values if v not in EVADERS]
    if bad:
        raise argparse.ArgumentTypeError(f"evader {bad[0]!r} is not one of {', '.join(EVADERS)}")
    return values


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("what", choices=("env", "train", "sweep", "peers", "scaling", "pipeline"),
                        help="which benchmark")  # fmt: skip
    parser.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    parser.add_argument("--xla", type=_choices("XLA setting", ("pinned", "unpinned")),
                        default=("pinned",),
                        help="train: XLA settings to time each cell under, comma-separated: "
                        "pinned (msmar_jax's machine-independent default), unpinned "
                        "(MSMAR_XLA_PIN=0); pinned,unpinned: the pinning's cost",
                        )  # fmt: skip
    parser.add_argument("--quick", action="store_true",
                        help="smoke run: batch 64, short chunks and budgets")  # fmt: skip
    parser.add_argument("--evaders", type=_evaders, default=EVADERS,
                        help="comma-separated subset of flee,advantage,straight")  # fmt: skip
    parser.add_argument("--batches", type=_positive_ints, default=None,
                        help="JAX batch sizes (default 1,256,4096,16384)")  # fmt: skip
    parser.add_argument(
        "--devices",
        type=int,
        default=None,
        help=f"env: split the JAX batch over N host devices ({DEVICE_FLAG}=N, default 1); "
        "peers, scaling: ours' and rejax's sharded cells use N (default 2)",
    )
    parser.add_argument("--repeats", type=int, default=3, help="timed JAX chunks (best kept)")
    parser.add_argument("--loop-budget", type=float, default=2.0,
                        help="seconds per NumPy-loop cell")  # fmt: skip
    parser.add_argument("--vec-budget", type=float, default=2.0,
                        help="seconds per vectorised-NumPy cell (at least one step)")  # fmt: skip
    parser.add_argument("--no-numpy", action="store_true", help="JAX cells only")
    parser.add_argument("--auto-reset", choices=("batch", "env"), default="batch",
                        help="env: fresh starts built only for the finished envs (batch, "
                             "envs.batch_auto_reset_step) or for every env (env, vmapped "
                             "envs.auto_reset_step, what training steps use)")  # fmt: skip
    parser.add_argument("--peers", type=_choices("peer", ("ours", "skrl", "rejax")),
                        default=("ours", "skrl", "rejax"),
                        help="peers: comma-separated subset of ours,skrl,rejax")  # fmt: skip
    parser.add_argument("--shapes", type=_choices("shape", ("small", "authors")),
                        default=("small", "authors"),
                        help="peers: comma-separated subset of small,authors")  # fmt: skip
    parser.add_argument("--scenarios", type=_choices("scenario", ("pursuit", "spheres_paper")),
                        default=("pursuit", "spheres_paper"),
                        help="peers: comma-separated subset of pursuit,spheres_paper")  # fmt: skip
    parser.add_argument("--runs", type=_positive_ints, default=None,
                        help="peers: numbers of runs (default 1,16); scaling: the runs axis "
                             "(default 1,2,4,...,64)")  # fmt: skip
    parser.add_argument("--layouts", type=_layouts, default=None,
                        metavar="SEEDS:AXIS:DEVICES,...",
                        help="train: only these cells, e.g. 8:map:1,8:map:2 (default 1 and 16 "
                             "seeds vmapped, 16 mapped, 16 of both on 2 devices)")  # fmt: skip
    parser.add_argument("--target", choices=("table1", "table2", "figures", "all"),
                        default="all",
                        help="pipeline: the msmar reproduce target to cost")  # fmt: skip
    parser.add_argument("--profile", default="full",
                        help="pipeline: the config's profile whose shapes and budgets are "
                             "costed (default full)")  # fmt: skip
    parser.add_argument("--seeds", type=int, default=8,
                        help="pipeline: seeds per entry (default 8)")  # fmt: skip
    parser.add_argument("--device-counts", type=_positive_ints, default=(1, 2),
                        help="pipeline: host device counts to time each group on "
                             "(default 1,2)")  # fmt: skip
    parser.add_argument("--plot", default=None, metavar="PNG",
                        help="scaling: also draw the curves into this PNG")  # fmt: skip


# ----------------------------------------------------------------------------- setup


# ----------------------------------------------------------------------------- entry


def _with_devices(n: int) -> bool:
    """Ask XLA for n host devices; False when JAX is already initialised without them."""
    from msmar_jax import xla_setup

    xla_setup.host_devices(n)
    if "jax" not in sys.modules:
        return True
    jax = sys.modules["jax"]
    try:
        return len(jax.devices()) >= n
    except RuntimeError:
        return False


def _child_argv(args) -> list[str]:
    """The command line of `args` (to rerun the benchmark in a fresh interpreter)."""
    argv = [args.what, "--evaders", ",".join(args.evaders), "--devices", str(args.devices),
            "--repeats", str(args.repeats), "--loop-budget", str(args.loop_budget),
            "--vec-budget", str(args.vec_budget)]  # fmt: skip
    if args.batches:
        argv += ["--batches", ",".join(map(str, args.batches))]
    argv += ["--auto-reset", args.auto_reset]
    argv += [flag for flag, on in (("--json", args.json), ("--quick", args.quick),
                                   ("--no-numpy", args.no_numpy)) if on]  # fmt: skip
    return argv


def _peers(args) -> int:
    from msmar_jax import peers as peers_
    from msmar_jax.cli import bench_peers

    for peer in args.peers:
        if peer != "ours" and peers_.missing(peer):
            print(f"msmar bench: error: --peers {peer} needs {', '.join(peers_.missing(peer))} "
                  "(install the extra: pip install -e '.[peers]')", file=sys.stderr)  # fmt: skip
            return 2
    runs = args.runs or ((1, 2) if args.quick else bench_peers.RUNS)
    devices = args.devices or 2
    report = bench_peers.bench_peers(args.shapes, args.scenarios, args.peers, runs, devices,
                                     args.quick, log=_log)  # fmt: skip
    if args.json:
        print(json.dumps(report))
    else:
        bench_peers.print_table(report)
    return 0


def _pipeline(args) -> int:
    from msmar_jax import xla_setup
    from msmar_jax.cli import DEFAULT_CONFIG, bench_pipeline

    most = xla_setup.max_devices()
    if max(args.device_counts) > most or args.seeds < 1:
        print(f"msmar bench: error: --device-counts must be 1..{most} (the XLA thread pool's "
              "size) and --seeds >= 1", file=sys.stderr)  # fmt: skip
        return 2
    report = bench_pipeline.bench_pipeline(DEFAULT_CONFIG, args.profile, args.seeds,
                                           args.target, args.device_counts, log=_log)  # fmt: skip
    if args.json:
        print(json.dumps(report))
    else:
        bench_pipeline.print_table(report)
    return 0


def run(args) -> int:
    if args.what == "peers":
        return _peers(args)
    if args.what == "pipeline":
        return _pipeline(args)
    if args.what == "scaling":
        from msmar_jax.cli import bench_scaling

        return bench_scaling.run(args, _log)
    if args.what == "sweep":
        from msmar_jax.cli import bench_sweep

        if args.quick:
            report = bench_sweep.bench_sweep(runs=(1, 2), device_runs=(2,), chunk_steps=10,
                                             log=_log)  # fmt: skip
        else:
            report = bench_sweep.bench_sweep(log=_log)
        if args.json:
            print(json.dumps(report))
        else:
            bench_sweep.print_table(report)
        return 0
    if args.what == "train":
        from msmar_jax.cli import bench_train

        seeds = (1, 2) if args.quick else (1, 16)
        report = bench_train.bench_train(seed_counts=seeds, chunks=1 if args.quick else 3,
                                         xla=args.xla, layouts=args.layouts)  # fmt: skip
        if args.json:
            print(json.dumps(report))
        else:
            bench_train.print_table(report)
        return 0
    args.devices = args.devices or 1
    if args.devices < 1 or args.repeats < 1 or args.loop_budget <= 0 or args.vec_budget <= 0:
        print("msmar bench: error: --devices and --repeats must be >= 1 and the budgets > 0",
              file=sys.stderr)  # fmt: skip
        return 2
    if args.devices > 1 and not _with_devices(args.devices):
        # JAX is already initialised with fewer devices: XLA_FLAGS only act in a new process.
        cmd = [sys.executable, "-m", "msmar_jax", "bench", *_child_argv(args)]
        return subprocess.run(cmd, env=os.environ.copy(), check=False).returncode
    jax, _, _ = bench_env.import_quietly()
    if len(jax.devices()) < args.devices:
        print(f"msmar bench: error: --devices {args.devices} but JAX has {len(jax.devices())} "
              f"(set XLA_FLAGS={DEVICE_FLAG}={args.devices})", file=sys.stderr)  # fmt: skip
        return 2
    bench_env.AUTO_RESET["mode"] = args.auto_reset
    report = bench_env.bench_env(args)
    report["auto_reset"] = args.auto_reset
    if args.json:
        print(json.dumps(report))
    else:
        bench_env.print_table(report)
    return 0
