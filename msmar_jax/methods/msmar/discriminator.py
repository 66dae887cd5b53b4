"""Multi-step safety discriminator (docs/method.md 3.3, paper eqs. 12 and 17).

D(s) has n heads; head k regresses y_k(s_t) = max_{j=0..k} g(s_{t+j}) on rollouts of the
frozen pursuit policy among obstacles (window targets from `msmar_jax.targets`). The
switch hands control to the recovery policy when max(g(s), max_k D_k(s)) > epsilon.
n = 1 is the single-step ablation.

This module trains it as MSMAR's stage 2: the rollouts of the frozen pursuit policy, the
window-target dataset and its fit, the held-out report and the `DiscriminatorStage`.
The model itself (config, traced values, network, loss, switch statistic) is
`disc_model`, the TD target's fit `disc_td`, the switch's held-out scores `disc_scores`.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

import envs
from msmar_jax.core import axis, targets, traced
from msmar_jax.methods.base import STREAMS, Block, float32_values
from msmar_jax.methods.msmar.disc_model import (  # noqa: F401  (the model's names, here too)
    LOSSES,
    TARGETS,
    Dataset,
    DiscHyper,
    Discriminator,
    DiscriminatorConfig,
    Rollout,
    adam_step,
    discriminator_loss,
    init_discriminator,
    predict,
    risk,
    step_lrs,
)
from msmar_jax.methods.msmar.disc_scores import calibration, trade_off
from msmar_jax.methods.msmar.disc_td import fit_td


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


def make_dataset(rollout: Rollout, n: int) -> Dataset:
    """Window targets per env (time on the last axis), then rows flattened."""
    y, valid = targets.transition_window_targets(
        rollout.g.T, rollout.g_next.T, rollout.terminated.T, rollout.truncated.T, n=n
    )  # [E, T, n]
    obs = jnp.swapaxes(rollout.obs, 0, 1)
    m = obs.shape[0] * obs.shape[1]
    return Dataset(obs=obs.reshape(m, -1), y=y.reshape(m, n), valid=valid.reshape(m, n))


def _fit_step(cfg: DiscriminatorConfig, data: Dataset, carry, xs):
    params, opt_state = carry
    k, lr = xs
    idx = jax.random.randint(k, (cfg.batch_size,), 0, data.obs.shape[0])
    batch = jax.tree.map(lambda a: a[idx], data)
    grads, metrics = jax.grad(discriminator_loss, has_aux=True)(
        params, batch, model=cfg.model(), loss=cfg.loss
    )
    return adam_step(lr, params, opt_state, grads), metrics["disc_loss"]


def fit(key: jax.Array, cfg: DiscriminatorConfig, data: Dataset, d_params, lr):
    """`fit_steps` Adam steps (learning rate `lr`, traced, under `cfg.lr_decay`) on
    minibatches drawn uniformly from the dataset. Returns (params, per-step losses
    [fit_steps])."""
    body = functools.partial(_fit_step, cfg, data)
    init = (d_params, optax.scale_by_adam().init(d_params))
    xs = (jax.random.split(key, cfg.fit_steps), step_lrs(cfg, lr, cfg.fit_steps))
    (d_params, _), losses = jax.lax.scan(body, init, xs)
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


def held_out_report(cfg: DiscriminatorConfig, d_params, data: Dataset, g, runs_axis: str) -> dict:
    """The trade-off over TRADE_OFF_EPSILONS and the calibration of a stage's held-out
    rows (`DiscriminatorStage.report`; `msmar render` draws them)."""
    fn = axis.over_runs(functools.partial(predict, cfg), (0, 0), runs_axis)
    pred = np.asarray(jax.device_get(jnp.max(fn(d_params, data.obs), axis=-1)))  # [R, M]
    g = np.asarray(jax.device_get(g))
    valid = np.asarray(jax.device_get(data.valid[..., -1]))
    y = np.asarray(jax.device_get(data.y[..., -1]))
    return {"trade_off": trade_off(np.maximum(g, pred), y > 0, valid),
            "calibration": calibration(pred, y, valid)}  # fmt: skip


# ------------------------------------------------------------------ stage 2 of MSMAR

F32 = 4


@struct.dataclass
class DiscRunner:
    """The stage's state before (and after) its one chunk: its key and the params."""

    key: jax.Array
    params: object


def _flat_levels(d):
    """[levels, M, ...] -> [levels * M, ...]."""
    return jax.tree.map(lambda a: a.reshape((-1,) + a.shape[2:]), d)


def _collect(env, dc: DiscriminatorConfig, actor, actor_params, next_obs: bool, key, params):
    policy = functools.partial(actor.apply, actor_params)
    return rollout_policy(env, params, policy, key, dc.rollout_envs, dc.rollout_steps,
                          dc.rollout_noise, next_obs)  # fmt: skip


