"""`msmar reproduce`: the paper's Tables 1 and 2 and Figures 2-4 (docs/method.md 3.6,
docs/metrics.md 3.7, docs/interfaces.md) from runs it trains itself, on the sweep
machinery (`runs.sweep`): every entry (a method and its config overrides) is a point;
stage 1 (every method's) and stage 2 (every MSMAR variant with the same horizon n) are
trained once per seed and shared; runs with the same static config share one compiled
call per stage; every entry is evaluated on the same held-out TEST keys (the choices,
e.g. epsilon, are the config's, made earlier on validation keys), so differences between
entries are paired by seed.

The folder holds the sweep's store (results/, units/ with each unit's checkpoints and
metrics): re-running skips every finished training and evaluation and resumes an
unfinished unit from its checkpoint. Each entry's wall time (its share of the units
that trained its stages) is in reproduce.json.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import sys
import time

import numpy as np

from msmar_jax import methods
from msmar_jax.methods.base import Entry
from msmar_jax.runs import config, reproduce_report, run_io, sweep, sweep_points, sweep_store

TARGETS = ("table1", "table2", "figures", "all")
RECORD = "reproduce.json"
FIG2_SCENARIOS = ("spheres_paper", "cylinders")


TABLES = ("table1", "table2")


def entries(cfg) -> dict[str, Entry]:
    """Every method's entries (`Method.entries`), by name, in the registry's order; each
    entry's overrides start with its method (`method=NAME`)."""
    out = {}
    for name in methods.NAMES:
        for e in methods.get(name).entries(cfg):
            if e.name in out:
                raise ValueError(f"reproduce entry {e.name!r} declared twice")
            out[e.name] = dataclasses.replace(e, sets=(f"method={name}", *e.sets))
    return out


def rows(table: str, by_name: dict[str, Entry]) -> list[str]:
    """The entries of a table, in declaration order."""
    return [n for n, e in by_name.items() if table in e.tables]


def curves(by_name: dict[str, Entry]) -> list[str]:
    """The entries whose training curves Figures 3-4 draw."""
    return [n for n, e in by_name.items() if e.curves]


def needed(target: str, by_name: dict[str, Entry]) -> list[str]:
    """The entries a target trains, in table order."""
    if target not in TARGETS:
        raise config.ConfigError(f"target {target!r} must be one of {', '.join(TARGETS)}")
    figures = [n for n, e in by_name.items() if e.figures or e.curves]
    names = {
        "table1": rows("table1", by_name),
        "table2": rows("table2", by_name),
        "figures": figures,
        "all": [*rows("table1", by_name), *rows("table2", by_name), *figures],
    }[target]
    return list(dict.fromkeys(names))


