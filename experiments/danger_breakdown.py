"""Where the combined agent's dangers start: for each held-out episode with a danger
step, whether the recovery policy was acting at its first danger step, whether that was
an obstacle's danger zone or the altitude band, and how many steps earlier the switch
fired (a short lead means a late switch; a long one, a recovery that failed).

    python experiments/danger_breakdown.py runs/full [--eps=-0.1] [--episodes 256]

(a `msmar reproduce` store's entries: `experiments/validation_scores.py --reproduce OUT
ENTRY --breakdown`.)
"""

from __future__ import annotations

import argparse
import functools
import json
import pathlib
import sys


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir", type=pathlib.Path)
    ap.add_argument("--eps", type=float, default=None, help="switch threshold (default: the run's)")
    ap.add_argument("--episodes", type=int, default=256)
    ap.add_argument("--keys", choices=("validation", "test"), default="validation")
    args = ap.parse_args(argv)

    from msmar_jax import methods
    from msmar_jax.runs import run_io

    cfg, params = run_io.load_run(args.run_dir)
    eps = cfg.epsilon if args.eps is None else args.eps
    out = breakdown(methods.get(cfg.method), cfg, params, eps, args.episodes, args.keys)
    print(json.dumps(out))
    return 0


def breakdown(method, cfg, params, eps: float, episodes: int, keys: str) -> dict:
    """`evaluate_stats.danger_onsets` of the combined agent's `episodes` per seed of the
    `keys` stream at switch threshold `eps` (params [S, ...])."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from msmar_jax.runs import evaluate, evaluate_stats

    env = cfg.eval_env()
    ep_keys = evaluate.eval_keys(episodes, keys)
    policy, part, field = method.threshold
    hyper = method.hyper(cfg)
    hyper = {**hyper, part: hyper[part].replace(**{field: jnp.float32(eps)})}

    def one(p):
        act = functools.partial(method.policies[policy].act, cfg, p, hyper)
        return evaluate.run_episodes(env, env.params, act, ep_keys, int(env.params.max_steps),
                                     return_rows=True)[1]  # fmt: skip

    rows = jax.device_get(jax.jit(jax.vmap(one))(params))
    # seeds side by side as more episodes: [S, T, E] -> [T, S * E]
    rows = {k: np.concatenate(list(v), axis=1) for k, v in rows.items()}
    return {"epsilon": eps, "keys": keys,
            **evaluate_stats.danger_onsets(rows, float(env.params.d_safe))}  # fmt: skip


if __name__ == "__main__":
    sys.exit(main())
