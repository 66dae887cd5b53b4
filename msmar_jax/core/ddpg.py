"""DDPG (docs/method.md 3.1): networks' params with Polyak targets, Adam with global-norm
clipping, importable pure losses, and one update step. Shapes are static config
(`DDPGConfig`); what a sweep changes is the traced `Hyper` pytree."""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable

import chex
import jax
import jax.numpy as jnp
import optax
from flax import struct

from msmar_jax.core import checks, replay
from msmar_jax.core.networks import ENCODER_KINDS, FLAT, Actor, Critic

Metrics = dict[str, jax.Array]


@dataclasses.dataclass(frozen=True)
class DDPGConfig:
    """Static DDPG settings. Defaults suit 2 CPU cores (small nets, batch 128).

    Bounds (`checks`): 1..16 hidden layers of 1..8192 units, batch_size <= 65_536,
    batch_size <= buffer_capacity <= 2**30, envs_per_seed <= 65_536, updates_per_step
    <= 1024, max_obstacles <= 256, max_grad_norm in (0, 1e6]. `encoder`: None (the ego
    features only), "flat" (the whole flat observation into the MLP) or an obstacle
    encoder of `networks.ENCODER_KINDS`."""

    actor_hidden: tuple[int, ...] = (128, 128)
    critic_hidden: tuple[int, ...] = (128, 128)
    batch_size: int = 128
    buffer_capacity: int = 200_000
    envs_per_seed: int = 16
    updates_per_step: int = 2
    max_grad_norm: float = 1.0
    encoder: str | None = None
    max_obstacles: int = 16
    slot_fraction: float = 0.0  # > 0: the attention encoder's slot MLP on the valid slots only

    def __post_init__(self):
        checks.int_in(self, 1, checks.WIDTH, "actor_hidden", "critic_hidden")
        checks.int_in(self, 1, checks.BATCH, "batch_size")
        checks.int_in(self, 1, checks.ENVS, "envs_per_seed")
        checks.int_in(self, 1, checks.UPDATES, "updates_per_step")
        checks.int_in(self, self.batch_size, checks.BUFFER, "buffer_capacity")
        checks.int_in(self, 0, checks.OBSTACLES, "max_obstacles")
        checks.in_range(self, "max_grad_norm", 0.0, 1e6, lo_open=True)
        checks.one_of(self, "encoder", (None, FLAT, *ENCODER_KINDS))
        checks.in_range(self, "slot_fraction", 0.0, 1.0)

    def actor(self, action_size: int = 3) -> Actor:
        return Actor(self.actor_hidden, action_size, self.max_obstacles, self.encoder,
                     self.slot_fraction)  # fmt: skip

    def critic(self) -> Critic:
        return Critic(self.critic_hidden, self.max_obstacles, self.encoder, self.slot_fraction)


@dataclasses.dataclass(frozen=True)
class HyperConfig:
    """The config-file form of `Hyper` (plain floats, range-checked); `.make()` gives the
    traced pytree. Learning rates are in (0, 1]."""

    actor_lr: float = 3e-4
    critic_lr: float = 1e-3
    tau: float = 0.005
    noise_std: float = 0.2
    gamma: float = 0.99

    def __post_init__(self):
        for name in ("actor_lr", "critic_lr"):
            checks.in_range(self, name, 0.0, checks.LR, lo_open=True)
        checks.in_range(self, "tau", 0.0, 1.0, lo_open=True)
        checks.in_range(self, "noise_std", 0.0, 10.0)
        checks.in_range(self, "gamma", 0.0, 1.0, hi_open=True)

    def make(self) -> Hyper:
        return Hyper.make(**dataclasses.asdict(self))


@struct.dataclass
class Hyper:
    """Traced hyper-parameters (scalars per run; vmap over a leading axis for sweeps)."""

    actor_lr: jax.Array
    critic_lr: jax.Array
    tau: jax.Array
    noise_std: jax.Array
    gamma: jax.Array

    @staticmethod
    def make(actor_lr=3e-4, critic_lr=1e-3, tau=0.005, noise_std=0.2, gamma=0.99) -> Hyper:
        f = jnp.float32
        return Hyper(f(actor_lr), f(critic_lr), f(tau), f(noise_std), f(gamma))

    def stack(self, runs: int) -> Hyper:
        """The same values for `runs` runs (leading axis)."""
        return jax.tree.map(lambda a: jnp.broadcast_to(a, (runs,)), self)


@struct.dataclass
class Transition:
    """Replay item: obs [OBS], action [3], reward [], next_obs [OBS], terminated [] (1 on
    capture/crash; a truncation is not a termination, so it bootstraps); demo_action [3]
    (optional): a demonstrator's action at obs, for the actor's behaviour-cloning term;
    cost [] (optional): a constraint cost of the step, for a cost critic (`lagrangian`)."""

    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    terminated: jax.Array
    demo_action: jax.Array | None = None
    cost: jax.Array | None = None


