"""Train MSMAR (stages 1-3) and evaluate MSMAR and pursuit_only for N seeds; write the
evaluation JSON of DESIGN.md §4 (one object per method, plus paired differences), the
training curves and the discriminator scores into --out.

    python experiments/train_eval.py --profile quick --out runs/quick
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import pathlib
import sys
import tempfile

PROFILES = {
    "quick": {
        "seeds": 2,
        "pursuit_chunks": 70,
        "recovery_chunks_per_level": 2,
        "eval_episodes": 128,
    },
    "medium": {
        "seeds": 4,
        "pursuit_chunks": 90,
        "recovery_chunks_per_level": 8,
        "eval_episodes": 512,
    },
    "long": {
        "seeds": 8,
        "pursuit_chunks": 130,
        "recovery_chunks_per_level": 12,
        "eval_episodes": 512,
    },
    "full": {
        "seeds": 8,
        "pursuit_chunks": 90,
        "recovery_chunks_per_level": 12,
        "eval_episodes": 512,
    },
}


def write_json(path: pathlib.Path, obj) -> None:
    """Atomic write: temporary file in the same folder, then rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    with os.fdopen(fd, "w") as f:
        json.dump(obj, f, indent=2)
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--profile", choices=sorted(PROFILES), default="quick")
    ap.add_argument("--seeds", type=int, default=None)
    ap.add_argument("--epsilon", type=float, default=None, help="switch threshold override")
    ap.add_argument("--out", type=pathlib.Path, default=pathlib.Path("runs/train_eval"))
    args = ap.parse_args(argv)

    from msmar_jax import pipeline

    overrides = dict(PROFILES[args.profile])
    if args.seeds is not None:
        if args.seeds < 1:
            print("train_eval: error: --seeds must be >= 1", file=sys.stderr)
            return 2
        overrides["seeds"] = args.seeds
    cfg = pipeline.PipelineConfig(**overrides)
    epsilon = dict(cfg.recovery_hyper).get("epsilon", 0.0) if args.epsilon is None else args.epsilon
    if args.epsilon is not None:
        hyper = dict(cfg.recovery_hyper) | {"epsilon": args.epsilon}
        cfg = dataclasses.replace(cfg, recovery_hyper=tuple(hyper.items()))

    learner, p_curve = pipeline.train_pursuit(cfg)
    p_params = learner.actor_params
    d_params, held_out = pipeline.train_discriminator(cfg, p_params)
    scores = pipeline.discriminator_scores(cfg, d_params, held_out, epsilon)
    rec, r_curve = pipeline.train_recovery(cfg, p_params, d_params)
    po, ms = pipeline.evaluate_methods(cfg, p_params, d_params, rec.actor_params, epsilon)

    from msmar_jax import evaluate

    pursuit_eval = {}
    for evader in ("straight", "flee", "advantage"):
        learned, ref = pipeline.evaluate_pursuit(cfg, p_params, evader)
        pursuit_eval[evader] = {
            "pursuit_policy": evaluate.summarise(learned),
            "per_seed_success": [s["success_rate"] for s in learned],
            "lead_pursuit_reference": ref,
        }

    result = {
        "profile": args.profile,
        "scenario": cfg.eval_scenario,
        "evader": cfg.eval_evader,
        "epsilon": epsilon,
        "methods": [
            {"method": "pursuit_only", "seeds": cfg.seeds, "episodes": cfg.eval_episodes,
             "metrics": evaluate.summarise(po), "per_seed": po},
            {"method": "msmar", "seeds": cfg.seeds, "episodes": cfg.eval_episodes,
             "metrics": evaluate.summarise(ms), "per_seed": ms},
        ],
        "msmar_minus_pursuit_only": evaluate.paired(ms, po),
        "discriminator": {k: [float(x) for x in v] for k, v in scores.items()},
        "pursuit_scenario": pursuit_eval,
    }  # fmt: skip
    from msmar_jax import run_io

    params = {"pursuit": p_params, "disc": d_params, "recovery": rec.actor_params}
    run_io.save_run(args.out, cfg, epsilon, params)
    write_json(args.out / "evaluation.json", result)
    write_json(args.out / "curves.json", {"pursuit": p_curve, "recovery": r_curve})
    for m in result["methods"]:
        print(
            f"{m['method']:>13}: "
            + "  ".join(f"{k}={v['mean']:.3f}" for k, v in m["metrics"].items())
        )
    print(f"wrote {args.out / 'evaluation.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
