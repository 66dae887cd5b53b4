"""Obstacle encoders: NumPy oracles, masking invariances and the factory."""

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from msmar_jax.core.networks import (
    ENCODER_KINDS,
    MLP,
    AttentionEncoder,
    LSTMEncoder,
    MLPEncoder,
    ObsTorso,
    RNNEncoder,
    make_encoder,
)

N, F, HIDDEN, OUT = 6, 4, (8,), 5
KEY = jax.random.PRNGKey(0)


def _obstacles(seed, shape):
    return np.random.default_rng(seed).normal(size=shape).astype(np.float32)


@functools.cache
def _params(module):
    """Random N(0, 0.5^2) parameters of the module's [N, F] layout (shapes do not depend on B).

    Shapes come from jax.eval_shape (nothing compiled: flax's random init costs
    seconds of XLA compile per module on CPU); nonzero biases also exercise more.
    """
    shapes = jax.eval_shape(module.init, KEY, jnp.zeros((N, F)), jnp.ones(N, bool))
    rng = np.random.default_rng(1234)
    return jax.tree.map(
        lambda x: jnp.asarray(0.5 * rng.standard_normal(x.shape), dtype=x.dtype), shapes
    )


@functools.partial(jax.jit, static_argnums=0)
def _apply(module, params, obstacles, mask):
    """module.apply, compiled once per module and shape (eager flax is slow on CPU)."""
    return module.apply(params, obstacles, mask)


@functools.partial(jax.jit, static_argnums=0)
def _grads(module, params, obstacles, mask):
    """d sum(z * c) / d (params, obstacles) for a fixed non-uniform cotangent c."""
    c = jnp.arange(1.0, OUT + 1.0)

    def loss(p, o):
        return jnp.sum(module.apply(p, o, mask) * c)

    return jax.grad(loss, argnums=(0, 1))(params, obstacles)


def _assert_tree_equal(a, b):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def _assert_tree_finite(a):
    assert all(bool(jnp.isfinite(x).all()) for x in jax.tree.leaves(a))


def _relu(x):
    return np.maximum(x, 0.0)


def _dense(p, x):
    return x @ np.asarray(p["kernel"]) + (np.asarray(p["bias"]) if "bias" in p else 0.0)


# ---------------------------------------------------------------------------
# Attention


def np_slot_features(params, x, mask):
    """NumPy h_i [M, OUT] of the valid rows of x [N, F]."""
    p = params["params"]["slot_mlp"]
    return _dense(p["out"], _relu(_dense(p["hidden_0"], x[mask])))


def np_logits(params, x, mask):
    """NumPy e_i = q . h_i [M] of the valid rows."""
    return np_slot_features(params, x, mask) @ np.asarray(params["params"]["query"])


def np_attention(params, x, mask):
    """NumPy eqs. 13-15 over the valid rows of x [N, F] only."""
    h = np_slot_features(params, x, mask)
    e = np_logits(params, x, mask)
    if e.size == 0:
        return np.zeros(OUT)
    a = np.exp(e - e.max())
    return (a / a.sum()) @ h


def test_attention_matches_numpy_oracle():
    enc = AttentionEncoder(HIDDEN, OUT)
    obs = _obstacles(1, (3, N, F)) * 3.0  # larger logits exercise the max shift
    mask = np.array([[1, 0, 1, 1, 0, 0], [1, 1, 1, 1, 1, 1], [0, 0, 0, 1, 0, 0]], bool)
    params = _params(enc)
    z = np.asarray(_apply(enc, params, obs, mask))
    assert z.shape == (3, OUT)
    want = np.stack([np_attention(params, obs[b].astype(np.float64), mask[b]) for b in range(3)])
    np.testing.assert_allclose(z, want, rtol=1e-5, atol=1e-6)  # float32 vs float64


