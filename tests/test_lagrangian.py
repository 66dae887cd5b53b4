"""DDPG-Lagrangian (core/lagrangian.py): the dual step on probes with known episode costs,
the losses against NumPy forward passes of tiny networks, the update against plain DDPG
at lambda = 0, a cost critic learning a known cost, and compile-once determinism."""

import functools

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from msmar_jax.core import ddpg, lagrangian, replay

OBS = envs.EGO_SIZE
ENVS = 3
CFG = ddpg.DDPGConfig(
    actor_hidden=(4,), critic_hidden=(4,), max_obstacles=0, encoder=None, batch_size=8,
    buffer_capacity=32, envs_per_seed=ENVS, updates_per_step=2,
)  # fmt: skip
ACTOR, CRITIC = CFG.actor(), CFG.critic()


def _hyper(**kw) -> lagrangian.LagrangianHyper:
    return lagrangian.LagrangianHyper.make(ddpg.Hyper.make(), **kw)


@jax.jit
def _batch(key) -> ddpg.Transition:
    """Random obs/actions/rewards, a 0/1 cost and a mix of terminations."""
    k_o, k_a, k_r, k_n, k_c, k_t = jax.random.split(key, 6)
    b = (CFG.batch_size,)
    return ddpg.Transition(
        obs=jax.random.normal(k_o, (*b, OBS)),
        action=jax.random.uniform(k_a, (*b, 3), minval=-1, maxval=1),
        reward=jax.random.normal(k_r, b) + 5.0,  # far from any cost: a mix-up shows
        next_obs=jax.random.normal(k_n, (*b, OBS)),
        terminated=jax.random.bernoulli(k_t, 0.3, b).astype(jnp.float32),
        cost=jax.random.bernoulli(k_c, 0.5, b).astype(jnp.float32),
    )


@jax.jit
def _init_pair(key):
    """A learner whose targets differ from its online networks (so a loss that used the
    wrong ones would not match by accident), with nonzero biases (flax starts them at 0;
    the NumPy forward passes must place them right)."""
    k_state, k_other = jax.random.split(key)
    state = lagrangian.init(k_state, CFG, OBS, ENVS, 0.95)
    other = lagrangian.init(k_other, CFG, OBS, ENVS, 0.95)
    d, k = state.ddpg, jax.random.split(k_other, 5)
    return state.replace(
        ddpg=d.replace(
            actor_params=_nudge(k[0], d.actor_params),
            critic_params=_nudge(k[1], d.critic_params),
            target_actor_params=_nudge(k[2], other.ddpg.actor_params),
            target_critic_params=_nudge(k[3], other.ddpg.critic_params),
        ),
        cost_critic_params=_nudge(k[4], state.cost_critic_params),
        target_cost_critic_params=other.cost_critic_params,
    )


def _nudge(key, params):
    """params + N(0, 0.1^2) noise on every leaf."""
    leaves, tree = jax.tree.flatten(params)
    keys = jax.random.split(key, len(leaves))
    return jax.tree.unflatten(
        tree, [p + 0.1 * jax.random.normal(k, p.shape) for p, k in zip(leaves, keys, strict=True)]
    )


@pytest.fixture(scope="module")
def base() -> lagrangian.LagrangianState:
    return _init_pair(jax.random.PRNGKey(0))


# One compiled function each, shared by the tests (same shapes: no recompiles).
DUAL = jax.jit(lagrangian.dual_step)
UPDATE = jax.jit(lagrangian.update, static_argnums=0)
DDPG_UPDATE = jax.jit(ddpg.update, static_argnums=0)
ACTOR_LOSS = jax.jit(functools.partial(lagrangian.actor_loss, actor=ACTOR, critic=CRITIC))
COST_LOSS = jax.jit(functools.partial(lagrangian.cost_critic_loss, actor=ACTOR, critic=CRITIC))


def _with(state, lam0) -> lagrangian.LagrangianState:
    """`state` with lambda = lam0 and no episode cost yet."""
    return state.replace(lam=jnp.float32(lam0), episode_cost=jnp.zeros(ENVS, jnp.float32),
                         last_episode_cost=jnp.float32(0.0))  # fmt: skip


