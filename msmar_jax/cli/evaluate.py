"""`msmar evaluate RUN_DIR [--episodes N] [--scenario S] [--evader E] [--policy P]
[--json]`: a trained run's policy on held-out episodes (the test key stream shared by
every method), every seed, as a table or as the docs/interfaces.md JSON object.

`msmar evaluate RUN_DIR --generalisation [--conditions S/E[/L][/K=V] ...] [--out DIR]`:
the switching policy beside the run's pursuit policy in other scenarios, curriculum
levels, evaders and env parameters, no retraining (`runs.generalise`; conditions where
it is worse than its pursuit policy flagged), written as generalisation.md/.csv/.json
into DIR (default RUN_DIR) and printed."""

from __future__ import annotations

import argparse
import json
import pathlib

from msmar_jax.cli import add_run_options, int_in

KEYS = ("test", "validation")  # held-out streams (runs.evaluate.STREAMS) a user may pick
MAX_EPISODES = 10_000_000  # evaluated in blocks (evaluate.EVAL_BLOCK), with a progress bar


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_run_options(parser)
    parser.add_argument(
        "--episodes",
        type=int_in(1, MAX_EPISODES + 1),
        default=None,
        help=f"episodes per seed, at most {MAX_EPISODES:,} (default the run's eval_episodes)",
    )
    parser.add_argument(
        "--policy",
        choices=("combined", "pursuit"),
        default="combined",
        help="combined: MSMAR; pursuit: pursuit_only",
    )
    parser.add_argument(
        "--epsilon", type=float, default=None, help="switch threshold (default the run's)"
    )
    parser.add_argument(
        "--keys",
        choices=KEYS,
        default="test",
        help="held-out key stream: test (default) or validation",
    )
    parser.add_argument(
        "--json", action="store_true", help="print one JSON object (docs/interfaces.md)"
    )
    parser.add_argument(
        "--generalisation",
        action="store_true",
        help="MSMAR vs its pursuit policy in cylinders, mixed levels 0-3, dynamic, against "
        "every evader in spheres_paper and with 16 obstacles (paired; worse conditions "
        "flagged), written as files",
    )
    parser.add_argument(
        "--conditions",
        nargs="+",
        default=None,
        metavar="S/E[/L][/K=V]",
        help="with --generalisation: these SCENARIO/EVADER[/LEVEL][/FIELD=VALUE ...] "
        "conditions instead (FIELD an EnvParams field, e.g. mixed/flee/3/n_obstacles=16)",
    )
    parser.add_argument(
        "--out", type=pathlib.Path, default=None,
        help="with --generalisation: the folder of its files (default RUN_DIR)",
    )  # fmt: skip


def run(args) -> int:
    from msmar_jax import methods
    from msmar_jax.runs import evaluate, evaluate_format, evaluate_stats, memory, run_io, spec

    if args.epsilon is not None and not -1.0 <= args.epsilon <= 1.0:
        raise ValueError(f"--epsilon={args.epsilon} must be in [-1, 1]")
    cfg, params = run_io.load_run(args.run_dir)
    episodes = args.episodes or cfg.eval_episodes
    # one block's rows and states, plus every episode's key and results, and the params
    need = memory.evaluation_bytes(cfg, episodes) + memory.tree_bytes(params)
    need += episodes * (8 + cfg.seeds * memory.EPISODE_RESULT_BYTES)
    memory.check({"evaluate": need, "peak": need}, f"evaluating {episodes} episodes")
    method = methods.get(cfg.method)
    if args.policy not in method.policies:
        raise ValueError(f"--policy={args.policy} must be one of {', '.join(method.policies)} "
                         f"for method {cfg.method}")  # fmt: skip
    runs = spec.RunSpec.of(method, cfg)
    if args.generalisation:
        return _generalisation(args, method, cfg, params, runs, episodes)
    if args.conditions is not None or args.out is not None:
        raise ValueError("--conditions and --out need --generalisation")
    kw = {"episodes": episodes, "scenario": args.scenario, "evader": args.evader,
          "stream": args.keys}  # fmt: skip
    thresholded = method.threshold is not None and method.threshold[0] == args.policy
    if args.epsilon is not None and thresholded:  # other policies have no threshold
        eps = [args.epsilon]
        (per_seed,) = evaluate.evaluate_thresholds(method, cfg, params, runs.hyper, eps, **kw)
    else:
        per_seed = evaluate.evaluate_policy(method, cfg, params, runs.hyper, args.policy, **kw)
    record = evaluate_stats.method_record(method.policies[args.policy].record, per_seed, episodes)
    if args.json:
        print(json.dumps(run_io.json_safe(evaluate_stats.schema_record(record)), allow_nan=False))
    else:
        print(
            f"{args.run_dir}: {args.policy} policy in {args.scenario or cfg.eval_scenario} "
            f"against {args.evader or cfg.eval_evader}"
        )
        print(evaluate_format.format_table([record]))
    return 0


def _generalisation(args, method, cfg, params, runs, episodes) -> int:
    from msmar_jax.runs import generalise

    if (
        args.scenario
        or args.evader
        or args.policy != "combined"
        or args.json
        or (args.epsilon is not None)
    ):
        raise ValueError(
            "--generalisation sets its own scenarios, evaders and policies: "
            "leave out --scenario, --evader, --policy, --epsilon and --json"
        )
    conditions = generalise.CONDITIONS
    if args.conditions is not None:
        conditions = tuple(generalise.parse_condition(c) for c in args.conditions)
    generalise.check_conditions(cfg, conditions)
    out = args.out or args.run_dir
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out}: not a folder")
    table = generalise.generalise(method, cfg, params, runs.hyper, conditions,
                                  episodes=episodes, stream=args.keys)  # fmt: skip
    try:
        out.mkdir(parents=True, exist_ok=True)
        paths = generalise.write(table, out)
    except OSError as exc:
        raise ValueError(f"--out {out}: cannot write ({exc.strerror or exc})") from None
    print(generalise.markdown(table), end="")
    print("wrote " + ", ".join(str(p) for p in paths))
    return 0
