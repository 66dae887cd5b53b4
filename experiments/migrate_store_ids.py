"""Rename a reproduction's stored results to today's training identities
(`runs.sweep_store.identity`) from those of an older rule:

- `--rule seeds` (the first): identities without the seed count, since the change that
  lets a 4-seed sweep reuse an 8-seed reproduction's trainings under runs_axis "map";
- `--rule disc`: the baselines' identities without the discriminator's fitting fields
  (`methods.from_pursuit.DISC_FIT`, which a baseline does not read), since the change that
  lets a discriminator change keep the trained baselines;
- `--rule slot`: the baselines' identities without `recovery.ddpg.slot_fraction` (the
  recovery learner's, which a baseline does not read), since the change that ignores it.

    python experiments/migrate_store_ids.py OUT --rule seeds|disc [--config C] [--profile P]
                                            [--seeds N] [--set K=V ...] [--dry-run]

OUT is a `msmar reproduce` folder made under the older rule with the same config, profile,
seeds and --set (for `disc`: run it with the discriminator's values the stored
trainings were made with, e.g. --set disc.fit_steps=4000). Each training result
`results/<stage>/<old>.msgpack`, each evaluation `results/<stream>/<old>.json` and each
run id in `units/*/unit.json` moves to its new identity; files that are not the
reproduction's are left alone. Prints what it renames."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys

from msmar_jax.methods import from_pursuit
from msmar_jax.runs import reproduce, run_io, sweep, sweep_store


def seeds_identity(method, cfg, seed: int, upto: int) -> str:
    """The identity before the seeds change: every stage key, the seed count included."""
    keys = sweep_store.stage_keys(method, upto) | {"seeds"}
    items = sorted((k, v) for k, v in sweep_store.flat(cfg).items() if k.split(".")[0] in keys)
    return sweep_store.digest([seed, sweep_store.stage_chain(method, upto), items])


def disc_identity(method, cfg, seed: int, upto: int) -> str:
    """The identity before the disc change: a baseline's stage ignoring only what it
    ignored then (the discriminator's fitting fields in its identity)."""
    fit = {f"disc.{k}" for k in from_pursuit.DISC_FIT}
    return _identity_ignoring_less(method, cfg, seed, upto, fit)


def slot_identity(method, cfg, seed: int, upto: int) -> str:
    """The identity before the slot change: a baseline's stage with the recovery
    learner's slot_fraction in its identity."""
    return _identity_ignoring_less(method, cfg, seed, upto, {"recovery.ddpg.slot_fraction"})


def _identity_ignoring_less(method, cfg, seed: int, upto: int, keep: set) -> str:
    """`sweep_store.identity` with the baselines' stages not ignoring the keys `keep`."""

    def before(stage):
        if not isinstance(stage, from_pursuit.FromPursuitStage):
            return stage
        return dataclasses.replace(stage, ignores=tuple(k for k in stage.ignores if k not in keep))

    older = dataclasses.replace(method, stages=tuple(before(s) for s in method.stages))
    return sweep_store.identity(older, cfg, seed, upto)


RULES = {"seeds": seeds_identity, "disc": disc_identity, "slot": slot_identity}


def renames(rep: reproduce.Reproduction, old_identity=seeds_identity) -> tuple[dict, dict]:
    """({old training id: new}, {old evaluation file name: new}) of every entry x seed."""
    names = reproduce.needed("all", rep.entries)
    points = rep.points(names)
    s = sweep.Sweep(rep.out, points, sweep.SweepOptions(seeds=rep.seeds, progress=False))
    ids, evals = {}, {}
    for p in points:
        method = s.methods[p.index]
        last = len(method.stages) - 1
        for seed in range(rep.seeds):
            for i in range(last + 1):
                ids[old_identity(method, p.cfg, seed, i)] = sweep_store.identity(
                    method, p.cfg, seed, i)  # fmt: skip
            for episodes in {rep.base.eval_episodes}:
                tail = [sweep_store.flat(p.cfg), episodes]
                old = sweep_store.digest([old_identity(method, p.cfg, seed, last), *tail])
                new = sweep_store.digest([sweep_store.identity(method, p.cfg, seed, last), *tail])
                evals[f"{old}.json"] = f"{new}.json"
    return ids, evals


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out")
    ap.add_argument("--rule", choices=sorted(RULES), required=True)
    ap.add_argument("--config", default="experiments/configs/msmar.toml")
    ap.add_argument("--profile", default="full")
    ap.add_argument("--seeds", type=int, default=None)
    ap.add_argument("--set", action="append", default=[], dest="sets")
    ap.add_argument("--dry-run", action="store_true")
    a = ap.parse_args(argv)
    rep = reproduce.Reproduction(a.config, a.profile, a.seeds, a.out, a.sets, progress=False)
    ids, evals = renames(rep, RULES[a.rule])
    moved = 0
    for path in sorted((rep.out / "results").glob("*/*")):
        table = evals if path.suffix == ".json" else ids
        new = table.get(path.name if path.suffix == ".json" else path.stem)
        if new is None:
            continue
        target = path.with_name(new if path.suffix == ".json" else f"{new}{path.suffix}")
        if target == path:
            continue
        print(f"{path.relative_to(rep.out)} -> {target.name}")
        moved += 1
        if not a.dry_run:
            path.rename(target)
    for unit in sorted((rep.out / "units").glob("*/unit.json")):
        rec = json.loads(unit.read_text())
        changed = [r for r in rec.get("runs", []) if ids.get(r["id"], r["id"]) != r["id"]]
        for r in changed:
            r["id"] = ids[r["id"]]
        if changed and not a.dry_run:
            run_io.write_json_atomic(unit, rec)
        moved += len(changed)
    print(f"{moved} renamed{' (dry run)' if a.dry_run else ''}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
