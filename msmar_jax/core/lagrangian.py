"""DDPG-Lagrangian (docs/method.md 3.6, the primal-dual baseline): a reward critic, a cost
critic Q_c on the per-step cost c (e.g. [g(s') > 0]), an actor that maximises
Q_r - lambda Q_c, and a multiplier lambda raised by dual ascent on (episode cost - limit),
clipped to [0, lambda_max].

The DDPG half (actor, reward critic, targets, optimisers) is a `ddpg.DDPGState`, so a
state warm-started by plain DDPG is wrapped as it is (:func:`from_ddpg`). The learner
step (:func:`update`) and the dual step (:func:`dual_step`, once per env step, on the
costs and episode ends the rollout sees) are separate pure functions."""

from __future__ import annotations

import functools

import chex
import jax
import jax.numpy as jnp
import optax
from flax import struct

from msmar_jax.core import ddpg, replay
from msmar_jax.core.networks import Actor, Critic

Metrics = dict[str, jax.Array]


@struct.dataclass
class LagrangianHyper:
    """Traced hyper-parameters (scalars per run; vmap over a leading axis for sweeps):
    the DDPG ones (the cost critic shares critic_lr and tau), lambda's step size, the
    episode-cost limit, lambda's upper clip and the cost critic's discount."""

    ddpg: ddpg.Hyper
    lambda_lr: jax.Array
    cost_limit: jax.Array
    lambda_max: jax.Array
    cost_gamma: jax.Array

    @staticmethod
    def make(
        ddpg_hyper: ddpg.Hyper, lambda_lr=1e-3, cost_limit=0.5, lambda_max=100.0,
        cost_gamma=0.99,
    ) -> LagrangianHyper:  # fmt: skip
        f = jnp.float32
        return LagrangianHyper(ddpg_hyper, f(lambda_lr), f(cost_limit), f(lambda_max),
                               f(cost_gamma))  # fmt: skip

    def stack(self, runs: int) -> LagrangianHyper:
        """The same values for `runs` runs (leading axis)."""
        return jax.tree.map(lambda a: jnp.broadcast_to(a, (runs,)), self)


@struct.dataclass
class LagrangianState:
    """The DDPG learner, the cost critic with its Polyak target and optimiser state,
    lambda [], each env's running episode cost [E], and last_episode_cost []: the mean
    cost of the episodes that finished at the latest dual step where any finished."""

    ddpg: ddpg.DDPGState
    cost_critic_params: chex.ArrayTree
    target_cost_critic_params: chex.ArrayTree
    cost_critic_opt_state: chex.ArrayTree
    lam: jax.Array
    episode_cost: jax.Array
    last_episode_cost: jax.Array


def from_ddpg(
    state: ddpg.DDPGState, key: jax.Array, cfg: ddpg.DDPGConfig, obs_size: int, envs: int,
    lam0: float, action_size: int = 3,
) -> LagrangianState:  # fmt: skip
    """Wrap a DDPG state (e.g. a warm-started one): a fresh cost critic from `key` with
    its target equal to it, lambda = lam0, no episode cost yet."""
    obs = jnp.zeros((1, obs_size), jnp.float32)
    act = jnp.zeros((1, action_size), jnp.float32)
    cost_params = cfg.critic().init(key, obs, act)
    return LagrangianState(
        ddpg=state,
        cost_critic_params=cost_params,
        target_cost_critic_params=cost_params,
        cost_critic_opt_state=ddpg.optimiser(cfg).init(cost_params),
        lam=jnp.asarray(lam0, jnp.float32),
        episode_cost=jnp.zeros((envs,), jnp.float32),
        last_episode_cost=jnp.float32(0.0),
    )


def init(
    key: jax.Array, cfg: ddpg.DDPGConfig, obs_size: int, envs: int, lam0: float,
    action_size: int = 3,
) -> LagrangianState:  # fmt: skip
    """A fresh DDPG-Lagrangian learner for `envs` environments, lambda = lam0."""
    k_ddpg, k_cost = jax.random.split(key)
    state = ddpg.init_ddpg(k_ddpg, cfg, obs_size, action_size)
    return from_ddpg(state, k_cost, cfg, obs_size, envs, lam0, action_size)


