"""The multi-step safety discriminator's model (docs/method.md 3.3): its static config and
traced values, the network D(s) with n heads, the rows it learns from, its loss, the
switch statistic max(g, max_k D_k), and the Adam step with a traced learning rate.
`discriminator` trains it (window targets) and runs it as MSMAR's stage 2; `disc_td`
fits the TD target; `disc_scores` scores the switch on held-out rows."""

from __future__ import annotations

import dataclasses

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from msmar_jax.core import checks, traced
from msmar_jax.core.networks import ENCODER_KINDS, MLP, ObsTorso

LOSSES = ("mse", "bce")
TARGETS = ("window", "td")
LR_DECAYS = ("constant", "cosine")
SLOT_CONTEXTS = ("none", "ego")


@dataclasses.dataclass(frozen=True)
class DiscriminatorConfig:
    """Static discriminator settings: heads n, widths, the encoder (None: an MLP over the
    whole flat observation), the loss, and the rollout / fitting budget per run.

    Bounds (`checks`): n_heads <= 1024, 1..16 hidden layers of 1..8192 units,
    rollout_envs <= 65_536, rollout_steps <= 100_000, batch_size <= 65_536, fit_steps and
    td_refresh <= 10_000_000, max_obstacles <= 256, lr in (0, 1]."""

    n_heads: int = 5
    hidden: tuple[int, ...] = (128, 128)
    encoder: str | None = None
    loss: str = "mse"
    rollout_envs: int = 64
    rollout_steps: int = 1000
    rollout_noise: float = 0.1
    batch_size: int = 256
    fit_steps: int = 4000
    lr: float = 1e-3  # traced (DiscHyper)
    lr_decay: str = "constant"  # or "cosine": lr x (1 + cos(pi t / fit_steps)) / 2 at step t
    max_obstacles: int = 16
    target: str = "window"  # "window": n heads on window maxima; "td": one V by n-step TD
    gamma_s: float = 0.9  # td: discount of the safety backup (traced)
    td_tau: float = 0.5  # td: Polyak rate of the target network, once per refresh (traced)
    td_refresh: int = 50  # td: SGD steps between recomputing targets with the target net
    slot_context: str = "none"  # "ego": each obstacle slot read with the ego block
    slot_fraction: float = 0.0  # > 0: the attention slot MLP on the valid slots only

    def __post_init__(self):
        checks.int_in(self, 1, checks.HORIZON, "n_heads")
        checks.int_in(self, 1, checks.WIDTH, "hidden")
        checks.int_in(self, 1, checks.ENVS, "rollout_envs")
        checks.int_in(self, 1, checks.STEPS, "rollout_steps")
        checks.int_in(self, 1, checks.BATCH, "batch_size")
        checks.int_in(self, 1, checks.FIT_STEPS, "fit_steps", "td_refresh")
        checks.int_in(self, 0, checks.OBSTACLES, "max_obstacles")
        checks.in_range(self, "rollout_noise", 0.0, 10.0)
        checks.in_range(self, "lr", 0.0, checks.LR, lo_open=True)
        checks.one_of(self, "loss", LOSSES)
        checks.one_of(self, "target", TARGETS)
        checks.one_of(self, "lr_decay", LR_DECAYS)
        checks.in_range(self, "gamma_s", 0.0, 1.0, hi_open=True)
        checks.in_range(self, "td_tau", 0.0, 1.0, lo_open=True)
        if self.target == "td" and self.loss != "mse":
            raise ValueError("loss must be 'mse' with target='td' (a value regression)")
        checks.one_of(self, "encoder", (None, *ENCODER_KINDS))
        checks.one_of(self, "slot_context", SLOT_CONTEXTS)
        checks.in_range(self, "slot_fraction", 0.0, 1.0)
        if self.slot_context != "none" and self.encoder is None:
            raise ValueError("slot_context must be 'none' without an obstacle encoder "
                             "(encoder = 'none' reads the flat observation)")  # fmt: skip

    def model(self) -> Discriminator:
        """n heads (window targets), or one safety value V with target "td"."""
        heads = 1 if self.target == "td" else self.n_heads
        return Discriminator(self.hidden, heads, self.max_obstacles, self.encoder,
                             self.slot_context == "ego", self.slot_fraction)  # fmt: skip


