"""The environment's equations against the independent float64 golden cases."""

import jax
import jax.numpy as jnp
import numpy as np

import envs
from envs import evader as evader_lib
from envs.dynamics import Aircraft, Control, action_to_control, integrate
from envs.obstacles import cylinder_distance, sphere_distance

CFG = envs.EnvConfig(scenario="pursuit")
PARAMS = envs.make_params(CFG)


def _aircraft(a):
    a = jnp.asarray(a, jnp.float32)
    return Aircraft(*(a[..., i] for i in range(6)))


def _stack(ac):
    return np.stack([np.asarray(f) for f in (ac.x, ac.y, ac.z, ac.v, ac.gamma, ac.psi)], -1)


def test_dynamics_step(golden):
    case = golden["dynamics_step"]
    state, control = np.asarray(case["state"]), np.asarray(case["control"])
    u = Control.from_overloads(*(jnp.asarray(control[:, i], jnp.float32) for i in range(3)))
    got = _stack(integrate(_aircraft(state), u, 1.0, 4, 50.0, 400.0))
    want = np.asarray(case["next_state"])
    # float32 carries ~7 digits: positions ~1e4 m after 4 sub-steps agree to ~1e-2 m;
    # speeds and angles to ~1e-5 relative.
    np.testing.assert_allclose(got[:, :3], want[:, :3], rtol=0, atol=0.05)
    np.testing.assert_allclose(got[:, 3], want[:, 3], rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(got[:, 4], want[:, 4], rtol=0, atol=2e-5)
    dpsi = np.angle(np.exp(1j * (got[:, 5] - want[:, 5])))  # psi modulo 2 pi
    np.testing.assert_allclose(dpsi, 0.0, atol=2e-5)
    assert np.all(got[:, 5] >= -np.pi) and np.all(got[:, 5] < np.pi)


def test_action_to_control(golden):
    case = golden["action_to_control"]
    a = jnp.asarray(case["action"], jnp.float32)
    got = np.stack(action_to_control(a, (-1.0, 2.0), (0.0, 8.0), PARAMS.mu_max), -1)
    np.testing.assert_allclose(got, np.asarray(case["control"]), rtol=1e-6, atol=1e-6)


def test_sphere_and_cylinder_distance(golden):
    s = golden["sphere_distance"]
    p, c = np.asarray(s["point"]), np.asarray(s["centre"])
    got = sphere_distance(
        *(jnp.asarray(p[:, i]) for i in range(3)),
        *(jnp.asarray(c[:, i]) for i in range(3)),
        jnp.asarray(s["radius"]),
    )
    # |p - c| up to ~2e4 m in float32: ~2e-3 m rounding
    np.testing.assert_allclose(np.asarray(got), s["distance"], rtol=0, atol=1e-2)
    cy = golden["cylinder_distance"]
    p, ax = np.asarray(cy["point"]), np.asarray(cy["axis_xy"])
    got = cylinder_distance(
        *(jnp.asarray(p[:, i]) for i in range(3)),
        jnp.asarray(ax[:, 0]),
        jnp.asarray(ax[:, 1]),
        jnp.asarray(cy["radius"]),
        jnp.asarray(cy["top"]),
    )
    np.testing.assert_allclose(np.asarray(got), cy["distance"], rtol=0, atol=1e-2)


def test_g_and_l_margins(golden):
    g = golden["g_margin"]
    got = envs.failure_margin(jnp.asarray(g["z"]), jnp.asarray(g["d_obs"]), PARAMS)
    np.testing.assert_allclose(np.asarray(got), g["g"], rtol=0, atol=1e-5)
    lm = golden["l_margin"]
    got = envs.target_margin(jnp.asarray(lm["range"], jnp.float32), PARAMS)
    np.testing.assert_allclose(np.asarray(got), lm["l"], rtol=0, atol=1e-5)


def _choices(kind, cases):
    cfg = envs.EnvConfig(scenario="pursuit", evader=kind)
    p = _aircraft([c["pursuer"] for c in cases])
    e = _aircraft([c["evader"] for c in cases])
    fn = jax.vmap(lambda p, e: evader_lib.game_choice(cfg, PARAMS, p, e, None))
    return np.asarray(fn(p, e))


def test_evader_choices(golden):
    for kind in ("flee", "advantage"):
        cases = golden["evader_choice"][kind]
        got = _choices(kind, cases)
        want = np.asarray([c["choice"] for c in cases])
        np.testing.assert_array_equal(got, want, err_msg=kind)
