"""The tasks of a run, from a Method's stages (ARCHITECTURE.md `runs/plan.py`): each
block's chunks in order, stage after stage, then the evaluation; which state a
checkpoint after N tasks holds; and which finished stages another run may share."""

from __future__ import annotations

import dataclasses

EVALUATE = "evaluate"


@dataclasses.dataclass(frozen=True)
class Task:
    stage: str  # a stage's name, or "evaluate"
    learn: bool = True
    level: int | None = None
    chunk: int = 0  # index within its block (a warm-up, learning, or one level)


def plan(method, cfg) -> list[Task]:
    tasks = []
    for stage in method.stages:
        for block in stage.blocks(cfg):
            tasks += [Task(stage.name, block.learn, block.level, i) for i in range(block.chunks)]
    tasks.append(Task(EVALUATE))
    return tasks


def runner_key(name: str) -> str:
    """The state item of a stage that is still running (its runners)."""
    return f"{name}_runner"


def state_keys(method, tasks: list[Task], done: int) -> tuple[str, ...]:
    """Which state items a checkpoint after `done` tasks holds: the results of finished
    stages and the runners of the stage in progress."""
    started = {t.stage for t in tasks[:done]}
    finished = started - {t.stage for t in tasks[done:]}
    keys = []
    for stage in method.stages:
        if stage.name in finished:
            keys.append(stage.name)
        elif stage.name in started:
            keys.append(runner_key(stage.name))
    return tuple(keys)


def shared_stages(method, differ: list[str], donor=None) -> int:
    """How many leading stages a run may take from another whose config differs in the
    dotted keys `differ`: those before the first stage that depends on one of them, and
    never the last stage (a run started from another trains at least that one). `donor`:
    the other run's method, whose leading stages bound it (a pursuit_only run gives stage
    1 only)."""
    tops = {k.split(".")[0] for k in differ}
    stages = method.stages[:-1]
    if donor is not None:
        same = [a.name == b.name for a, b in zip(stages, donor.stages, strict=False)]
        stages = stages[: same.index(False) if False in same else len(same)]
    for i, stage in enumerate(stages):
        if tops & set(stage.keys):
            return i
    return len(stages)


def stage_end(tasks: list[Task], name: str) -> int:
    """Tasks done at the end of stage `name`."""
    return 1 + max(i for i, t in enumerate(tasks) if t.stage == name)
