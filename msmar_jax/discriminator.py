"""Multi-step safety discriminator (DESIGN.md §3.3, paper eqs. 12 and 17).

D(s) has n heads; head k regresses y_k(s_t) = max_{j=0..k} g(s_{t+j}) on rollouts of the
frozen pursuit policy among obstacles (window targets from `msmar_jax.targets`). The
switch hands control to the recovery policy when max(g(s), max_k D_k(s)) > epsilon.
n = 1 is the single-step ablation.
"""

from __future__ import annotations

import dataclasses

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

import envs
from msmar_jax import checks, targets
from msmar_jax.encoders import ENCODER_KINDS
from msmar_jax.networks import MLP, ObsTorso

LOSSES = ("mse", "bce")
TARGETS = ("window", "td")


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
    lr: float = 1e-3
    max_obstacles: int = 16
    target: str = "window"  # "window": n heads on window maxima; "td": one V by n-step TD
    gamma_s: float = 0.9  # td: discount of the safety backup
    td_tau: float = 0.5  # td: Polyak rate of the target network, once per refresh
    td_refresh: int = 50  # td: SGD steps between recomputing targets with the target net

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
        checks.in_range(self, "gamma_s", 0.0, 1.0, hi_open=True)
        checks.in_range(self, "td_tau", 0.0, 1.0, lo_open=True)
        if self.target == "td" and self.loss != "mse":
            raise ValueError("loss must be 'mse' with target='td' (a value regression)")
        checks.one_of(self, "encoder", (None, *ENCODER_KINDS))

    def model(self) -> Discriminator:
        """n heads (window targets), or one safety value V with target "td"."""
        heads = 1 if self.target == "td" else self.n_heads
        return Discriminator(self.hidden, heads, self.max_obstacles, self.encoder)


class Discriminator(nn.Module):
    """D(s): flat obs [..., OBS] -> n head values [..., n] (predicted future max g)."""

    hidden: tuple[int, ...]
    n_heads: int
    max_obstacles: int
    encoder: str | None = None

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        x = obs if self.encoder is None else ObsTorso(self.max_obstacles, self.encoder)(obs)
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


def rollout_policy(
    env: envs.PursuitEnv, params: envs.EnvParams, policy, key: jax.Array, n_envs: int,
    steps: int, noise_std: float = 0.0, next_obs: bool = False,
) -> Rollout:  # fmt: skip
    """Roll `policy(obs [E, OBS]) -> actions [E, 3]` with Gaussian noise for `steps` steps
    of `n_envs` auto-resetting envs (with `next_obs`, also keep s_{t+1}'s observation)."""
    k_reset, k_run = jax.random.split(key)
    state = jax.vmap(lambda k: env.reset(k, params))(jax.random.split(k_reset, n_envs))

    def body(state, k):
        action = jnp.clip(policy(state.obs) + noise_std * jax.random.normal(k, (n_envs, 3)), -1, 1)
        nxt, stepped = jax.vmap(lambda s, a: envs.auto_reset_step(env, s, a, params))(state, action)
        row = Rollout(
            obs=state.obs, g=state.metrics["g"], g_next=stepped.metrics["g"],
            terminated=stepped.info["terminated"] > 0, truncated=stepped.info["truncated"] > 0,
            next_obs=stepped.obs if next_obs else None,
        )  # fmt: skip
        return nxt, row

    _, rows = jax.lax.scan(body, state, jax.random.split(k_run, steps))
    return rows


@struct.dataclass
class Dataset:
    """Flattened training rows: obs [M, OBS], targets y [M, n], valid [M, n]."""

    obs: jax.Array
    y: jax.Array
    valid: jax.Array


def make_dataset(rollout: Rollout, n: int) -> Dataset:
    """Window targets per env (time on the last axis), then rows flattened."""
    y, valid = targets.transition_window_targets(
        rollout.g.T, rollout.g_next.T, rollout.terminated.T, rollout.truncated.T, n=n
    )  # [E, T, n]
    obs = jnp.swapaxes(rollout.obs, 0, 1)
    m = obs.shape[0] * obs.shape[1]
    return Dataset(obs=obs.reshape(m, -1), y=y.reshape(m, n), valid=valid.reshape(m, n))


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