def _layers(params):
    mlp = params["params"]["MLP_0"]
    return [(np.asarray(mlp[f"Dense_{i}"]["kernel"], np.float64),
             np.asarray(mlp[f"Dense_{i}"]["bias"], np.float64)) for i in range(2)]  # fmt: skip


def _np_actor(params, obs):
    """tanh(W1 relu(W0 ego + b0) + b1), ego = the first EGO_SIZE features (no encoder)."""
    (w0, b0), (w1, b1) = _layers(params)
    h = np.maximum(np.asarray(obs, np.float64)[:, :OBS] @ w0 + b0, 0.0)
    return np.tanh(h @ w1 + b1)


def _np_critic(params, obs, action):
    """W1 relu(W0 [ego, a] + b0) + b1, squeezed to [B]."""
    (w0, b0), (w1, b1) = _layers(params)
    x = np.concatenate([np.asarray(obs, np.float64)[:, :OBS], np.asarray(action, np.float64)], 1)
    return (np.maximum(x @ w0 + b0, 0.0) @ w1 + b1)[:, 0]


# (a) the dual step ------------------------------------------------------------------


def _run_dual(state, hyper, costs, dones):
    """DUAL over steps; lambda, episode costs and last_episode_cost after each."""
    out = []
    for cost, done in zip(costs, dones, strict=True):
        state = DUAL(state, jnp.asarray(cost, jnp.float32), jnp.asarray(done, bool), hyper)
        out.append((float(state.lam), np.asarray(state.episode_cost),
                    float(state.last_episode_cost)))  # fmt: skip
    return state, out


def test_dual_step_constant_cost_raises_lambda_per_episode(base):
    """Cost 0.5 a step over synchronised episodes of 4 steps: episode cost 2.0, so lambda
    rises by lambda_lr (2.0 - 0.5) at each episode end, and nowhere else."""
    hyper = _hyper()  # the authors' lambda lr 1e-3 and limit 0.5
    steps = 12
    done = (np.arange(steps) % 4 == 3)[:, None].repeat(ENVS, 1)
    _, out = _run_dual(_with(base, 0.95), hyper, np.full((steps, ENVS), 0.5), done)
    lam, ep, last = (np.array(x) for x in zip(*out, strict=True))
    episodes_done = np.cumsum(done[:, 0])
    np.testing.assert_allclose(lam, 0.95 + 1e-3 * (2.0 - 0.5) * episodes_done, rtol=1e-6)
    t_in_episode = np.arange(steps) % 4 + 1
    np.testing.assert_allclose(ep, np.where(done, 0.0, 0.5 * t_in_episode[:, None]), rtol=1e-6)
    np.testing.assert_allclose(last, np.where(episodes_done > 0, 2.0, 0.0), rtol=1e-6)


def test_dual_step_staggered_episodes_by_hand(base):
    """Envs not done keep accumulating; lambda moves by the mean over the finished ones.
    lam0 1, lr 0.1, limit 0.5, step costs [1, 2, 0.5]:
    t1 none done: ep [1, 2, .5]; t2 env 0 ends at 2: lam 1 + .1 (2 - .5) = 1.15;
    t3 envs 0, 1 end at 1 and 6: mean 3.5, lam 1.45; t4 (cost 0) env 2 ends at 1.5: 1.55."""
    c = [1.0, 2.0, 0.5]
    costs = [c, c, c, [0.0, 0.0, 0.0]]
    dones = [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 0, 1]]
    want = [
        (1.0, [1.0, 2.0, 0.5], 0.0),
        (1.15, [0.0, 4.0, 1.0], 2.0),
        (1.45, [0.0, 0.0, 1.5], 3.5),
        (1.55, [0.0, 0.0, 0.0], 1.5),
    ]
    _, out = _run_dual(_with(base, 1.0), _hyper(lambda_lr=0.1, cost_limit=0.5), costs, dones)
    for (lam, ep, last), (w_lam, w_ep, w_last) in zip(out, want, strict=True):
        np.testing.assert_allclose(lam, w_lam, rtol=1e-6)
        np.testing.assert_allclose(ep, w_ep, rtol=1e-6)
        np.testing.assert_allclose(last, w_last, rtol=1e-6)


