"""The scripted reference pursuers (lead pursuit, the H = 8 look-ahead shield) in the
generalisation conditions of `msmar evaluate --generalisation` (runs/generalise.py):
what a pursuer that sees the whole state reaches where MSMAR was not trained. Every row
of a condition plays the same episodes (PRNGKey(seed) split per condition, then per
episode), as `msmar reference` does for its rows.

    python experiments/reference_conditions.py [--episodes 1000] [--seed 0]
"""

import argparse

import msmar_jax  # noqa: F401  (first: it pins XLA's settings before JAX starts)

# isort: split
import jax
import numpy as np

import envs
from envs import reference
from msmar_jax.runs import generalise


def row(condition, policy, keys):
    cfg = envs.EnvConfig(scenario=condition.scenario, evader=condition.evader)
    params = envs.make_params(cfg)
    if condition.level is not None:
        params = envs.curriculum_params(params, condition.level)
    params = envs.override_params(cfg, params, **generalise._overrides(condition))
    r = jax.device_get(reference.rollout(cfg, params, policy, keys, steps=int(params.max_steps)))
    return {"success": float(np.mean(r.success)), "crash": float(np.mean(r.crash)),
            "zero_danger": float(np.mean(np.asarray(r.danger_steps) == 0))}  # fmt: skip


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    policies = {"lead pursuit": reference.lead_pursuit, "shield H=8": reference.shield_policy(8)}
    per = jax.random.split(jax.random.PRNGKey(a.seed), len(generalise.CONDITIONS))
    print("| condition | policy | success | zero-danger | crash |\n|---|---|---|---|---|")
    for condition, key in zip(generalise.CONDITIONS, per, strict=True):
        keys = jax.random.split(key, a.episodes)
        for name, policy in policies.items():
            m = row(condition, policy, keys)
            print(f"| {condition.label} | {name} | {m['success']:.3f} | {m['zero_danger']:.3f} | "
                  f"{m['crash']:.3f} |", flush=True)  # fmt: skip


if __name__ == "__main__":
    main()
