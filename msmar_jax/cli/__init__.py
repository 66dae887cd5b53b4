"""The `msmar` command line (docs/interfaces.md). Each sub-command lives in its own module
with `add_arguments(parser)` and `run(args) -> int`; this file only dispatches.

Exit status: 0 success, 2 usage or configuration error (one line on stderr), 1 failure
at run time.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import pathlib
import sys

# the config `msmar train`, `sweep` and `reproduce` read when none is given
DEFAULT_CONFIG = pathlib.Path(__file__).resolve().parents[2] / "experiments/configs/msmar.toml"

COMMANDS = {
    "train": ("msmar_jax.cli.train", "train a method for N seeds (checkpointed, --resume)"),
    "evaluate": ("msmar_jax.cli.evaluate", "evaluate a run directory on held-out episodes"),
    "sweep": ("msmar_jax.cli.sweep", "train and compare grid / random points x seeds"),
    "reproduce": ("msmar_jax.cli.reproduce", "the paper's tables and figures, trained here"),
    "render": ("msmar_jax.cli.render", "draw one evaluation episode of a run"),
    "bench": ("msmar_jax.cli.bench", "throughput benchmarks (env, train)"),
    "reference": ("msmar_jax.cli.reference", "the scripted reference pursuers' table and picture"),
}


class UsageError(Exception):
    """A bad argument or configuration value: reported in one line, exit status 2."""


class Parser(argparse.ArgumentParser):
    """argparse, but a usage error is one line on stderr (exit status 2)."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def int_in(lo: int, hi: int | None = None):
    """argparse type: an integer in [lo, hi) (hi None: no upper bound)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if value < lo or (hi is not None and value >= hi):
            bound = f">= {lo}" if hi is None else f"in [{lo}, {hi})"
            raise argparse.ArgumentTypeError(f"{value} must be {bound}")
        return value

    return parse


def add_out_option(parser: argparse.ArgumentParser, default: str, what: str) -> None:
    """`--out DIR` (a path; `what` says what the folder holds, its default is named)."""
    parser.add_argument("--out", type=pathlib.Path, default=pathlib.Path(default),
                        help=f"{what} (default {default})")  # fmt: skip


def add_set_option(parser: argparse.ArgumentParser, help_text: str) -> None:
    """`--set KEY=VALUE` (repeatable): a config override, as `msmar train` and `sweep` read it."""
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help=help_text)


def add_devices_option(parser: argparse.ArgumentParser, what: str) -> None:
    """`--devices N`: how many devices `what` is sharded over (default every one JAX has:
    on a CPU MSMAR_DEVICES host devices, msmar_jax.xla_setup)."""
    parser.add_argument(
        "--devices", type=int_in(1, 4097), default=None,
        help=f"shard {what} over N JAX devices (default: all JAX has; on a CPU "
        "MSMAR_DEVICES host devices, default one per core up to 2; 1: no sharding)",
    )  # fmt: skip


def add_job_options(parser: argparse.ArgumentParser, out: tuple[str, str], set_help: str,
                    devices: str) -> None:  # fmt: skip
    """The options the three long jobs (train, sweep, reproduce) share: `--set`, `--out`
    (`out`: its default and what the folder holds), `--devices` (`devices`: what is
    sharded) and `--quiet`."""
    add_set_option(parser, set_help)
    add_out_option(parser, *out)
    add_devices_option(parser, devices)
    parser.add_argument("--quiet", action="store_true", help="no progress output")


def add_engine_options(parser: argparse.ArgumentParser) -> None:
    """`--engine local|ray` and `--address` (sweep and reproduce: where the units run)."""
    parser.add_argument("--engine", choices=("local", "ray"), default="local",
                        help="local: this process; ray: Ray tasks (a cluster with "
                        "--address)")  # fmt: skip
    parser.add_argument("--address", default=None,
                        help="Ray cluster: auto or HOST:PORT (default: start a local "
                        "one)")  # fmt: skip


def use_devices(n: int | None) -> int:
    """The device count of `--devices n` (None: every device), with XLA asked for n host
    devices before JAX starts; ConfigError (one line) where JAX has fewer, or more host
    devices than the XLA thread pool's size (they would change the numbers)."""
    from msmar_jax import xla_setup
    from msmar_jax.runs import spec
    from msmar_jax.runs.config import ConfigError

    xla_setup.default_devices()  # a bad MSMAR_DEVICES: ValueError, one line, exit 2
    if n is not None:
        xla_setup.host_devices(n)
    have = spec.default_devices()
    if n is not None and n > have:
        raise ConfigError(
            f"--devices {n}: JAX sees {have} device(s) (it started before "
            f"--devices could ask for more; set {xla_setup.DEVICES_VARIABLE}={n})"
        )
    most = xla_setup.max_devices()
    if have > most and spec.platform() == "cpu":
        raise ConfigError(
            f"JAX has {have} host devices: at most {most}, the XLA thread pool's size "
            f"({xla_setup.POOL_VARIABLE}), keep a run's numbers (more grow the pool); set "
            f"{xla_setup.DEVICES_VARIABLE}=1..{most}"
        )
    return have if n is None else n


