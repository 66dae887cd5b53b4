"""Run directories: atomic result files, the resolved config, the final params, and
loading a run back as a policy (DESIGN.md §4 Python API).

A run directory holds `config.toml` (the resolved `PipelineConfig`), an orbax checkpoint
`params/` with the pursuit actor, discriminator and recovery actor params of every seed
(leading seed axis), `checkpoints/` (the trainer's), `metrics.jsonl`, `metrics.csv`,
`tb/` and `evaluation.json`. `load_run` restores `params/` against an abstract target
built from the config (`jax.eval_shape` of the initialisers), so a checkpoint that does
not match the config is an error naming the directory.
"""

from __future__ import annotations

import json
import math
import os
import pathlib
import tempfile

import jax
import jax.numpy as jnp
import orbax.checkpoint as ocp

import envs
from msmar_jax import config, ddpg, discriminator, pipeline, recovery

CONFIG_FILE = "config.toml"
PARAMS_DIR = "params"


def write_text_atomic(path, text: str) -> None:
    """Temporary file in the same folder, then rename: readers never see half a file."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        pathlib.Path(tmp).unlink(missing_ok=True)
        raise


def json_safe(obj):
    """Non-finite floats as None (strict JSON has no NaN or inf)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
    return obj


def write_json_atomic(path, obj) -> None:
    write_text_atomic(path, json.dumps(json_safe(obj), indent=2, allow_nan=False) + "\n")


def save_config(run_dir, cfg: pipeline.PipelineConfig) -> None:
    write_text_atomic(pathlib.Path(run_dir) / CONFIG_FILE, config.dumps(cfg))


def save_params(run_dir, params: dict) -> None:
    """params {pursuit, disc, recovery} [S, ...] as the orbax checkpoint `params/`."""
    with ocp.StandardCheckpointer() as ckpt:
        ckpt.save(pathlib.Path(run_dir).resolve() / PARAMS_DIR, params, force=True)


def save_run(run_dir, cfg: pipeline.PipelineConfig, params: dict) -> None:
    """config.toml (atomically) and the params checkpoint."""
    pathlib.Path(run_dir).mkdir(parents=True, exist_ok=True)
    save_config(run_dir, cfg)
    save_params(run_dir, params)


def load_config(run_dir) -> pipeline.PipelineConfig:
    path = pathlib.Path(run_dir) / CONFIG_FILE
    if not path.exists():
        raise ValueError(f"{path}: not found ({run_dir} is not a run directory)")
    return config.load(path)


def abstract_params(cfg: pipeline.PipelineConfig):
    """Shapes of {pursuit, disc, recovery} params with a leading seed axis."""
    obs_size = cfg.train_env().observation_size

    def init(key):
        k1, k2, k3 = jax.random.split(key, 3)
        return {
            "pursuit": ddpg.init_ddpg(k1, cfg.pursuit, envs.EGO_SIZE).actor_params,
            "disc": discriminator.init_discriminator(k2, cfg.disc, obs_size),
            "recovery": ddpg.init_ddpg(k3, cfg.recovery.ddpg, obs_size).actor_params,
        }

    keys = jax.random.split(jax.random.PRNGKey(0), cfg.seeds)
    return jax.eval_shape(jax.vmap(init), keys)


def load_run(run_dir):
    """(PipelineConfig, params) of a finished run; ValueError naming the file."""
    run_dir = pathlib.Path(run_dir).resolve()
    cfg = load_config(run_dir)
    path = run_dir / PARAMS_DIR
    if not path.exists():
        raise ValueError(f"{path}: not found (has the run finished? `msmar train --resume`)")
    try:
        with ocp.StandardCheckpointer() as ckpt:
            params = ckpt.restore(path, abstract_params(cfg))
    except Exception as exc:  # orbax raises many types for damaged or mismatched files
        raise ValueError(f"{path}: checkpoint does not match {run_dir / CONFIG_FILE} "
                         f"or is damaged ({type(exc).__name__})") from exc  # fmt: skip
    return cfg, params


def load_policy(run_dir, seed: int = 0, policy: str = "combined"):
    """A jitted `policy(obs [..., OBS]) -> action [..., 3]` of one seed of a saved run:
    "combined" (MSMAR: the recovery policy acts when the switch fires) or "pursuit".
    `obs` is the flat observation of an env with the run's max_obstacles; the switch uses
    g recomputed from the observation's ego altitude and nearest obstacle distance."""
    if policy not in pipeline.POLICIES:
        raise ValueError(f"policy={policy!r} must be one of {', '.join(pipeline.POLICIES)}")
    cfg, params = load_run(run_dir)
    if not 0 <= seed < cfg.seeds:
        raise ValueError(f"seed={seed} must be in [0, {cfg.seeds - 1}] for {run_dir}")
    one = jax.tree.map(lambda a: a[seed], params)
    p_actor, r_actor = cfg.pursuit.actor(), cfg.recovery.ddpg.actor()
    env = cfg.train_env()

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
            p_actor, r_actor, cfg.disc, frozen, one["recovery"], obs, g_from_obs(obs),
            cfg.epsilon,
        )  # fmt: skip
        return jnp.where(switch[..., None], a_r, a_p)

    return act
