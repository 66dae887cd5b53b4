"""`msmar sweep` end to end on the tiny config. make test: a grid over the static
`recovery.cost` (g, g_clamped) x 2 seeds = 4 runs: stages 1-2 trained once per seed and
shared, stage 3 in two static groups of 2 runs (the g group compiles the programs of
`msmar train`'s tiny run, which shares this worker and the session's XLA cache). make
test-slow: a 2 x 2 grid (switch.epsilon x recovery.bc_weight) x 2 seeds = 8 runs, stage 3
in two static groups (bc on / off) of 4 runs each; the same table comes back after kill
-9 and --resume, and the same rows from 2 devices with the memory planner cutting the
groups and from the Ray engine with a worker killed mid-task (on the bc-off half of the
grid). That a sweep's run equals `msmar train`'s bitwise is in test_train_cli, beside
its tiny run."""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
import time

import hypothesis.strategies as st
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from test_train_cli import TINY

from msmar_jax import cli, methods, xla_setup
from msmar_jax.runs import config, memory, run_io, sweep

METHOD = methods.get("msmar")
GRID = ["--grid", "switch.epsilon=-0.1,0.0", "--grid", "recovery.bc_weight=0,0.4", "--seeds", "2"]
COSTS = ["--grid", "recovery.cost=g,g_clamped", "--seeds", "2"]


def _sweep(work, out, *extra, env=None, grid=GRID):
    root, base_env = work
    cmd = [sys.executable, "-m", "msmar_jax", "sweep", str(root / "tiny.toml"), *grid,
           "--out", str(out), *extra]  # fmt: skip
    return subprocess.Popen(cmd, env={**base_env, **(env or {})}, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)  # fmt: skip


def _done(proc, timeout=900):
    stdout, stderr = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, stderr[-3000:]
    return stdout, stderr


@pytest.fixture(scope="module")
def swept(work):
    """The make-test sweep: recovery.cost = g, g_clamped x 2 seeds."""
    out = work[0] / "sweep_costs"
    _done(_sweep(work, out, "--quiet", grid=COSTS))
    return out


@pytest.fixture(scope="module")
def swept_2x2(work):
    """The slow tests' sweep: `GRID` (switch.epsilon x recovery.bc_weight x 2 seeds)."""
    out = work[0] / "sweep"
    _done(_sweep(work, out, "--quiet"))
    return out


def _table(out) -> dict:
    """sweep.json without what depends on the invocation (units' timings, wall time)."""
    r = json.loads((out / "sweep.json").read_text())
    return {k: v for k, v in r.items() if k not in ("units", "wall_s", "devices")}


def test_stages_are_shared_and_grouped_and_the_files_are_written(swept):
    r = json.loads((swept / "sweep.json").read_text())
    assert r["stages"] == {
        "pursuit": {"runs": 4, "trainings": 2, "shared": True},
        "disc": {"runs": 4, "trainings": 2, "shared": True},
        "recovery": {"runs": 4, "trainings": 4, "shared": False},
    }
    train = [(u["stage"], u["runs"]) for u in r["units"] if u["kind"] == "train"]
    assert train == [("pursuit", 2), ("disc", 2), ("recovery", 2), ("recovery", 2)]
    assert all(u["compile_s"] > 0 for u in r["units"] if u["kind"] == "train")
    assert sorted(p["label"] for p in r["points"]) == ["recovery.cost=g", "recovery.cost=g_clamped"]
    assert len(r["points"]) == 2 and sum(p["best"] for p in r["points"]) == 1
    means = [p["metrics"]["reach_avoid_rate"]["mean"] for p in r["points"]]
    assert means == sorted(means, reverse=True)
    for p in r["points"]:
        assert len(p["per_seed"]) == 2
        for name, m in p["metrics"].items():
            if name != "success_time_s":
                assert 0.0 <= m["ci95"][0] <= m["mean"] <= m["ci95"][1] <= 1.0, (name, m)
                per = np.mean([s[name] for s in p["per_seed"]])
                assert m["mean"] == pytest.approx(per)
    best = next(p for p in r["points"] if p["best"])
    assert r["best"]["index"] == best["index"] and len(r["best"]["test"]["per_seed"]) == 2
    assert r["best"]["test"]["per_seed"] != best["per_seed"]  # other keys: test, not validation
    for name in ("sweep.md", "sweep.csv", "sweep.png"):
        assert (swept / name).stat().st_size > 0
    assert len((swept / "sweep.csv").read_text().splitlines()) == 3


