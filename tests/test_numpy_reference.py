"""The JAX env against the independent float64 NumPy reference (envs/numpy_reference.py),
and the env's fast float32 trigonometry and unrolled threefry (envs.prng) against float64
NumPy and jax.random.

Both NumPy forms (per-env and batched) step from the same JAX-reset states with the
same random actions as the JAX env. Tolerances are float32 ones: positions ~1e4 m
carry ~1e-3 m of rounding per sub-step, angles ~1e-6 rad, observation entries ~1e-5.

An evader index may legitimately differ where two manoeuvres' float64 scores tie to
float32 precision (a near-tie); every mismatch is checked to be one, and that env is
left out of the comparison from then on.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import core, prng
from envs import numpy_reference as ref
from envs.dynamics import arccos, sin_cos, wrap_angle

SCORE_TIE = {"flee": 0.02, "advantage": 1e-4}  # float32 noise of a score [m | 1]
CLEAR_TIE = 0.05  # float32 noise of a clearance [m]
POS_ATOL = 0.02  # m per step taken
ANGLE_ATOL = 1e-5  # rad per step taken
OBS_ATOL = 2e-4

# make test: every scenario and every evader at least once (6 cases, each ~8-16 s of
# compile); make test-slow: the other pairs as well
SLOW = pytest.mark.slow
CASES = [
    ("pursuit", "flee"), pytest.param("pursuit", "advantage", marks=SLOW),
    pytest.param("pursuit", "straight", marks=SLOW),
    pytest.param("spheres", "flee", marks=SLOW), ("spheres", "advantage"),
    pytest.param("spheres", "straight", marks=SLOW),
    pytest.param("dynamic", "flee", marks=SLOW), pytest.param("dynamic", "advantage", marks=SLOW),
    ("dynamic", "straight"),
    ("cylinders", "flee"), pytest.param("cylinders", "advantage", marks=SLOW),
    pytest.param("cylinders", "straight", marks=SLOW),
    ("mixed", "flee"), ("spheres_paper", "advantage"),
]  # fmt: skip


B, ROUNDS = 48, 8  # envs per batch, steps per test (and batches of JAX starts)


def _env(scenario, evader):
    kw = {"n_obstacles": 5} if scenario != "pursuit" else {}
    env = envs.make(scenario, evader=evader, **kw)
    return env.config, env.params, ref.numpy_params(env.params)


@functools.cache
def _jax_starts(scenario):
    """ROUNDS + 1 batches of B JAX-reset starts (NumPy leaves), one compile per scenario
    (the evader kind does not change a start)."""
    cfg, params, _ = _env(scenario, "flee")
    keys = jax.random.split(jax.random.PRNGKey(7), (ROUNDS + 1) * B)
    gs = ref.to_numpy(jax.jit(jax.vmap(lambda k: core.reset(cfg, params, k)))(keys))
    return [jax.tree.map(lambda a, r=r: a[r * B : (r + 1) * B], gs) for r in range(ROUNDS + 1)]


@functools.cache
def _jax_step(scenario, evader):
    cfg, params, _ = _env(scenario, evader)
    return jax.jit(jax.vmap(lambda s, a: core.step(cfg, params, s, a)))


def _actions(rng, b):
    return rng.uniform(-1.0, 1.0, (b, 3)).astype(np.float32)


def _with_events(cfg, gs, b):
    """Rewrite some starts so the first step captures (evader 440 m ahead, head-on),
    crashes into an obstacle (one 700 m ahead) or into the floor (a dive at 1100 m):
    all within the step, at different sub-steps."""
    g = jax.tree.map(np.array, gs)  # writable copies
    p, e, ob = g.pursuer, g.evader, g.obstacles
    ux, uy, uz = (np.asarray(a) / p.v for a in ref.velocity(ref._stack_aircraft(p)))
    i = np.arange(b)
    cap = i % 4 == 1
    e.x[cap], e.y[cap] = (p.x + 440 * ux)[cap], (p.y + 440 * uy)[cap]
    e.z[cap] = (p.z + 440 * uz)[cap]
    e.psi[cap] = ((p.psi + np.pi) % (2 * np.pi) - np.pi)[cap]
    e.gamma[cap] = -p.gamma[cap]
    if cfg.has_obstacles:
        hit = i % 4 == 2
        ob.cx[hit, 0] = (p.x + 700 * ux)[hit]
        ob.cy[hit, 0] = (p.y + 700 * uy)[hit]
        ob.cz[hit, 0] = (p.z + 700 * uz)[hit]
        ob.active[hit, 0] = True
        ob.top[hit, 0] = np.where(ob.kind[hit, 0] == 1, p.z[hit] + 2000.0, 0.0)
        ob.radius[hit, 0] = 500.0
        ob.cz[hit, 0] = np.where(ob.kind[hit, 0] == 1, 0.0, ob.cz[hit, 0])
    dive = i % 4 == 3
    p.z[dive], p.gamma[dive] = 1100.0, np.float32(-np.radians(60.0))
    return jax.tree.map(jnp.asarray, g)


def _near_tie(kind, score, clear, a, b):
    """Whether manoeuvres a and b are equally good to float32 precision."""
    if abs(clear[a]) <= CLEAR_TIE or abs(clear[b]) <= CLEAR_TIE:
        return True
    if clear[a] >= 0 and clear[b] >= 0:
        return abs(score[a] - score[b]) <= SCORE_TIE[kind]
    return abs(clear[a] - clear[b]) <= CLEAR_TIE


def _check_choices(cfg, par, before, got_jax, got_np, live):
    """Mismatching evader choices must be near-ties; returns the envs that agree."""
    agree = got_jax == got_np
    for i in np.flatnonzero(live & ~agree):
        one = jax.tree.map(lambda a, i=i: a[i], before)
        ob = jax.tree.map(lambda a: a.astype(np.float64) if a.dtype.kind == "f" else a,
                          one.obstacles)  # fmt: skip
        score, clear = ref.game_table(
            cfg, par, ref._floats(one.pursuer), ref._floats(one.evader), ob
        )
        assert _near_tie(cfg.evader, score, clear, got_jax[i], got_np[i]), (
            f"env {i}: jax chose {got_jax[i]}, numpy {got_np[i]}; scores "
            f"{score[got_jax[i]]:.9g} vs {score[got_np[i]]:.9g}, clearances "
            f"{clear[got_jax[i]]:.4f} vs {clear[got_np[i]]:.4f}"
        )
    return live & agree


def _aircraft_close(a, b, live, steps, what):
    for f in ("x", "y", "z"):
        got, want = np.asarray(getattr(a, f))[live], np.asarray(getattr(b, f))[live]
        np.testing.assert_allclose(got, want, rtol=0, atol=POS_ATOL * steps, err_msg=f"{what}.{f}")
    np.testing.assert_allclose(np.asarray(a.v)[live], np.asarray(b.v)[live], rtol=1e-5,
                               atol=1e-3 * steps, err_msg=f"{what}.v")  # fmt: skip
    np.testing.assert_allclose(np.asarray(a.gamma)[live], np.asarray(b.gamma)[live], rtol=0,
                               atol=ANGLE_ATOL * steps, err_msg=f"{what}.gamma")  # fmt: skip
    dpsi = np.angle(np.exp(1j * (np.asarray(a.psi) - np.asarray(b.psi))))[live]
    np.testing.assert_allclose(dpsi, 0.0, atol=ANGLE_ATOL * steps, err_msg=f"{what}.psi")


def _single_steps(cfg, par, states, actions):
    outs = [ref.step_single(cfg, par, s, a) for s, a in zip(states, actions, strict=True)]
    return [o[0] for o in outs], np.stack([o[1] for o in outs]), outs


def _compare_step(cfg, par, jx, nb, live, steps):
    """Compare one JAX step result `jx` with the batched NumPy one `nb` on `live` envs."""
    (gj, oj, rj, ij), (gb, ob, rb, ib) = jx, nb
    _aircraft_close(gj.pursuer, gb.pursuer, live, steps, "pursuer")
    _aircraft_close(gj.evader, gb.evader, live, steps, "evader")
    for f in ("terminated", "truncated", "success", "crash", "danger"):
        np.testing.assert_array_equal(np.asarray(getattr(ij, f))[live], getattr(ib, f)[live], f)
    np.testing.assert_array_equal(np.asarray(gj.t)[live], gb.t[live])
    for f, atol in (("g", 1e-4), ("l", 1e-5), ("range", POS_ATOL * steps), ("d_obs", 0.05)):
        got, want = np.asarray(getattr(ij, f))[live], getattr(ib, f)[live]
        np.testing.assert_allclose(got, want, rtol=1e-6, atol=atol, err_msg=f)
    np.testing.assert_allclose(np.asarray(oj)[live], ob[live], rtol=0, atol=OBS_ATOL * steps)
    np.testing.assert_allclose(np.asarray(rj)[live], rb[live], rtol=1e-5, atol=1e-3)
    if cfg.has_obstacles:
        np.testing.assert_allclose(np.asarray(gj.obstacles.cx)[live], gb.obstacles.cx[live],
                                   rtol=0, atol=1e-2 * steps)  # fmt: skip


def _compare_single_batch(nb, singles, single_obs):
    """The per-env form equals the batched form to float64 rounding."""
    gb, ob = nb[0], nb[1]
    stacked = jax.tree.map(lambda *a: np.stack(a), *singles)
    for f in ("x", "y", "z", "v", "gamma", "psi"):
        for who in ("pursuer", "evader"):
            got, want = getattr(getattr(stacked, who), f), getattr(getattr(gb, who), f)
            np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-8)
    np.testing.assert_array_equal(stacked.evader_index, gb.evader_index)
    np.testing.assert_allclose(single_obs, ob, rtol=1e-12, atol=1e-10)


@pytest.mark.parametrize("scenario,evader", CASES)
def test_one_step_from_jax_states(scenario, evader):
    """Teacher-forced: every step starts both sides from the JAX state; the first step
    holds crafted captures and crashes (obstacle, floor) at different sub-steps."""
    cfg, params, par = _env(scenario, evader)
    step, starts = _jax_step(scenario, evader), _jax_starts(scenario)
    b, rng = B, np.random.default_rng(7)
    gs = _with_events(cfg, starts[0], b)
    events = {"success": 0, "crash": 0}
    for n in range(ROUNDS):
        actions = _actions(rng, b)
        before = ref.to_numpy(gs)
        jx = step(gs, jnp.asarray(actions))
        nb = ref.step_batch(cfg, par, before, actions)
        singles, single_obs, _ = _single_steps(
            cfg, par, [jax.tree.map(lambda a, i=i: a[i], before) for i in range(b)], actions
        )
        _compare_single_batch(nb, singles, single_obs)
        live = _check_choices(cfg, par, before, np.asarray(jx[0].evader_index),
                              nb[0].evader_index, np.ones(b, bool))  # fmt: skip
        assert live.mean() > 0.9
        _compare_step(cfg, par, jx, nb, live, 1)
        for k in events:
            events[k] += int(np.sum(getattr(nb[3], k)))
        done = np.asarray(jx[3].terminated) | np.asarray(jx[3].truncated)
        gs = jax.tree.map(jnp.asarray, ref.where_state(done, starts[n + 1], ref.to_numpy(jx[0])))
    assert events["success"] >= b // 8, events  # the crafted captures happened
    assert events["crash"] >= b // 8, events


@pytest.mark.parametrize(
    "scenario,evader",
    [("spheres", "flee"), ("dynamic", "advantage"), ("cylinders", "straight"),
     ("pursuit", "advantage")],
)  # fmt: skip
def test_rollout_from_jax_reset(scenario, evader):
    """Free-running: N steps of the JAX env and of both NumPy forms from the same starts."""
    cfg, params, par = _env(scenario, evader)
    step, b, n_steps = _jax_step(scenario, evader), B, 6
    gb, rng = _jax_starts(scenario)[1], np.random.default_rng(11)
    gj = jax.tree.map(jnp.asarray, gb)
    singles = [jax.tree.map(lambda a, i=i: a[i], gb) for i in range(b)]
    live = np.ones(b, bool)
    for n in range(n_steps):
        actions = _actions(rng, b)
        before = gb
        jx = step(gj, jnp.asarray(actions))
        nb = ref.step_batch(cfg, par, gb, actions)
        singles, single_obs, _ = _single_steps(cfg, par, singles, actions)
        _compare_single_batch(nb, singles, single_obs)
        live = _check_choices(cfg, par, before, np.asarray(jx[0].evader_index),
                              nb[0].evader_index, live)  # fmt: skip
        _compare_step(cfg, par, jx, nb, live, n + 1)
        live &= ~np.asarray(jx[3].terminated)
        gj, gb = jx[0], nb[0]
    assert live.mean() > 0.5


def test_numpy_reset_invariants():
    """NumPy starts obey docs/environment.md 2.3: no pursuer in a danger zone, nobody in a body."""
    rng = np.random.default_rng(0)
    for scenario in ("spheres", "cylinders", "mixed", "dynamic", "spheres_paper"):
        cfg, _, par = _env(scenario, "flee")
        gs = ref.reset_batch(cfg, par, rng, 512)
        d_p = ref.nearest(ref.surface_distance(gs.pursuer.x, gs.pursuer.y, gs.pursuer.z,
                                               gs.obstacles))  # fmt: skip
        d_e = ref.nearest(ref.surface_distance(gs.evader.x, gs.evader.y, gs.evader.z,
                                               gs.obstacles))  # fmt: skip
        assert np.all(d_p >= par.d_safe), scenario
        assert np.all(d_e > 0.0), scenario
        assert np.all(gs.obstacles.active.sum(axis=1) <= par.n_obstacles)


def test_prng_split_and_fold_in_equal_jax_random():
    """envs.prng (unrolled threefry) reproduces jax.random.split / fold_in bit for bit."""
    keys = jax.random.split(jax.random.PRNGKey(3), 64)
    for n in (1, 2, 5):
        got = jax.jit(jax.vmap(lambda k, n=n: prng.split(k, n)))(keys)
        np.testing.assert_array_equal(got, jax.vmap(lambda k, n=n: jax.random.split(k, n))(keys))
    for data in (0, 1, 2**31 + 5):
        got = jax.jit(jax.vmap(lambda k, d=data: prng.fold_in(k, d)))(keys)
        want = jax.vmap(lambda k, d=data: jax.random.fold_in(k, d))(keys)
        np.testing.assert_array_equal(got, want)


def test_prng_uniform_streams():
    """Uniforms lie in [0, 1) with mean 1/2 and variance 1/12; streams and keys differ."""
    key = jax.random.PRNGKey(0)
    u = np.asarray(prng.uniform(key, 200_001, 1), np.float64)
    assert u.min() >= 0.0 and u.max() < 1.0
    sigma = np.sqrt(1 / 12 / u.size)
    assert abs(u.mean() - 0.5) < 5 * sigma
    assert abs(u.var() - 1 / 12) < 5e-3 / 12
    other_stream = np.asarray(prng.uniform(key, 1000, 2))
    other_key = np.asarray(prng.uniform(jax.random.PRNGKey(1), 1000, 1))
    assert abs(np.corrcoef(u[:1000], other_stream)[0, 1]) < 0.15
    assert not np.array_equal(u[:1000], other_key)
    with pytest.raises(ValueError, match="stream"):
        prng.uniform(key, 4, 0)


def test_fast_trig_against_float64():
    """The float32 polynomial sin/cos/arccos of envs.dynamics against float64 NumPy, and the
    wrap into [-pi, pi)."""
    x = np.concatenate([np.linspace(-50.0, 50.0, 400_001), np.arange(-32, 33) * np.pi / 2])
    x32 = x.astype(np.float32)
    s, c = (np.asarray(a, np.float64) for a in jax.jit(sin_cos)(x32))
    np.testing.assert_allclose(s, np.sin(x32.astype(np.float64)), rtol=0, atol=2e-7)
    np.testing.assert_allclose(c, np.cos(x32.astype(np.float64)), rtol=0, atol=2e-7)
    u = np.concatenate([np.linspace(-1.0, 1.0, 200_001), 1 - np.logspace(-8, -1, 1000)])
    u32 = u.astype(np.float32)
    got = np.asarray(jax.jit(arccos)(u32), np.float64)
    np.testing.assert_allclose(got, np.arccos(u32.astype(np.float64)), rtol=0, atol=5e-7)
    assert float(arccos(np.float32(1.0))) == 0.0
    a = np.linspace(-20.0, 20.0, 100_001).astype(np.float32)
    w = np.asarray(jax.jit(wrap_angle)(a))
    assert np.all(w >= -np.pi) and np.all(w < np.pi)
    np.testing.assert_allclose(np.angle(np.exp(1j * (w - a.astype(np.float64)))), 0.0, atol=1e-5)
    inside = np.abs(a) < 3.0
    np.testing.assert_array_equal(w[inside], a[inside])
