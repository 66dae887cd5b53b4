"""The peers benchmark's adapters and plumbing (`msmar_jax.peers`, `msmar bench peers`).

skrl, torch and rejax are not needed: the vector env is checked against the NumPy
reference (an independent implementation of the game), its auto-reset by forcing a
truncation, the gymnax adapter against the env's own auto-reset step, the FLOP count
against XLA's cost analysis of our update, and the CLI's refusals by their exit code."""

from __future__ import annotations

import argparse
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from msmar_jax import peers
from msmar_jax.cli import bench
from msmar_jax.peers import gymnax_env, shapes, vector_env

OBS_ATOL = 2e-4  # as tests/test_numpy_reference.py, per step


def _actions(n, steps, seed=0):
    return np.random.default_rng(seed).uniform(-1, 1, (steps, n, 3)).astype(np.float32)


@pytest.mark.parametrize(
    "scenario",
    [pytest.param(s, marks=pytest.mark.slow) if s == "pursuit" else s for s in shapes.SCENARIOS],
)  # make test: spheres_paper (its obstacles); make test-slow: both
def test_vector_env_backends_agree_with_each_other(scenario):
    """From the same start, the jitted JAX batch and the NumPy reference batch give the
    same observations, rewards and terminations (float32 vs float64 tolerance) while no
    env restarts (fresh starts come from different generators)."""
    env = shapes.make_env(scenario)
    n, steps = 16, 4
    jb, nb = vector_env.make_batch("jax", env, n), vector_env.make_batch("numpy", env, n)
    obs0 = jb.reset(3)
    nb.set_state(jb.state)
    live = np.ones(n, bool)
    for k, a in enumerate(_actions(n, steps)):
        oj, rj, tj, uj, fj = jb.step(a)
        on, rn, tn, un, fn = nb.step(a)
        np.testing.assert_array_equal(tj[live], tn[live])
        np.testing.assert_array_equal(uj[live], un[live])
        np.testing.assert_allclose(fj[live], fn[live], rtol=0, atol=OBS_ATOL * (k + 1) * 50)
        np.testing.assert_allclose(rj[live], rn[live], rtol=1e-4, atol=1e-3)
        live &= ~(tj | uj)
    assert obs0.shape == (n, env.observation_size) and obs0.dtype == np.float32
    assert live.sum() >= n // 2  # the comparison covered most envs


