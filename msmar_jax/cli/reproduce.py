"""`msmar reproduce {table1,table2,figures,all} [CONFIG] [--seeds N] [--profile quick|full]
[--out DIR] [--engine local|ray] [--address ADDR] [--set KEY=VALUE ...] [--devices N]`:
train every run the paper's tables and figures need (shared stages, grouped compiles:
`runs.reproduce`; sharded over every device by default), evaluate them on the shared
held-out test keys, and write table1/table2 (.md/.csv/.json), fig2_*/fig3_training/
fig4_ablation/fig5_baselines (.png), claims.md/.json (the paper's claims judged on the tables built
so far: `runs.reproduce_claims`) and reproduce.json into --out. Re-running the same
command skips finished runs and resumes unfinished ones."""

from __future__ import annotations

import argparse
import pathlib
import sys

from msmar_jax.cli import DEFAULT_CONFIG, add_engine_options, add_job_options, int_in, use_devices


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from msmar_jax.runs.reproduce import TARGETS

    parser.add_argument("target", choices=TARGETS, help="what to reproduce")
    parser.add_argument("config", type=pathlib.Path, nargs="?", default=DEFAULT_CONFIG,
                        help="TOML config of every entry (default "
                        "experiments/configs/msmar.toml)")  # fmt: skip
    parser.add_argument("--profile", default=None, help="a [profiles.NAME] table: quick, full")
    parser.add_argument("--seeds", type=int_in(1, 4097), default=None,
                        help="seeds per entry (default the profile's seeds)")  # fmt: skip
    add_engine_options(parser)
    add_job_options(parser, ("runs/reproduce", "output folder; rerun: resume"),
                    "override a config key for every entry", "each unit's runs")  # fmt: skip


def run(args) -> int:
    devices = use_devices(args.devices)
    from msmar_jax.runs import engines, reproduce, run_io

    if not args.config.is_file():
        raise ValueError(f"{args.config}: no such config file")
    rep = reproduce.Reproduction(args.config, args.profile, args.seeds, args.out, args.set,
                                 progress=not args.quiet, devices=devices)  # fmt: skip
    rep.command = " ".join(["msmar", *sys.argv[1:]])
    with run_io.RunLock(rep.out):
        engine = engines.make(args.engine, args.address, progress=not args.quiet)
        try:
            record = rep.run(args.target, engine)
        finally:
            engine.close()
        if args.target in ("figures", "all"):
            from msmar_jax.cli import reproduce_figures

            figs = reproduce_figures.write_all(rep)
            record["files"] += [p.name for p in figs["files"]]
            record["learning_speed"] = figs["learning_speed"]
            record["fig2_episodes"] = figs["fig2_episodes"]
            rep.save()
        from msmar_jax.runs import reproduce_claims

        judged = reproduce_claims.judge(reproduce_claims.load(rep.out))
        record["files"] += [p.name for p in reproduce_claims.write(rep.out, judged)]
        rep.save()
    for name in record["files"]:
        if name.endswith(".md"):
            print((rep.out / name).read_text())
    print(f"wrote {', '.join(record['files'])} and {reproduce.RECORD} into {rep.out} "
          f"({record['wall_s']:.0f} s)", file=sys.stderr)  # fmt: skip
    return 0
