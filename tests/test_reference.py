"""Reference pursuers (envs.reference) against oracles: action bounds, a closed-form
tail chase, and the shield's look-ahead checked with an independent NumPy integration
of docs/environment.md 2.1 and 2.4."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import core, reference
from envs.dynamics import N_MANOEUVRES, Aircraft, library

G = 9.81
MU_MAX = math.acos(1.0 / 8.0)
H = 5


# ----------------------------------------------------------------- NumPy oracle (float64)


def np_control(action):
    """docs/environment.md 2.1 action mapping: (n_x, n_z, mu) of a pursuer action [3]."""
    a = np.clip(np.asarray(action, np.float64), -1.0, 1.0)
    return 0.5 + 1.5 * a[0], 4.0 + 4.0 * a[1], MU_MAX * a[2]


def np_step(s, u, v_max, dt=1.0, substeps=4):
    """One step of the 3-DOF model: explicit Euler sub-steps, derivatives at the current
    state, then V, gamma clipped and psi wrapped. s = (x, y, z, V, gamma, psi)."""
    x, y, z, v, gam, psi = s
    n_x, n_z, mu = u
    h = dt / substeps
    for _ in range(substeps):
        dv = G * (n_x - math.sin(gam))
        dgam = G / v * (n_z * math.cos(mu) - math.cos(gam))
        dpsi = G * n_z * math.sin(mu) / (v * math.cos(gam))
        dx = v * math.cos(gam) * math.sin(psi)
        dy = v * math.cos(gam) * math.cos(psi)
        dz = v * math.sin(gam)
        x, y, z = x + h * dx, y + h * dy, z + h * dz
        v = min(max(v + h * dv, 50.0), v_max)
        gam = min(max(gam + h * dgam, -math.radians(80)), math.radians(80))
        psi = (psi + h * dpsi + math.pi) % (2 * math.pi) - math.pi
    return (x, y, z, v, gam, psi)


def np_g(s, spheres):
    """Failure margin g (docs/environment.md 2.4) with sphere obstacles [(cx, cy, cz, r)]."""
    x, y, z = s[:3]
    d = min((math.dist((x, y, z), c[:3]) - c[3] for c in spheres), default=1e9)
    return max(-1.0, (1000.0 - d) / 1000.0, (1500.0 - z) / 500.0, (z - 11500.0) / 500.0)


def np_worst_g(s, controls, spheres):
    """Max g over the step ends of flying `controls` (one (n_x, n_z, mu) per step)."""
    worst = -1.0
    for u in controls:
        s = np_step(s, u, 400.0)
        worst = max(worst, np_g(s, spheres))
    return worst


# ----------------------------------------------------------------- helpers


def aircraft(x, y, z, v, gamma, psi):
    f = jnp.float32
    return Aircraft(x=f(x), y=f(y), z=f(z), v=f(v), gamma=f(gamma), psi=f(psi))


def state_of(aircraft_tuple):
    a = aircraft_tuple
    return tuple(float(getattr(a, k)) for k in ("x", "y", "z", "v", "gamma", "psi"))


@pytest.fixture(scope="module")
def pursuit():
    cfg = envs.EnvConfig(scenario="pursuit", evader="straight")
    return cfg, envs.make_params(cfg)


@pytest.fixture(scope="module")
def spheres():
    cfg = envs.EnvConfig(scenario="spheres_paper", evader="straight")
    return cfg, envs.make_params(cfg)


reset = jax.jit(core.reset, static_argnums=0)


def game(cfg, params, pursuer, evader, obstacles=None):
    gs = reset(cfg, params, jax.random.PRNGKey(0))
    gs = gs.replace(pursuer=pursuer, evader=evader)
    return gs if obstacles is None else gs.replace(obstacles=obstacles)


def one_sphere(gs, cx, cy, cz, r):
    """The state's obstacles with only slot 0 active: a sphere at (cx, cy, cz), radius r."""
    o = gs.obstacles
    return o.replace(
        kind=o.kind.at[0].set(0), cx=o.cx.at[0].set(cx), cy=o.cy.at[0].set(cy),
        cz=o.cz.at[0].set(cz), radius=o.radius.at[0].set(r), top=o.top.at[0].set(0.0),
        vx=jnp.zeros_like(o.vx), vy=jnp.zeros_like(o.vy),
        active=jnp.zeros_like(o.active).at[0].set(True),
    )  # fmt: skip