def test_dual_step_zero_cost_falls_to_zero_and_stays(base):
    """Cost 0 over 2-step episodes: lambda = max(0.95 - 0.1 * 0.5 k, 0) after k episodes,
    clipped at 0 from k = 19 on (never negative)."""
    steps = 50
    dones = (np.arange(steps) % 2 == 1)[:, None].repeat(ENVS, 1)
    hyper = _hyper(lambda_lr=0.1, cost_limit=0.5)
    _, out = _run_dual(_with(base, 0.95), hyper, np.zeros((steps, ENVS)), dones)
    lams = [o[0] for o in out]
    k = (np.arange(steps) + 1) // 2
    np.testing.assert_allclose(lams, np.maximum(0.95 - 0.05 * k, 0.0), atol=1e-6)
    assert min(lams) >= 0.0 and lams[-12:] == [0.0] * 12


def test_dual_step_clips_at_lambda_max(base):
    """Episode cost 10 (cost 1 over 10 steps), lr 0.1: an unclipped step would take 0.95
    to 1.9; lambda_max 1 holds it at exactly 1 over later episodes."""
    hyper = _hyper(lambda_lr=0.1, cost_limit=0.5, lambda_max=1.0)
    steps = 30
    dones = (np.arange(steps) % 10 == 9)[:, None].repeat(ENVS, 1)
    _, out = _run_dual(_with(base, 0.95), hyper, np.ones((steps, ENVS)), dones)
    assert [o[0] for o in out] == [float(np.float32(0.95))] * 9 + [1.0] * 21
    np.testing.assert_allclose(out[-1][2], 10.0, rtol=1e-6)


# (b) the losses against NumPy ---------------------------------------------------------


def test_actor_loss_by_hand(base):
    """-mean(Q_r(s, pi(s)) - lam Q_c(s, pi(s))) / (1 + lam) from NumPy forward passes."""
    d, batch, lam = base.ddpg, _batch(jax.random.PRNGKey(2)), 0.7
    loss, m = ACTOR_LOSS(d.actor_params, d.critic_params, base.cost_critic_params,
                         jnp.float32(lam), batch)  # fmt: skip
    pi = _np_actor(d.actor_params, batch.obs)
    q = _np_critic(d.critic_params, batch.obs, pi)
    qc = _np_critic(base.cost_critic_params, batch.obs, pi)
    np.testing.assert_allclose(float(loss), -np.mean(q - lam * qc) / (1.0 + lam), rtol=1e-5)
    assert float(m["actor_loss"]) == float(loss)


def test_cost_critic_loss_by_hand(base):
    """Mean (Qc(s, a) - (c + gamma (1 - terminated) Qc'(s', pi'(s'))))^2, with the cost
    (not the reward) and the target networks, from NumPy forward passes."""
    batch, gamma = _batch(jax.random.PRNGKey(3)), 0.9
    loss, m = COST_LOSS(base.cost_critic_params, base.target_cost_critic_params,
                        base.ddpg.target_actor_params, batch, gamma=jnp.float32(gamma))  # fmt: skip
    next_a = _np_actor(base.ddpg.target_actor_params, batch.next_obs)
    next_qc = _np_critic(base.target_cost_critic_params, batch.next_obs, next_a)
    target = np.asarray(batch.cost) + gamma * (1.0 - np.asarray(batch.terminated)) * next_qc
    qc = _np_critic(base.cost_critic_params, batch.obs, batch.action)
    np.testing.assert_allclose(float(loss), np.mean((qc - target) ** 2), rtol=1e-5)
    np.testing.assert_allclose(float(m["qc_mean"]), qc.mean(), rtol=1e-5, atol=1e-7)
    with pytest.raises(ValueError, match="cost"):
        lagrangian.cost_critic_loss(
            base.cost_critic_params, base.target_cost_critic_params,
            base.ddpg.target_actor_params, batch.replace(cost=None), gamma=gamma,
            actor=ACTOR, critic=CRITIC,
        )  # fmt: skip


# (c) the update ---------------------------------------------------------------------