class Reproduction:
    """Trains, evaluates and reports the entries of a target in `out`."""

    def __init__(self, path, profile: str | None, seeds: int | None, out, sets=(),
                 progress: bool = True, devices: int | None = None):  # fmt: skip
        self.path, self.profile, self.sets = pathlib.Path(path), profile, tuple(sets)
        self.base = config.load(self.path, profile, self.sets)
        self.seeds = seeds or self.base.seeds
        self.out = pathlib.Path(out).resolve()
        self.entries = entries(self.base)
        self.progress = progress
        self.devices = devices  # None: every device (spec.default_devices)
        self.command: str | None = None  # the command line, for reproduce.json

    def _say(self, text: str) -> None:
        if self.progress:
            print(f"msmar reproduce: {text}", file=sys.stderr, flush=True)

    def points(self, names: list[str]) -> list[sweep_points.Point]:
        overrides = [tuple(tuple(s.split("=", 1)) for s in self.entries[n].sets) for n in names]
        return sweep_points.resolve_points(
            self.path, self.profile, self.sets, overrides, self.seeds
        )

    def run(self, target: str, engine) -> dict:
        names = needed(target, self.entries)
        t0 = time.perf_counter()
        points = self.points(names)
        opts = sweep.SweepOptions(seeds=self.seeds, progress=self.progress,
                                  devices=self.devices)  # fmt: skip
        s = sweep.Sweep(self.out, points, opts)
        self._say(f"{target}: {len(names)} entries x {self.seeds} seeds -> {self.out}")
        s.train(engine)
        s.evaluate(engine, sweep.STREAM_TEST, s.runs, "test")
        by_name = dict(zip(names, points, strict=True))
        per_seed = {n: s._aggregates(sweep.STREAM_TEST, p) for n, p in by_name.items()}
        walls = self.walls(s, by_name)
        record = {
            "target": target, "profile": self.profile, "seeds": self.seeds,
            "config": str(self.path), "sets": list(self.sets),
            "episodes": self.base.eval_episodes,
            "entries": {n: {"label": self.entries[n].label, "sets": list(self.entries[n].sets),
                            "method": by_name[n].cfg.method, **walls[n]} for n in names},
            "sharing": s.sharing, "files": [],
        }  # fmt: skip
        for table in TABLES:
            if target in (table, "all"):
                built = self.table(table, rows(table, self.entries), per_seed, walls)
                record["files"] += [p.name for p in reproduce_report.write(self.out, built)]
        record["wall_s"] = round(time.perf_counter() - t0, 1)
        record["units"] = s.units
        record["invocations"] = [*self.previous_invocations(), {
            "command": self.command, "target": target, "wall_s": record["wall_s"],
            "units_run": len(s.units), "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        }]  # fmt: skip
        record["total_wall_s"] = round(sum(i["wall_s"] for i in record["invocations"]), 1)
        self.sweep, self.by_name, self.record = s, by_name, record
        self.save()
        return record

    def previous_invocations(self) -> list[dict]:
        """The calls recorded in this folder's reproduce.json before this one (a resumed
        reproduction's wall time is their sum); a record from before the history counts
        as one call; an unreadable one is left out."""
        path = self.out / RECORD
        try:
            old = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError):
            return []
        if "invocations" in old:
            return list(old["invocations"])
        return [{"command": None, "target": old.get("target"), "wall_s": old.get("wall_s", 0.0),
                 "units_run": len(old.get("units", [])), "date": None}]  # fmt: skip

    def save(self) -> None:
        """(Re)write reproduce.json (atomically)."""
        run_io.write_json_atomic(self.out / RECORD, self.record)

    def table(self, name: str, names: list[str], per_seed: dict, walls: dict) -> dict:
        """Table `name` of the entries `names`; the first (the default method's entry) is
        the reference of its paired differences."""
        built = [
            {"name": n, "label": self.entries[n].label, "per_seed": per_seed[n],
             "episodes": self.base.eval_episodes, "wall_s": walls[n]["wall_s"],
             "notes": self.entries[n].notes, "paper": self.entries[n].paper.get(name, {})}
            for n in names
        ]  # fmt: skip
        return reproduce_report.build_table(name, built, reference=names[0])

    # ------------------------------------------------------------ units' records

    def unit_records(self) -> list[dict]:
        """Every finished training unit's record (unit.json) and metrics rows."""
        out = []
        for f in sorted((self.out / "units").glob("*/unit.json")):
            rec = json.loads(f.read_text())
            metrics = f.parent / "metrics.jsonl"
            rows = [json.loads(line) for line in metrics.read_text().splitlines()] if (
                metrics.exists()) else []  # fmt: skip
            out.append({**rec, "rows": rows})
        return out

    def walls(self, s: sweep.Sweep, by_name: dict) -> dict:
        """Per entry: the training wall time of its runs (each unit's wall split evenly
        over its runs; a shared training counts fully for every entry that uses it)."""
        per_run = {}
        for u in self.unit_records():
            for r in u["runs"]:
                per_run[r["id"]] = (u["stage"], u["wall_s"] / len(u["runs"]))
        out = {}
        for name, p in by_name.items():
            method = s.methods[p.index]
            stages: dict[str, float] = {}
            for seed in range(self.seeds):
                for i, stage in enumerate(method.stages):
                    got = per_run.get(sweep_store.identity(method, p.cfg, seed, i))
                    if got is not None:
                        stages[stage.name] = stages.get(stage.name, 0.0) + got[1]
            out[name] = {"wall_s": round(sum(stages.values()), 1),
                         "stage_wall_s": {k: round(v, 1) for k, v in stages.items()}}  # fmt: skip
        return out

    def _seed_rows(self, s: sweep.Sweep, p: sweep_points.Point, stage: str):
        """Per seed of an entry: (its index in the unit that trained `stage`, that unit's
        rows of the stage with per-run values), or None where not trained here."""
        method = s.methods[p.index]
        i = [st.name for st in method.stages].index(stage)
        units = {r["id"]: (u, j) for u in self.unit_records() for j, r in enumerate(u["runs"])}
        out = []
        for seed in range(self.seeds):
            got = units.get(sweep_store.identity(method, p.cfg, seed, i))
            if got is None:
                return None
            u, j = got
            out.append((j, [r for r in u["rows"] if r.get("stage") == stage and "per_run" in r]))
        return out

    def curves(self, s: sweep.Sweep, p: sweep_points.Point, stage: str, metric: str):
        """(x [T] env steps per run, values [seeds, T]) of one stage's metrics rows for an
        entry's seeds (`per_run` values of each chunk), or None where not trained here."""
        got = self._seed_rows(s, p, stage)
        if got is None:
            return None
        xs = np.asarray([r["env_steps"] for r in got[0][1]], np.float64)
        return xs, np.asarray([[r["per_run"][metric][j] for r in rows] for j, rows in got],
                              np.float64)  # fmt: skip

    def disc_curves(self, s: sweep.Sweep, p: sweep_points.Point):
        """(fitting steps [T], loss [seeds, T]) of the discriminator of an entry's seeds."""
        got = self._seed_rows(s, p, "disc")
        if got is None:
            return None
        steps = np.asarray(got[0][1][0]["per_run"]["loss_curve_steps"], np.float64)
        return steps, np.asarray([rows[0]["per_run"]["loss_curve"][j] for j, rows in got],
                                 np.float64)  # fmt: skip

    def params(self, s: sweep.Sweep, p: sweep_points.Point, seed: int) -> dict:
        """One trained run's params {stage: result} (from the store)."""
        import jax

        stacked = s._params([(p, seed)])
        return jax.tree.map(lambda a: a[0], stacked)


def stored_entry(config_path, store, name: str, seeds: int, sets=()):
    """A table entry's config and trained params of seeds 0..seeds-1 (stacked on a
    leading run axis, {stage: result}) from a `msmar reproduce --profile full` store,
    read without training anything (the experiments' scripts use it)."""
    rep = Reproduction(config_path, "full", seeds, store, sets, progress=False)
    p = rep.points([name])[0]
    s = sweep.Sweep(rep.out, [p], sweep.SweepOptions(seeds=seeds, progress=False))
    return p.cfg, s._params([(p, seed) for seed in range(seeds)])
