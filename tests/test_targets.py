"""Reach-avoid, window and TD safety targets against golden cases and NumPy brute force."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from msmar_jax.core.targets import (
    episode_reach_avoid_values,
    reach_avoid_values,
    td_safety_target,
    transition_window_targets,
    window_targets,
)

# ---------------------------------------------------------------------------
# Brute-force float64 references: one explicit walk per start index.


def ref_reach_avoid(l, g, last):
    """V [T] by the backward recursion, one scalar at a time."""
    t_len = len(l)
    v = np.zeros(t_len)
    for t in range(t_len - 1, -1, -1):
        if last[t] or t == t_len - 1:
            v[t] = max(l[t], g[t])
        else:
            v[t] = max(g[t], min(l[t], v[t + 1]))
    return v


def ref_window(g, terminated, truncated, n):
    """State-indexed: walk from s_t through at most k further states of the same episode."""
    t_len = len(g)
    y, valid = np.zeros((t_len, n)), np.zeros((t_len, n), bool)
    for t in range(t_len):
        for k in range(1, n + 1):
            vals, ok, cur = [g[t]], True, t
            for _ in range(k):
                if terminated[cur]:
                    break  # clipped at the terminal state
                if truncated[cur] or cur + 1 >= t_len:
                    ok = False  # the next state is unknown
                    break
                cur += 1
                vals.append(g[cur])
            y[t, k - 1], valid[t, k - 1] = max(vals), ok
    return y, valid


def ref_transition_window(g, g_next, terminated, truncated, n):
    """Transition-indexed: states s_t = g[t], then g_next along transitions of one episode."""
    t_len = len(g)
    y, valid = np.zeros((t_len, n)), np.zeros((t_len, n), bool)
    for t in range(t_len):
        for k in range(1, n + 1):
            vals, ok, cur = [g[t], g_next[t]], True, t
            for _ in range(k - 1):
                if terminated[cur]:
                    break
                if truncated[cur] or cur + 1 >= t_len:
                    ok = False
                    break
                cur += 1
                vals.append(g_next[cur])
            y[t, k - 1], valid[t, k - 1] = max(vals), ok
    return y, valid


def ref_td(g, g_next, v_next, terminated, truncated, gamma, n):
    """n-step TD safety backup per start index, following the docstring's rules literally."""
    t_len = len(g)
    w0, valid = np.zeros(t_len), np.ones(t_len, bool)
    for t in range(t_len):
        steps, cur = [], t
        for j in range(n):
            steps.append(cur)
            if terminated[cur]:
                tail = g_next[cur]
                break
            if truncated[cur] or j == n - 1:
                tail = v_next[cur]
                break
            if cur == t_len - 1:
                tail, valid[t] = v_next[cur], False
                break
            cur += 1
        w = tail
        for s in reversed(steps):
            w = (1 - gamma) * g[s] + gamma * max(g[s], w)
        w0[t] = w
    return w0, valid


def random_episodes(rng, t_len):
    """A consistent stream from one env: states with per-state end flags, and its transitions.

    Returns (states, transitions): states = (g, terminated, truncated) over every
    state including each episode's last one; transitions = (g, g_next, terminated,
    truncated, state_index) with state_index[t] the state-stream index of s_t.
    """
    gs, term_s, trunc_s = [], [], []
    while len(gs) < t_len:
        length = int(rng.integers(1, 9))
        end = rng.choice(["terminated", "truncated"], p=[0.55, 0.45])
        gs.extend(rng.uniform(-1.0, 1.0, length))
        term_s.extend([False] * (length - 1) + [end == "terminated"])
        trunc_s.extend([False] * (length - 1) + [end == "truncated"])
    g, te, tr = np.array(gs[:t_len]), np.array(term_s[:t_len]), np.array(trunc_s[:t_len])
    # The array end cuts the final episode (an open tail). Transitions start at
    # every state that is not an episode's last state nor the array's last state.
    idx = [i for i in range(t_len - 1) if not (te[i] or tr[i])]
    idx = np.array(idx, dtype=int)
    nxt = idx + 1
    transitions = (g[idx], g[nxt], te[nxt], tr[nxt], idx)
    return (g, te, tr), transitions