@jax.jit
def _actor_grads(state, batch):
    """Gradients wrt the actor: of ddpg.actor_loss on the reward critic (g_r) and on the
    cost critic, negated (g_c: of +mean Q_c(s, pi(s))); of the Lagrangian loss at lam 0
    and 0.5."""
    d, kw = state.ddpg, dict(actor=ACTOR, critic=CRITIC)

    def plain(p, critic_params):
        return ddpg.actor_loss(p, critic_params, batch, **kw)[0]

    def lag(p, lam):
        return lagrangian.actor_loss(p, d.critic_params, state.cost_critic_params, lam, batch,
                                     **kw)[0]  # fmt: skip

    g_r = jax.grad(plain)(d.actor_params, d.critic_params)
    g_c = jax.tree.map(jnp.negative, jax.grad(plain)(d.actor_params, state.cost_critic_params))
    return g_r, g_c, jax.grad(lag)(d.actor_params, 0.0), jax.grad(lag)(d.actor_params, 0.5)


def test_actor_gradient_is_ddpg_at_lambda_zero_and_mixed_above(base):
    """lam = 0: the gradient g_r of the plain DDPG actor loss -mean Q_r(s, pi(s)).
    lam = 0.5: (g_r + 0.5 g_c) / 1.5, g_c the gradient of +mean Q_c(s, pi(s)); it differs
    from g_r."""
    g_r, g_c, g_0, g_half = _actor_grads(base, _batch(jax.random.PRNGKey(4)))
    chex.assert_trees_all_close(g_0, g_r, rtol=1e-6, atol=1e-8)
    mixed = jax.tree.map(lambda r, c: (r + 0.5 * c) / 1.5, g_r, g_c)
    chex.assert_trees_all_close(g_half, mixed, rtol=1e-5, atol=1e-7)
    diff = sum(float(jnp.abs(a - b).sum()) for a, b in
               zip(jax.tree.leaves(g_half), jax.tree.leaves(g_r), strict=True))  # fmt: skip
    assert diff > 1e-4


def test_update_at_lambda_zero_is_ddpg_update(base):
    """With lam = 0 the actor, reward critic and their targets follow ddpg.update (to
    float rounding); with lam > 0 the reward critic still does, the actor does not."""
    hyper, batch = _hyper(), _batch(jax.random.PRNGKey(5))
    want, want_m = DDPG_UPDATE(CFG, base.ddpg, batch, hyper.ddpg)
    got, m = UPDATE(CFG, _with(base, 0.0), batch, hyper)
    chex.assert_trees_all_close(got.ddpg, want, rtol=1e-6, atol=1e-7)
    for k in ("critic_loss", "q_mean", "actor_loss"):
        np.testing.assert_allclose(float(m[k]), float(want_m[k]), rtol=1e-6)
    assert float(m["lambda"]) == 0.0
    got, m = UPDATE(CFG, _with(base, 2.0), batch, hyper)
    chex.assert_trees_all_close(got.ddpg.critic_params, want.critic_params, rtol=1e-6)
    assert float(m["lambda"]) == 2.0
    leaves = zip(jax.tree.leaves(got.ddpg.actor_params), jax.tree.leaves(want.actor_params),
                 strict=True)  # fmt: skip
    assert not all(np.allclose(a, b) for a, b in leaves)


def test_update_moves_cost_critic_toward_cost_target(base):
    """One update on a constant-cost batch lowers the cost critic's TD loss (same
    targets); its target moves by tau toward it; the metrics are the losses at the old
    parameters."""
    hyper = _hyper(cost_gamma=0.5)
    batch = _batch(jax.random.PRNGKey(6)).replace(cost=jnp.ones(CFG.batch_size))
    old_t = (base.target_cost_critic_params, base.ddpg.target_actor_params)
    before, _ = COST_LOSS(base.cost_critic_params, *old_t, batch, gamma=hyper.cost_gamma)
    new, m = UPDATE(CFG, base, batch, hyper)
    after, _ = COST_LOSS(new.cost_critic_params, *old_t, batch, gamma=hyper.cost_gamma)
    assert float(after) < float(before)
    np.testing.assert_allclose(float(m["cost_critic_loss"]), float(before), rtol=1e-6)
    assert set(m) == {"critic_loss", "cost_critic_loss", "actor_loss", "q_mean", "qc_mean",
                      "lambda"}  # fmt: skip
    tau = float(hyper.ddpg.tau)
    want_t = jax.tree.map(lambda p, t: tau * p + (1 - tau) * t, new.cost_critic_params,
                          base.target_cost_critic_params)  # fmt: skip
    chex.assert_trees_all_close(new.target_cost_critic_params, want_t, rtol=1e-6, atol=1e-7)