# ----------------------------------------------------------------- lead pursuit


def test_lead_actions_inside_bounds(pursuit):
    """Over random (also extreme) states the action is finite and inside [-1, 1], and maps
    to overloads inside n_x in [-1, 2], n_z in [0, 8], |mu| <= mu_max."""
    cfg, params = pursuit
    n = 4096
    rng = np.random.default_rng(0)

    def draw(v_lo, v_hi):
        return Aircraft(
            x=jnp.asarray(rng.uniform(-2e4, 2e4, n), jnp.float32),
            y=jnp.asarray(rng.uniform(-2e4, 2e4, n), jnp.float32),
            z=jnp.asarray(rng.uniform(800.0, 12200.0, n), jnp.float32),
            v=jnp.asarray(rng.uniform(v_lo, v_hi, n), jnp.float32),
            gamma=jnp.asarray(rng.uniform(-1.0, 1.0, n) * math.radians(80), jnp.float32),
            psi=jnp.asarray(rng.uniform(-math.pi, math.pi, n), jnp.float32),
        )

    p, e = draw(50.0, 400.0), draw(50.0, 200.0)
    # a few exact extremes: co-located, gamma at the clip, minimum speed
    p = p.replace(gamma=p.gamma.at[:8].set(math.radians(80)), v=p.v.at[8:16].set(50.0))
    e = e.replace(x=e.x.at[16:24].set(p.x[16:24]), y=e.y.at[16:24].set(p.y[16:24]),
                  z=e.z.at[16:24].set(p.z[16:24]))  # fmt: skip
    gs0 = reset(cfg, params, jax.random.PRNGKey(0))
    gs = jax.tree.map(lambda a: jnp.broadcast_to(a, (n,) + a.shape), gs0)
    gs = gs.replace(pursuer=p, evader=e)
    act = np.asarray(jax.jit(jax.vmap(lambda s: reference.lead_pursuit(cfg, params, s)))(gs))
    assert act.shape == (n, 3)
    assert np.all(np.isfinite(act))
    assert act.min() >= -1.0 and act.max() <= 1.0
    n_x, n_z, mu = np_control(act.T)
    assert n_x.min() >= -1.0 - 1e-9 and n_x.max() <= 2.0 + 1e-9
    assert n_z.min() >= -1e-9 and n_z.max() <= 8.0 + 1e-9
    assert np.abs(mu).max() <= MU_MAX + 1e-9


VP, VE = 250.0, 150.0
# Speed held at VP: v_fast = v_turn = VP, and at short range VE + v_close = VP.
HOLD = reference.LeadGains(v_fast=VP, v_turn=VP, v_close=VP - VE)
STEPS = 60


def hold_policy(cfg, params, gs):
    return reference.lead_pursuit(cfg, params, gs, HOLD)


def test_lead_tail_chase_closed_form(pursuit):
    """Evader R0 straight ahead, level, same heading, pursuer 100 m/s faster: the lead
    action commands no bank, n_z = 1 (level) and a positive n_x (default gains: speed
    up); with the speed held the capture comes within a step of the closed form
    t = (R0 - d_success) / (Vp - Ve), on the line x = 0, z = 5000 m."""
    cfg, params = pursuit
    r0 = np.linspace(1000.0, 6000.0, 16)
    gs = game(cfg, params, aircraft(0.0, 0.0, 5000.0, VP, 0.0, 0.0),
              aircraft(0.0, 3000.0, 5000.0, VE, 0.0, 0.0))  # fmt: skip
    n_x, n_z, mu = np_control(jax.jit(reference.lead_pursuit, static_argnums=0)(cfg, params, gs))
    assert abs(mu) < 1e-6 and abs(n_z - 1.0) < 1e-5 and n_x > 0.0

    states = jax.tree.map(lambda a: jnp.broadcast_to(a, (r0.size,) + a.shape), gs)
    states = states.replace(evader=states.evader.replace(y=jnp.asarray(r0, jnp.float32)))
    res = reference.rollout_from(cfg, params, hold_policy, states, steps=STEPS, trace_index=0)
    t_expected = (r0 - 300.0) / (VP - VE)
    steps = np.asarray(res.steps) * float(params.dt)
    assert np.all(np.asarray(res.success)) and not np.any(np.asarray(res.crash))
    assert np.all(np.abs(steps - t_expected) <= 1.0), (steps, t_expected)
    path = np.asarray(res.trace.pursuer)[: int(res.steps[0]) + 1]
    np.testing.assert_allclose(path[:, 0], 0.0, atol=1e-3)
    np.testing.assert_allclose(path[:, 2], 5000.0, atol=1e-2)