# ---------------------------------------------------------------------------
# Golden cases. Tolerance: none. max and min commute with float32 rounding
# (rounding is monotone), and these recursions only select inputs, so the
# float32 result must equal float32(golden) bit for bit.


def test_reach_avoid_golden(golden):
    episodes = golden["reach_avoid"]["episodes"]
    assert len(episodes) > 0
    # All episodes back to back in one stream, restarted at each last step.
    l = np.concatenate([ep["l"] for ep in episodes])
    g = np.concatenate([ep["g"] for ep in episodes])
    last = np.concatenate([np.arange(len(ep["l"])) == len(ep["l"]) - 1 for ep in episodes])
    want = np.concatenate([ep["V"] for ep in episodes])
    got = reach_avoid_values(l, g, last)
    assert got.dtype == jnp.float32
    np.testing.assert_array_equal(np.asarray(got), np.float32(want))
    for ep in episodes[:3]:  # the single-episode convenience
        got = episode_reach_avoid_values(np.asarray(ep["l"]), np.asarray(ep["g"]))
        np.testing.assert_array_equal(np.asarray(got), np.float32(ep["V"]))


def _pad_rows(seqs, fill):
    """Stack ragged sequences into [B, L] rows, padding after each with `fill`."""
    width = max(len(x) for x in seqs)
    return np.stack([np.concatenate([x, np.full(width - len(x), fill)]) for x in seqs])


def test_window_targets_golden(golden):
    episodes = golden["window_targets"]["episodes"]
    assert len(episodes) > 0 and {ep["n"] for ep in episodes} == {5}
    # One batched call: row b holds episode b, then padding whose g (= 5, above any
    # real g) must never leak back across the terminal step into the episode.
    lengths = [len(ep["g"]) for ep in episodes]
    g = _pad_rows([np.asarray(ep["g"]) for ep in episodes], 5.0)
    terminated = np.arange(g.shape[1])[None, :] == np.asarray(lengths)[:, None] - 1
    y, valid = window_targets(g, terminated, np.zeros_like(terminated), n=5)
    # As transitions s_t -> s_{t+1}: every state but the terminal one.
    y_tr, valid_tr = transition_window_targets(
        g[:, :-1], g[:, 1:], terminated[:, 1:], np.zeros_like(terminated[:, 1:]), n=5
    )
    y, valid, y_tr, valid_tr = (np.asarray(a) for a in (y, valid, y_tr, valid_tr))
    for b, ep in enumerate(episodes):
        want, t_len = np.float32(ep["y"]), lengths[b]
        # terminated: windows past the end are clipped, never masked
        assert valid[b, :t_len].all()
        np.testing.assert_array_equal(y[b, :t_len], want)
        assert valid_tr[b, : t_len - 1].all()
        np.testing.assert_array_equal(y_tr[b, : t_len - 1], want[:-1])


def test_window_targets_golden_concatenated(golden):
    episodes = golden["window_targets"]["episodes"]
    g = np.concatenate([ep["g"] for ep in episodes])
    terminated = np.concatenate([np.arange(len(ep["g"])) == len(ep["g"]) - 1 for ep in episodes])
    y, valid = window_targets(g, terminated, np.zeros_like(terminated), n=5)
    assert np.asarray(valid).all()
    np.testing.assert_array_equal(
        np.asarray(y), np.float32(np.concatenate([ep["y"] for ep in episodes]))
    )


# ---------------------------------------------------------------------------
# Brute force on random streams with terminations, truncations and resets.


def test_reach_avoid_random_vs_bruteforce():
    rng = np.random.default_rng(0)
    l = rng.uniform(-1, 1, (6, 40))
    g = rng.uniform(-1, 1, (6, 40))
    last = rng.random((6, 40)) < 0.15
    got = np.asarray(jax.jit(reach_avoid_values)(l, g, last))  # leading batch axis
    want = np.stack([ref_reach_avoid(*x) for x in zip(l, g, last, strict=True)])
    np.testing.assert_array_equal(got, np.float32(want))  # selections only: exact


