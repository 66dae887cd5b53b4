"""Interruptions a user makes, with real signals and a real file-size limit on the tiny
`msmar train` run (issue 23): SIGTERM and SIGINT finish the running chunk, save a
checkpoint of it and exit 143 / 130 with one line saying how to resume; a checkpoint
that cannot be written ends the run with one line naming the path and the reason,
keeping the earlier checkpoints; each `--resume` then continues, and the run ends
bitwise the uninterrupted one (`finished`). All in make test-slow, beside the kill -9
tests; make test checks the parts cheaply (tests/test_interrupt_parts.py)."""

from __future__ import annotations

import json
import resource
import signal
import time

import pytest
from test_sweep_cli import (
    COSTS,
    _done,
    _sweep,
    _table,
    swept,  # noqa: F401  (the uninterrupted sweep, a fixture)
)
from test_train_cli import _assert_same_run, _finalised_steps, _train

# only stage ends and interruptions write checkpoints: the one an interruption writes
# is not one the run would have written anyway
SPARSE = ("--set", "checkpoint_every=100")
LIMIT = 40_000  # bytes per file: stage 1-2 checkpoints (<25 KB) fit, stage 3's (~70 KB) do not


def _n_rows(run_dir, since: float = 0.0) -> int:
    """Rows of metrics.jsonl, 0 while it was last written before `since` (a resumed run
    rewrites the stale file, which may hold more rows, at its first new row)."""
    f = run_dir / "metrics.jsonl"
    if not f.exists() or f.stat().st_mtime < since:
        return 0
    return len(f.read_text().splitlines())


def _signal_when(proc, run_dir, rows: int, signum, times: int = 1):
    start, deadline = time.time(), time.time() + 600
    while _n_rows(run_dir, start) < rows:
        assert proc.poll() is None, proc.communicate()[1][-3000:]
        assert time.time() < deadline
        time.sleep(0.02)
    for _ in range(times):
        proc.send_signal(signum)
        time.sleep(0.05)
    _, err = proc.communicate(timeout=600)
    return proc.returncode, err


def _one_line(err: str, needle: str) -> str:
    assert "Traceback" not in err, err[-3000:]
    lines = [line for line in err.splitlines() if needle in line]
    assert len(lines) == 1, err[-3000:]
    return lines[0]


def _limit_file_size():
    resource.setrlimit(resource.RLIMIT_FSIZE, (LIMIT, LIMIT))


@pytest.mark.slow  # about 3 minutes of tiny runs on make test's busiest worker; make test-slow
def test_sigterm_sigint_and_a_full_disk_lose_nothing_and_resume_bitwise(work, finished):
    out = work[0] / "signalled"
    # SIGTERM inside stage 1 (after its first chunk): a checkpoint of every finished chunk
    code, err = _signal_when(_train(work, out, *SPARSE), out, 1, signal.SIGTERM)
    assert code == 143
    line = _one_line(err, ": interrupted:")
    assert "msmar train: interrupted:" in line and "--resume" in line
    done = _n_rows(out)
    assert max(_finalised_steps(out / "checkpoints")) == done < 3  # mid-stage, none lost
    assert str(out / "checkpoints" / str(done)) in line

    # a file-size limit: the first stage-3 checkpoint cannot be written
    proc = _train(work, out, *SPARSE, "--resume", preexec_fn=_limit_file_size)
    _, err = proc.communicate(timeout=600)
    assert proc.returncode == 1
    line = _one_line(err, "train: error:")
    assert str(out / "checkpoints") in line and "File too large" in line, line
    steps = _finalised_steps(out / "checkpoints")
    assert steps and max(steps) >= 4  # the stage-1 and stage-2 ends are kept

    # SIGINT inside stage 3, resumed from the kept stage-2 checkpoint
    proc = _train(work, out, *SPARSE, "--resume")
    code, err = _signal_when(proc, out, 6, signal.SIGINT)
    assert code == 130
    assert "--resume" in _one_line(err, ": interrupted:")
    assert max(_finalised_steps(out / "checkpoints")) == _n_rows(out)

    proc = _train(work, out, *SPARSE, "--resume")
    _, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err[-3000:]
    _assert_same_run(out, finished)


@pytest.mark.slow  # two more tiny-run starts; make test-slow
def test_a_second_ctrl_c_stops_at_once(work, finished):
    out = work[0] / "twice"
    code, err = _signal_when(_train(work, out, *SPARSE), out, 1, signal.SIGINT, times=2)
    assert code == 130 and "again: stopping now" in err and "Traceback" not in err
    proc = _train(work, out, *SPARSE, "--resume")
    _, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err[-3000:]
    _assert_same_run(out, finished)


@pytest.mark.slow  # a whole sweep more; make test-slow
def test_a_sweep_stopped_by_sigterm_resumes_to_the_same_table(work, swept, tmp_path):  # noqa: F811
    out = tmp_path / "sweep_term"
    proc = _sweep(work, out, "--quiet", grid=COSTS)  # the grid of `swept`
    deadline = time.time() + 900
    while not list((out / "units").glob("train-disc-*/unit.json")):
        assert proc.poll() is None, proc.communicate()[1][-3000:]
        assert time.time() < deadline
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=600)
    assert proc.returncode == 143, err[-3000:]
    assert "--resume" in _one_line(err, ": interrupted:")
    assert not (out / "sweep.json").exists()
    _done(_sweep(work, out, "--resume", "--quiet", grid=COSTS))
    r = json.loads((out / "sweep.json").read_text())
    assert [u["stage"] for u in r["units"] if u["kind"] == "train"][0] == "recovery"  # no redo
    assert _table(out) == _table(swept)