# ----------------------------------------------------------------- shield


def test_shield_is_lead_when_nothing_is_near(spheres):
    """Spheres >= 25 km away and altitude >= 4 km inside both danger bands: within
    H = 8 steps at <= 400 m/s the pursuer moves <= 3.2 km, so g < 0 on every plan and the
    shield must return the lead action exactly."""
    cfg, params = spheres
    n = 64
    rng = np.random.default_rng(1)
    gs0 = reset(cfg, params, jax.random.PRNGKey(0))
    far = one_sphere(gs0, 0.0, 30000.0, 6000.0, 500.0)
    gs = jax.tree.map(lambda a: jnp.broadcast_to(a, (n,) + a.shape), gs0.replace(obstacles=far))

    def draw(v_lo, v_hi, spread):
        u = lambda lo, hi: jnp.asarray(rng.uniform(lo, hi, n), jnp.float32)  # noqa: E731
        return Aircraft(x=u(-spread, spread), y=u(-spread, spread), z=u(5500.0, 7500.0),
                        v=u(v_lo, v_hi), gamma=u(-0.5, 0.5), psi=u(-math.pi, math.pi))  # fmt: skip

    gs = gs.replace(pursuer=draw(150.0, 400.0, 3000.0), evader=draw(150.0, 200.0, 3000.0))
    lead = jax.jit(jax.vmap(lambda s: reference.lead_pursuit(cfg, params, s)))(gs)
    decide = jax.jit(jax.vmap(lambda s: reference.shield_decision(cfg, params, s, 8)))
    shielded, pick, lead_worst = decide(gs)
    assert np.all(np.asarray(pick) == 0) and np.all(np.asarray(lead_worst) < 0.0)
    np.testing.assert_allclose(np.asarray(shielded), np.asarray(lead), rtol=0, atol=1e-6)


def test_shield_turns_away_from_a_sphere_ahead(spheres):
    """Level at 250 m/s straight at a sphere 2 km ahead (surface), the evader behind it:
    the lead action, held for H steps, enters the failure set (NumPy oracle); the shield
    overrides it, and flying its actions from there (closed loop, states integrated by
    the NumPy oracle) keeps every step end out of the failure set."""
    cfg, params = spheres
    gs = game(cfg, params, aircraft(0.0, -2500.0, 5000.0, 250.0, 0.0, 0.0),
              aircraft(0.0, 3000.0, 5000.0, 150.0, 0.0, 0.0))  # fmt: skip
    sphere = (0.0, 0.0, 5000.0, 500.0)
    gs = gs.replace(obstacles=one_sphere(gs, *sphere))
    start = state_of(gs.pursuer)

    decide = jax.jit(lambda s: reference.shield_decision(cfg, params, s, H))
    lead_action = np.asarray(jax.jit(reference.lead_pursuit, static_argnums=0)(cfg, params, gs))
    assert np_worst_g(start, [np_control(lead_action)] * H, [sphere]) > 0.0

    action, pick, lead_worst = decide(gs)
    assert int(pick) != 0 and float(lead_worst) > 0.0
    assert not np.allclose(np.asarray(action), lead_action)

    # Closed loop for H steps, the shield deciding on states integrated by the oracle.
    p_np, e_np, s = start, state_of(gs.evader), gs
    for k in range(H):
        a = np.asarray(decide(s)[0])
        p_np = np_step(p_np, np_control(a), 400.0)
        e_np = np_step(e_np, (math.sin(e_np[4]), math.cos(e_np[4]), 0.0), 200.0)  # straight
        assert np_g(p_np, [sphere]) <= 0.0, f"step {k}: g > 0"
        s = s.replace(pursuer=aircraft(*p_np), evader=aircraft(*e_np), t=s.t + 1)
    # Here it picks a held library manoeuvre (plans 1..15), itself safe for H steps.
    assert 1 <= int(pick) <= N_MANOEUVRES
    nx, nz, mu = (float(a[int(pick) - 1]) for a in library(MU_MAX))
    assert np_worst_g(start, [(nx, nz, mu)] * H, [sphere]) <= 0.0


