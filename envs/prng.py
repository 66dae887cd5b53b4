"""Threefry-2x32 random draws for the env's resets and steps, unrolled.

On CPU, JAX lowers its threefry hash as a rolled 5-iteration while loop, which runs
as many small kernels and fuses with nothing; in an env step that resets every env
(vmapped auto-reset) the random draws then cost more than the game itself. These
helpers compute the same hash with the rounds unrolled, so XLA fuses it into the
surrounding elementwise code. Keys stay raw ``jax.random.PRNGKey`` keys (uint32[2]).

- :func:`split` and :func:`fold_in` are bitwise equal to ``jax.random.split`` and
  ``jax.random.fold_in`` (the default partitionable threefry).
- :func:`uniform` draws n uniforms in [0, 1) from counters (stream, i), stream >= 1,
  using both 32-bit words of each hash (``jax.random.uniform`` xors them), i.e.
  ceil(n / 2) hashes. The counters never meet those of :func:`split` and
  :func:`fold_in` (0, i), so all these streams are independent.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

_ROTATIONS = ((13, 15, 26, 6), (17, 29, 16, 24))
_PARITY = np.uint32(0x1BD11BDA)


def _rotl(x: jax.Array, d: int) -> jax.Array:
    return (x << np.uint32(d)) | (x >> np.uint32(32 - d))


def threefry2x32(k1, k2, x1, x2) -> tuple[jax.Array, jax.Array]:
    """The Threefry-2x32 hash (20 rounds) of counters (x1, x2) under key (k1, k2); all
    uint32 (Python ints up to 2^32 - 1), broadcasting. Equal to JAX's `threefry2x32_p`."""
    return _threefry2x32(*(jnp.asarray(a, jnp.uint32) for a in (k1, k2, x1, x2)))


@jax.jit  # traced once per input shape, not at each of an env step's ~150 calls (inlined)
def _threefry2x32(k1, k2, x1, x2) -> tuple[jax.Array, jax.Array]:
    ks = (k1, k2, k1 ^ k2 ^ _PARITY)
    x1, x2 = x1 + ks[0], x2 + ks[1]
    for group in range(5):
        for rot in _ROTATIONS[group % 2]:
            x1 = x1 + x2
            x2 = _rotl(x2, rot) ^ x1
        x1 = x1 + ks[(group + 1) % 3]
        x2 = x2 + ks[(group + 2) % 3] + np.uint32(group + 1)
    return x1, x2


def split(key: jax.Array, num: int = 2) -> jax.Array:
    """``jax.random.split(key, num)`` [num, 2], each key its own hash (so XLA drops the
    ones that are never used)."""
    keys = [jnp.stack(threefry2x32(key[0], key[1], 0, i)) for i in range(num)]
    return jnp.stack(keys)


def fold_in(key: jax.Array, data: int) -> jax.Array:
    """``jax.random.fold_in(key, data)`` for a Python int 0 <= data < 2^32."""
    return jnp.stack(threefry2x32(key[0], key[1], 0, data))


def uniform(key: jax.Array, n: int, stream: int = 1) -> jax.Array:
    """n float32 uniforms in [0, 1) [n] (23 random mantissa bits each, as
    ``jax.random.uniform``) from ceil(n / 2) hashes of counters (stream, i); streams
    1, 2, ... of one key are independent of each other and of its split keys."""
    if stream < 1:
        raise ValueError(f"stream={stream!r} must be >= 1 (0 holds the split keys)")
    half = (n + 1) // 2
    y1, y2 = threefry2x32(key[0], key[1], stream, jnp.arange(half, dtype=jnp.uint32))
    bits = jnp.concatenate([y1, y2])[:n]
    one = np.array(1.0, np.float32).view(np.uint32)
    return jax.lax.bitcast_convert_type((bits >> np.uint32(9)) | one, jnp.float32) - 1.0


def scale(u: jax.Array, lo, hi) -> jax.Array:
    """Map uniforms u in [0, 1) onto [lo, hi) as ``jax.random.uniform`` does."""
    lo = jnp.asarray(lo, jnp.float32)
    hi = jnp.asarray(hi, jnp.float32)
    return jnp.maximum(lo, u * (hi - lo) + lo)