def cost_critic_loss(
    cost_params, target_cost_params, target_actor_params, batch: ddpg.Transition, *,
    gamma, actor: Actor, critic: Critic,
) -> tuple[jax.Array, Metrics]:  # fmt: skip
    """Mean squared TD error against c + gamma (1 - terminated) Qc'(s', pi'(s')), with
    c = batch.cost [B] (`ddpg.critic_loss` on the batch with the cost as its reward)."""
    if batch.cost is None:
        raise ValueError("cost_critic_loss needs a batch with a cost (Transition.cost)")
    loss, m = ddpg.critic_loss(
        cost_params, target_cost_params, target_actor_params, batch.replace(reward=batch.cost),
        gamma=gamma, actor=actor, critic=critic,
    )  # fmt: skip
    return loss, {"cost_critic_loss": loss, "qc_mean": m["q_mean"]}


def actor_loss(
    actor_params, critic_params, cost_params, lam, batch: ddpg.Transition, *,
    actor: Actor, critic: Critic, bc_weight: jax.Array | None = None,
) -> tuple[jax.Array, Metrics]:  # fmt: skip
    """-mean(Q_r(s, pi(s)) - lam Q_c(s, pi(s))) / (1 + lam), lam held constant; with demo
    actions in the batch and a bc_weight, plus `ddpg.with_bc`'s term (its scale: the mean
    |.| of the per-sample objective (Q_r - lam Q_c) / (1 + lam)).

    The 1 / (1 + lam) factor (as in the Lagrangian baselines of Safety Gym and OmniSafe)
    keeps the size of the actor's gradient bounded as lambda grows: the loss is a convex
    combination of -Q_r and Q_c, so lambda sets the trade-off, not the step size. It
    does not change the minimiser for a given lambda."""
    lam = jax.lax.stop_gradient(lam)
    pi = actor.apply(actor_params, batch.obs)
    q = critic.apply(critic_params, batch.obs, pi)
    qc = critic.apply(cost_params, batch.obs, pi)
    loss = -jnp.mean(q - lam * qc) / (1.0 + lam)
    loss, metrics = ddpg.with_bc(loss, (q - lam * qc) / (1.0 + lam), pi, batch, bc_weight)
    return loss, {"actor_loss": loss, **metrics}


def update(
    cfg: ddpg.DDPGConfig, state: LagrangianState, batch: ddpg.Transition,
    hyper: LagrangianHyper, bc_weight: jax.Array | None = None,
) -> tuple[LagrangianState, Metrics]:  # fmt: skip
    """One reward-critic step (gamma, critic_lr), one cost-critic step (cost_gamma,
    critic_lr), one actor step on the Lagrangian loss with the updated critics
    (actor_lr; `bc_weight`: see :func:`actor_loss`), then Polyak averaging (tau) of the
    actor's and both critics' targets."""
    if batch.cost is None:
        raise ValueError("the Lagrangian update needs a batch with a cost (Transition.cost)")
    chex.assert_shape([batch.reward, batch.cost], (cfg.batch_size,))
    actor, critic = cfg.actor(batch.action.shape[-1]), cfg.critic()
    h, d = hyper.ddpg, state.ddpg
    r_grads, r_metrics = jax.grad(ddpg.critic_loss, has_aux=True)(
        d.critic_params, d.target_critic_params, d.target_actor_params, batch,
        gamma=h.gamma, actor=actor, critic=critic,
    )  # fmt: skip
    critic_params, critic_opt = ddpg.apply_gradients(
        cfg, d.critic_params, d.critic_opt_state, r_grads, h.critic_lr
    )
    c_grads, c_metrics = jax.grad(cost_critic_loss, has_aux=True)(
        state.cost_critic_params, state.target_cost_critic_params, d.target_actor_params,
        batch, gamma=hyper.cost_gamma, actor=actor, critic=critic,
    )  # fmt: skip
    cost_params, cost_opt = ddpg.apply_gradients(
        cfg, state.cost_critic_params, state.cost_critic_opt_state, c_grads, h.critic_lr
    )
    a_grads, a_metrics = jax.grad(actor_loss, has_aux=True)(
        d.actor_params, critic_params, cost_params, state.lam, batch, actor=actor,
        critic=critic, bc_weight=bc_weight,
    )  # fmt: skip
    actor_params, actor_opt = ddpg.apply_gradients(
        cfg, d.actor_params, d.actor_opt_state, a_grads, h.actor_lr
    )
    learner = ddpg.DDPGState(
        actor_params=actor_params,
        critic_params=critic_params,
        target_actor_params=optax.incremental_update(actor_params, d.target_actor_params, h.tau),
        target_critic_params=optax.incremental_update(critic_params, d.target_critic_params, h.tau),
        actor_opt_state=actor_opt,
        critic_opt_state=critic_opt,
        updates=d.updates + 1,
    )
    state = state.replace(
        ddpg=learner,
        cost_critic_params=cost_params,
        target_cost_critic_params=optax.incremental_update(
            cost_params, state.target_cost_critic_params, h.tau
        ),
        cost_critic_opt_state=cost_opt,
    )
    return state, {**r_metrics, **c_metrics, **a_metrics, "lambda": state.lam}