def train(cfg, runner: DiscRunner, frozen: dict, hyper: dict, level_params):
    """Stage 2 of one run: rollouts of the frozen pursuit policy at every curriculum
    level, the targets, the fit; then held-out rollouts and their window dataset.
    Returns (runner with the fitted params, {losses, test, g})."""
    dc, env, actor = cfg.disc, cfg.train_env(), cfg.pursuit.actor()
    k_data, _, k_fit, k_test = jax.random.split(runner.key, 4)
    n_levels = jax.tree.leaves(level_params)[0].shape[0]
    td = dc.target == "td"
    collect = functools.partial(_collect, env, dc, actor, frozen["pursuit"])
    roll = jax.vmap(functools.partial(collect, td))(
        jax.random.split(k_data, n_levels), level_params
    )
    windows = jax.vmap(functools.partial(make_dataset, n=dc.n_heads))
    if td:
        d_params, losses = fit_td(k_fit, dc, roll, runner.params, hyper["disc"])
    else:
        d_params, losses = fit(k_fit, dc, _flat_levels(windows(roll)), runner.params,
                               hyper["disc"].lr)  # fmt: skip
    test_roll = jax.vmap(functools.partial(collect, False))(
        jax.random.split(k_test, n_levels), level_params
    )
    test = _flat_levels(windows(test_roll))
    g_rows = jnp.swapaxes(test_roll.g, 1, 2).reshape(-1)
    return DiscRunner(runner.key, d_params), {"losses": losses, "test": test, "g": g_rows}


CURVE_POINTS = 50  # points of each run's fitting-loss curve in its metrics row


@dataclasses.dataclass(frozen=True)
class DiscriminatorStage:
    """Stage 2 (docs/method.md 3.3): one chunk that trains the discriminator and scores the
    switch on held-out rollouts (missed danger, false alarms at the switch's epsilon)."""

    name: str = "disc"
    stream: int = STREAMS["disc"]
    keys: tuple[str, ...] = ("train_scenario", "levels", "level_obstacles", "disc", "eval_evader",
                             "train_evader")  # fmt: skip
    ignores: tuple[str, ...] = ()
    reads: tuple[str, ...] = ("pursuit",)
    summary_key: str | None = "discriminator"
    progress: tuple[str, ...] = ("disc_loss", "false_alarm", "missed_danger")

    @property
    def traced(self) -> tuple[str, ...]:
        return traced.sources(DiscHyper)

    def static(self, cfg) -> tuple:
        return ()

    def blocks(self, cfg) -> list[Block]:
        return [Block(True, 1)]

    def hyper(self, cfg) -> DiscHyper:
        return DiscHyper.of(cfg.disc)

    def init(self, cfg, key, hyper) -> DiscRunner:
        k_init = jax.random.split(key, 4)[1]
        return DiscRunner(
            key, init_discriminator(k_init, cfg.disc, cfg.train_env().observation_size)
        )

    def chunk(self, cfg, learn: bool):
        return functools.partial(train, cfg)

    def env_params(self, cfg, level):
        return envs.stack_params([cfg.level_params(lv) for lv in cfg.levels])

    def env_steps(self, cfg) -> int:
        return 0

    def result(self, runner: DiscRunner):
        return runner.params

    def watched(self, runner: DiscRunner):
        return runner.params

    def report(self, cfg, runner, metrics, hyper):
        epsilon = hyper["switch"].epsilon
        scores = axis.over_runs(functools.partial(switch_scores, cfg.disc), (0, 0, 0, 0),
                                cfg.runs_axis)  # fmt: skip
        scores = jax.device_get(scores(runner.params, metrics["test"], metrics["g"], epsilon))
        losses = np.asarray(jax.device_get(metrics["losses"]))
        k = max(1, losses.shape[1] // 40)
        row = {
            "env_steps": 0,
            "disc_loss_start": float(losses[:, :k].mean()),
            "disc_loss": float(losses[:, -k:].mean()),
            **{name: float(jnp.mean(v)) for name, v in scores.items()},
        }
        every = max(1, losses.shape[1] // CURVE_POINTS)  # each run's loss curve, subsampled
        row["per_run"] = {
            "disc_loss": [float(x) for x in losses[:, -k:].mean(1)],
            "loss_curve_steps": list(range(0, losses.shape[1], every)),
            "loss_curve": [[float(x) for x in run[::every]] for run in losses],
        }
        summary = {"epsilon": float32_values(jax.device_get(epsilon)),
                   **{n: [float(x) for x in v] for n, v in scores.items()},
                   **held_out_report(cfg.disc, runner.params, metrics["test"], metrics["g"],
                                     cfg.runs_axis)}  # fmt: skip
        return row, summary

    def memory(self, cfg, runs: int) -> int:
        """What the chunk returns for every run: the held-out window dataset (a copy of
        obs, targets and validity [M, n]) and g; and what one run computes on the way:
        the training and held-out rollouts of every level (obs, g, g_next, flags; with
        the td target also next_obs), the training windows and one fitting batch with its
        activations, for one run at a time under the runs axis "map", for all under
        "vmap"."""
        dc = cfg.disc
        obs = cfg.train_env().observation_size * F32
        rows = len(cfg.levels) * dc.rollout_steps * dc.rollout_envs
        row = obs + 2 * F32 + 2  # obs, g, g_next, terminated, truncated
        train_row = row + (obs if dc.target == "td" else 0)
        dataset_row = obs + dc.n_heads * (F32 + 1)
        datasets = 1 if dc.target == "td" else 2  # held-out always; training with windows
        fit_batch = dc.batch_size * (dataset_row + 3 * sum(dc.hidden) * F32)
        outputs = rows * (dataset_row + F32)
        # the training windows, and the held-out windows before they reach the output
        work = rows * (train_row + row + datasets * dataset_row) + fit_batch
        return runs * outputs + (1 if cfg.runs_axis == "map" else runs) * work
