"""The sweep driver (docs/method.md 3.5, docs/interfaces.md `msmar sweep`): points of a
grid or a random search (`sweep_points.py`) x seeds, trained as few compiled calls as the
configs allow, evaluated on validation keys, the best point reported on test keys.

A *run* is (point, seed). For each stage in turn:
- runs whose configs agree on every key the stage's result depends on (its `keys` and
  the earlier stages', `Stage.keys`) and have the same seed share ONE training of the
  stage (*stage sharing*: an epsilon grid does not retrain stages 1 and 2);
- the distinct trainings are grouped by *static signature* (those keys without the
  traced ones, `Stage.traced`, plus the facts a stage derives from traced values,
  `Stage.static`): a group is one compiled function for all its runs, each run with its
  own seed and traced hyper values (`RunSpec.of_configs`);
- a group larger than the memory allows (`memory` of the stage x runs, `--max-memory`)
  is cut into slices; each slice is a *unit*, the thing an engine runs: a `Trainer` over
  that one stage in its own directory `units/<id>/` (checkpoints, metrics.jsonl), so an
  interrupted sweep resumes each unfinished unit from its checkpoint, and a unit whose
  results exist is never run again.
Results are stored per training (`sweep_store.py`: `results/<stage>/<id>.msgpack`,
atomically); the evaluation is a unit too (`results/validation/`, `results/test/`), per
static group of the whole config. Engines (`engines.py`) only run units: locally one
after another, or as Ray tasks on a cluster; both write the same files."""

from __future__ import annotations

import dataclasses
import json
import pathlib
import sys
import time
import tomllib

import jax
import numpy as np

from msmar_jax import methods
from msmar_jax.runs import (
    config,
    evaluate,
    interrupt,
    memory,
    run_io,
    spec,
    sweep_points,
    sweep_store,
)
from msmar_jax.runs.config import ConfigError

PLAN_FILE = "sweep_plan.json"
STREAM_VALIDATION, STREAM_TEST = "validation", "test"


# ----------------------------------------------------------------------- units