def test_lookahead_plans_against_numpy_and_each_plan_alone(spheres):
    """The shield's look-ahead (H steps, the 31 candidate plans) from a state flying at a
    sphere: each held library manoeuvre's max g and final range to the evader equal the
    NumPy integration of that plan and of the evader holding its own manoeuvre (one
    predicted evader path for every plan); and any plan computed alone, or beside
    another, gives bitwise its numbers in the full batch (the lead policy is computed
    only for the plans that fly it, the evader once)."""
    cfg, params = spheres
    gs = game(cfg, params, aircraft(0.0, -2500.0, 5000.0, 250.0, 0.05, 0.1),
              aircraft(300.0, 3000.0, 5200.0, 180.0, 0.0, -0.3))  # fmt: skip
    sphere = (0.0, 0.0, 5000.0, 500.0)
    gs = gs.replace(obstacles=one_sphere(gs, *sphere))
    lead = reference.lead_control(params, gs.pursuer, gs.evader, reference.DEFAULT_GAINS)
    first, hold, _ = reference.candidate_controls(params, lead, H)
    run = jax.jit(lambda f, h: reference.lookahead(cfg, params, gs, f, h, H), static_argnums=1)
    worst, r_end = (np.asarray(a) for a in run(first, hold))
    assert hold == (1,) + (H,) * N_MANOEUVRES + (1,) * N_MANOEUVRES

    nx, nz, mu = (np.asarray(a, np.float64) for a in library(MU_MAX))
    enx, enz, emu = (float(np.asarray(a)[int(gs.evader_index)]) for a in library())
    e_np = state_of(gs.evader)
    for _ in range(H):
        e_np = np_step(e_np, (enx, enz, emu), float(params.v_max_evader))
    for i in range(1, 1 + N_MANOEUVRES):
        u = (nx[i - 1], nz[i - 1], mu[i - 1])
        p_np, want = state_of(gs.pursuer), np_worst_g(state_of(gs.pursuer), [u] * H, [sphere])
        for _ in range(H):
            p_np = np_step(p_np, u, 400.0)
        np.testing.assert_allclose(worst[i], want, atol=1e-3, err_msg=f"plan {i}")
        np.testing.assert_allclose(r_end[i], math.dist(p_np[:3], e_np[:3]), rtol=1e-4)
    assert np.any(worst > 0.0) and np.any(worst <= 0.0)  # the plans differ in safety

    def rows(idx):
        sub = jax.tree.map(lambda a: a[jnp.asarray(idx)], first)
        return (np.asarray(a) for a in run(sub, tuple(hold[i] for i in idx)))

    for idx in ((0,), (3,), (20,), (0, 20), (3, 20, 30)):
        w, r = rows(idx)
        assert np.array_equal(w, worst[list(idx)]) and np.array_equal(r, r_end[list(idx)]), idx


# ----------------------------------------------------------------- rollout


def test_rollout_freezes_and_repeats(pursuit):
    """One seed repeats exactly, two seeds differ; a finished episode stays frozen: steps
    equals the step count at which the episode ended, and outcomes are exclusive."""
    cfg, params = pursuit
    keys = jax.random.split(jax.random.PRNGKey(3), 16)
    a = reference.rollout(cfg, params, hold_policy, keys, steps=STEPS, trace_index=0)
    b = reference.rollout(cfg, params, hold_policy, keys, steps=STEPS, trace_index=0)
    other = jax.random.split(jax.random.PRNGKey(4), 16)
    c = reference.rollout(cfg, params, hold_policy, other, steps=STEPS, trace_index=0)
    for f in ("success", "crash", "danger_steps", "steps", "min_range"):
        np.testing.assert_array_equal(np.asarray(getattr(a, f)), np.asarray(getattr(b, f)))
    assert not np.array_equal(np.asarray(a.min_range), np.asarray(c.min_range))
    assert not np.any(np.asarray(a.success) & np.asarray(a.crash))
    done = np.asarray(a.success | a.crash)
    assert done.any() and np.all(np.asarray(a.steps)[~done] == STEPS)
    n0 = int(a.steps[0])
    alive = np.asarray(a.trace.alive)
    assert alive[: n0 + 1].all() and not alive[n0 + 1 :].any()
    frozen = np.asarray(a.trace.pursuer)[n0:]
    np.testing.assert_array_equal(frozen, np.broadcast_to(frozen[0], frozen.shape))
