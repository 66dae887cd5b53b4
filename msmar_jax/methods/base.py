"""The method protocol (ARCHITECTURE.md): a Method is a list of Stages, the policies it
is evaluated as, and how its config is read. The trainer, checkpoints, logs, evaluation,
`load_policy` and `render` work through these objects only; they never name a stage or
a method. A new baseline is one folder under `methods/` with one `Method`.

Every function a Stage exposes works on ONE run; the run axis [R] (seeds x traced hyper
values) is added by `msmar_jax.runs` (`over_runs`), so a run's numbers never depend on
which other runs share its compiled call.

- `hyper(cfg)`: the run's traced values of this stage (a pytree of scalars); everything
  that does not change a shape or Python control flow belongs here.
- `init(cfg, key, hyper) -> runner`: the stage's state before its first chunk.
- `chunk(cfg, learn) -> fn(runner, frozen, hyper, env_params) -> (runner, metrics)`:
  one chunk, a pure function (jitted and mapped over runs by the caller). `frozen` holds
  the results of the stages named in `reads`, `hyper` the run's whole hyper pytree
  ({stage or policy part: values}), `env_params` the block's traced env params.
- `result(runner)`: what later stages and the policies read (e.g. an actor's params).
- `report(cfg, runner [R], metrics [R], hyper [R]) -> (row fields, summary or None)`:
  host-side numbers of one chunk for metrics.jsonl (may run its own compiled calls);
  a summary is kept in evaluation.json under `summary_key`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np


@dataclasses.dataclass(frozen=True)
class Block:
    """`chunks` chunks of one stage with the same compiled function: learn=False is a
    warm-up; `level` selects the block's env params (a curriculum level, or None)."""

    learn: bool
    chunks: int
    level: int | None = None


# Every trained stage's key stream, in one table: a run's training key of stage NAME is
# fold_in(PRNGKey(seed), STREAMS[NAME]). Stages of the same name are the same training
# (shared between methods); a new trained stage takes the next free id here (a reused
# id would give two stages the same random numbers). tests/test_method_units.py checks it.
STREAMS = {"pursuit": 1, "disc": 2, "recovery": 3, "negative_reward": 4, "primal_dual": 5}


class Stage(Protocol):
    name: str  # metrics rows' "stage", the params key of its result
    stream: int  # key stream: STREAMS[name]
    keys: tuple[str, ...]  # config keys (top-level) its result depends on, with earlier stages'
    # dotted keys inside `keys`' tables that its result does not read, left out of its
    # identity (e.g. a baseline reads MSMAR's recovery table for its budget only)
    ignores: tuple[str, ...]
    reads: tuple[str, ...]  # earlier stages whose results it reads (frozen)
    summary_key: str | None  # where evaluation.json keeps its report's summary
    # dotted config keys (or whole tables) whose values reach the stage only through
    # `hyper(cfg)`: a sweep varies them per run inside one compiled call
    traced: tuple[str, ...]
    progress: tuple[str, ...]  # the row fields the progress line shows, beside env steps/s

    def static(self, cfg) -> tuple: ...  # static facts derived from traced keys (e.g. bc on)

    def blocks(self, cfg) -> list[Block]: ...
    def hyper(self, cfg) -> Any: ...
    def init(self, cfg, key, hyper) -> Any: ...
    def chunk(self, cfg, learn: bool) -> Callable: ...
    def env_params(self, cfg, level: int | None) -> Any: ...
    def env_steps(self, cfg) -> int: ...  # env steps of one chunk of one run (0: none)
    def result(self, runner) -> Any: ...
    def watched(self, runner) -> Any: ...  # what must stay finite (the NaN stop)
    def report(self, cfg, runner, metrics, hyper) -> tuple[dict, dict | None]: ...
    def memory(self, cfg, runs: int) -> int: ...  # bytes of its buffers for `runs` runs


@dataclasses.dataclass(frozen=True)
class Policy:
    """One way a method acts at evaluation: `act(cfg, params, hyper, obs [E, OBS], g [E])
    -> (action [E, 3], switched [E])` of one run (params {stage: result}); `record` is its
    name in evaluation records, `stages` the results it needs; `score(cfg, params, obs,
    g)`, for a switching policy, the statistic its threshold compares (drawn by render)."""

    record: str
    act: Callable
    stages: tuple[str, ...]
    score: Callable | None = None