def memory_slices(n: int, per_run: int, limit: float, devices: int, what: str) -> list[int]:
    """Sizes of the slices a group of n runs is cut into so that each fits `limit`
    bytes; a slice is a multiple of the device count where it can be. ConfigError (one
    line, naming the need) when a single run does not fit."""
    if per_run > limit:
        raise ConfigError(f"{what}: one run needs {memory.gib(per_run)}, more than the "
                          f"memory limit {memory.gib(int(limit))} (--max-memory)")  # fmt: skip
    k = min(n, int(limit // per_run))
    if k >= devices:
        k -= k % devices
    sizes = [k] * (n // k)
    if n % k:
        sizes.append(n % k)
    return sizes


def unit_task(kind: str, stage: str | None, runs: list, points: dict, out: pathlib.Path,
              devices: int, inputs: dict | None = None, **extra) -> dict:  # fmt: skip
    """The description of one unit an engine runs (plain data: picklable for Ray)."""
    ids = [r["id"] for r in runs]
    uid = f"{kind}-{stage or 'eval'}-{sweep_store.digest(ids)}"
    return {
        "kind": kind, "stage": stage, "id": uid, "runs": runs,
        "configs": {str(i): config.dumps(points[i].cfg) for i in {r["point"] for r in runs}},
        "dir": str(out / "units" / uid), "devices": devices, "inputs": inputs or {}, **extra,
    }  # fmt: skip


def _configs(task: dict) -> list:
    cache = {i: config.resolve(tomllib.loads(t), "sweep unit") for i, t in task["configs"].items()}
    return [cache[str(r["point"])] for r in task["runs"]]


def run_unit(task: dict, progress: bool = False) -> dict:
    """Run one unit (in this process: the local engine, or a Ray worker): train its
    stage for its runs (resuming from its own checkpoints), or evaluate them. Returns
    plain host data: per-run results, metrics rows, timings."""
    from msmar_jax.runs import trainer

    t0 = time.perf_counter()
    cfgs = _configs(task)
    cfg = cfgs[0]
    method = methods.get(cfg.method)
    seeds = [r["seed"] for r in task["runs"]]
    # a training unit shared by several methods carries the hyper values of its stage
    # chain only; one of a single method all of them (the same compiled call as msmar
    # train's, so a sweep and a run share XLA's compilation cache)
    upto = None
    if task["kind"] == "train" and len({c.method for c in cfgs}) > 1:
        upto = [s.name for s in method.stages].index(task["stage"])
    runs = spec.RunSpec.of_configs(method, cfgs, seeds, cfg.runs_axis, upto)
    n = len(task["runs"])
    if task["kind"] == "evaluate":  # on one device, as msmar train evaluates
        per_run = evaluate.evaluate_policy(
            method, cfg, task["inputs"], runs.hyper, method.main, episodes=task["episodes"],
            stream=task["stream"], axis=cfg.runs_axis,
        )  # fmt: skip
        return {"id": task["id"], "per_run": per_run, "wall_s": time.perf_counter() - t0,
                "compile_s": {}}  # fmt: skip
    runs = runs.on_devices(task["devices"])
    inputs = spec.pad_tree(jax.tree.map(np.asarray, task["inputs"]), runs.pad)
    unit_dir = pathlib.Path(task["dir"])
    t = trainer.Trainer(cfg, unit_dir, progress=progress, runs=runs, stages=(task["stage"],),
                        inputs=runs.place(inputs))  # fmt: skip
    resume = bool(trainer.checkpoint_steps(t.ckpt_dir))
    out = t.run(resume=resume)
    result = jax.device_get(runs.real(out["results"][task["stage"]]))
    summary = out["summaries"].get(method.stage(task["stage"]).summary_key or "")
    return {
        "id": task["id"], "results": [jax.tree.map(lambda a, i=i: a[i], result) for i in range(n)],
        "rows": out["rows"], "summary": summary, "wall_s": time.perf_counter() - t0,
        "compile_s": t.compile_s, "resumed": resume, "padded": runs.pad,
    }  # fmt: skip


# ---------------------------------------------------------------------- driver


@dataclasses.dataclass
class SweepOptions:
    seeds: int
    metric: str = "reach_avoid_rate"
    devices: int | None = None  # None: every device (spec.default_devices)
    max_memory: float | None = None  # bytes; None: memory.FRACTION of what is available
    progress: bool = True


class Sweep:
    """Plans and runs a sweep in `out` with an engine (`engines.LocalEngine`,
    `engines.RayEngine`)."""

    def __init__(self, out, points: list[sweep_points.Point], options: SweepOptions):
        self.out = pathlib.Path(out).resolve()
        if options.devices is None:
            options = dataclasses.replace(options, devices=spec.default_devices())
        self.points, self.opt = points, options
        self.methods = {p.index: methods.get(p.cfg.method) for p in points}
        self.method = self.methods[points[0].index]  # the first point's
        self.runs = [(p, s) for p in points for s in range(options.seeds)]
        have = memory.available_bytes()
        self.limit = options.max_memory or (memory.FRACTION * have if have else float("inf"))
        self.log: list[str] = []
        self.units: list[dict] = []  # what each unit did (wall, compile, runs, resumed)
        self.sharing: dict[str, dict] = {}

    # ------------------------------------------------------------ planning
    def plan_record(self) -> dict:
        return {
            "method": self.method.name if len({m.name for m in self.methods.values()}) == 1
            else sorted({m.name for m in self.methods.values()}),
            "seeds": self.opt.seeds, "metric": self.opt.metric,
            "points": [{"index": p.index, "overrides": [list(o) for o in p.overrides],
                        "config": sweep_store.config_digest(p.cfg)} for p in self.points],
        }  # fmt: skip

    def check_plan(self, resume: bool) -> None:
        """A new sweep needs an empty --out; --resume needs the same points."""
        path = self.out / PLAN_FILE
        mine = self.plan_record()
        if path.exists():
            if not resume:
                raise ConfigError(f"{self.out}: holds a sweep already; pass --resume to "
                                  "continue it, or choose another --out")  # fmt: skip
            try:
                saved = json.loads(path.read_text())
            except (OSError, json.JSONDecodeError) as exc:
                raise run_io.integrity.DamagedFile(f"{path}: unreadable ({exc})") from None
            if saved != mine:
                raise ConfigError(
                    f"{path}: --resume with other points, seeds or metric than "
                    "the sweep in this folder; resume with the same options"
                )
        elif resume and (self.out / "units").exists():
            raise run_io.integrity.DamagedFile(f"{path}: missing; not a sweep folder")
        run_io.write_json_atomic(path, mine)

    def _result_path(self, stage: str, ident: str) -> pathlib.Path:
        return self.out / "results" / stage / f"{ident}.msgpack"

    def stages_at(self, i: int) -> list[str]:
        """The names of the points' i-th stages (methods differ from stage 2 on)."""
        names = [m.stages[i].name for m in self.methods.values() if len(m.stages) > i]
        return list(dict.fromkeys(names))

    def stage_units(self, i: int) -> list[dict]:
        """The units still to run for the points' i-th stages (trainings without a stored
        result), grouped by stage and static signature."""
        needed: dict[str, tuple] = {}
        runs: dict[str, int] = {}
        for p, seed in self.runs:
            method = self.methods[p.index]
            if len(method.stages) <= i:
                continue
            name = method.stages[i].name
            runs[name] = runs.get(name, 0) + 1
            needed.setdefault(sweep_store.identity(method, p.cfg, seed, i), (p, seed))
        names = [self.methods[p.index].stages[i].name for p, _ in needed.values()]
        for name in runs:
            self.sharing[name] = {"runs": runs[name], "trainings": names.count(name)}
        groups: dict[tuple, list] = {}
        for ident, (p, seed) in needed.items():
            method = self.methods[p.index]
            stage = method.stages[i]
            if self._result_path(stage.name, ident).exists():
                continue
            key = (stage.name, sweep_store.signature(method, p.cfg, i))
            groups.setdefault(key, []).append((ident, p, seed))
        tasks = []
        for members in groups.values():
            cfg = members[0][1].cfg
            stage = self.methods[members[0][1].index].stages[i]
            per_run = (
                stage.memory(cfg, 1) + memory.tree_bytes(run_io.abstract_params(cfg)) // cfg.seeds
            )
            sizes = memory_slices(len(members), per_run, self.limit, self.opt.devices,
                                  f"stage {stage.name}")  # fmt: skip
            start = 0
            for size in sizes:
                part = members[start : start + size]
                start += size
                runs = [{"id": ident, "point": p.index, "seed": seed} for ident, p, seed in part]
                inputs = {name: self._stacked(name, [(p, seed) for _, p, seed in part])
                          for name in stage.reads}  # fmt: skip
                tasks.append(unit_task("train", stage.name, runs, self._points(), self.out,
                                       self.opt.devices, inputs))  # fmt: skip
        return tasks

    def _points(self) -> dict:
        return {p.index: p for p in self.points}

    def _stacked(self, stage_name: str, runs: list) -> object:
        """The stored results [R] of `stage_name` for the runs (point, seed)."""
        trees = []
        for p, seed in runs:
            method = self.methods[p.index]
            i = [s.name for s in method.stages].index(stage_name)
            path = self._result_path(stage_name, sweep_store.identity(method, p.cfg, seed, i))
            target = sweep_store.one_result(method.stages[i], p.cfg)
            trees.append(sweep_store.load_tree(path, target))
        return jax.tree.map(lambda *a: np.stack(a), *trees)

    def _params(self, runs: list) -> dict:
        method = self.methods[runs[0][0].index]
        return {s.name: self._stacked(s.name, runs) for s in method.stages}

    def _eval_path(
        self, stream: str, p: sweep_points.Point, seed: int, episodes: int
    ) -> pathlib.Path:
        method = self.methods[p.index]
        last = len(method.stages) - 1
        key = [sweep_store.identity(method, p.cfg, seed, last), sweep_store.flat(p.cfg), episodes]
        return self.out / "results" / stream / f"{sweep_store.digest(key)}.json"

    def eval_units(self, stream: str, runs: list) -> list[dict]:
        groups: dict[str, list] = {}
        for p, seed in runs:
            episodes = p.cfg.eval_episodes
            if not self._eval_path(stream, p, seed, episodes).exists():
                sig = sweep_store.signature(self.methods[p.index], p.cfg)
                groups.setdefault(sig, []).append((p, seed))
        tasks = []
        for members in groups.values():
            cfg = members[0][0].cfg
            per_run = memory.evaluation_bytes(cfg, runs=1) + memory.tree_bytes(
                run_io.abstract_params(cfg)) // cfg.seeds  # fmt: skip
            start = 0
            for size in memory_slices(len(members), per_run, self.limit, self.opt.devices,
                                      "the evaluation"):  # fmt: skip
                part = members[start : start + size]
                start += size
                runs_ = [{"id": self._eval_path(stream, p, s, p.cfg.eval_episodes).stem,
                          "point": p.index, "seed": s} for p, s in part]  # fmt: skip
                tasks.append(unit_task("evaluate", None, runs_, self._points(), self.out, 1,
                                       self._params(part), stream=stream,
                                       episodes=cfg.eval_episodes))  # fmt: skip
        return tasks

    # ---------------------------------------------------------------- running
    def _say(self, text: str) -> None:
        self.log.append(text)
        if self.opt.progress:
            print(f"msmar sweep: {text}", file=sys.stderr, flush=True)

    def _run_units(self, engine, tasks: list[dict], what: str) -> list[dict]:
        outs = []
        total_steps = sum(self._unit_steps(t) for t in tasks)
        total_runs = sum(len(t["runs"]) for t in tasks)
        done_steps, done_runs, t0 = 0, 0, time.perf_counter()
        for k, (task, out) in enumerate(engine.map(tasks), 1):
            outs.append((task, out))
            self._store(task, out)
            done_steps += self._unit_steps(task)
            done_runs += len(task["runs"])
            wall = time.perf_counter() - t0
            rate = done_steps / wall if wall > 0 else 0.0
            eta = (total_steps - done_steps) / rate if rate > 0 else 0.0
            compile_s = sum(out["compile_s"].values())
            self.units.append({
                "unit": task["id"], "kind": task["kind"], "stage": task["stage"],
                "runs": len(task["runs"]), "wall_s": round(out["wall_s"], 2),
                "compile_s": round(compile_s, 2), "resumed": out.get("resumed", False),
            })  # fmt: skip
            steps = f", {rate:,.0f} env steps/s, eta {eta:,.0f} s" if total_steps else ""
            self._say(f"{what} unit {k}/{len(tasks)} done in {out['wall_s']:.1f} s (compile "
                      f"{compile_s:.1f} s); runs {done_runs}/{total_runs}{steps}")  # fmt: skip
            if interrupt.requested() is not None:
                interrupt.check(f"stopped after {what} unit {k}/{len(tasks)}; every "
                                f"finished unit is stored in {self.out}")  # fmt: skip
        return outs

    def _unit_steps(self, task: dict) -> int:
        if task["kind"] != "train":
            return 0
        cfg = self.points[task["runs"][0]["point"]].cfg
        stage = self.methods[task["runs"][0]["point"]].stage(task["stage"])
        chunks = sum(b.chunks for b in stage.blocks(cfg))
        return len(task["runs"]) * chunks * stage.env_steps(cfg)

    def _store(self, task: dict, out: dict) -> None:
        if task["kind"] == "train":
            d = pathlib.Path(task["dir"])
            run_io.write_json_atomic(d / "unit.json", {
                "stage": task["stage"], "runs": task["runs"], "wall_s": out["wall_s"],
                "compile_s": out["compile_s"], "summary": out["summary"],
            })  # fmt: skip
            for r, tree in zip(task["runs"], out["results"], strict=True):
                sweep_store.save_tree(self._result_path(task["stage"], r["id"]), tree)
        else:
            for r, agg in zip(task["runs"], out["per_run"], strict=True):
                run_io.write_json_atomic(self.out / "results" / task["stream"] / f"{r['id']}.json",
                                         agg)  # fmt: skip

    def _aggregates(self, stream: str, p: sweep_points.Point) -> list[dict]:
        out = []
        for seed in range(self.opt.seeds):
            path = self._eval_path(stream, p, seed, p.cfg.eval_episodes)
            out.append(json.loads(path.read_text()))
        return out

    def train(self, engine) -> None:
        """Every stage of every run, stage index by stage index (stage i of every method
        after stage i - 1 of every method), skipping trainings already stored."""
        depth = max(len(m.stages) for m in self.methods.values())
        for i in range(depth):
            tasks = self.stage_units(i)
            for name in self.stages_at(i):
                share = self.sharing[name]
                todo = sum(t["stage"] == name for t in tasks)
                self._say(f"stage {name}: {share['trainings']} trainings for "
                          f"{share['runs']} runs, {todo} units to run")  # fmt: skip
            self._run_units(engine, tasks, f"stage {'/'.join(self.stages_at(i))}")

    def evaluate(self, engine, stream: str, runs: list, what: str) -> None:
        """Evaluate the runs (point, seed) on `stream`'s keys (stored ones skipped)."""
        self._run_units(engine, self.eval_units(stream, runs), what)

    def run(self, engine, resume: bool = False) -> dict:
        from msmar_jax.runs import sweep_report

        self.check_plan(resume)
        t0 = time.perf_counter()
        self.train(engine)
        self._run_units(engine, self.eval_units(STREAM_VALIDATION, self.runs), "validation")
        per_point = {p.index: self._aggregates(STREAM_VALIDATION, p) for p in self.points}
        best = sweep_report.best_point(self.points, per_point, self.opt.metric)
        best_runs = [(self.points[best], s) for s in range(self.opt.seeds)]
        self._run_units(engine, self.eval_units(STREAM_TEST, best_runs), "test (best point)")
        test = self._aggregates(STREAM_TEST, self.points[best])
        result = sweep_report.build(self, per_point, best, test, time.perf_counter() - t0)
        sweep_report.write(self.out, result, self.points)
        return result
