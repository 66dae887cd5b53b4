"""Replay in JAX arrays, one buffer per run, and its size in bytes (DESIGN.md §3.5).

A ring buffer that adds a *masked* subset of a batch: the recovery learner stores only
the transitions its policy took, which flashbax's item buffers (whole-batch adds) do not
express. Sampling is uniform over the stored items.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class ReplayState:
    items: object  # pytree of [capacity, ...]
    index: jax.Array  # next write position
    size: jax.Array  # number of stored items (<= capacity)


def init_replay(example, capacity: int) -> ReplayState:
    """An empty buffer of `capacity` items shaped like `example` (unbatched pytree)."""
    items = jax.tree.map(
        lambda a: jnp.zeros((capacity, *jnp.shape(a)), jnp.asarray(a).dtype), example
    )
    return ReplayState(items=items, index=jnp.int32(0), size=jnp.int32(0))


def add(state: ReplayState, batch, mask: jax.Array | None = None) -> ReplayState:
    """Write the rows of `batch` [B, ...] where mask [B] is true, in order, wrapping."""
    capacity = jax.tree.leaves(state.items)[0].shape[0]
    b = jax.tree.leaves(batch)[0].shape[0]
    mask = jnp.ones((b,), bool) if mask is None else mask.astype(bool)
    offset = jnp.cumsum(mask) - 1
    slots = jnp.where(mask, (state.index + offset) % capacity, capacity)  # capacity = dropped
    items = jax.tree.map(lambda buf, x: buf.at[slots].set(x, mode="drop"), state.items, batch)
    count = jnp.sum(mask).astype(jnp.int32)
    return ReplayState(
        items=items,
        index=(state.index + count) % capacity,
        size=jnp.minimum(state.size + count, capacity),
    )


def sample(state: ReplayState, key: jax.Array, batch_size: int):
    """`batch_size` items drawn uniformly (with replacement) from the stored ones."""
    idx = jax.random.randint(key, (batch_size,), 0, jnp.maximum(state.size, 1))
    return jax.tree.map(lambda buf: buf[idx], state.items)


def tree_bytes(tree) -> int:
    """Bytes of every array (or ShapeDtypeStruct) leaf of a pytree."""
    return sum(math.prod(x.shape) * jnp.dtype(x.dtype).itemsize for x in jax.tree.leaves(tree))


def item_bytes(state: ReplayState) -> int:
    """Bytes of one stored item of a buffer (or of a stack of buffers [R, capacity, ...])."""
    runs = state.size.shape  # () for one buffer, (R,) for a stack
    capacity = jax.tree.leaves(state.items)[0].shape[len(runs)]
    return tree_bytes(state.items) // (math.prod(runs) * capacity)