def test_slot_context_reads_each_valid_slot_with_the_ego_block():
    # ObsTorso(slot_context=True) = [ego, attention over the rows [slot_i, ego] of the
    # valid slots]: the NumPy oracle on the hand-built rows; padded slots (junk written
    # into them) change nothing.
    from envs.observation import EGO_SIZE, OBSTACLE_FEATURES, observation_size

    n = 4
    torso = ObsTorso(n, "attention", encoder_hidden=HIDDEN, encoder_out=OUT, slot_context=True)
    rng = np.random.default_rng(7)
    obs = rng.normal(size=(2, observation_size(n))).astype(np.float32)
    mask = np.array([[1, 0, 1, 0], [1, 1, 1, 1]], np.float32)
    obs[:, EGO_SIZE + n * OBSTACLE_FEATURES :] = mask
    params = jax.tree.map(
        lambda x: jnp.asarray(0.5 * rng.standard_normal(x.shape), x.dtype),
        jax.eval_shape(torso.init, KEY, jnp.zeros_like(obs)),
    )
    enc = {"params": params["params"]["AttentionEncoder_0"]}
    assert enc["params"]["slot_mlp"]["hidden_0"]["kernel"].shape[0] == OBSTACLE_FEATURES + EGO_SIZE
    out = np.asarray(jax.jit(torso.apply)(params, obs))
    for b in range(2):
        ego = obs[b, :EGO_SIZE].astype(np.float64)
        slots = obs[b, EGO_SIZE : EGO_SIZE + n * OBSTACLE_FEATURES].reshape(n, -1)
        rows = np.concatenate([slots, np.broadcast_to(ego, (n, EGO_SIZE))], axis=1)
        want = np.concatenate([ego, np_attention(enc, rows, mask[b].astype(bool))])
        np.testing.assert_allclose(out[b], want, rtol=1e-5, atol=1e-5)
    junk = obs.copy()
    junk[0, EGO_SIZE + OBSTACLE_FEATURES : EGO_SIZE + 2 * OBSTACLE_FEATURES] = 1e6  # slot 1 padded
    np.testing.assert_array_equal(np.asarray(jax.jit(torso.apply)(params, junk)), out)