@pytest.mark.parametrize("n", [1, 3, 6])
def test_window_targets_random_vs_bruteforce(n):
    rng = np.random.default_rng(n)
    streams = [random_episodes(rng, 37)[0] for _ in range(8)]
    g, te, tr = (np.stack(a) for a in zip(*streams, strict=True))
    y, valid = jax.vmap(lambda a, b, c: window_targets(a, b, c, n=n))(g, te, tr)
    assert y.shape == valid.shape == (8, 37, n)
    for i in range(8):
        want_y, want_valid = ref_window(g[i], te[i], tr[i], n)
        np.testing.assert_array_equal(np.asarray(valid[i]), want_valid)
        np.testing.assert_array_equal(np.asarray(y[i]), np.float32(want_y))
    assert (~np.asarray(valid)).any() and np.asarray(valid).any()  # both cases occur


@pytest.mark.parametrize("n", [1, 2, 5])
def test_transition_window_targets_random(n):
    rng = np.random.default_rng(10 + n)
    for _ in range(4):
        (gs, te_s, tr_s), (g, g_next, te, tr, idx) = random_episodes(rng, 45)
        y, valid = transition_window_targets(g, g_next, te, tr, n=n)
        want_y, want_valid = ref_transition_window(g, g_next, te, tr, n)
        np.testing.assert_array_equal(np.asarray(valid), want_valid)
        np.testing.assert_array_equal(np.asarray(y), np.float32(want_y))
        # Same answer as the state-indexed stream wherever the state stream is complete:
        # the transition buffer only lacks the open tail of the array, not interior states.
        ys, valid_s = window_targets(gs, te_s, tr_s, n=n)
        ys, valid_s = np.asarray(ys)[idx], np.asarray(valid_s)[idx]
        np.testing.assert_array_equal(np.asarray(valid), valid_s)
        np.testing.assert_array_equal(np.asarray(y), ys)


def test_window_shapes_and_errors():
    y, valid = window_targets(np.zeros((2, 3, 7)), np.zeros((2, 3, 7)), np.zeros((2, 3, 7)), n=4)
    assert y.shape == valid.shape == (2, 3, 7, 4) and y.dtype == jnp.float32
    assert valid.dtype == jnp.bool_
    with pytest.raises(ValueError, match="n must be >= 1"):
        window_targets(np.zeros(5), np.zeros(5), np.zeros(5), n=0)
    with pytest.raises(AssertionError):
        window_targets(np.zeros(5), np.zeros(4), np.zeros(5), n=2)


# ---------------------------------------------------------------------------
# TD safety backup.


def test_td_hand_computed_episode_ends():
    # n = 3, gamma_s = 0.5. Transitions 0-2 are one episode that terminates at
    # s_3 (g(s_3) = g_next[2] = 0.6); transition 3 starts a new episode and is
    # truncated at s_4 (V_target(s_4) = v_next[3] = 0.2). v_next[2] = 99 is unused.
    g = [0.1, -0.2, 0.3, -0.4]
    g_next = [-0.2, 0.3, 0.6, -0.5]
    v_next = [0.05, 0.0, 99.0, 0.2]
    terminated = [False, False, True, False]
    truncated = [False, False, False, True]
    # t = 2: W_1 = 0.6 (terminal);  W_0 = 0.5*0.3 + 0.5*max(0.3, 0.6) = 0.15 + 0.30 = 0.45
    # t = 1: W_2 = 0.6, W_1 = 0.45; W_0 = 0.5*(-0.2) + 0.5*max(-0.2, 0.45) = -0.1 + 0.225 = 0.125
    # t = 0: W_1 = 0.125;           W_0 = 0.5*0.1 + 0.5*max(0.1, 0.125) = 0.05 + 0.0625 = 0.1125
    # t = 3: W_1 = 0.2 (truncated); W_0 = 0.5*(-0.4) + 0.5*max(-0.4, 0.2) = -0.2 + 0.1 = -0.1
    w, valid = td_safety_target(g, g_next, v_next, terminated, truncated, gamma_s=0.5, n=3)
    # float32 arithmetic on O(1) numbers over <= 3 steps: a few ulps (~1e-7).
    np.testing.assert_allclose(np.asarray(w), [0.1125, 0.125, 0.45, -0.1], rtol=0, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(valid), [True, True, True, True])