def _sampled_update(cfg: ddpg.DDPGConfig, buf, hyper: LagrangianHyper, bc_weight, demo, state,
                    key):  # fmt: skip
    return update(cfg, state, ddpg.sample(cfg, buf, key, demo), hyper, bc_weight)


def update_many(
    cfg: ddpg.DDPGConfig, state: LagrangianState, buf: replay.ReplayState, key: jax.Array,
    hyper: LagrangianHyper, bc_weight: jax.Array | None = None, demo=None,
) -> tuple[LagrangianState, Metrics]:  # fmt: skip
    """cfg.updates_per_step updates on fresh samples of the replay `buf` (its items are
    Transitions with a cost; `demo`: see `ddpg.sample`); metrics averaged."""
    one = functools.partial(_sampled_update, cfg, buf, hyper, bc_weight, demo)
    state, metrics = jax.lax.scan(one, state, jax.random.split(key, cfg.updates_per_step))
    return state, jax.tree.map(jnp.mean, metrics)


def dual_step(
    state: LagrangianState, cost: jax.Array, done: jax.Array, hyper: LagrangianHyper
) -> LagrangianState:
    """Add each env's step cost [E] to its episode cost; where episodes ended this step
    (done [E], terminated or truncated), lam <- clip(lam + lambda_lr (mean episode cost
    of those episodes - cost_limit), 0, lambda_max), their episode costs restart at 0 and
    last_episode_cost is that mean. With no episode ended, lam and last_episode_cost
    are unchanged."""
    chex.assert_shape([cost, done], state.episode_cost.shape)
    done = jnp.asarray(done).astype(bool)
    episode_cost = state.episode_cost + jnp.asarray(cost, jnp.float32)
    finished = jnp.sum(done)
    mean_cost = jnp.sum(jnp.where(done, episode_cost, 0.0)) / jnp.maximum(finished, 1)
    ascended = state.lam + hyper.lambda_lr * (mean_cost - hyper.cost_limit)
    any_done = finished > 0
    return state.replace(
        lam=jnp.where(any_done, jnp.clip(ascended, 0.0, hyper.lambda_max), state.lam),
        episode_cost=jnp.where(done, 0.0, episode_cost),
        last_episode_cost=jnp.where(any_done, mean_cost, state.last_episode_cost),
    )


def update_bytes(runs: int, cfg: ddpg.DDPGConfig, item: int) -> int:
    """Memory of one update for `runs` runs: `ddpg.update_bytes` plus the cost critic's
    share, the same 4 passes of batch x critic widths (f32) for the cost critic and its
    target."""
    return (
        ddpg.update_bytes(runs, cfg, item) + runs * cfg.batch_size * 4 * sum(cfg.critic_hidden) * 4
    )