@struct.dataclass
class DDPGState:
    actor_params: chex.ArrayTree
    critic_params: chex.ArrayTree
    target_actor_params: chex.ArrayTree
    target_critic_params: chex.ArrayTree
    actor_opt_state: chex.ArrayTree
    critic_opt_state: chex.ArrayTree
    updates: jax.Array


def optimiser(cfg: DDPGConfig) -> optax.GradientTransformation:
    """Global-norm clipping of the gradient to max_grad_norm, then Adam's scaling; the
    traced learning rate is applied in :func:`apply_gradients`."""
    return optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), optax.scale_by_adam())


def init_ddpg(key: jax.Array, cfg: DDPGConfig, obs_size: int, action_size: int = 3) -> DDPGState:
    k_actor, k_critic = jax.random.split(key)
    obs = jnp.zeros((1, obs_size), jnp.float32)
    act = jnp.zeros((1, action_size), jnp.float32)
    actor_params = cfg.actor(action_size).init(k_actor, obs)
    critic_params = cfg.critic().init(k_critic, obs, act)
    opt = optimiser(cfg)
    return DDPGState(
        actor_params=actor_params,
        critic_params=critic_params,
        target_actor_params=actor_params,
        target_critic_params=critic_params,
        actor_opt_state=opt.init(actor_params),
        critic_opt_state=opt.init(critic_params),
        updates=jnp.int32(0),
    )


@dataclasses.dataclass(frozen=True)
class Residual:
    """A residual actor: its action is clip(base(obs) + scale pi(obs), -1, 1), where `base`
    (obs [B, OBS] -> actions [B, 3]) is a frozen policy and pi the learned actor (tanh, so
    the correction is at most `scale` per component)."""

    base: Callable
    scale: float

    def action(self, pi: jax.Array, base_action: jax.Array) -> jax.Array:
        return residual_action(pi, base_action, self.scale)


def residual_action(pi: jax.Array, base_action: jax.Array, scale: float) -> jax.Array:
    """clip(base_action + scale pi, -1, 1): a residual actor's action."""
    return jnp.clip(base_action + scale * pi, -1.0, 1.0)


def _acted(pi: jax.Array, residual: tuple | None) -> jax.Array:
    """pi itself, or (residual: (Residual, base actions)) the residual actor's action."""
    return pi if residual is None else residual[0].action(pi, residual[1])


def critic_loss(
    critic_params, target_critic_params, target_actor_params, batch: Transition, *,
    gamma, actor: Actor, critic: Critic, residual: tuple | None = None,
) -> tuple[jax.Array, Metrics]:  # fmt: skip
    """Mean squared TD error against r + gamma (1 - terminated) Q'(s', pi'(s')); with
    `residual` ((Residual, base actions at s')), pi'(s') is the residual actor's action."""
    next_action = _acted(actor.apply(target_actor_params, batch.next_obs), residual)
    next_q = critic.apply(target_critic_params, batch.next_obs, next_action)
    target = batch.reward + gamma * (1.0 - batch.terminated) * next_q
    q = critic.apply(critic_params, batch.obs, batch.action)
    loss = jnp.mean((q - jax.lax.stop_gradient(target)) ** 2)
    return loss, {"critic_loss": loss, "q_mean": jnp.mean(q)}


def actor_loss(
    actor_params, critic_params, batch: Transition, *, actor: Actor, critic: Critic,
    bc_weight: jax.Array | None = None, residual: tuple | None = None,
) -> tuple[jax.Array, Metrics]:  # fmt: skip
    """-mean Q(s, pi(s)); with demo actions in the batch and a (traced) bc_weight, plus the
    behaviour-cloning term bc_weight |Q| mean (pi(s) - a_demo)^2, |Q| = mean |Q(s, pi(s))|
    held constant (TD3+BC's scale-free weighting, Fujimoto & Gu 2021, bc_weight = 1 /
    alpha). Whether the term exists is static (the batch has demo actions); its weight
    is traced, so runs with different weights share one compiled update. With `residual`
    ((Residual, base actions at s)), pi(s) is the residual actor's action, in Q and in the
    behaviour-cloning term."""
    pi = _acted(actor.apply(actor_params, batch.obs), residual)
    q = critic.apply(critic_params, batch.obs, pi)
    loss, metrics = with_bc(-jnp.mean(q), q, pi, batch, bc_weight)
    return loss, {"actor_loss": loss, **metrics}