def test_slot_fraction_runs_the_slot_mlp_on_the_valid_slots_only():
    # slot_fraction: the same z and gradients as every slot (float32 rounding apart: the
    # weight gradients sum over other rows); a call with more valid slots than the
    # gathered rows, or with fewer rows than COMPACT_MIN_ROWS, is every slot's, bitwise.
    from msmar_jax.core.networks import COMPACT_MIN_ROWS

    b = COMPACT_MIN_ROWS // N + 1
    obs = _obstacles(21, (b, N, F))
    mask = np.arange(N)[None] < np.random.default_rng(22).integers(0, 3, size=(b, 1))
    full, compact = AttentionEncoder(HIDDEN, OUT), AttentionEncoder(HIDDEN, OUT, slot_fraction=0.4)
    params = _params(full)
    assert 0.1 < mask.mean() < 0.4  # a real compaction: ceil(0.4 x rows) gathered rows
    np.testing.assert_allclose(_apply(compact, params, obs, mask), _apply(full, params, obs, mask),
                               rtol=1e-6, atol=1e-6)  # fmt: skip
    want = np.stack([np_attention(params, obs[i].astype(np.float64), mask[i]) for i in range(b)])
    np.testing.assert_allclose(_apply(compact, params, obs, mask), want, rtol=1e-5, atol=1e-5)
    for a, c in zip(jax.tree.leaves(_grads(full, params, obs, mask)),
                    jax.tree.leaves(_grads(compact, params, obs, mask)), strict=True):  # fmt: skip
        np.testing.assert_allclose(c, a, rtol=1e-5, atol=1e-5)
    crowded = np.ones_like(mask)  # every slot valid: more than 0.4 of the rows
    _assert_tree_equal(_grads(compact, params, obs, crowded), _grads(full, params, obs, crowded))
    small = obs[: COMPACT_MIN_ROWS // N - 1], mask[: COMPACT_MIN_ROWS // N - 1]
    _assert_tree_equal(_grads(compact, params, *small), _grads(full, params, *small))


def test_attention_large_logits_are_stable():
    # Logits of order 1e3 overflow exp in float32 unless the valid-slot max is subtracted.
    enc = AttentionEncoder(HIDDEN, OUT)
    obs = _obstacles(13, (3, N, F)) * 1000.0
    mask = np.array([[1, 0, 1, 1, 0, 0], [1, 1, 1, 1, 1, 1], [0, 0, 0, 1, 0, 0]], bool)
    params = _params(enc)
    z = np.asarray(_apply(enc, params, obs, mask))
    logits = [np.abs(np_logits(params, obs[b].astype(np.float64), mask[b])).max() for b in range(3)]
    assert max(logits) > 200.0  # the case is really in the overflow regime
    want = np.stack([np_attention(params, obs[b].astype(np.float64), mask[b]) for b in range(3)])
    assert np.isfinite(z).all()
    np.testing.assert_allclose(z, want, rtol=1e-4, atol=1e-2)  # float32 on values ~1e3


def test_attention_gradients_finite_when_padding_logit_dominates():
    # A padded (zeroed) slot whose logit exceeds the valid max by > 400 would give
    # exp(> 400) = inf in the unselected where-branch and NaN gradients, unless the
    # padded exponent itself is neutralised.
    enc = AttentionEncoder(HIDDEN, OUT)
    params = jax.tree.map(np.array, _params(enc))
    p = params["params"]
    q = p["query"]
    p["slot_mlp"]["out"]["bias"] = p["slot_mlp"]["out"]["bias"] + 500.0 * q / (q @ q)
    zero_logit = np_logits(params, np.zeros((1, F)), np.ones(1, bool))[0]
    # A large input along the direction whose logit falls fastest puts the valid slot far below.
    rng = np.random.default_rng(14)
    dirs = rng.standard_normal((64, F))
    slope = np_logits(params, 1e3 * dirs, np.ones(64, bool)) - zero_logit
    x = 1e3 * dirs[np.argmin(slope)]
    obs = np.zeros((3, N, F), np.float32)
    obs[:, 0] = x
    mask = np.zeros((3, N), bool)
    mask[:, 0] = True
    valid_logit = np_logits(params, obs[0].astype(np.float64), mask[0])[0]
    assert zero_logit - valid_logit > 400.0  # exp of the gap overflows float32
    z = np.asarray(_apply(enc, params, obs, mask))
    np.testing.assert_allclose(
        z[0], np_slot_features(params, x[None], np.ones(1, bool))[0], rtol=1e-5
    )  # one valid slot: alpha = 1
    gp, gx = _grads(enc, params, obs, mask)
    _assert_tree_finite(gp)
    _assert_tree_finite(gx)


def test_attention_permutation_of_valid_slots():
    enc = AttentionEncoder(HIDDEN, OUT)
    obs = _obstacles(2, (N, F))
    mask = np.array([1, 1, 0, 1, 1, 0], bool)
    params = _params(enc)
    perm = np.random.default_rng(0).permutation(N)  # moves valid rows and padding around
    z = _apply(enc, params, obs, mask)
    z_perm = _apply(enc, params, obs[perm], mask[perm])
    np.testing.assert_allclose(np.asarray(z_perm), np.asarray(z), rtol=1e-6, atol=1e-6)
    # A change to a valid slot does change z (the check above can fail).
    obs2 = obs.copy()
    obs2[0] += 1.0
    assert not np.allclose(np.asarray(_apply(enc, params, obs2, mask)), np.asarray(z))


@pytest.mark.parametrize("cls", [AttentionEncoder, MLPEncoder, LSTMEncoder, RNNEncoder])
def test_padded_slots_change_neither_output_nor_gradients(cls):
    enc = cls(HIDDEN, OUT)
    obs = _obstacles(3, (3, N, F))
    mask = np.array([[1, 0, 1, 0, 1, 0], [1, 1, 1, 1, 0, 0], [1, 1, 1, 1, 1, 1]], bool)
    params = _params(enc)
    junk = obs.copy()
    junk[~mask] = np.array([1e6, -np.inf, np.nan, 3.0], np.float32)
    z, z_junk = _apply(enc, params, obs, mask), _apply(enc, params, junk, mask)
    np.testing.assert_array_equal(np.asarray(z_junk), np.asarray(z))
    (gp, gx), (gp_junk, gx_junk) = _grads(enc, params, obs, mask), _grads(enc, params, junk, mask)
    _assert_tree_equal(gp_junk, gp)
    np.testing.assert_array_equal(np.asarray(gx_junk), np.asarray(gx))
    assert np.all(np.asarray(gx)[~mask] == 0.0)  # nothing flows into padding
    assert np.any(np.asarray(gx)[mask] != 0.0)


def test_attention_all_masked_is_zero_with_finite_gradients():
    enc = AttentionEncoder(HIDDEN, OUT)
    obs = _obstacles(4, (3, N, F))
    mask = np.zeros((3, N), bool)
    params = _params(enc)
    for o in (obs, np.full_like(obs, np.nan)):
        z = np.asarray(_apply(enc, params, o, mask))
        np.testing.assert_array_equal(z, np.zeros((3, OUT), np.float32))
        gp, gx = _grads(enc, params, o, mask)
        _assert_tree_finite(gp)
        _assert_tree_finite(gx)


def test_attention_vmap_matches_unpadded_items():
    enc = AttentionEncoder(HIDDEN, OUT)
    obs = _obstacles(5, (3, N, F))
    rng = np.random.default_rng(6)
    mask = np.zeros((3, N), bool)
    for b, count in enumerate([1, 3, 6]):  # different valid counts, scattered slots
        mask[b, rng.choice(N, count, replace=False)] = True
    params = _params(enc)
    z = jax.vmap(lambda o, m: _apply(enc, params, o, m))(obs, mask)
    for b in range(3):
        rows = obs[b][mask[b]]
        want = _apply(enc, params, rows, np.ones(len(rows), bool))  # attention over valid rows only
        np.testing.assert_allclose(np.asarray(z[b]), np.asarray(want), rtol=1e-6, atol=1e-6)


def test_float_mask_equals_bool_mask():
    enc = AttentionEncoder(HIDDEN, OUT)
    obs = _obstacles(7, (3, N, F))
    mask = np.array([[1, 0, 1, 0, 0, 1], [0, 1, 1, 1, 1, 0], [0] * 6], bool)
    params = _params(enc)
    np.testing.assert_array_equal(
        np.asarray(_apply(enc, params, obs, mask.astype(np.float32))),
        np.asarray(_apply(enc, params, obs, mask)),
    )


# ---------------------------------------------------------------------------
# MLP, LSTM, RNN


def test_mlp_encoder_matches_numpy_oracle():
    enc = MLPEncoder(HIDDEN, OUT)
    obs = _obstacles(8, (3, N, F))
    mask = np.array([[1, 1, 0, 0, 0, 0], [1] * 6, [0] * 6], bool)
    params = _params(enc)
    p = params["params"]["mlp"]
    x = np.where(mask[..., None], obs, 0.0).reshape(3, N * F)
    x = np.concatenate([x, mask.astype(np.float64)], axis=-1)
    want = _dense(p["out"], _relu(_dense(p["hidden_0"], x)))
    np.testing.assert_allclose(
        np.asarray(_apply(enc, params, obs, mask)), want, rtol=1e-5, atol=1e-6
    )


def np_rnn(params, x):
    """NumPy Elman RNN over rows of x [M, F] (all valid): h = tanh(x W_i + b_i + h W_h)."""
    p = params["params"]
    e = _relu(_dense(p["slot_mlp"]["out"], x))
    c = p["scan"]["cell"]
    h = np.zeros(OUT)
    for row in e:
        h = np.tanh(_dense(c["i"], row) + _dense(c["h"], h))
    return h


def np_lstm(params, x):
    """NumPy LSTM (flax's OptimizedLSTMCell: gates i, f, g, o) over rows of x [M, F]."""
    p = params["params"]
    e = _relu(_dense(p["slot_mlp"]["out"], x))
    cell = p["scan"]["cell"]
    c, h = np.zeros(OUT), np.zeros(OUT)
    sigmoid = lambda v: 1.0 / (1.0 + np.exp(-v))  # noqa: E731
    for row in e:
        gate = {g: _dense(cell[f"h{g}"], h) + _dense(cell[f"i{g}"], row) for g in "ifgo"}
        c = sigmoid(gate["f"]) * c + sigmoid(gate["i"]) * np.tanh(gate["g"])
        h = sigmoid(gate["o"]) * np.tanh(c)
    return h


class _FlaxStep(nn.Module):
    """The oracle step: flax's own cell, a padded slot keeping the carry."""

    cell: str

    @nn.compact
    def __call__(self, carry, inputs):
        x, m = inputs
        cell = nn.OptimizedLSTMCell if self.cell == "lstm" else nn.SimpleCell
        new, _ = cell(OUT, name="cell")(carry, x)
        return jax.tree.map(lambda n, o: jnp.where(m[..., None], n, o), new, carry), None


class _FlaxRecurrent(nn.Module):
    """The encoder written with `nn.scan` over flax's cell (every slot computed)."""

    cell: str

    @nn.compact
    def __call__(self, obstacles, mask):
        x = jnp.where(mask[..., None], obstacles, 0.0)
        x = nn.relu(MLP(HIDDEN, nn.relu, named_layers=True, name="slot_mlp")(x))
        zeros = jnp.zeros(mask.shape[:-1] + (OUT,))
        carry = (zeros, zeros) if self.cell == "lstm" else zeros
        scan = nn.scan(_FlaxStep, variable_broadcast="params", split_rngs={"params": False})
        carry, _ = scan(self.cell, name="scan")(carry, (jnp.moveaxis(x, -2, 0), mask.T))
        return carry[1] if self.cell == "lstm" else carry


@pytest.mark.parametrize("cls,cell", [(LSTMEncoder, "lstm"), (RNNEncoder, "rnn")])
def test_recurrent_is_bitwise_flax_cell_scan(cls, cell):
    """Skipping a slot padded in every row changes no bit of z or of any gradient, and
    the parameters (names, shapes, init) are flax's cell's."""
    enc, ref = cls(HIDDEN, OUT), _FlaxRecurrent(cell)
    obs = _obstacles(13, (4, N, F))
    counts = np.array([0, 1, 3, 2])  # filled nearest first: slots 3-5 padded in every row
    mask = np.arange(N)[None, :] < counts[:, None]
    mask[3, 3] = True  # slot 3 filled in one row only: computed, masked elsewhere
    init = enc.init(KEY, obs, mask)
    _assert_tree_equal(ref.init(KEY, obs, mask), init)
    params = _params(enc)
    np.testing.assert_array_equal(
        np.asarray(_apply(enc, params, obs, mask)), np.asarray(_apply(ref, params, obs, mask))
    )
    ours, theirs = _grads(enc, params, obs, mask), _grads(ref, params, obs, mask)
    _assert_tree_equal(ours, theirs)
    assert np.any(np.asarray(ours[0]["params"]["scan"]["cell"]["h" if cell == "rnn" else "hf"]
                             ["kernel"]) != 0.0)  # fmt: skip


@pytest.mark.parametrize("cls", [LSTMEncoder, RNNEncoder])
def test_recurrent_skips_padded_slots(cls):
    enc = cls(HIDDEN, OUT)
    valid_rows = _obstacles(9, (3, F))
    slots = [0, 2, 3]  # padding interleaved (1) and at the end (4, 5)
    obs = _obstacles(10, (N, F)) * 100.0  # junk everywhere, then the real rows
    obs[slots] = valid_rows
    mask = np.zeros(N, bool)
    mask[slots] = True
    params = _params(enc)
    z_unpadded = _apply(enc, params, valid_rows, np.ones(3, bool))
    z_padded = _apply(enc, params, obs, mask)
    np.testing.assert_allclose(np.asarray(z_padded), np.asarray(z_unpadded), rtol=1e-6, atol=1e-6)
    # Order matters (nearest first is the caller's job): reversing the rows changes z.
    z_rev = _apply(enc, params, valid_rows[::-1], np.ones(3, bool))
    assert not np.allclose(np.asarray(z_rev), np.asarray(z_unpadded))
    # All masked leaves the zero initial carry.
    z_none = _apply(enc, params, obs, np.zeros(N, bool))
    np.testing.assert_array_equal(np.asarray(z_none), np.zeros(OUT, np.float32))
    oracle = np_rnn if cls is RNNEncoder else np_lstm
    want = oracle(params, valid_rows.astype(np.float64))
    np.testing.assert_allclose(np.asarray(z_unpadded), want, rtol=1e-5, atol=1e-6)


def test_recurrent_vmap_matches_unpadded_items():
    enc = LSTMEncoder(HIDDEN, OUT)
    obs = _obstacles(11, (3, N, F))
    mask = np.array([[1, 0, 0, 1, 0, 0], [1, 1, 1, 1, 1, 1], [0, 1, 0, 1, 0, 1]], bool)
    params = _params(enc)
    z = jax.vmap(lambda o, m: _apply(enc, params, o, m))(obs, mask)
    for b in range(3):
        rows = obs[b][mask[b]]
        want = _apply(enc, params, rows, np.ones(len(rows), bool))
        np.testing.assert_allclose(np.asarray(z[b]), np.asarray(want), rtol=1e-6, atol=1e-6)


# ---------------------------------------------------------------------------
# Factory


def test_make_encoder_kinds_and_batch_axes():
    obs = _obstacles(12, (2, 3, N, F))
    mask = np.random.default_rng(1).random((2, 3, N)) < 0.5
    classes = {
        "attention": AttentionEncoder,
        "mlp": MLPEncoder,
        "lstm": LSTMEncoder,
        "rnn": RNNEncoder,
    }
    assert set(ENCODER_KINDS) == set(classes)
    for kind, cls in classes.items():
        enc = make_encoder(kind, hidden=HIDDEN, out=OUT)
        assert type(enc) is cls and enc.out == OUT and enc.hidden == HIDDEN
        params = _params(enc)
        z = _apply(enc, params, obs, mask)
        assert z.shape == (2, 3, OUT) and z.dtype == jnp.float32
        # Leading axes are plain batch axes: same as applying item by item.
        np.testing.assert_allclose(
            np.asarray(z[1, 2]),
            np.asarray(_apply(enc, params, obs[1, 2], mask[1, 2])),
            rtol=1e-6,
            atol=1e-6,
        )


def test_make_encoder_rejects_unknown_kind():
    with pytest.raises(ValueError, match="allowed: attention, lstm, mlp, rnn"):
        make_encoder("transformer")


def test_mask_shape_is_checked():
    enc = AttentionEncoder(HIDDEN, OUT)
    with pytest.raises(AssertionError):
        enc.init(KEY, np.zeros((N, F)), np.ones(N + 1, bool))
