"""The checkpointed training loop behind `msmar train` (DESIGN.md §3.5, §6).

A run is a fixed list of tasks: the stage-1 chunks (warm-up, then learning), the
discriminator, the stage-3 chunks (warm-up, then each curriculum level), and the
evaluation. Each chunk is one compiled call for every seed; between calls this loop
checks for non-finite values, records a metrics row, draws the progress bar, and every
`checkpoint_every` chunks (and at every stage end) saves an orbax checkpoint of all the
state the remaining tasks need: runners with their replay buffers, optimiser states and
keys, and the finished stages' params, plus the metrics rows so far. `--resume` restores
the newest checkpoint against an abstract target and continues with the same compiled
chunks, so a killed run ends bitwise equal to an uninterrupted one (the metrics rows'
`wall_s` and `env_steps_per_s` are the only fields that differ).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import math
import pathlib
import shutil
import sys
import time
import tomllib

import jax
import jax.numpy as jnp
import orbax.checkpoint as ocp
import tqdm

from msmar_jax import config, evaluate, integrity, pipeline, recovery, run_io

CHECKPOINTS = "checkpoints"
DAMAGED = "checkpoints.damaged"  # where --resume moves the checkpoints it skips
# PipelineConfig keys that decide stage 1, and those that decide stage 2 besides them
# (the env of stage 2 included)
STAGE1_KEYS = (
    "seeds", "runs_axis", "chunk_steps", "pursuit_evader", "pursuit", "pursuit_hyper",
    "pursuit_warmup_chunks", "pursuit_demo", "pursuit_chunks",
)  # fmt: skip
STAGE2_KEYS = ("train_scenario", "levels", "disc", "eval_evader")
SHARED_KEYS = STAGE1_KEYS + STAGE2_KEYS
TIMING_KEYS = ("wall_s", "env_steps_per_s")  # the only run-dependent fields of a row


class TrainingFailure(RuntimeError):
    """A run-time failure (non-finite values, a damaged checkpoint): exit status 1."""


def checkpoint_steps(ckpt_dir: pathlib.Path) -> list[int]:
    """Steps N of every `checkpoints/N` entry, finished or not (orbax's own temporaries,
    `N.orbax-checkpoint-tmp-*`, are not steps), newest first."""
    if not ckpt_dir.is_dir():
        return []
    return sorted((int(p.name) for p in ckpt_dir.iterdir() if p.name.isdigit()), reverse=True)


@dataclasses.dataclass(frozen=True)
class Task:
    stage: str  # pursuit | disc | recovery | evaluate
    learn: bool = True
    level: int | None = None
    chunk: int = 0  # index within its block (warm-up, learning, or one level)


def plan(cfg: pipeline.PipelineConfig) -> list[Task]:
    tasks = []
    for learn, n in ((False, cfg.pursuit_warmup_chunks), (True, cfg.pursuit_chunks)):
        tasks += [Task("pursuit", learn, None, i) for i in range(n)]
    tasks.append(Task("disc"))
    for learn, level, n in pipeline.recovery_plan(cfg):
        tasks += [Task("recovery", learn, level, i) for i in range(n)]
    tasks.append(Task("evaluate"))
    return tasks


def state_keys(tasks: list[Task], done: int) -> tuple[str, ...]:
    """Which state items a checkpoint after `done` tasks holds."""
    finished = {t.stage for t in tasks[:done]} - {t.stage for t in tasks[done:]}
    started = {t.stage for t in tasks[:done]}
    keys = []
    for stage, running, result in (
        ("pursuit", "pursuit_runner", "pursuit_actor"),
        ("disc", None, "disc"),
        ("recovery", "recovery_runner", "recovery_actor"),
    ):
        if stage in finished:
            keys.append(result)
        elif stage in started and running:
            keys.append(running)
    return tuple(keys)


def abstract_state(cfg: pipeline.PipelineConfig, keys) -> dict:
    """Shapes and dtypes of the named state items (restore targets)."""
    out = {}
    if {"pursuit_runner", "pursuit_actor"} & set(keys):
        runner = jax.eval_shape(lambda: pipeline.init_pursuit(cfg))
        out["pursuit_runner"], out["pursuit_actor"] = runner, runner.learner.actor_params
    if {"recovery_runner", "recovery_actor"} & set(keys):
        runner = jax.eval_shape(lambda: pipeline.init_recovery(cfg))
        out["recovery_runner"], out["recovery_actor"] = runner, runner.learner.actor_params
    if "disc" in keys:
        out["disc"] = run_io.abstract_params(cfg)["disc"]
    return {k: out[k] for k in keys}


def _flat_nonempty(tree) -> dict:
    """{path: leaf} of the leaves with elements (orbax cannot save zero-size arrays, which
    the obstacle-free stage-1 env state has)."""
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    return {jax.tree_util.keystr(p): x for p, x in leaves if math.prod(x.shape) > 0}


def _unflat(target, flat: dict):
    """The inverse of _flat_nonempty against an abstract target (empty leaves as zeros)."""
    paths, treedef = jax.tree_util.tree_flatten_with_path(target)
    leaves = [
        flat[jax.tree_util.keystr(p)] if math.prod(x.shape) > 0 else jnp.zeros(x.shape, x.dtype)
        for p, x in paths
    ]
    return jax.tree_util.tree_unflatten(treedef, leaves)


@jax.jit
def _all_finite(tree) -> jax.Array:
    leaves = [
        jnp.all(jnp.isfinite(x))
        for x in jax.tree.leaves(tree)
        if jnp.issubdtype(x.dtype, jnp.floating)
    ]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.bool_(True)


class MetricsLog:
    """metrics.jsonl, metrics.csv (both rewritten atomically after every row) and
    TensorBoard events under tb/ (rebuilt from the rows on resume)."""

    def __init__(self, run_dir: pathlib.Path, rows: list[dict]):
        from tensorboardX import SummaryWriter

        self.run_dir, self.rows = run_dir, list(rows)
        shutil.rmtree(run_dir / "tb", ignore_errors=True)
        self.tb = SummaryWriter(str(run_dir / "tb"))
        for row in self.rows:
            self._scalars(row)
        self._write()

    def _scalars(self, row: dict) -> None:
        step = row.get("env_steps", 0)
        for k, v in row.items():
            if isinstance(v, float | int) and not isinstance(v, bool) and k not in ("task",):
                self.tb.add_scalar(f"{row['stage']}/{k}", v, step)

    def _write(self) -> None:
        run_io.write_text_atomic(
            self.run_dir / "metrics.jsonl",
            "".join(run_io.json.dumps(run_io.json_safe(r)) + "\n" for r in self.rows),
        )
        fields = list(dict.fromkeys(k for r in self.rows for k in r))
        buf = io.StringIO()
        writer = csv.DictWriter(buf, fields)
        writer.writeheader()
        writer.writerows(self.rows)
        run_io.write_text_atomic(self.run_dir / "metrics.csv", buf.getvalue())
        self.tb.flush()

    def add(self, row: dict) -> None:
        self.rows.append(row)
        self._scalars(row)
        self._write()

    def close(self) -> None:
        self.tb.close()


class Progress:
    """One tqdm bar per stage on a terminal; one line per chunk otherwise (logs)."""

    def __init__(self, tasks: list[Task], enabled: bool = True):
        self.totals = {}
        for t in tasks:
            self.totals[t.stage] = self.totals.get(t.stage, 0) + 1
        self.tty = enabled and sys.stderr.isatty()
        self.enabled = enabled
        self.bar, self.stage = None, None

    def update(self, task: Task, done_in_stage: int, row: dict) -> None:
        if not self.enabled:
            return
        keys = (
            "level",
            "env_steps",
            "env_steps_per_s",
            "success",
            "crash",
            "switch",
            "danger",
            "disc_loss",
            "missed_danger",
        )
        info = {k: row[k] for k in keys if row.get(k) is not None}
        if not self.tty:
            text = " ".join(
                f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}" for k, v in info.items()
            )
            total = self.totals[task.stage]
            print(f"[{task.stage} {done_in_stage}/{total}] {text}", file=sys.stderr, flush=True)
            return
        if self.stage != task.stage:
            self.close()
            self.stage = task.stage
            self.bar = tqdm.tqdm(
                total=self.totals[task.stage],
                desc=task.stage,
                initial=done_in_stage - 1,
                file=sys.stderr,
                leave=True,
            )
        self.bar.set_postfix(
            {k: f"{v:.3g}" if isinstance(v, float) else v for k, v in info.items()}, refresh=False
        )
        self.bar.update(1)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


class Trainer:
    """Runs (or resumes) the tasks of one run directory."""

    def __init__(self, cfg: pipeline.PipelineConfig, run_dir, *, progress: bool = True):
        self.cfg, self.tasks = cfg, plan(cfg)
        self.run_dir = pathlib.Path(run_dir).resolve()
        self.ckpt_dir = self.run_dir / CHECKPOINTS
        self.progress = Progress(self.tasks, progress)
        self._fns: dict = {}

    # ---------------------------------------------------------------- checkpoints

    def stage_ends(self) -> list[int]:
        """Checkpoint steps (tasks done) at the end of each stage."""
        return [i + 1 for i in range(len(self.tasks)) if self._stage_end(i)]

    def _manager(self, directory=None) -> ocp.CheckpointManager:
        """The newest two checkpoints, and every stage end (so later runs can start from
        this run's stages 1 and 2: `msmar train --from`)."""
        from orbax.checkpoint import checkpoint_managers as cm

        keep = cm.AnyPreservationPolicy([cm.LatestN(2), cm.CustomSteps(steps=self.stage_ends())])
        options = ocp.CheckpointManagerOptions(
            create=True,
            enable_async_checkpointing=False,
            cleanup_tmp_directories=True,
            preservation_policy=keep,
        )
        return ocp.CheckpointManager(directory or self.ckpt_dir, options=options)

    def save(self, mngr, done: int, state: dict, meta: dict) -> None:
        items = {"meta": ocp.args.JsonSave(meta)}
        if state:
            items["state"] = ocp.args.StandardSave(_flat_nonempty(state))
        try:
            mngr.save(done, args=ocp.args.Composite(**items), force=True)
            mngr.wait_until_finished()
            integrity.write_manifest(self.ckpt_dir / str(done))
        except Exception as exc:  # a full disk, permissions, ...
            raise TrainingFailure(
                f"{self.ckpt_dir / str(done)}: cannot write the checkpoint "
                f"({type(exc).__name__}: {exc})"
            ) from exc

    def restore(self, mngr, step: int) -> tuple[dict, dict]:
        where = self.ckpt_dir / str(step)
        try:
            meta = mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))
            meta = meta["meta"]
        except Exception as exc:  # orbax raises many types for damaged files
            raise TrainingFailure(
                f"{where}: damaged checkpoint, metadata unreadable ({type(exc).__name__})"
            ) from exc
        try:  # parsed, so fields added later with their default still match
            saved = config.resolve(tomllib.loads(meta.get("config", "")), str(where))
        except (tomllib.TOMLDecodeError, ValueError):
            saved = None
        if saved != self.cfg:
            raise TrainingFailure(
                f"{where}: checkpoint was written with another config "
                f"than {self.run_dir / run_io.CONFIG_FILE}"
            )
        keys = state_keys(self.tasks, meta["done"])
        if not keys:
            return {}, meta
        try:
            target = abstract_state(self.cfg, keys)
            restored = mngr.restore(
                step,
                args=ocp.args.Composite(state=ocp.args.StandardRestore(_flat_nonempty(target))),
            )
            restored = {"state": _unflat(target, restored["state"])}
        except Exception as exc:
            raise TrainingFailure(
                f"{where}: checkpoint state does not match the config or "
                f"is damaged ({type(exc).__name__})"
            ) from exc
        return dict(restored["state"]), meta

    # -------------------------------------------------------------------- stages

    def _fn(self, stage: str, learn: bool):
        if (stage, learn) not in self._fns:
            make = pipeline.pursuit_chunk_fn if stage == "pursuit" else pipeline.recovery_chunk_fn
            self._fns[stage, learn] = make(self.cfg, learn)
        return self._fns[stage, learn]

    def _chunk(self, task: Task, state: dict) -> tuple[dict, dict, object]:
        t0 = time.perf_counter()
        if task.stage == "pursuit":
            runner = state.pop("pursuit_runner", None) or pipeline.init_pursuit(self.cfg)
            runner, m = self._fn("pursuit", task.learn)(runner)
            state["pursuit_runner"] = runner
        else:
            runner = state.pop("recovery_runner", None) or pipeline.init_recovery(self.cfg)
            frozen = recovery.Frozen(state["pursuit_actor"], state["disc"])
            runner, m = self._fn("recovery", task.learn)(runner, frozen, task.level)
            state["recovery_runner"] = runner
        m = jax.device_get(m)
        wall = time.perf_counter() - t0
        steps = (
            self.cfg.chunk_steps
            * (
                self.cfg.pursuit.envs_per_seed
                if task.stage == "pursuit"
                else self.cfg.recovery.ddpg.envs_per_seed
            )
            * self.cfg.seeds
        )
        row = {
            "stage": task.stage,
            "learn": task.learn,
            "level": task.level,
            "chunk": task.chunk,
            "env_steps": int(runner.env_steps[0]),
            **pipeline._chunk_row(m),
            "wall_s": round(wall, 3),
            "env_steps_per_s": round(steps / wall, 1),
        }
        return state, row, runner.learner

    def _disc(self, state: dict) -> tuple[dict, dict, dict]:
        t0 = time.perf_counter()
        d_params, held_out = pipeline.train_discriminator(self.cfg, state["pursuit_actor"])
        scores = pipeline.discriminator_scores(self.cfg, d_params, held_out, self.cfg.epsilon)
        losses = jax.device_get(held_out["losses"])
        k = max(1, losses.shape[1] // 40)
        state["disc"] = d_params
        row = {
            "stage": "disc",
            "learn": True,
            "level": None,
            "chunk": 0,
            "env_steps": 0,
            "disc_loss_start": float(losses[:, :k].mean()),
            "disc_loss": float(losses[:, -k:].mean()),
            **{name: float(jnp.mean(v)) for name, v in scores.items()},
            "wall_s": round(time.perf_counter() - t0, 3),
        }
        return (
            state,
            row,
            {"epsilon": self.cfg.epsilon, **{n: [float(x) for x in v] for n, v in scores.items()}},
        )

    def _evaluate(self, state: dict) -> dict:
        cfg = self.cfg
        params = self.final_params(state)
        po, ms = pipeline.evaluate_methods(cfg, params)
        pursuit_eval = {}
        for evader in cfg.eval_pursuit_evaders:
            learned, ref = pipeline.evaluate_pursuit(cfg, params["pursuit"], evader)
            pursuit_eval[evader] = {
                "pursuit_policy": evaluate.summarise(learned),
                "per_seed_success": [s["success_rate"] for s in learned],
                "lead_pursuit_reference": ref,
            }
        return {
            "scenario": cfg.eval_scenario,
            "evader": cfg.eval_evader,
            "epsilon": cfg.epsilon,
            "methods": [
                evaluate.method_record("pursuit_only", po, cfg.eval_episodes),
                evaluate.method_record("msmar", ms, cfg.eval_episodes),
            ],
            "msmar_minus_pursuit_only": evaluate.paired(ms, po),
            "pursuit_scenario": pursuit_eval,
        }

    @staticmethod
    def final_params(state: dict) -> dict:
        return {
            "pursuit": state["pursuit_actor"],
            "disc": state["disc"],
            "recovery": state["recovery_actor"],
        }

    # ---------------------------------------------------------------------- loop

    def _stage_end(self, i: int) -> bool:
        return i + 1 == len(self.tasks) or self.tasks[i + 1].stage != self.tasks[i].stage

    def _task(self, i: int, state: dict, extra: dict, last_good) -> tuple[dict, dict]:
        """Run task i; (state, metrics row). Non-finite values raise TrainingFailure."""
        task = self.tasks[i]
        if task.stage == "evaluate":
            extra["evaluation"] = self._evaluate(state)
            row = {"stage": "evaluate", "learn": False, "level": None, "chunk": 0, "env_steps": 0}
            for m in extra["evaluation"]["methods"]:
                for name in ("success_rate", "zero_danger_rate", "reach_avoid_rate"):
                    row[f"{m['method']}/{name}"] = m["metrics"][name]["mean"]
            return state, row
        if task.stage == "disc":
            state, row, extra["discriminator"] = self._disc(state)
            learned = state["disc"]
        else:
            state, row, learner = self._chunk(task, state)
            learned = (learner.actor_params, learner.critic_params)
        numbers = [v for v in row.values() if isinstance(v, float)]
        if not (bool(_all_finite(learned)) and all(math.isfinite(v) for v in numbers)):
            where = self.ckpt_dir / str(last_good) if last_good is not None else "none yet"
            raise TrainingFailure(
                f"non-finite loss or parameters in stage {task.stage} at chunk {task.chunk} "
                f"(task {i}, env step {row['env_steps']} per run); last good checkpoint: {where}"
            )
        return state, row

    def _finish_stage(self, stage: str, state: dict) -> dict:
        """At a stage end, keep the learned actor and drop the runner (and its replay)."""
        if stage in ("pursuit", "recovery"):
            state[f"{stage}_actor"] = state.pop(f"{stage}_runner").learner.actor_params
        return state

    def stage_step(self, stage: str) -> int:
        """Tasks done at the end of `stage` (pursuit or disc)."""
        return 1 + max(i for i, t in enumerate(self.tasks) if t.stage == stage)

    def from_run(self, source) -> tuple[dict, dict]:
        """State and metrics rows after stage 2 of another run whose stages 1 and 2 have the
        same config (DESIGN.md §3.5: stages 1 and 2 are shared by every method), or after
        its stage 1 when only stage 2's keys differ (then the discriminator is trained
        anew, e.g. for another horizon n)."""
        source = pathlib.Path(source).resolve()
        other = run_io.load_config(source)
        differ = config.diff(other, self.cfg)
        differ1 = [k for k in differ if k.split(".")[0] in STAGE1_KEYS]
        if differ1:
            raise config.ConfigError(
                f"{source / run_io.CONFIG_FILE}: its stage 1 differs from this config in "
                f"{', '.join(differ1)}; --from needs them equal"
            )
        shared = "pursuit" if any(k.split(".")[0] in STAGE2_KEYS for k in differ) else "disc"
        donor = Trainer(other, source, progress=False)
        step = donor.stage_step(shared)
        if step not in checkpoint_steps(donor.ckpt_dir):
            raise TrainingFailure(
                f"{donor.ckpt_dir / str(step)}: no checkpoint at the end of stage "
                f"{shared} (has that run finished it?)"
            )
        why = integrity.problem(donor.ckpt_dir / str(step))
        if why is not None:
            raise TrainingFailure(f"{donor.ckpt_dir / str(step)}: damaged checkpoint ({why})")
        mngr = donor._manager()
        try:
            state, donor_meta = donor.restore(mngr, step)
        finally:
            mngr.close()
        meta = {
            "done": step, "rows": donor_meta["rows"][:step], "config": config.dumps(self.cfg),
            "reused": {"run": str(source), "through_stage": shared},
        }  # fmt: skip
        if shared == "disc":
            meta["discriminator"] = donor_meta.get("discriminator")
        return state, meta

    def newest_intact(self) -> int | None:
        """The newest checkpoint whose files match their content hashes. Newer ones that
        are damaged, empty or unfinished are moved to checkpoints.damaged/ (kept, not
        deleted), each named on stderr with the reason. None if there are no checkpoints;
        TrainingFailure if there are some but none is intact (never a silent restart)."""
        steps = checkpoint_steps(self.ckpt_dir)
        skipped = []
        for step in steps:
            why = integrity.problem(self.ckpt_dir / str(step))
            if why is None:
                break
            skipped.append((step, why))
        else:
            if steps:
                listed = "; ".join(f"{self.ckpt_dir / str(s)}: {w}" for s, w in skipped)
                raise TrainingFailure(f"no intact checkpoint to resume from ({listed})")
            return None
        for bad, why in skipped:
            dest = self.run_dir / DAMAGED / f"{bad}-{time.strftime('%Y%m%d-%H%M%S')}"
            dest.parent.mkdir(parents=True, exist_ok=True)
            (self.ckpt_dir / str(bad)).rename(dest)
            print(
                f"msmar: skipped {self.ckpt_dir / str(bad)} ({why}); moved it to {dest}",
                file=sys.stderr,
                flush=True,
            )
        if skipped:
            print(f"msmar: resuming from {self.ckpt_dir / str(step)}", file=sys.stderr)
        return step

    def run(self, resume: bool = False, from_run=None, lock: bool = True) -> dict:
        """Run every remaining task; returns the evaluation (also in evaluation.json).
        `from_run`: start after stage 2 with the pursuit policy and discriminator of that
        run directory. Holds the run directory's lock (one writer) while it runs;
        `lock=False` when the caller holds it already."""
        if not lock:
            return self._run(resume, from_run)
        with run_io.RunLock(self.run_dir):
            return self._run(resume, from_run)

    def _run(self, resume: bool, from_run) -> dict:
        if checkpoint_steps(self.ckpt_dir) and not resume:
            raise config.ConfigError(
                f"{self.ckpt_dir}: holds checkpoints of an earlier run; pass --resume to "
                "continue it, or choose another --out"
            )
        latest = self.newest_intact() if resume else None
        mngr = self._manager()
        try:
            return self._loop(mngr, latest, from_run)
        finally:
            mngr.close()

    def _loop(self, mngr, latest: int | None, from_run) -> dict:
        if latest is not None:
            state, meta = self.restore(mngr, latest)
        elif from_run is not None:
            run_io.save_config(self.run_dir, self.cfg)
            state, meta = self.from_run(from_run)
            self.save(mngr, meta["done"], state, meta)
        else:
            run_io.save_config(self.run_dir, self.cfg)
            state, meta = {}, {"done": 0, "rows": [], "config": config.dumps(self.cfg)}
        log = MetricsLog(self.run_dir, meta["rows"])
        extra = {k: v for k, v in meta.items() if k not in ("done", "rows", "config")}
        try:
            for i in range(meta["done"], len(self.tasks)):
                task = self.tasks[i]
                state, row = self._task(i, state, extra, mngr.latest_step())
                log.add({"task": i, **row})
                done_in_stage = sum(t.stage == task.stage for t in self.tasks[: i + 1])
                self.progress.update(task, done_in_stage, log.rows[-1])
                end = self._stage_end(i)
                if end:
                    state = self._finish_stage(task.stage, state)
                if end or (task.chunk + 1) % self.cfg.checkpoint_every == 0:
                    meta = {"done": i + 1, "rows": log.rows, "config": meta["config"], **extra}
                    self.save(mngr, i + 1, state, meta)
        finally:
            self.progress.close()
            log.close()
        result = {**extra["evaluation"], "discriminator": extra.get("discriminator")}
        run_io.write_json_atomic(self.run_dir / "evaluation.json", result)
        run_io.save_params(self.run_dir, self.final_params(state))
        return result