@struct.dataclass
class DiscHyper:
    """The discriminator's traced values: Adam's learning rate and the td target's
    discount and Polyak rate (used with target = "td" only)."""

    lr: jax.Array = traced.field("disc.lr")
    gamma_s: jax.Array = traced.field("disc.gamma_s")
    td_tau: jax.Array = traced.field("disc.td_tau")

    @staticmethod
    def of(cfg: DiscriminatorConfig) -> DiscHyper:
        """From the [disc] table itself."""
        return traced.build(DiscHyper, cfg, prefix="disc.")


class Discriminator(nn.Module):
    """D(s): flat obs [..., OBS] -> n head values [..., n] (predicted future max g)."""

    hidden: tuple[int, ...]
    n_heads: int
    max_obstacles: int
    encoder: str | None = None
    slot_context: bool = False  # the encoder reads each slot with the ego block
    slot_fraction: float = 0.0  # the attention encoder's slot MLP on the valid slots only

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        if self.encoder is None:
            x = obs
        else:
            x = ObsTorso(self.max_obstacles, self.encoder, slot_context=self.slot_context,
                         slot_fraction=self.slot_fraction)(obs)  # fmt: skip
        return MLP((*self.hidden, self.n_heads))(x)


@struct.dataclass
class Rollout:
    """Time-major rollout of E envs: obs [T, E, OBS], g = g(s_t) [T, E], g_next = g(s_{t+1})
    before any auto-reset [T, E], terminated / truncated [T, E] (s_{t+1} ended the episode)."""

    obs: jax.Array
    g: jax.Array
    g_next: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    next_obs: jax.Array | None = None  # obs of s_{t+1} before auto-reset (td only)


@struct.dataclass
class Dataset:
    """Flattened training rows: obs [M, OBS], targets y [M, n], valid [M, n]."""

    obs: jax.Array
    y: jax.Array
    valid: jax.Array


def discriminator_loss(d_params, batch: Dataset, *, model: Discriminator, loss: str = "mse"):
    """Masked regression of the heads on window targets (eq. 17); "bce" classifies y > 0."""
    pred = model.apply(d_params, batch.obs)
    chex.assert_equal_shape([pred, batch.y])
    w = batch.valid.astype(jnp.float32)
    if loss == "bce":
        per = optax.sigmoid_binary_cross_entropy(pred, (batch.y > 0).astype(jnp.float32))
    else:
        per = (pred - batch.y) ** 2
    value = jnp.sum(per * w) / jnp.maximum(jnp.sum(w), 1.0)
    return value, {"disc_loss": value}


def predict(cfg: DiscriminatorConfig, d_params, obs: jax.Array) -> jax.Array:
    """Head values [..., n] on the g scale (sigmoid mapped to [-1, 1] for "bce")."""
    out = cfg.model().apply(d_params, obs)
    return 2.0 * jax.nn.sigmoid(out) - 1.0 if cfg.loss == "bce" else out


def risk(cfg: DiscriminatorConfig, d_params, obs: jax.Array, g: jax.Array) -> jax.Array:
    """The switch statistic max(g(s), max_k D_k(s)) [...]."""
    return jnp.maximum(g, jnp.max(predict(cfg, d_params, obs), axis=-1))


def init_discriminator(key: jax.Array, cfg: DiscriminatorConfig, obs_size: int):
    return cfg.model().init(key, jnp.zeros((1, obs_size), jnp.float32))


def step_lrs(cfg: DiscriminatorConfig, lr, steps: int):
    """The learning rate of each of `steps` Adam steps [steps]: `lr` throughout, or under
    lr_decay = "cosine" lr x (1 + cos(pi t / fit_steps)) / 2 at step t
    (optax.cosine_decay_schedule: from lr at the first step towards 0 at fit_steps)."""
    if cfg.lr_decay == "constant":
        return jnp.broadcast_to(lr, (steps,))
    return lr * optax.cosine_decay_schedule(1.0, cfg.fit_steps)(jnp.arange(steps))


def adam_step(lr, params, opt_state, grads):
    """Adam's scaling (optax.scale_by_adam), then the traced learning rate: what
    optax.adam(lr) computes, with lr an array."""
    updates, opt_state = optax.scale_by_adam().update(grads, opt_state, params)
    updates = jax.tree.map(lambda g: -lr * g, updates)
    return optax.apply_updates(params, updates), opt_state
