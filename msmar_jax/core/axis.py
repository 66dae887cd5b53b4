"""The run axis of compiled calls (ARCHITECTURE.md rule 2): `over_runs` maps a one-run
function over a leading axis [R] of some of its arguments."""

from __future__ import annotations

import functools

import jax

AXES = ("map", "vmap")


def _one_run(fn, args, in_axes, xs):
    it = iter(xs)
    return fn(*(next(it) if ax == 0 else a for a, ax in zip(args, in_axes, strict=True)))


def _mapped(fn, in_axes, *args):
    mapped = tuple(a for a, ax in zip(args, in_axes, strict=True) if ax == 0)
    return jax.lax.map(functools.partial(_one_run, fn, args, in_axes), mapped)


def over_runs(fn, in_axes: tuple, how: str):
    """`fn` over the leading run axis of the arguments whose in_axes entry is 0 (None:
    shared by every run). "vmap": jax.vmap (vectorised; XLA's CPU reductions then depend
    on how many runs share the call). "map": jax.lax.map, one run after another in the
    same compiled call, so each run computes exactly what it computes alone."""
    if how == "vmap":
        return jax.vmap(fn, in_axes=in_axes)
    if how != "map":
        raise ValueError(f"runs axis {how!r} must be one of {', '.join(AXES)}")
    return functools.partial(_mapped, fn, in_axes)
