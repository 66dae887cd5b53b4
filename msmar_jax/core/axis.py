"""The run axis of compiled calls (ARCHITECTURE.md rule 2): `over_runs` maps a one-run
function over a leading axis [R] of some of its arguments."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

AXES = ("map", "vmap")


def _one_run(fn, args, in_axes, xs):
    it = iter(xs)
    return fn(*(next(it) if ax == 0 else a for a, ax in zip(args, in_axes, strict=True)))


def _mapped(fn, in_axes, *args):
    mapped = tuple(a for a, ax in zip(args, in_axes, strict=True) if ax == 0)
    one = functools.partial(_one_run, fn, args, in_axes)
    first = jax.tree.map(lambda a: a[0], mapped)
    out = jax.eval_shape(one, first)
    if _updates_first(out, first[0]):
        return _in_place(one, mapped, out[1])
    return jax.lax.map(one, mapped)


def _updates_first(out, first) -> bool:
    """Whether fn returns (new value of its first mapped argument, other outputs)."""
    if not (isinstance(out, tuple) and len(out) == 2):
        return False
    a, b = jax.tree.structure(out[0]), jax.tree.structure(first)
    return a == b and all(
        x.shape == y.shape and x.dtype == y.dtype
        for x, y in zip(jax.tree.leaves(out[0]), jax.tree.leaves(first), strict=True)
    )


def _in_place(one, mapped, other):
    """lax.map for fn(state, ...) -> (state, outputs): a loop whose carry is the stacked
    state, each run sliced out and its new state written back into the same buffer.
    lax.map would collect the new states in a second stacked copy (for a DDPG stage
    with its replays, as large as the runners); the numbers are the same."""
    n = jax.tree.leaves(mapped)[0].shape[0]

    def body(i, carry):
        state, outs = carry
        xs = jax.tree.map(lambda a: a[i], (state, *mapped[1:]))
        new, m = one(xs)
        put = functools.partial(_put, i)
        return jax.tree.map(put, state, new), jax.tree.map(put, outs, m)

    outs = jax.tree.map(lambda s: jnp.zeros((n, *s.shape), s.dtype), other)
    return jax.lax.fori_loop(0, n, body, (mapped[0], outs))


def _put(i, stacked, row):
    return jax.lax.dynamic_update_index_in_dim(stacked, row, i, 0)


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
