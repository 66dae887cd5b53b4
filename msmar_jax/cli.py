"""The `msmar` command line (DESIGN.md §4). Each sub-command lives in its own module
with `add_arguments(parser)` and `run(args) -> int`; this file only dispatches.

Exit status: 0 success, 2 usage or configuration error (one line on stderr), 1 failure
at run time.
"""

from __future__ import annotations

import argparse
import importlib
import sys

COMMANDS = {
    "bench": ("msmar_jax.bench", "throughput benchmarks (env, train)"),
    "demo": ("msmar_jax.demo", "the main job: reference pursuers, or a quick training"),
}


class UsageError(Exception):
    """A bad argument or configuration value: reported in one line, exit status 2."""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="msmar", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text)
        importlib.import_module(module).add_arguments(p)
        p.set_defaults(module=module)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(importlib.import_module(args.module).run(args) or 0)
    except (UsageError, ValueError) as exc:
        print(f"msmar {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
