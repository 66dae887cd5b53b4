"""Range checks for the frozen config dataclasses: each raises ValueError naming the
field, its value and what is allowed (the config loader adds the section and file)."""

from __future__ import annotations

from collections.abc import Iterable


def at_least(obj, lo, *names: str) -> None:
    """Each named field (a number, or every entry of a tuple) is >= lo."""
    for name in names:
        value = getattr(obj, name)
        items = value if isinstance(value, tuple) else (value,)
        if not items or any(v < lo for v in items):
            each = " (each, and at least one)" if isinstance(value, tuple) else ""
            raise ValueError(f"{name}={value!r} must be >= {lo}{each}")


def in_range(obj, name: str, lo: float, hi: float, *, lo_open=False, hi_open=False) -> None:
    """lo <= value <= hi, with either end optionally open."""
    v = getattr(obj, name)
    ok = (v > lo if lo_open else v >= lo) and (v < hi if hi_open else v <= hi)
    if not ok:
        left, right = "(" if lo_open else "[", ")" if hi_open else "]"
        raise ValueError(f"{name}={v!r} must be in {left}{lo}, {hi}{right}")


def one_of(obj, name: str, choices: Iterable) -> None:
    choices = tuple(choices)
    if getattr(obj, name) not in choices:
        shown = ", ".join("none" if c is None else repr(c) for c in choices)
        raise ValueError(f"{name}={getattr(obj, name)!r} must be one of {shown}")
