"""Networks (Flax linen): the one MLP, the obstacle encoders (docs/method.md 3.2), and the
actor, critic and observation torso built from them.

A network reads the flat env observation; without an obstacle encoder it sees only the
ego block (the pursuit policy), with one it sees [ego, z] where z encodes the obstacle
slots. Every encoder is called as ``encoder(obstacles, mask)`` with obstacles [..., N, F]
(float features, nearest first) and mask [..., N] (bool or 0/1 float; True/1 = a real
obstacle), and returns z [..., out] (float32). Padded slots are zeroed before any
computation, so nothing written into them changes z or any gradient (gradients into
padded inputs are exactly 0). Leading axes are batch axes; ``jax.vmap`` works too.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
from flax.linen.recurrent import DenseParams

from envs.observation import EGO_SIZE, OBSTACLE_FEATURES

ENCODER_KINDS = ("attention", "lstm", "mlp", "rnn")
FLAT = "flat"  # ObsTorso: no encoder, the whole flat observation

Activation = Callable[[jax.Array], jax.Array]


class MLP(nn.Module):
    """Dense layers of widths `features` with `activation` between them (none after the
    last). Layers are named Dense_0, Dense_1, ... (flax's own names), or, with
    `named_layers`, hidden_0, hidden_1, ... and out (the obstacle encoders' layout)."""

    features: Sequence[int]
    activation: Activation = nn.relu
    named_layers: bool = False

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        last = len(self.features) - 1
        for i, width in enumerate(self.features):
            name = (f"hidden_{i}" if i < last else "out") if self.named_layers else None
            x = nn.Dense(width, name=name)(x)
            if i < last:
                x = self.activation(x)
        return x


def _check_and_clean(obstacles, mask) -> tuple[jax.Array, jax.Array]:
    """Float32 obstacles [..., N, F] with padded slots zeroed, and a bool mask [..., N]."""
    obstacles = jnp.asarray(obstacles, dtype=jnp.float32)
    mask = jnp.asarray(mask).astype(bool)
    if obstacles.ndim < 2:
        raise ValueError(f"obstacles must be [..., N, F], got shape {obstacles.shape}")
    chex.assert_shape(mask, obstacles.shape[:-1])
    # where (not multiply) so NaN/inf junk in padding cannot leak into values or grads.
    return jnp.where(mask[..., None], obstacles, 0.0), mask


class SlotEncoder(nn.Module):
    """The fields every obstacle encoder has: the widths of its per-slot (or flat) MLP,
    the output size of z, and the activation."""

    hidden: tuple[int, ...]
    out: int
    activation: Activation = nn.relu


COMPACT_MIN_ROWS = 1024  # slot rows of a call below which `slot_fraction` is not applied


def _valid_rows(x, mask, k: int):
    """The first k valid slot rows of the whole call, gathered: rows [k, F] (zeros past
    the valid ones) and their flat indices [k] (B*N past the valid ones)."""
    flat_m = mask.reshape(-1)
    idx = jnp.nonzero(flat_m, size=k, fill_value=flat_m.shape[0])[0]
    rows = x.reshape(-1, x.shape[-1]).at[idx].get(mode="fill", fill_value=0.0)
    return rows, idx


class AttentionEncoder(SlotEncoder):
    """Masked attention pooling (paper eqs. 13-15): [..., N, F] -> z = sum_i alpha_i h_i [..., out].

    h_i = MLP(x_i) [out] shared over slots; e_i = q . h_i with a learnable query
    q [out]; alpha = softmax of e over valid slots only (max over valid slots
    subtracted; alpha = 0 exactly on padding). All slots masked gives z = 0.

    `slot_fraction` > 0 (a call of at least `COMPACT_MIN_ROWS` slot rows): the slot MLP
    runs only on the call's valid slots, gathered into ceil(fraction x rows) rows, and
    its outputs are scattered back (h = 0 on padding, where alpha = 0 anyway); a call
    with more valid slots than that runs every slot (`lax.cond`). The same z and
    gradients in exact arithmetic, not bitwise: the weight gradients sum over other rows.
    """

    slot_fraction: float = 0.0

    @nn.compact
    def __call__(self, obstacles, mask) -> jax.Array:
        x, mask = _check_and_clean(obstacles, mask)
        layers = ((*self.hidden, self.out), self.activation)
        rows = mask.size
        if self.slot_fraction > 0.0 and rows >= COMPACT_MIN_ROWS:
            k = min(rows, int(-(-self.slot_fraction * rows // 1)))

            def compact(mdl, x, mask):
                valid, idx = _valid_rows(x, mask, k)
                h = MLP(*layers, named_layers=True, name="slot_mlp")(valid)
                flat = jnp.zeros((rows, h.shape[-1]), h.dtype).at[idx].set(h, mode="drop")
                return flat.reshape(mask.shape + (h.shape[-1],))

            def every(mdl, x, mask):
                return MLP(*layers, named_layers=True, name="slot_mlp")(x)

            h = nn.cond(jnp.sum(mask) <= k, compact, every, self, x, mask)
        else:
            h = MLP(*layers, named_layers=True, name="slot_mlp")(x)  # [..., N, out]
        query = self.param("query", nn.initializers.normal(stddev=self.out**-0.5), (self.out,))
        e = h @ query  # [..., N]
        any_valid = mask.any(axis=-1, keepdims=True)
        e_max = jnp.max(jnp.where(mask, e, -jnp.inf), axis=-1, keepdims=True)
        # Softmax is shift invariant, so the shift carries no gradient.
        e_max = jax.lax.stop_gradient(jnp.where(any_valid, e_max, 0.0))
        # Padded exponents are exp(0) (finite) and then dropped: no inf * 0 in the VJP.
        w = jnp.where(mask, jnp.exp(jnp.where(mask, e - e_max, 0.0)), 0.0)
        denom = w.sum(axis=-1, keepdims=True)  # >= 1 when any slot is valid
        alpha = w / jnp.where(any_valid, denom, 1.0)
        z = jnp.einsum("...n,...nh->...h", alpha, h)
        chex.assert_shape(z, mask.shape[:-1] + (self.out,))
        return z


class MLPEncoder(SlotEncoder):
    """No-attention ablation: MLP over [zeroed flat obstacles, mask] [..., N*F + N] -> [..., out].

    The padded slots are zeroed, so the layer sees N*F + N inputs that depend on
    the valid slots and their positions only (slot order matters here, unlike attention).
    """

    @nn.compact
    def __call__(self, obstacles, mask) -> jax.Array:
        x, mask = _check_and_clean(obstacles, mask)
        flat = x.reshape(x.shape[:-2] + (x.shape[-2] * x.shape[-1],))
        inp = jnp.concatenate([flat, mask.astype(jnp.float32)], axis=-1)
        z = MLP((*self.hidden, self.out), self.activation, named_layers=True, name="mlp")(inp)
        chex.assert_shape(z, mask.shape[:-1] + (self.out,))
        return z


class _CellParams(nn.Module):
    """The parameters of flax's `nn.OptimizedLSTMCell` ("lstm") or `nn.SimpleCell` ("rnn"):
    the same names, shapes and initialisers, so a tree (and its init) is the cell's.
    Returns (input kernel, input bias or None, hidden kernel, hidden bias or None), the
    lstm's four gates (i, f, g, o) side by side in each, as the cell concatenates them."""

    features: int
    cell: str  # "lstm" | "rnn"

    @nn.compact
    def __call__(self, d_in: int):
        h, x = jnp.zeros((self.features,)), jnp.zeros((d_in,))
        orthogonal = nn.initializers.orthogonal()
        if self.cell == "rnn":  # SimpleCell: tanh(Dense_i(x) + Dense_h(h)), h without bias
            wi, bi = DenseParams(self.features, use_bias=True, name="i")(x)
            wh, _ = DenseParams(self.features, use_bias=False, kernel_init=orthogonal,
                                name="h")(h)  # fmt: skip
            return wi, bi, wh, None
        gi = [DenseParams(self.features, use_bias=False, name=f"i{g}")(x) for g in "ifgo"]
        gh = [DenseParams(self.features, use_bias=True, kernel_init=orthogonal, name=f"h{g}")(h)
              for g in "ifgo"]  # fmt: skip
        cat = lambda parts: jnp.concatenate(parts, axis=-1)  # noqa: E731
        return cat([k for k, _ in gi]), None, cat([k for k, _ in gh]), cat([b for _, b in gh])


class _SlotScan(nn.Module):
    """The cell over the slots (axis 0 of xs) in order, a padded slot (m False) leaving the
    carry unchanged: flax's cell step's arithmetic (bitwise `nn.scan` over the cell),
    except that a slot padded in every row of the batch is skipped (`lax.cond`) instead of
    computed and discarded. Slots are filled nearest first and only within sensing range,
    so most batches fill a few of the 16 and the rest cost nothing (under `jax.vmap` the
    cond becomes a select and computes every slot, with the same result). The 16 steps
    are unrolled: XLA's CPU loop pays a dispatch per op per step, which dominated."""

    features: int
    cell: str

    @nn.compact
    def __call__(self, carry, xs, ms):
        wi, bi, wh, bh = _CellParams(self.features, self.cell, name="cell")(xs.shape[-1])

        def cell(carry, x):
            if self.cell == "rnn":  # SimpleCell: Dense_i(x) + Dense_h(h)
                return jnp.tanh((jnp.dot(x, wi) + bi) + jnp.dot(carry, wh))
            c, h = carry  # OptimizedLSTMCell: gate = Dense_h(h) + Dense_i(x)
            hi, hf, hg, ho = jnp.split(jnp.dot(h, wh) + bh, 4, axis=-1)
            xi, xf, xg, xo = jnp.split(jnp.dot(x, wi), 4, axis=-1)
            i, f = jax.nn.sigmoid(hi + xi), jax.nn.sigmoid(hf + xf)
            g, o = jnp.tanh(hg + xg), jax.nn.sigmoid(ho + xo)
            new_c = f * c + i * g
            return new_c, o * jnp.tanh(new_c)

        def masked(carry, x, m):
            new = cell(carry, x)
            return jax.tree.map(lambda n, o: jnp.where(m[..., None], n, o), new, carry)

        def step(carry, inputs):
            x, m = inputs
            return jax.lax.cond(jnp.any(m), masked, lambda c, x, m: c, carry, x, m), None

        carry, _ = jax.lax.scan(step, carry, (xs, ms), unroll=True)
        return carry


def _recurrent_encode(module: nn.Module, obstacles, mask, cell: str) -> jax.Array:
    """Shared body of the LSTM/RNN encoders: z = final hidden state [..., out]."""
    x, mask = _check_and_clean(obstacles, mask)
    if module.hidden:
        x = module.activation(
            MLP(module.hidden, module.activation, named_layers=True, name="slot_mlp")(x)
        )
    zeros = jnp.zeros(mask.shape[:-1] + (module.out,), dtype=jnp.float32)
    carry = (zeros, zeros) if cell == "lstm" else zeros
    xs, ms = jnp.moveaxis(x, -2, 0), jnp.moveaxis(mask, -1, 0)  # slots first, in order
    carry = _SlotScan(module.out, cell, name="scan")(carry, xs, ms)
    z = carry[1] if cell == "lstm" else carry  # OptimizedLSTMCell carry is (c, h)
    chex.assert_shape(z, mask.shape[:-1] + (module.out,))
    return z


class LSTMEncoder(SlotEncoder):
    """LSTM over slots in order (nearest first), skipping padded slots, [..., N, F] -> [..., out].

    Each slot is first embedded by an activated MLP with widths `hidden` (none if
    empty); z is the final hidden state h (zeros when all slots are masked).
    """

    @nn.compact
    def __call__(self, obstacles, mask) -> jax.Array:
        return _recurrent_encode(self, obstacles, mask, "lstm")


class RNNEncoder(SlotEncoder):
    """Elman RNN (flax SimpleCell, tanh) over slots in order, skipping padded slots.

    Same layout as `LSTMEncoder`: [..., N, F] -> final hidden state [..., out].
    """

    @nn.compact
    def __call__(self, obstacles, mask) -> jax.Array:
        return _recurrent_encode(self, obstacles, mask, "rnn")


_ENCODERS: dict[str, type[nn.Module]] = {
    "attention": AttentionEncoder,
    "lstm": LSTMEncoder,
    "mlp": MLPEncoder,
    "rnn": RNNEncoder,
}


def make_encoder(
    kind: str, *, hidden: tuple[int, ...] = (64,), out: int = 64, activation: Activation = nn.relu,
    slot_fraction: float = 0.0,
) -> nn.Module:  # fmt: skip
    """Obstacle encoder module of `kind` ("attention" | "lstm" | "mlp" | "rnn");
    `slot_fraction` > 0: the attention encoder's slot MLP on the valid slots only."""
    if kind not in _ENCODERS:
        raise ValueError(f"unknown encoder kind {kind!r}; allowed: {', '.join(ENCODER_KINDS)}")
    extra = {"slot_fraction": slot_fraction} if slot_fraction and kind == "attention" else {}
    return _ENCODERS[kind](hidden=tuple(hidden), out=out, activation=activation, **extra)


class ObsTorso(nn.Module):
    """Features of a flat observation [..., OBS]: ego [..., E], or [ego, z] with an
    obstacle encoder over the max_obstacles slots, or (encoder "flat") the whole flat
    observation, obstacle slots and mask included, for a plain MLP over all of it (the
    form other libraries' DDPG takes; `msmar bench peers` uses it). With `slot_context`,
    the encoder reads each slot's features followed by the ego block [..., N, F + E], so
    its per-slot MLP can relate an obstacle to the aircraft's own motion (a padded slot
    stays zero, ego included). `slot_fraction`: the attention encoder's (`AttentionEncoder`)."""

    max_obstacles: int
    encoder: str | None = None
    encoder_hidden: Sequence[int] = (64,)
    encoder_out: int = 64
    slot_context: bool = False
    slot_fraction: float = 0.0

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        ego = obs[..., :EGO_SIZE]
        if self.encoder is None:
            return ego
        if self.encoder == FLAT:
            return obs
        n, f = self.max_obstacles, OBSTACLE_FEATURES
        obstacles = obs[..., EGO_SIZE : EGO_SIZE + n * f].reshape(obs.shape[:-1] + (n, f))
        mask = obs[..., EGO_SIZE + n * f : EGO_SIZE + n * f + n]
        if self.slot_context:
            context = jnp.broadcast_to(ego[..., None, :], obstacles.shape[:-1] + (EGO_SIZE,))
            obstacles = jnp.concatenate([obstacles, context], axis=-1)
        enc = make_encoder(self.encoder, hidden=tuple(self.encoder_hidden), out=self.encoder_out,
                           slot_fraction=self.slot_fraction)  # fmt: skip
        return jnp.concatenate([ego, enc(obstacles, mask)], axis=-1)


class Actor(nn.Module):
    """Deterministic policy: obs [..., OBS] -> action [..., 3] in (-1, 1) (tanh)."""

    hidden: Sequence[int]
    action_size: int
    max_obstacles: int
    encoder: str | None = None
    slot_fraction: float = 0.0  # the attention encoder's (`AttentionEncoder`)

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        x = ObsTorso(self.max_obstacles, self.encoder, slot_fraction=self.slot_fraction)(obs)
        return jnp.tanh(MLP((*self.hidden, self.action_size))(x))


class Critic(nn.Module):
    """Q(s, a): obs [..., OBS], action [..., 3] -> [...]."""

    hidden: Sequence[int]
    max_obstacles: int
    encoder: str | None = None
    slot_fraction: float = 0.0  # the attention encoder's (`AttentionEncoder`)

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        x = ObsTorso(self.max_obstacles, self.encoder, slot_fraction=self.slot_fraction)(obs)
        return MLP((*self.hidden, 1))(jnp.concatenate([x, action], axis=-1))[..., 0]