@dataclasses.dataclass(frozen=True)
class Probe:
    """An extra evaluation of one policy in another scenario against each evader of
    `evaders(cfg)`, beside a scripted `reference(env_config, env_params, game_state)`
    on the same held-out keys (stream "probe"); kept under `key` in evaluation.json."""

    key: str
    policy: str
    scenario: str
    evaders: Callable
    reference: Callable
    label: str  # the policy's entry name
    reference_label: str  # the reference's entry name


def float32_values(x):
    """Traced float32 values as the shortest decimals that read back as them (-0.1, not
    -0.10000000149): one float when all are equal, else the list."""
    values = [float(str(np.float32(v))) for v in np.ravel(np.asarray(x))]
    return values[0] if len(set(values)) == 1 else values


@dataclasses.dataclass(frozen=True)
class Entry:
    """One row `msmar reproduce` trains for the paper's tables and figures: the method
    with config overrides `sets` (KEY=VALUE over the config file, e.g. "disc.n_heads=1";
    the declaring method's `method=NAME` is added), the `tables` it is a row of
    ("table1", "table2"), whether the figures need it (`figures`: Figure 2's episodes,
    `curves`: the ablation curves of Figures 3-4), and the paper's printed numbers per
    table (`paper`: {table: {metric: value}}; rates as fractions)."""

    name: str
    label: str
    sets: tuple[str, ...] = ()
    notes: str = ""
    tables: tuple[str, ...] = ()
    figures: bool = False
    curves: bool = False
    paper: dict = dataclasses.field(default_factory=dict)


@dataclasses.dataclass(frozen=True)
class Method:
    """A method: its config class, its stages in training order, the traced hyper
    values of its policies (`policy_hyper(cfg)`, e.g. the switch threshold), its
    policies (the evaluation reports each; `paired` = (a, b) adds paired differences a -
    b), `threshold` = (policy, hyper part, field): the traced threshold an epsilon sweep
    varies, and optional probes."""

    name: str
    config: type
    stages: tuple[Any, ...]
    policies: dict[str, Policy]
    policy_hyper: Callable
    paired: tuple[str, str] | None = None
    threshold: tuple[str, str, str] | None = None
    probes: tuple[Probe, ...] = ()
    migrate: Callable | None = None  # a config table of an earlier version -> today's
    policy_traced: tuple[str, ...] = ()  # the config keys `policy_hyper` reads (traced)
    # values the method fixes over a config file and its profile (before --set): a
    # method that is another's with some choices pinned (msmar_spec)
    overlay: dict | None = None
    check: Callable | None = None  # cfg -> None or ValueError: the method's own checks
    # cfg -> tuple[Entry, ...]: the rows this method gives `msmar reproduce`
    entries: Callable = lambda cfg: ()

    @property
    def main(self) -> str:
        """The policy a sweep scores: the first of `paired`, else the first policy."""
        return self.paired[0] if self.paired else next(iter(self.policies))

    @property
    def traced(self) -> tuple[str, ...]:
        """Every traced config key (or table) of the method: its stages' and policies'."""
        return tuple(k for s in self.stages for k in s.traced) + self.policy_traced

    def threshold_values(self, hyper):
        """The traced threshold of R runs' hyper pytree (`threshold`): one float when
        every run has the same, else the list by run; None for a method without one."""
        if self.threshold is None:
            return None
        _, part, field = self.threshold
        return float32_values(getattr(hyper[part], field))

    def stage(self, name: str):
        for s in self.stages:
            if s.name == name:
                return s
        raise KeyError(name)

    def hyper(self, cfg, upto: int | None = None) -> dict:
        """The traced values of one run: {stage name: values, **policy_hyper(cfg)}; with
        `upto`, of the stages up to that index only (a unit training a stage that several
        methods share)."""
        stages = self.stages if upto is None else self.stages[: upto + 1]
        return {**{s.name: s.hyper(cfg) for s in stages}, **self.policy_hyper(cfg)}