def test_vector_env_auto_resets_in_the_same_step():
    """A truncated env returns its fresh start as the observation and its terminal one
    in infos["final_obs"]; the others continue; step calls are counted and timed."""
    env = shapes.make_env("pursuit")
    batch = vector_env.make_batch("jax", env, 4)
    venv = vector_env.vector_env(batch)
    obs, _ = venv.reset(seed=1)
    assert venv.single_observation_space.contains(obs[0])
    t = np.asarray(batch.state.pipeline_state.t).copy()
    t[2] = int(env.params.max_steps) - 1  # env 2 truncates on this step
    batch.state = batch.state.replace(
        pipeline_state=batch.state.pipeline_state.replace(t=jnp.asarray(t))
    )
    cont, stepped = jax.jit(jax.vmap(lambda s, a: envs.auto_reset_step(env, s, a)))(
        batch.state, jnp.zeros((4, 3))
    )
    obs, reward, terminated, truncated, infos = venv.step(np.zeros((4, 3), np.float32))
    assert truncated.tolist() == [False, False, True, False] and not terminated.any()
    np.testing.assert_allclose(obs, np.asarray(cont.obs), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(infos["final_obs"], np.asarray(stepped.obs), rtol=1e-6, atol=1e-6)
    assert not np.allclose(obs[2], infos["final_obs"][2])  # a fresh start, not the end
    np.testing.assert_array_equal(obs[[0, 1, 3]], infos["final_obs"][[0, 1, 3]])
    np.testing.assert_array_equal(reward, np.asarray(stepped.reward))
    assert venv.steps == 1 and len(venv.marks) == 1


def test_gymnax_adapter_is_the_envs_auto_reset_step():
    env = shapes.make_env("spheres_paper")
    g = gymnax_env.GymnaxPursuit(env)
    obs, state = g.reset(jax.random.PRNGKey(0))
    np.testing.assert_array_equal(obs, env.reset(jax.random.PRNGKey(0)).obs)
    state = state.replace(
        pipeline_state=state.pipeline_state.replace(t=jnp.int32(env.params.max_steps - 1))
    )
    a = jnp.array([0.3, -0.2, 0.1])
    obs2, state2, reward, done, info = jax.jit(g.step)(jax.random.PRNGKey(9), state, a)
    cont, stepped = jax.jit(lambda s, x: envs.auto_reset_step(env, s, x))(state, a)
    np.testing.assert_array_equal(obs2, cont.obs)
    np.testing.assert_array_equal(reward, stepped.reward)
    assert bool(done) and float(info["truncated"]) == 1.0 and float(info["terminated"]) == 0.0
    assert g.default_params.max_steps_in_episode == int(env.params.max_steps)


@pytest.mark.parametrize("slots", [0, 16])
def test_update_flops_match_xla_cost_analysis(slots):
    """The analytic dense-layer count of one DDPG update (small shape; pursuit's 22 and
    the flat 182 features of 16 obstacle slots) is within 15% of what XLA counts for our
    compiled update (XLA adds biases, activations, clipping and Adam)."""
    from msmar_jax.core import ddpg
    from msmar_jax.peers import ours

    shape = shapes.SHAPES["small"]
    cfg = ours.ddpg_config(shape, slots)
    obs = envs.observation_size(slots)
    state = ddpg.init_ddpg(jax.random.PRNGKey(0), cfg, obs)
    b = shape.batch
    batch = ddpg.Transition(obs=jnp.ones((b, obs)), action=jnp.zeros((b, 3)),
                            reward=jnp.ones((b,)), next_obs=jnp.ones((b, obs)),
                            terminated=jnp.zeros((b,)))  # fmt: skip
    fn = jax.jit(lambda s, x: ddpg.update(cfg, s, x, ddpg.Hyper.make())[0])
    cost = fn.lower(state, batch).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    xla = float(cost["flops"])
    mine = shapes.update_flops(shape, obs)
    assert mine <= xla <= 1.15 * mine, (mine, xla)


def _args(**kw):
    ns = argparse.ArgumentParser()
    bench.add_arguments(ns)
    return ns.parse_args(["peers", *kw.pop("argv", [])])


def test_bench_peers_without_the_extra_is_one_line_exit_2(monkeypatch, capsys):
    monkeypatch.setattr(peers, "missing", lambda peer: ["torch"] if peer == "skrl" else [])
    assert bench.run(_args(argv=["--peers", "ours,skrl"])) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "skrl" in err and ".[peers]" in err


def test_bench_options_name_what_is_allowed(capsys):
    with pytest.raises(SystemExit) as e:
        _args(argv=["--peers", "sb3"])
    assert e.value.code == 2
    assert "peer 'sb3' is not one of ours, skrl, rejax" in capsys.readouterr().err


def test_ratios_by_hand():
    from msmar_jax.cli import bench_peers

    row = dict(shape="small", scenario="pursuit")
    results = [
        {**row, "peer": "ours", "runs": 1, "devices": 1, "updates_per_s": 500.0},
        {**row, "peer": "ours", "runs": 16, "devices": 1, "updates_per_s": 900.0},
        {**row, "peer": "ours", "runs": 16, "devices": 2, "updates_per_s": 1600.0},
        {**row, "peer": "skrl", "runs": 16, "devices": 1, "updates_per_s": 200.0},
        {**row, "peer": "rejax", "runs": 16, "devices": 1, "updates_per_s": 300.0},
        {**row, "peer": "rejax", "runs": 16, "devices": 2, "updates_per_s": 400.0},
    ]
    out = {r["runs"]: r for r in bench_peers.ratios(results)}
    assert out[16]["ours_over_skrl"] == pytest.approx(8.0)  # best of ours: 1600
    assert out[16]["ours_over_rejax"] == pytest.approx(4.0)  # best of rejax: 400
    assert out[16]["cost_of_runs_vs_one"] == pytest.approx(16 * 500 / 1600)
    assert "ours_over_skrl" not in out[1]


def test_scaling_plot_path_that_is_a_folder_is_exit_2(tmp_path, capsys):
    from msmar_jax.cli import bench_scaling

    args = types.SimpleNamespace(plot=str(tmp_path), runs=None, batches=None, quick=True,
                                 devices=None, json=False)  # fmt: skip
    assert bench_scaling.run(args, print) == 2
    assert "--plot" in capsys.readouterr().err


@pytest.mark.slow
def test_bench_peers_ours_cells_count_their_work():
    """`msmar bench peers --peers ours --quick`: each cell trains exactly QUICK_STEPS
    vector steps of every run with one update each (1 run; 2 runs on 1 and 2 devices)."""
    import json
    import subprocess
    import sys

    from msmar_jax.cli import bench_peers

    cmd = [sys.executable, "-m", "msmar_jax", "bench", "peers", "--peers", "ours", "--shapes",
           "small", "--scenarios", "pursuit", "--runs", "1,2", "--quick", "--json"]  # fmt: skip
    out = subprocess.run(cmd, capture_output=True, text=True, check=True)
    report = json.loads(out.stdout)
    cells = {(r["runs"], r["devices"]): r for r in report["results"]}
    assert set(cells) == {(1, 1), (2, 1), (2, 2)}
    for (runs, _), r in cells.items():
        assert r["updates"] == bench_peers.QUICK_STEPS * runs
        assert r["env_steps"] == bench_peers.QUICK_STEPS * 64 * runs
        assert r["updates_per_s"] == pytest.approx(r["updates"] / r["wall_s"])
    assert report["ratios"][1]["cost_of_runs_vs_one"] > 0