def add_run_options(parser: argparse.ArgumentParser) -> None:
    """RUN_DIR and the env choices shared by the commands that read a trained run."""
    from envs.params import EVADERS, SCENARIOS

    parser.add_argument("run_dir", type=pathlib.Path, help="a run directory of msmar train")
    parser.add_argument("--scenario", choices=SCENARIOS, default=None,
                        help="env scenario (default the run's eval_scenario)")  # fmt: skip
    parser.add_argument("--evader", choices=EVADERS, default=None,
                        help="evader (default the run's eval_evader)")  # fmt: skip


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(
        prog="msmar",
        description="msmar-jax: train, evaluate and render MSMAR-RL runs; benchmarks. "
        "Exit status 0 ok, 2 usage or configuration error, 1 run-time failure.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND",
                                parser_class=Parser)  # fmt: skip
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text)
        importlib.import_module(module).add_arguments(p)
        p.set_defaults(module=module)
    return parser


# how each command that writes checkpoints continues after an interruption
RESUME = {"train": "the same command with --resume", "sweep": "the same command with --resume",
          "reproduce": "the same command (it skips what is finished)"}  # fmt: skip


def write_failure(exc: OSError) -> str:
    """One line for a file that could not be written (a full disk, a file-size limit, a
    read-only folder): the path and the reason."""
    where = exc.filename or "a file"
    return f"cannot write {where}: {exc.strerror or exc}"


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from msmar_jax.runs import interrupt
    from msmar_jax.runs.integrity import DamagedFile
    from msmar_jax.runs.trainer import TrainingFailure

    name = f"msmar {args.command}"
    # the long jobs stop at their next safe point and save; the others stop at once
    guard = interrupt.catch() if args.command in RESUME else contextlib.nullcontext()
    try:
        with guard:
            return int(importlib.import_module(args.module).run(args) or 0)
    except KeyboardInterrupt:  # a short command's Ctrl-C: nothing to save
        print(f"{name}: interrupted", file=sys.stderr)
        return 130
    except (UsageError, ValueError) as exc:
        print(f"{name}: error: {exc}", file=sys.stderr)
        return 2
    except (TrainingFailure, DamagedFile) as exc:
        print(f"{name}: error: {exc}", file=sys.stderr)
        return 1
    except interrupt.Interrupted as exc:
        how = RESUME.get(args.command, "the same command")
        print(f"{name}: interrupted: {exc}; to continue, run {how}", file=sys.stderr)
        return exc.status
    except OSError as exc:  # what was finished before stays (atomic writes, checkpoints)
        how = RESUME.get(args.command, "the same command")
        print(f"{name}: error: {write_failure(exc)}; finished work is kept: once it can be "
              f"written, run {how}", file=sys.stderr)  # fmt: skip
        return 1


if __name__ == "__main__":
    sys.exit(main())
