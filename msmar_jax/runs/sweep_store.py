"""A sweep's store (docs/interfaces.md 4.4): which training a run needs (`identity`),
which runs share a compiled call (`signature`), and each training's result on disk
(`results/<stage>/<id>.msgpack`, with its sha256, written atomically)."""

from __future__ import annotations

import hashlib
import json
import pathlib

import jax
import numpy as np
from flax import serialization

from msmar_jax.runs import config, run_io, spec

# ----------------------------------------------------- identities and signatures


# Keys added after trainings were stored, each with the value at which the code acts as
# it did before the key existed: at that value `flat` leaves the key out, so the
# identities and evaluation keys of what was stored before stay valid (a committed
# reproduction is not retrained because a new option appeared).
NEUTRAL = {"baseline.critic_warmup_chunks": 0, "baseline.anchor_weight": 0.0,
           "recovery.danger_weight": 0.0, "train_evader": "eval",
           "disc.lr_decay": "constant", "level_obstacles": (),
           "recovery.capture_bonus": 0.0, "recovery_evader": "train",
           "disc.slot_context": "none", "disc.slot_fraction": 0.0,
           "pursuit.slot_fraction": 0.0, "recovery.ddpg.slot_fraction": 0.0,
           "baseline.ddpg.slot_fraction": 0.0, "recovery.residual": 0.0,
           "recovery_evader_weights": ()}  # fmt: skip


def flat(cfg) -> dict:
    """The config as {dotted key: value} (lists as tuples), without a `NEUTRAL` key at its
    neutral value."""

    def walk(d, prefix=""):
        for k, v in d.items():
            if isinstance(v, dict):
                yield from walk(v, f"{prefix}{k}.")
            else:
                yield f"{prefix}{k}", tuple(v) if isinstance(v, list) else v

    return {k: v for k, v in walk(config.to_dict(cfg)) if k not in NEUTRAL or NEUTRAL[k] != v}


def _under(key: str, tables) -> bool:
    return any(key == t or key.startswith(t + ".") for t in tables)


def stage_keys(method, upto: int) -> set[str]:
    """Top-level keys the result of stage `upto` depends on (its and earlier stages')."""
    return {k for s in method.stages[: upto + 1] for k in s.keys}


def _depends(key: str, method, upto: int) -> bool:
    """Whether stage `upto`'s result depends on the dotted config key: under a stage's
    `keys` and not among its `ignores`."""
    stages = method.stages[: upto + 1]
    return any(key.split(".")[0] in s.keys and not _under(key, s.ignores) for s in stages)


def stage_chain(method, upto: int) -> list[str]:
    """The stages (class and name) whose training leads to stage `upto`: two methods
    whose chains and keys agree share the training (e.g. every method's stage 1)."""
    return [f"{type(s).__module__}.{type(s).__qualname__}:{s.name}"
            for s in method.stages[: upto + 1]]  # fmt: skip


def digest(obj) -> str:
    """A short sha256 of a JSON-able object: the store's ids and the sweep's unit ids."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def config_digest(cfg) -> str:
    """A whole config's digest under the same rule as the identities (`flat`: a `NEUTRAL`
    key at its neutral value left out), so a sweep planned before a new option existed
    resumes after it (the sweep plan's point check)."""
    return digest(sorted(flat(cfg).items()))


def identity(method, cfg, seed: int, upto: int) -> str:
    """Which training of stage `upto` a run needs: equal for runs that share it. Under
    runs_axis "map" a seed's training is bitwise the same whatever else shares its call
    (tests/test_runs_axis.py), so the seed count is not part of it: a 4-seed sweep reuses
    the trainings of an 8-seed reproduction. Under "vmap" the batch width can change the
    last bits, so there it is."""
    values = flat(cfg)
    width_free = values.get("runs_axis") == "map"
    items = sorted((k, v) for k, v in values.items()
                   if _depends(k, method, upto) and not (width_free and k == "seeds"))  # fmt: skip
    return digest([seed, stage_chain(method, upto), items])


def signature(method, cfg, upto: int | None = None) -> str:
    """The static part of a config for stage `upto` (None: the whole config without the
    stages' static facts, which are about training: the evaluation's): runs with equal
    signatures share one compiled function."""
    stages = () if upto is None else method.stages[: upto + 1]
    items = sorted(
        (k, v) for k, v in flat(cfg).items()
        if (upto is None or _depends(k, method, upto)) and not _under(k, method.traced)
        and k != "seeds"
    )  # fmt: skip
    chain = [] if upto is None else stage_chain(method, upto)
    return digest([items, chain, [list(s.static(cfg)) for s in stages]])


# ------------------------------------------------------------- results store


def save_tree(path: pathlib.Path, tree) -> None:
    """One training's result: msgpack bytes with their sha256, written atomically."""
    data = serialization.to_bytes(jax.device_get(tree))
    blob = serialization.msgpack_serialize({"sha256": hashlib.sha256(data).hexdigest(),
                                            "tree": data})  # fmt: skip
    run_io.write_bytes_atomic(path, blob)


def load_tree(path: pathlib.Path, target):
    def damaged(why: str):
        return run_io.integrity.DamagedFile(
            f"{path}: damaged result file ({why}); delete it to train that run again"
        )

    try:
        blob = serialization.msgpack_restore(path.read_bytes())
        data = blob["tree"]
    except Exception as exc:  # msgpack raises many types on damaged bytes
        raise damaged(type(exc).__name__) from exc
    if hashlib.sha256(data).hexdigest() != blob.get("sha256"):
        raise damaged("content hash mismatch")
    try:
        return serialization.from_bytes(target, data)
    except Exception as exc:
        raise damaged(f"does not match the config: {type(exc).__name__}") from exc


def one_result(stage, cfg):
    """Shapes of one run's result of `stage` (the store's restore target)."""
    return jax.tree.map(
        lambda a: np.zeros(a.shape[1:], a.dtype), spec.abstract_result(stage, cfg, 1)
    )