def _metrics_rows(out, stage: str) -> int:
    n = 0
    for d in (out / "units").glob(f"train-{stage}-*"):
        f = d / "metrics.jsonl"
        if f.exists():
            n += len(f.read_text().splitlines())
    return n


def _wait_for(proc, what, deadline=600):
    end = time.time() + deadline
    while not what():
        assert proc.poll() is None, proc.communicate()[1][-3000:]
        assert time.time() < end
        time.sleep(0.05)


@pytest.mark.slow  # about 160 s; make test-slow (the Ray test below resumes a killed unit too)
def test_kill_9_then_resume_gives_the_same_table_and_damage_is_named(work, swept_2x2, tmp_path):
    out = work[0] / "sweep_killed"
    proc = _sweep(work, out, "--quiet")
    _wait_for(proc, lambda: _metrics_rows(out, "recovery") >= 2)  # inside stage 3
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (out / "sweep.json").exists()
    # a copy whose unfinished unit's checkpoints are all damaged: exit 1 naming them
    broken = tmp_path / "broken"
    shutil.copytree(out, broken, ignore=shutil.ignore_patterns(".lock"))
    unit = next(d for d in (broken / "units").glob("train-recovery-*")
                if not (d / "unit.json").exists())  # fmt: skip
    for f in (unit / "checkpoints").rglob("*"):
        if f.is_file() and f.stat().st_size > 64:
            f.write_bytes(b"\0" * f.stat().st_size)
    bad = _sweep(work, broken, "--quiet", "--resume")
    _, err = bad.communicate(timeout=600)
    assert bad.returncode == 1 and "Traceback" not in err
    assert str(unit / "checkpoints") in err and "no intact checkpoint" in err
    # the real resume: finished units are not run again, the table is the uninterrupted one
    _, err = _done(_sweep(work, out, "--resume"))
    r = json.loads((out / "sweep.json").read_text())
    assert [u["stage"] for u in r["units"] if u["kind"] == "train"] in (
        ["recovery"], ["recovery", "recovery"])  # fmt: skip
    assert any(u["resumed"] for u in r["units"])
    assert _table(out) == _table(swept_2x2)