def test_td_hand_computed_open_stream():
    # n = 2, gamma_s = 0.5, no episode end; g_next is not used (no termination).
    g = [0.1, -0.2, 0.3, -0.4]
    v_next = [0.5, 0.6, 0.7, 0.8]
    flags = [False] * 4
    # t = 0: W_2 = v_next[1] = 0.6; W_1 = -0.1 + 0.5*0.6 = 0.2;  W_0 = 0.05 + 0.5*0.2 = 0.15
    # t = 1: W_2 = v_next[2] = 0.7; W_1 = 0.15 + 0.5*0.7 = 0.5;  W_0 = -0.1 + 0.5*0.5 = 0.15
    # t = 2: W_2 = v_next[3] = 0.8; W_1 = -0.2 + 0.5*0.8 = 0.2;  W_0 = 0.15 + 0.5*0.3 = 0.3
    # t = 3: array ends after one step: W_1 = v_next[3] = 0.8; W_0 = -0.2 + 0.4 = 0.2, not valid
    w, valid = td_safety_target(g, g, v_next, flags, flags, gamma_s=0.5, n=2)
    np.testing.assert_allclose(np.asarray(w), [0.15, 0.15, 0.3, 0.2], rtol=0, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(valid), [True, True, True, False])


@pytest.mark.parametrize("n", [1, 2, 4])
def test_td_random_vs_bruteforce(n):
    rng = np.random.default_rng(100 + n)
    batch = []
    for _ in range(6):
        _, (g, g_next, te, tr, _) = random_episodes(rng, 80)
        t_len = 30
        v_next = rng.uniform(-1, 1, len(g))
        batch.append(tuple(a[:t_len] for a in (g, g_next, v_next, te, tr)))
    arrays = [np.stack(a) for a in zip(*batch, strict=True)]
    gammas = np.array([0.0, 0.5, 0.9, 0.99, 0.7, 1.0])

    def one(g, g_next, v_next, te, tr, gamma):
        return td_safety_target(g, g_next, v_next, te, tr, gamma_s=gamma, n=n)

    w, valid = jax.jit(jax.vmap(one))(*arrays, gammas)  # gamma_s traced per row
    for i in range(6):
        want_w, want_valid = ref_td(*(a[i] for a in arrays), gammas[i], n)
        np.testing.assert_array_equal(np.asarray(valid[i]), want_valid)
        # float32 vs float64 on |values| <= 1 over <= n steps: well under 1e-5.
        np.testing.assert_allclose(np.asarray(w[i]), want_w, rtol=0, atol=1e-5)
    assert (~np.asarray(valid)).any() == (n > 1)  # n = 1 never needs a second step


def test_td_gamma_zero_and_one_closed_forms():
    rng = np.random.default_rng(7)
    g, g_next, v_next = (rng.uniform(-1, 1, 12) for _ in range(3))
    flags = np.zeros(12, bool)
    w0, _ = td_safety_target(g, g_next, v_next, flags, flags, gamma_s=0.0, n=3)
    np.testing.assert_allclose(np.asarray(w0), np.float32(g), rtol=0, atol=0)  # W_0 = g(s_t)
    # gamma_s = 1: W_0 = max(g(s_t), ..., g(s_{t+n-1}), V_target(s_{t+n})) for full windows.
    w1, valid = td_safety_target(g, g_next, v_next, flags, flags, gamma_s=1.0, n=3)
    want = [max(g[t], g[t + 1], g[t + 2], v_next[t + 2]) for t in range(10)]
    np.testing.assert_array_equal(np.asarray(w1)[:10], np.float32(want))
    np.testing.assert_array_equal(np.asarray(valid), [True] * 10 + [False] * 2)
