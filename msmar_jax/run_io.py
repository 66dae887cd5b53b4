"""Saving a trained run and loading it back as a policy (DESIGN.md §4 Python API).

A run directory holds `config.json` (the resolved PipelineConfig and epsilon) and an
orbax checkpoint `params/` with the pursuit actor, discriminator and recovery actor
params of every seed (leading seed axis). `load_policy` restores against an abstract
target built from the config (`jax.eval_shape` of the initialisers), so a checkpoint
that does not match the config is an error naming the directory.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import tempfile

import jax
import jax.numpy as jnp
import orbax.checkpoint as ocp

import envs
from msmar_jax import ddpg, discriminator, pipeline, recovery


def config_to_dict(cfg: pipeline.PipelineConfig) -> dict:
    return dataclasses.asdict(cfg)


def config_from_dict(d: dict) -> pipeline.PipelineConfig:
    """Rebuild the nested frozen dataclasses from `config_to_dict` output."""

    def tup(x):
        return tuple(tup(v) for v in x) if isinstance(x, list) else x

    d = {k: tup(v) for k, v in d.items()}
    d["pursuit"] = ddpg.DDPGConfig(**{k: tup(v) for k, v in d["pursuit"].items()})
    d["disc"] = discriminator.DiscriminatorConfig(**{k: tup(v) for k, v in d["disc"].items()})
    rec = {k: tup(v) for k, v in d["recovery"].items()}
    rec["ddpg"] = ddpg.DDPGConfig(**{k: tup(v) for k, v in rec["ddpg"].items()})
    d["recovery"] = recovery.RecoveryConfig(**rec)
    return pipeline.PipelineConfig(**d)


def _abstract_params(cfg: pipeline.PipelineConfig):
    """Shapes of {pursuit, disc, recovery} params with a leading seed axis."""
    obs_size = envs.make(cfg.train_scenario).observation_size

    def init(key):
        k1, k2, k3 = jax.random.split(key, 3)
        return {
            "pursuit": ddpg.init_ddpg(k1, cfg.pursuit, envs.EGO_SIZE).actor_params,
            "disc": discriminator.init_discriminator(k2, cfg.disc, obs_size),
            "recovery": ddpg.init_ddpg(k3, cfg.recovery.ddpg, obs_size).actor_params,
        }

    keys = jax.random.split(jax.random.PRNGKey(0), cfg.seeds)
    return jax.eval_shape(jax.vmap(init), keys)


def save_run(run_dir, cfg: pipeline.PipelineConfig, epsilon: float, params: dict) -> None:
    """Write config.json (atomically) and the params checkpoint."""
    run_dir = pathlib.Path(run_dir).resolve()
    run_dir.mkdir(parents=True, exist_ok=True)
    blob = json.dumps({"pipeline": config_to_dict(cfg), "epsilon": epsilon}, indent=2)
    fd, tmp = tempfile.mkstemp(dir=run_dir, prefix=".config.json.")
    with os.fdopen(fd, "w") as f:
        f.write(blob)
    os.chmod(tmp, 0o644)
    os.replace(tmp, run_dir / "config.json")
    with ocp.StandardCheckpointer() as ckpt:
        ckpt.save(run_dir / "params", params, force=True)


def load_run(run_dir):
    """(PipelineConfig, epsilon, params) of a saved run; ValueError naming the file."""
    run_dir = pathlib.Path(run_dir).resolve()
    path = run_dir / "config.json"
    try:
        meta = json.loads(path.read_text())
        cfg = config_from_dict(meta["pipeline"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{path}: not a readable run config ({exc})") from exc
    target = _abstract_params(cfg)
    try:
        with ocp.StandardCheckpointer() as ckpt:
            params = ckpt.restore(run_dir / "params", target)
    except Exception as exc:  # orbax raises many types for damaged or mismatched files
        raise ValueError(f"{run_dir / 'params'}: checkpoint does not match the config "
                         f"or is damaged ({type(exc).__name__})") from exc  # fmt: skip
    return cfg, float(meta["epsilon"]), params


def load_policy(run_dir, seed: int = 0, policy: str = "combined"):
    """A jitted `policy(obs [..., OBS]) -> action [..., 3]` of one seed of a saved run:
    "combined" (MSMAR: the recovery policy acts when the switch fires) or "pursuit".
    `obs` is the flat observation of an env with the run's max_obstacles; the switch uses
    g recomputed from the observation's ego altitude and nearest obstacle distance."""
    cfg, epsilon, params = load_run(run_dir)
    if not 0 <= seed < cfg.seeds:
        raise ValueError(f"seed={seed} must be in [0, {cfg.seeds - 1}] for {run_dir}")
    one = jax.tree.map(lambda a: a[seed], params)
    p_actor, r_actor = cfg.pursuit.actor(), cfg.recovery.ddpg.actor()
    env = envs.make(cfg.train_scenario)

    def g_from_obs(obs):
        ego, obstacles, mask = envs.split_observation(obs, env.config.max_obstacles)
        z = ego[..., 20] * 5500.0 + 6500.0
        d = jnp.where(mask > 0, obstacles[..., 3] * env.params.d_safe, 1e9)
        return envs.failure_margin(z, jnp.min(d, axis=-1), env.params)

    @jax.jit
    def act(obs):
        a_p = p_actor.apply(one["pursuit"], obs)
        if policy == "pursuit":
            return a_p
        frozen = recovery.Frozen(one["pursuit"], one["disc"])
        _, a_r, switch = recovery.combined_action(
            p_actor, r_actor, cfg.disc, frozen, one["recovery"], obs, g_from_obs(obs), epsilon
        )
        return jnp.where(switch[..., None], a_r, a_p)

    if policy not in ("combined", "pursuit"):
        raise ValueError(f"policy={policy!r} must be 'combined' or 'pursuit'")
    return act