def test_cost_critic_learns_known_cost(base):
    """Probe: cost 1 then terminated, so Q_c(s, a) = 1 on the batch; 150 updates."""
    hyper = lagrangian.LagrangianHyper.make(ddpg.Hyper.make(critic_lr=1e-2, tau=0.05))
    ones = jnp.ones(CFG.batch_size)
    batch = _batch(jax.random.PRNGKey(7)).replace(cost=ones, terminated=ones)
    state = base
    for _ in range(150):
        state, m = UPDATE(CFG, state, batch, hyper)
    qc = CRITIC.apply(state.cost_critic_params, batch.obs, batch.action)
    np.testing.assert_allclose(np.asarray(qc), 1.0, atol=0.02)
    assert float(m["cost_critic_loss"]) < 1e-3


# (d) init, compile once, determinism, memory --------------------------------------------


@jax.jit
def _wrapped_and_fresh(learner, key):
    """from_ddpg of `learner`, and the critic flax initialises from `key` (the oracle)."""
    state = lagrangian.from_ddpg(learner, key, CFG, OBS, 5, 0.95)
    return state, CRITIC.init(key, jnp.zeros((1, OBS)), jnp.zeros((1, 3)))


def test_from_ddpg_wraps_state_with_fresh_cost_critic(base):
    state, fresh = _wrapped_and_fresh(base.ddpg, jax.random.PRNGKey(9))
    chex.assert_trees_all_equal(state.ddpg, base.ddpg)
    chex.assert_trees_all_equal(state.cost_critic_params, fresh)
    chex.assert_trees_all_equal(state.target_cost_critic_params, fresh)
    np.testing.assert_allclose(float(state.lam), 0.95, rtol=1e-7)
    np.testing.assert_array_equal(np.asarray(state.episode_cost), np.zeros(5))


def _buffer(key):
    """A full replay of Transitions with costs."""
    rows = [_batch(k) for k in jax.random.split(key, CFG.buffer_capacity // CFG.batch_size)]
    rows = jax.tree.map(lambda *a: jnp.concatenate(a), *rows)
    buf = replay.init_replay(jax.tree.map(lambda a: a[0], rows), CFG.buffer_capacity)
    return replay.add(buf, rows)


def test_update_many_and_dual_step_compile_once_and_repeat_for_a_key(base):
    hyper, buf = _hyper(), _buffer(jax.random.PRNGKey(10))
    many = jax.jit(chex.assert_max_traces(lagrangian.update_many, n=1), static_argnums=0)
    dual = jax.jit(chex.assert_max_traces(lagrangian.dual_step, n=1))
    k1, k2 = jax.random.PRNGKey(11), jax.random.PRNGKey(12)
    a, m_a = many(CFG, base, buf, k1, hyper)
    b, m_b = many(CFG, base, buf, k1, hyper)  # second call: no retrace
    c, _ = many(CFG, base, buf, k2, hyper)
    chex.assert_trees_all_equal(a, b)
    chex.assert_trees_all_equal(m_a, m_b)
    assert int(a.ddpg.updates) == CFG.updates_per_step
    kernel = ("params", "MLP_0", "Dense_0", "kernel")
    get = lambda s: np.asarray(functools.reduce(dict.get, kernel, s.cost_critic_params))  # noqa: E731
    assert not np.array_equal(get(a), get(c)), "two keys must give different updates"
    assert set(m_a) >= {"cost_critic_loss", "lambda"}
    assert all(jnp.shape(v) == () for v in m_a.values())
    cost, done = jnp.array([0.0, 1.0, 1.0]), jnp.array([False, True, False])
    d1, d2 = dual(a, cost, done, hyper), dual(a, cost, done, hyper)
    chex.assert_trees_all_equal(d1, d2)
    np.testing.assert_allclose(float(d1.lam), 0.95 + 1e-3 * (1.0 - 0.5), rtol=1e-6)


def test_update_bytes_adds_cost_critic_share():
    """ddpg's 4 passes of batch x (actor + critic widths) f32, plus 4 of the critic's."""
    runs, item = 3, 200
    want = runs * 8 * (item + 4 * (4 + 4) * 4) + runs * 8 * 4 * 4 * 4
    assert lagrangian.update_bytes(runs, CFG, item) == want
    assert lagrangian.update_bytes(runs, CFG, item) > ddpg.update_bytes(runs, CFG, item)
