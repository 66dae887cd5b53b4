"""Range checks for the frozen config dataclasses: each raises ValueError naming the
field, its value and what is allowed (the config loader adds the section and file).

Every int count or size of a config has an upper bound (the constants below): far above
any real run, far below an int32 extent, so that no single field can hang a run's plan
or overflow an array shape (products of fields are the memory estimate's concern)."""

from __future__ import annotations

import math
from collections.abc import Iterable

SEEDS = 4096  # seeds of one run
CHUNKS = 100_000  # chunks of a stage (and checkpoint_every)
STEPS = 100_000  # scan steps of one chunk or one rollout
ENVS = 65_536  # parallel envs per seed (also eval_episodes, evaluated together)
BATCH = 65_536  # minibatch size
BUFFER = 2**30  # replay capacity per seed
UPDATES = 1024  # gradient steps per env step
FIT_STEPS = 10_000_000  # discriminator SGD steps (and td_refresh)
WIDTH = 8192  # units of one hidden layer
DEPTH = 16  # hidden layers of one network
HORIZON = 1024  # discriminator heads, shield look-ahead steps
OBSTACLES = 256  # obstacle slots of the observation
LISTS = 64  # entries of a list of levels or evaders
LR = 1.0  # learning rates are in (0, LR]


def show(value) -> str:
    """repr(value), shortened to one short line for an error message."""
    text = repr(value)
    return text if len(text) <= 80 else f"{text[:60]}...{text[-12:]}"


def at_least(obj, lo, *names: str) -> None:
    """Each named field (a number, or every entry of a tuple) is >= lo."""
    for name in names:
        value = getattr(obj, name)
        items = value if isinstance(value, tuple) else (value,)
        if not items or any(v < lo for v in items):
            each = " (each, and at least one)" if isinstance(value, tuple) else ""
            raise ValueError(f"{name}={show(value)} must be >= {lo}{each}")


def int_in(obj, lo: int, hi: int, *names: str, max_len: int = DEPTH) -> None:
    """Each named field (an int, or a tuple of 1..max_len ints: every entry) is in
    [lo, hi]; the message says which end is crossed."""
    for name in names:
        value = getattr(obj, name)
        items = value if isinstance(value, tuple) else (value,)
        each = " (each, and at least one)" if isinstance(value, tuple) else ""
        if not items or any(v < lo for v in items):
            raise ValueError(f"{name}={show(value)} must be >= {lo}{each}")
        if any(v > hi for v in items):
            raise ValueError(f"{name}={show(value)} must be <= {hi}{each}")
        if len(items) > max_len:
            raise ValueError(f"{name}={show(value)} must have at most {max_len} entries")


def in_range(obj, name: str, lo: float, hi: float, *, lo_open=False, hi_open=False) -> None:
    """lo <= value <= hi, with either end optionally open; never nan or inf."""
    v = getattr(obj, name)
    ok = (v > lo if lo_open else v >= lo) and (v < hi if hi_open else v <= hi)
    if not ok or not math.isfinite(v):
        left, right = "(" if lo_open else "[", ")" if hi_open else "]"
        raise ValueError(f"{name}={show(v)} must be in {left}{lo}, {hi}{right}")


def one_of(obj, name: str, choices: Iterable) -> None:
    choices = tuple(choices)
    if getattr(obj, name) not in choices:
        shown = ", ".join("none" if c is None else repr(c) for c in choices)
        raise ValueError(f"{name}={show(getattr(obj, name))} must be one of {shown}")
