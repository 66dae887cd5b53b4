"""DDPG on probe problems with known values, the masked replay against a NumPy model,
the pursuit chunk's compile-once and determinism guarantees, and evaluation aggregates."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from msmar_jax.core import ddpg, replay, rollout
from msmar_jax.methods.msmar import pursuit
from msmar_jax.runs import evaluate, evaluate_stats

OBS = envs.EGO_SIZE
CFG = ddpg.DDPGConfig(actor_hidden=(32,), critic_hidden=(64, 64), batch_size=64, max_obstacles=0)


def _probe_batch(key, kind):
    """kind +1: reward 1 then terminated (Q = 1). kind -1: reward 1 then truncated into a
    +1 state, so it bootstraps: Q = 1 + gamma * 1."""
    k_a, k_o = jax.random.split(key)
    sign = jnp.where(kind > 0, 1.0, -1.0)
    obs = jnp.zeros((CFG.batch_size, OBS)).at[:, 0].set(sign)
    obs = obs.at[:, 1].set(jax.random.normal(k_o, (CFG.batch_size,)) * 0.1)
    nxt = jnp.zeros((CFG.batch_size, OBS)).at[:, 0].set(1.0)
    return ddpg.Transition(
        obs=obs,
        action=jax.random.uniform(k_a, (CFG.batch_size, 3), minval=-1, maxval=1),
        reward=jnp.ones((CFG.batch_size,)),
        next_obs=nxt,
        terminated=jnp.where(kind > 0, 1.0, 0.0) * jnp.ones((CFG.batch_size,)),
    )


@pytest.fixture(scope="module")
def probe_learner():
    hyper = ddpg.Hyper.make(critic_lr=3e-3, tau=0.05, gamma=0.9)
    state = ddpg.init_ddpg(jax.random.PRNGKey(0), CFG, OBS)

    @jax.jit
    def train(state, key):
        def body(state, k):
            k1, k2 = jax.random.split(k)
            state, _ = ddpg.update(CFG, state, _probe_batch(k1, 1), hyper)
            state, _ = ddpg.update(CFG, state, _probe_batch(k2, -1), hyper)
            return state, None

        return jax.lax.scan(body, state, jax.random.split(key, 1500))[0]

    return train(state, jax.random.PRNGKey(1)), hyper


def _q(state, kind):
    b = _probe_batch(jax.random.PRNGKey(9), kind)
    return float(jnp.mean(CFG.critic().apply(state.critic_params, b.obs, b.action)))


def test_ddpg_learns_one_step_value(probe_learner):
    state, _ = probe_learner
    assert abs(_q(state, 1) - 1.0) < 0.1


def test_ddpg_bootstraps_through_truncation_not_termination(probe_learner):
    state, hyper = probe_learner
    assert abs(_q(state, -1) - (1.0 + float(hyper.gamma))) < 0.1


def test_critic_loss_matches_hand_target():
    state = ddpg.init_ddpg(jax.random.PRNGKey(3), CFG, OBS)
    b = _probe_batch(jax.random.PRNGKey(4), -1)
    actor, critic = CFG.actor(), CFG.critic()
    loss, _ = ddpg.critic_loss(
        state.critic_params, state.target_critic_params, state.target_actor_params, b,
        gamma=0.9, actor=actor, critic=critic,
    )  # fmt: skip
    q_next = critic.apply(
        state.critic_params, b.next_obs, actor.apply(state.actor_params, b.next_obs)
    )
    want = np.mean((np.asarray(critic.apply(state.critic_params, b.obs, b.action))
                    - (1.0 + 0.9 * np.asarray(q_next))) ** 2)  # fmt: skip
    np.testing.assert_allclose(float(loss), want, rtol=1e-5)


def test_masked_replay_matches_numpy_ring():
    cap = 7
    state = replay.init_replay({"x": jnp.zeros(())}, cap)
    ref, idx, size = np.zeros(cap), 0, 0
    rng = np.random.default_rng(0)
    for step in range(6):
        x = np.arange(4, dtype=np.float32) + 10 * step
        mask = rng.random(4) < 0.6
        state = replay.add(state, {"x": jnp.asarray(x)}, jnp.asarray(mask))
        for v in x[mask]:
            ref[idx] = v
            idx, size = (idx + 1) % cap, min(size + 1, cap)
        np.testing.assert_array_equal(np.asarray(state.items["x"]), ref)
        assert int(state.index) == idx and int(state.size) == size
    drawn = replay.sample(state, jax.random.PRNGKey(0), 256)["x"]
    assert set(np.asarray(drawn).tolist()) <= set(ref[:size].tolist())


TINY = ddpg.DDPGConfig(
    actor_hidden=(16,), critic_hidden=(16,), batch_size=8, buffer_capacity=64, envs_per_seed=2,
    updates_per_step=1, max_obstacles=0,
)  # fmt: skip


@pytest.fixture(scope="module")
def tiny_chunk():
    env = envs.make("pursuit", evader="straight", max_obstacles=0)
    step = rollout.Step(env, TINY, True, pursuit.act, pursuit.make_transition,
                        pursuit.learner_hyper, options=pursuit.Options(TINY.actor()))  # fmt: skip

    def six_steps(runner, frozen, hyper, params):
        return rollout.chunk(step, 6, runner, frozen, hyper, params)

    chunk = chex.assert_max_traces(six_steps, n=1)
    fn = jax.jit(jax.vmap(chunk, in_axes=(0, None, 0, None)))
    init = jax.jit(jax.vmap(lambda k: rollout.init_runner(k, env, TINY, env.params)))
    return env, fn, init


def test_chunk_traces_once_and_is_deterministic(tiny_chunk):
    env, fn, init = tiny_chunk
    keys = jnp.stack([jax.random.PRNGKey(0), jax.random.PRNGKey(1), jax.random.PRNGKey(0)])
    hyper = {"pursuit": pursuit.PursuitHyper(ddpg.Hyper.make().stack(3))}
    runner = init(keys)
    runner, _ = fn(runner, {}, hyper, env.params)
    runner, _ = fn(runner, {}, hyper, env.params)  # a second call must not retrace
    leaves = [np.asarray(a) for a in jax.tree.leaves(runner.learner.actor_params)]
    assert all(np.array_equal(a[0], a[2]) for a in leaves), "same seed must repeat bitwise"
    assert any(not np.array_equal(a[0], a[1]) for a in leaves), "two seeds must differ"


def test_seed_aggregates_by_hand():
    ep = evaluate.Episodes(
        success=np.array([True, False, True, False]),
        crash=np.array([False, True, False, False]),
        danger_steps=np.array([0, 3, 1, 0]),
        steps=np.array([10, 20, 30, 200]),
        min_clearance=np.array([5000.0, -1.0, 800.0, 3000.0]),
        recovery_steps=np.array([0, 5, 10, 0]),
        reach_avoid=np.array([True, False, False, False]),
    )
    agg = evaluate_stats.seed_aggregates(ep, dt=1.0)
    assert agg["success_rate"] == 0.5 and agg["crash_rate"] == 0.25
    assert agg["zero_danger_rate"] == 0.5 and agg["reach_avoid_rate"] == 0.25
    assert agg["safe_rate"] == pytest.approx(1 - 4 / 260)
    assert agg["success_time_s"] == pytest.approx(20.0)
    assert agg["recovery_fraction"] == pytest.approx(15 / 260)


def test_run_episodes_reach_avoid_matches_success_without_danger():
    env = envs.make("spheres_paper", evader="straight")
    keys = evaluate.eval_keys(32)

    def act(obs, g):  # fly straight and level: no capture expected for most episodes
        return jnp.tile(jnp.array([-1.0 / 3.0, -0.75, 0.0]), (obs.shape[0], 1)), g > 0

    ep = jax.device_get(evaluate.run_episodes(env, env.params, act, keys, 200))
    np.testing.assert_array_equal(ep.reach_avoid, ep.success & (ep.danger_steps == 0))
    assert np.all(ep.steps <= 200) and np.all(ep.steps >= 1)
    assert np.all(ep.recovery_steps <= ep.steps)


@pytest.mark.parametrize(
    "cost,danger,capture", [("g", 0.0, 0.0), ("g_clamped", 0.0, 0.0), ("g", 2.0, 20.0)]
)
def test_recovery_reward_by_hand(cost, danger, capture):
    """-C(s') + crash penalty + closing_weight (R - R') / 1000 m - danger_weight [g(s') > 0]
    + capture_bonus [capture], on hand-set metrics."""
    from msmar_jax.methods.msmar import recovery

    env = envs.make("spheres_paper", evader="flee")
    s = env.reset(jax.random.PRNGKey(0))
    metrics = {k: jnp.float32(0.0) for k in s.metrics}
    s = s.replace(metrics={**metrics, "range": jnp.float32(5000.0)})
    rows = [(-0.4, 0.0, 0.0, 4700.0), (0.3, 0.0, 0.0, 5200.0), (1.0, 1.0, 0.0, 4000.0),
            (0.0, 0.0, 0.0, 5000.0), (-0.2, 0.0, 1.0, 290.0)]  # fmt: skip
    cfg = recovery.RecoveryConfig(cost=cost, crash_penalty=-50.0, closing_weight=0.5,
                                  danger_weight=danger, capture_bonus=capture)  # fmt: skip
    hyper = recovery.RecoveryHyper(ddpg.Hyper.make(), jnp.float32(-50.0), jnp.float32(0.5),
                                   jnp.float32(0.0), jnp.float32(danger),
                                   jnp.float32(capture))  # fmt: skip
    for g, crash, success, r_next in rows:
        nxt = s.replace(
            metrics={**metrics, "g": jnp.float32(g), "crash": jnp.float32(crash),
                     "success": jnp.float32(success), "range": jnp.float32(r_next)},
        )  # fmt: skip
        t = recovery.recovery_transition(cfg, hyper, s, jnp.zeros(3), nxt)
        c = max(g, 0.0) if cost == "g_clamped" else g
        want = (
            -c
            - 50.0 * crash
            + 0.5 * (5000.0 - r_next) / 1000.0
            - danger * (g > 0.0)
            + capture * success
        )
        np.testing.assert_allclose(float(t.reward), want, rtol=1e-6, atol=1e-7)
        np.testing.assert_array_equal(np.asarray(t.obs), np.asarray(s.obs))


def test_actor_loss_bc_term_by_hand():
    """-mean Q + w mean|Q| mean (pi - a_demo)^2 with |Q| held constant; w = 0 or no demo
    actions give the plain DDPG loss."""
    state = ddpg.init_ddpg(jax.random.PRNGKey(3), CFG, OBS)
    batch = _probe_batch(jax.random.PRNGKey(4), 1)
    demo = jax.random.uniform(jax.random.PRNGKey(5), batch.action.shape, minval=-1, maxval=1)
    actor, critic = CFG.actor(), CFG.critic()
    pi = np.asarray(actor.apply(state.actor_params, batch.obs))
    q = np.asarray(critic.apply(state.critic_params, batch.obs, pi))
    kw = dict(actor=actor, critic=critic)
    plain, _ = ddpg.actor_loss(state.actor_params, state.critic_params, batch, **kw)
    np.testing.assert_allclose(float(plain), -q.mean(), rtol=1e-5)
    with_demo = batch.replace(demo_action=demo)
    loss, m = ddpg.actor_loss(state.actor_params, state.critic_params, with_demo,
                              bc_weight=jnp.float32(0.4), **kw)  # fmt: skip
    bc = np.mean((pi - np.asarray(demo)) ** 2)
    np.testing.assert_allclose(float(m["bc_loss"]), bc, rtol=1e-5)
    np.testing.assert_allclose(float(loss), -q.mean() + 0.4 * np.abs(q).mean() * bc, rtol=1e-5)
    off, _ = ddpg.actor_loss(state.actor_params, state.critic_params, with_demo, **kw)
    assert float(off) == float(plain)


def test_residual_actor_losses_by_hand():
    """A residual actor acts clip(base + scale pi, -1, 1): in the critic's target at s' (the
    base actions at s') and in the actor's loss and bc term at s (those at s)."""
    state = ddpg.init_ddpg(jax.random.PRNGKey(3), CFG, OBS)
    b = _probe_batch(jax.random.PRNGKey(4), -1)
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(5), 3)
    base_s, base_next = (jax.random.uniform(k, b.action.shape, minval=-1, maxval=1)
                         for k in (k1, k2))  # fmt: skip
    demo = np.asarray(jax.random.uniform(k3, b.action.shape, minval=-1, maxval=1))
    b = b.replace(demo_action=jnp.asarray(demo))
    residual = ddpg.Residual(base=None, scale=1.5)
    actor, critic = CFG.actor(), CFG.critic()
    kw = dict(actor=actor, critic=critic)

    pi_next = np.asarray(actor.apply(state.target_actor_params, b.next_obs))
    a_next = np.clip(np.asarray(base_next) + 1.5 * pi_next, -1.0, 1.0)
    assert np.any(np.abs(a_next) == 1.0) and np.any(np.abs(a_next) < 1.0)  # some clipped
    q_next = np.asarray(critic.apply(state.target_critic_params, b.next_obs, a_next))
    q = np.asarray(critic.apply(state.critic_params, b.obs, b.action))
    want = np.mean((q - (1.0 + 0.9 * q_next)) ** 2)
    loss, _ = ddpg.critic_loss(state.critic_params, state.target_critic_params,
                               state.target_actor_params, b, gamma=0.9,
                               residual=(residual, base_next), **kw)  # fmt: skip
    np.testing.assert_allclose(float(loss), want, rtol=1e-5)

    pi = np.asarray(actor.apply(state.actor_params, b.obs))
    a = np.clip(np.asarray(base_s) + 1.5 * pi, -1.0, 1.0)
    q_pi = np.asarray(critic.apply(state.critic_params, b.obs, a))
    bc = np.mean((a - demo) ** 2)
    w = jnp.float32(0.4)
    loss, m = ddpg.actor_loss(state.actor_params, state.critic_params, b, bc_weight=w,
                              residual=(residual, base_s), **kw)  # fmt: skip
    np.testing.assert_allclose(float(m["bc_loss"]), bc, rtol=1e-5)
    np.testing.assert_allclose(float(loss), -q_pi.mean() + 0.4 * np.abs(q_pi).mean() * bc,
                               rtol=1e-5)  # fmt: skip


def test_bc_actor_imitates_demonstrator_on_probe():
    """A large bc_weight pulls pi(s) to the demonstrator's action, a known function of s,
    against the pull of a frozen random critic (critic_lr 0, so |Q| stays non-zero)."""
    state = ddpg.init_ddpg(jax.random.PRNGKey(6), CFG, OBS)
    hyper = ddpg.Hyper.make(actor_lr=3e-3, critic_lr=0.0)

    def demo_of(obs):
        return jnp.stack([0.5 * jnp.tanh(obs[:, 1]), -0.3 + 0 * obs[:, 0], 0.2 * obs[:, 1]], 1)

    def batch(k):
        b = _probe_batch(k, 1)
        return b.replace(demo_action=demo_of(b.obs))

    @jax.jit
    def train(state, key):
        def body(state, k):
            return ddpg.update(CFG, state, batch(k), hyper, bc_weight=jnp.float32(100.0))[0], None

        return jax.lax.scan(body, state, jax.random.split(key, 800))[0]

    state = train(state, jax.random.PRNGKey(7))
    b = batch(jax.random.PRNGKey(8))
    pi = CFG.actor().apply(state.actor_params, b.obs)
    assert float(jnp.max(jnp.abs(pi - b.demo_action))) < 0.1


def test_danger_onsets_by_hand():
    """Four episodes over 5 steps: no danger; first danger at t=3 in an obstacle's zone
    after the switch fired at t=1 (lead 3, no hand-back); first danger at t=1 in the
    altitude band with the switch off (lead 0); an oscillating switch (recovery at t=0,
    2, 4, handing back at t=1 and 3) with its first danger at t=4 (lead 1, 2 hand-backs;
    with a 2-step window only the one at t=3 counts)."""
    f, t_ = False, True
    danger = np.array([[f, f, f, f], [f, f, t_, f], [f, f, t_, f], [f, t_, f, f], [f, t_, f, t_]])
    rec = np.array([[t_, f, f, t_], [f, t_, f, f], [f, t_, f, t_], [f, t_, f, f], [f, f, f, t_]])
    d_obs = np.full((5, 4), 5000.0)
    d_obs[3, 1] = 400.0
    rows = {"danger": danger, "rec": rec, "d_obs": d_obs}
    out = evaluate_stats.danger_onsets(rows, 1000.0, 4)
    assert out == {"episodes": 4, "with_danger": 3, "first_during_recovery": 2,
                   "first_at_obstacle": 1, "lead_histogram": [1, 1, 0, 1, 0],
                   "hand_backs_histogram": [2, 0, 1, 0, 0, 0]}  # fmt: skip
    short = evaluate_stats.danger_onsets(rows, 1000.0, 4, window=2)
    assert short["hand_backs_histogram"] == [2, 1, 0, 0, 0, 0]