@pytest.mark.slow  # about 290 s of 2-device compiles; make test-slow
def test_two_devices_with_groups_cut_by_memory_give_the_same_rows(work, swept_2x2):
    """MSMAR_DEVICES gives 2 host devices; --max-memory lets only 2 recovery runs in a unit,
    so the bc-off group of 4 runs (2 points x 2 seeds) is cut in 2 slices of 2, each
    sharded 1 run per device (the other stages cut as far as the same limit says). Each
    point's row is bitwise the one-device sweep's."""
    cfg = config.load(work[0] / "tiny.toml")
    params = memory.tree_bytes(run_io.abstract_params(cfg)) // cfg.seeds
    per_run = {s.name: s.memory(cfg, 1) + params for s in METHOD.stages}
    # every stage's run fits (2% above the largest: --max-memory is given in GB, rounded)
    limit = max(2.5 * per_run["recovery"], 1.02 * max(per_run.values()))
    assert 2 * per_run["recovery"] <= limit < 3 * per_run["recovery"]
    out = work[0] / "sweep_2dev"
    root, base_env = work
    cmd = [
        sys.executable,
        "-m",
        "msmar_jax",
        "sweep",
        str(root / "tiny.toml"),
        "--grid",
        "switch.epsilon=-0.1,0.0",
        "--grid",
        "recovery.bc_weight=0",
        "--seeds",
        "2",
        "--out",
        str(out),
        "--quiet",
        "--devices",
        "2",
        "--max-memory",
        f"{limit / 2**30:.9f}",
    ]
    env = xla_setup.child_devices(dict(base_env), 2)
    _done(subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
    r = json.loads((out / "sweep.json").read_text())
    want = [(s, k) for s, n in (("pursuit", 2), ("disc", 2), ("recovery", 4))
            for k in sweep.memory_slices(n, per_run[s], limit, 2, s)]  # fmt: skip
    assert ("recovery", 2) in want and ("recovery", 4) not in want
    assert [(u["stage"], u["runs"]) for u in r["units"] if u["kind"] == "train"] == want
    assert r["devices"] == 2
    _same_points(out, swept_2x2)


def _same_points(out, swept) -> None:
    """Each point of the sweep in `out` has the one-device local sweep's rows bitwise."""
    one = {p["label"]: p for p in json.loads((swept / "sweep.json").read_text())["points"]}
    r = json.loads((out / "sweep.json").read_text())
    assert len(r["points"]) == 2
    for p in r["points"]:
        assert p["metrics"] == one[p["label"]]["metrics"]
        assert p["per_seed"] == one[p["label"]]["per_seed"]


@pytest.mark.slow  # Ray start-up and a killed worker: about 130 s; make test-slow
def test_ray_engine_retries_a_killed_worker_and_gives_the_same_rows(work, swept_2x2):
    """The bc-off half of the grid (2 points x 2 seeds) through a local Ray cluster; a
    worker killed inside stage 3: the unit is retried, resumes its checkpoint, and every
    point's rows are the local sweep's bitwise (runs_axis map: a run's numbers do not
    depend on the other runs of its group)."""
    out = work[0] / "sweep_ray"
    root, base_env = work
    cmd = [sys.executable, "-m", "msmar_jax", "sweep", str(root / "tiny.toml"), "--grid",
           "switch.epsilon=-0.1,0.0", "--grid", "recovery.bc_weight=0", "--seeds", "2",
           "--out", str(out), "--quiet", "--engine", "ray"]  # fmt: skip
    proc = subprocess.Popen(cmd, env=base_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)  # fmt: skip
    _wait_for(proc, lambda: _metrics_rows(out, "recovery") >= 2)
    killed = subprocess.run(["pkill", "-9", "-f", "ray::_ray_unit"], capture_output=True)
    assert killed.returncode == 0  # a worker was running a unit and is gone
    _done(proc)
    r = json.loads((out / "sweep.json").read_text())
    assert any(u["resumed"] for u in r["units"])  # the retried unit resumed its checkpoint
    _same_points(out, swept_2x2)


def test_a_run_that_cannot_fit_is_refused_in_one_line(work, tmp_path, capsys):
    argv = ["sweep", str(work[0] / "tiny.toml"), *GRID, "--out", str(tmp_path / "s"),
            "--max-memory", "0.0001", "--quiet"]  # fmt: skip
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "stage pursuit: one run needs" in err and "--max-memory" in err


# ------------------------------------------------------------ hostile input


VALUE = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr), st.integers(-10**30, 10**30).map(str),
    st.text(max_size=12), st.sampled_from(["[16]", "[0]", "true", '"attention"', "{a = 1}",
                                           "[[[[1]]]]", "none", "-0.5"]),
)  # fmt: skip
KEY = st.one_of(
    st.sampled_from(["switch.epsilon", "recovery.bc_weight", "disc.lr", "disc.n_heads",
                     "recovery.ddpg.encoder", "pursuit.actor_hidden", "levels", "seeds",
                     "recovery", "bogus.key", "disc.lrr"]),
    st.text(max_size=10),
)  # fmt: skip


@settings(max_examples=20, deadline=None, suppress_health_check=list(HealthCheck))
@given(
    grids=st.lists(st.tuples(KEY, st.lists(VALUE, min_size=1, max_size=3)), max_size=2),
    spaces=st.lists(st.tuples(KEY, st.sampled_from(["log", "lin", "choice", "exp"]),
                              VALUE, VALUE), max_size=2),
    n_random=st.integers(0, 3),
    sets=st.lists(st.tuples(KEY, VALUE), max_size=2),
    toml=st.one_of(st.just(TINY), st.text(max_size=40), st.just(TINY + "\n[disc]\nlr = 5\n")),
)  # fmt: skip
def test_random_arguments_and_files_exit_0_or_2_in_one_line(
    tmp_path_factory, capsys, grids, spaces, n_random, sets, toml
):
    """Whatever the --grid / --space / --set values and the TOML file, the CLI answers
    with exit 2 and one line (a config error, or the planner refusing the tiny memory
    limit that keeps this test from training), never a traceback."""
    root = tmp_path_factory.mktemp("fuzz")
    (root / "c.toml").write_text(toml)
    argv = ["sweep", str(root / "c.toml"), "--out", str(root / "out"), "--max-memory", "1e-9",
            "--quiet"]  # fmt: skip
    for k, vals in grids:
        argv += ["--grid", f"{k}={','.join(vals)}"]
    for k, kind, a, b in spaces:
        argv += ["--space", f"{k}={kind}:{a}:{b}"]
    if n_random:
        argv += ["--random", str(n_random)]
    for k, v in sets:
        argv += ["--set", f"{k}={v}"]
    capsys.readouterr()
    try:
        code = cli.main(argv)
    except SystemExit as exc:  # argparse's usage errors
        code = exc.code
    err = capsys.readouterr().err
    assert code in (0, 2), err
    assert "Traceback" not in err
    if code == 2:
        assert len(err.strip().splitlines()) == 1, err