def with_bc(loss, q, pi, batch: Transition, bc_weight) -> tuple[jax.Array, Metrics]:
    """`loss` plus the behaviour-cloning term bc_weight |Q| mean (pi - a_demo)^2 where the
    batch has demo actions and a weight is given (else `loss` as it is); |Q| = mean |q|
    (the actor's objective per sample), held constant."""
    if bc_weight is None or batch.demo_action is None:
        return loss, {}
    bc = jnp.mean((pi - batch.demo_action) ** 2)
    return loss + bc_weight * jax.lax.stop_gradient(jnp.mean(jnp.abs(q))) * bc, {"bc_loss": bc}


def apply_gradients(cfg: DDPGConfig, params, opt_state, grads, lr):
    updates, opt_state = optimiser(cfg).update(grads, opt_state, params)
    params = jax.tree.map(lambda p, u: p - lr * u, params, updates)
    return params, opt_state


def update(
    cfg: DDPGConfig, state: DDPGState, batch: Transition, hyper: Hyper,
    bc_weight: jax.Array | None = None, residual: Residual | None = None,
) -> tuple[DDPGState, Metrics]:  # fmt: skip
    """One critic step, one actor step (`bc_weight`: see :func:`actor_loss`), then Polyak
    averaging of both targets; `residual`: the actor is a residual on a frozen policy,
    queried at the batch's states and next states."""
    chex.assert_shape(batch.reward, (cfg.batch_size,))
    actor, critic = cfg.actor(batch.action.shape[-1]), cfg.critic()
    at_obs = at_next = None
    if residual is not None:
        at_obs = (residual, residual.base(batch.obs))
        at_next = (residual, residual.base(batch.next_obs))
    c_grads, c_metrics = jax.grad(critic_loss, has_aux=True)(
        state.critic_params, state.target_critic_params, state.target_actor_params, batch,
        gamma=hyper.gamma, actor=actor, critic=critic, residual=at_next,
    )  # fmt: skip
    critic_params, critic_opt = apply_gradients(
        cfg, state.critic_params, state.critic_opt_state, c_grads, hyper.critic_lr
    )
    a_grads, a_metrics = jax.grad(actor_loss, has_aux=True)(
        state.actor_params,
        critic_params,
        batch,
        actor=actor,
        critic=critic,
        bc_weight=bc_weight,
        residual=at_obs,
    )
    actor_params, actor_opt = apply_gradients(
        cfg, state.actor_params, state.actor_opt_state, a_grads, hyper.actor_lr
    )
    state = DDPGState(
        actor_params=actor_params,
        critic_params=critic_params,
        target_actor_params=optax.incremental_update(
            actor_params, state.target_actor_params, hyper.tau
        ),
        target_critic_params=optax.incremental_update(
            critic_params, state.target_critic_params, hyper.tau
        ),
        actor_opt_state=actor_opt,
        critic_opt_state=critic_opt,
        updates=state.updates + 1,
    )
    return state, {**c_metrics, **a_metrics}


def explore(key: jax.Array, action: jax.Array, noise_std: jax.Array) -> jax.Array:
    """Gaussian exploration noise, clipped back into [-1, 1]."""
    return jnp.clip(action + noise_std * jax.random.normal(key, action.shape), -1.0, 1.0)


def sample(cfg: DDPGConfig, buf, key, demo=None) -> Transition:
    """A batch of the replay `buf`; `demo` (obs [B, OBS] -> actions [B, 3], or None): the
    demonstrator whose actions at the sampled states become the batch's demo actions."""
    batch = replay.sample(buf, key, cfg.batch_size)
    return batch if demo is None else batch.replace(demo_action=demo(batch.obs))


def _sampled_update(cfg: DDPGConfig, buf, hyper: Hyper, bc_weight, demo, residual, learner,
                    key):  # fmt: skip
    return update(cfg, learner, sample(cfg, buf, key, demo), hyper, bc_weight, residual)


def update_many(cfg: DDPGConfig, learner: DDPGState, buf, key, hyper: Hyper, bc_weight=None,
                demo=None, residual: Residual | None = None):  # fmt: skip
    """cfg.updates_per_step DDPG updates on fresh samples of the replay `buf` (`demo`: see
    :func:`sample`; `residual`: see :func:`update`); metrics averaged."""
    one = functools.partial(_sampled_update, cfg, buf, hyper, bc_weight, demo, residual)
    learner, metrics = jax.lax.scan(one, learner, jax.random.split(key, cfg.updates_per_step))
    return learner, jax.tree.map(jnp.mean, metrics)


def update_bytes(runs: int, cfg: DDPGConfig, item: int) -> int:
    """Memory of one update for `runs` runs: the sampled batch (`item` bytes a row) and
    the forward/backward activations of the actor, critic and their targets (4 passes of
    batch x widths, f32)."""
    widths = sum(cfg.actor_hidden) + sum(cfg.critic_hidden)
    return runs * cfg.batch_size * (item + 4 * widths * 4)