def fit(key: jax.Array, cfg: DiscriminatorConfig, data: Dataset, d_params):
    """`fit_steps` Adam steps on minibatches drawn uniformly from the dataset.
    Returns (params, per-step losses [fit_steps])."""
    opt = optax.adam(cfg.lr)
    model = cfg.model()
    m = data.obs.shape[0]

    def body(carry, k):
        params, opt_state = carry
        idx = jax.random.randint(k, (cfg.batch_size,), 0, m)
        batch = jax.tree.map(lambda a: a[idx], data)
        grads, metrics = jax.grad(discriminator_loss, has_aux=True)(
            params, batch, model=model, loss=cfg.loss
        )
        updates, opt_state = opt.update(grads, opt_state, params)
        return (optax.apply_updates(params, updates), opt_state), metrics["disc_loss"]

    (d_params, _), losses = jax.lax.scan(
        body, (d_params, opt.init(d_params)), jax.random.split(key, cfg.fit_steps)
    )
    return d_params, losses


def switch_scores(cfg: DiscriminatorConfig, d_params, data: Dataset, g: jax.Array, epsilon):
    """Missed-danger and false-alarm rates on held-out rows: a danger is y_n > 0 (danger
    within n steps, valid rows only); missed = danger and no switch; false alarm = switch
    and no danger. g [M] is g(s_t) of each row."""
    fired = risk(cfg, d_params, data.obs, g) > epsilon
    valid = data.valid[:, -1]
    danger = (data.y[:, -1] > 0) & valid
    safe = (data.y[:, -1] <= 0) & valid
    return {
        "missed_danger": jnp.sum(danger & ~fired) / jnp.maximum(jnp.sum(danger), 1),
        "false_alarm": jnp.sum(safe & fired) / jnp.maximum(jnp.sum(safe), 1),
        "danger_rows": jnp.sum(danger),
    }


def fit_td(key: jax.Array, cfg: DiscriminatorConfig, roll: Rollout, d_params):
    """Option target = "td" (DESIGN.md §3.3): policy evaluation of the discounted safety
    value V by the n-step backup of `targets.td_safety_target` (n = cfg.n_heads) along
    the stored trajectories `roll` ([..., T, E] time-major, next_obs required). Every
    `td_refresh` Adam steps the targets W_0 of all rows are recomputed with the target
    network V', which then moves towards V by Polyak averaging (rate td_tau).
    Returns (params, per-step losses [fit_steps // td_refresh * td_refresh])."""
    opt, model = optax.adam(cfg.lr), cfg.model()

    def seq(a, trailing: int = 0):  # [..., T, E, *trailing] -> env-major [M, T, *trailing]
        lead = a.ndim - 2 - trailing
        a = jnp.moveaxis(a, lead + 1, lead)
        return a.reshape((-1, a.shape[lead + 1]) + a.shape[lead + 2 :])

    g, g_next = seq(roll.g), seq(roll.g_next)  # [M, T]
    term, trunc = seq(roll.terminated), seq(roll.truncated)
    obs = seq(roll.obs, 1).reshape(-1, roll.obs.shape[-1])  # [M*T, OBS]
    next_obs = seq(roll.next_obs, 1).reshape(-1, roll.obs.shape[-1])
    rows = obs.shape[0]

    def refresh(carry, k):
        params, target, opt_state = carry
        v_next = model.apply(target, next_obs)[:, 0].reshape(g.shape)
        w0, valid = targets.td_safety_target(
            g, g_next, v_next, term, trunc, gamma_s=cfg.gamma_s, n=cfg.n_heads
        )
        w0, valid = w0.reshape(-1), valid.reshape(-1).astype(jnp.float32)

        def sgd(carry, k):
            params, opt_state = carry
            idx = jax.random.randint(k, (cfg.batch_size,), 0, rows)

            def loss_fn(p):
                pred = model.apply(p, obs[idx])[:, 0]
                w = valid[idx]
                return jnp.sum(w * (pred - w0[idx]) ** 2) / jnp.maximum(jnp.sum(w), 1.0)

            value, grads = jax.value_and_grad(loss_fn)(params)
            updates, opt_state = opt.update(grads, opt_state, params)
            return (optax.apply_updates(params, updates), opt_state), value

        (params, opt_state), losses = jax.lax.scan(
            sgd, (params, opt_state), jax.random.split(k, cfg.td_refresh)
        )
        target = optax.incremental_update(params, target, cfg.td_tau)
        return (params, target, opt_state), losses

    n_refresh = max(1, cfg.fit_steps // cfg.td_refresh)
    (d_params, _, _), losses = jax.lax.scan(
        refresh, (d_params, d_params, opt.init(d_params)), jax.random.split(key, n_refresh)
    )
    return d_params, losses.reshape(-1)
