"""The parts of docs/reliability.md 6.2-6.3 that make test checks cheaply, with real
signals and a real file-size limit (the whole `msmar train` interrupted and resumed
bitwise is tests/test_interrupts.py, in make test-slow beside the kill -9 tests):
a first SIGINT / SIGTERM only asks the job to stop (status 130 / 143), a second one
ends the process at once, the handlers go back when the job ends, and a checkpoint that
cannot be written is one line naming the path and the operating system's reason."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading

import pytest

from msmar_jax.runs import interrupt


@pytest.mark.parametrize(("signum", "status"), [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_first_signal_asks_to_stop_and_the_handlers_go_back(signum, status, capsys):
    if threading.current_thread() is not threading.main_thread():
        pytest.skip("signal handlers exist in the main thread only")
    before = signal.getsignal(signum)
    with interrupt.catch():
        assert interrupt.requested() is None
        interrupt.check("nothing asked yet")  # no stop asked: returns
        os.kill(os.getpid(), signum)  # delivered to the main thread's handler
        assert interrupt.requested() == signum
        with pytest.raises(interrupt.Interrupted) as info:
            interrupt.check("saved")
        assert info.value.status == status and str(info.value) == "saved"
    assert signal.getsignal(signum) is before and interrupt.requested() is None
    assert "received: finishing the running chunk" in capsys.readouterr().err


def _python(code: str, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True,
                          text=True, timeout=300, **kw)  # fmt: skip


def test_a_second_signal_ends_the_process_at_once():
    proc = _python("""
        import os, signal, time
        from msmar_jax.runs import interrupt
        with interrupt.catch():
            os.kill(os.getpid(), signal.SIGINT)
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(30)
        print("not reached")
    """)
    assert proc.returncode == 130 and "not reached" not in proc.stdout
    assert "SIGINT again: stopping now" in proc.stderr


def test_a_checkpoint_past_a_file_size_limit_is_one_line_and_keeps_the_earlier(tmp_path):
    """A real RLIMIT_FSIZE: the first (small) checkpoint fits, the second's arrays do not;
    the error names the checkpoint and says "File too large", with no traceback printed
    by orbax or tensorstore, and the first checkpoint is still intact."""
    proc = _python(f"""
        import resource, signal, pathlib
        import numpy as np
        from msmar_jax.runs import integrity
        from msmar_jax.runs.checkpoint import Checkpoints, TrainingFailure, checkpoint_steps
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # as msmar's command line does
        resource.setrlimit(resource.RLIMIT_FSIZE, (200_000, 200_000))
        ck = Checkpoints(pathlib.Path({str(tmp_path)!r}), keep=[1])
        mngr = ck.manager()
        ck.save(mngr, 1, {{"w": np.zeros(1000, np.float32)}}, {{"done": 1}})
        try:
            ck.save(mngr, 2, {{"w": np.random.rand(400_000).astype(np.float32)}}, {{"done": 2}})
        except TrainingFailure as exc:
            print("FAILURE", exc)
        print("STEPS", checkpoint_steps(ck.dir), integrity.problem(ck.dir / "1"))
    """)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr, proc.stderr[-3000:]
    failure = next(line for line in proc.stdout.splitlines() if line.startswith("FAILURE"))
    assert f"cannot write the checkpoint {tmp_path / 'checkpoints' / '2'}" in failure
    assert "File too large" in failure and "--resume continues from the newest" in failure
    assert "STEPS [1] None" in proc.stdout, proc.stdout  # 2 is no step; 1 is intact


def test_a_checkpoint_written_on_two_devices_is_read_on_one(tmp_path):
    """A state sharded over 2 host devices, saved, then read in a 1-device process
    against a target without a sharding (what a resume on another device count asks):
    the values come back exactly (orbax alone refuses the other topology)."""
    save = _python(
        f"""
        import msmar_jax, jax, numpy as np, pathlib
        from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
        from msmar_jax.runs.checkpoint import Checkpoints
        assert len(jax.devices()) == 2
        mesh = Mesh(np.array(jax.devices()), ("runs",))
        w = jax.device_put(np.arange(12, dtype=np.float32).reshape(4, 3),
                           NamedSharding(mesh, P("runs")))
        ck = Checkpoints(pathlib.Path({str(tmp_path)!r}), keep=[1])
        ck.save(ck.manager(), 1, {{"w": w}}, {{"done": 1}})
    """,
        env={**os.environ, "MSMAR_DEVICES": "2"},
    )
    assert save.returncode == 0, save.stderr[-3000:]
    read = _python(
        f"""
        import msmar_jax, jax, numpy as np, pathlib
        from msmar_jax.runs.checkpoint import Checkpoints
        assert len(jax.devices()) == 1
        ck = Checkpoints(pathlib.Path({str(tmp_path)!r}), keep=[1])
        target = {{"w": jax.ShapeDtypeStruct((4, 3), np.float32)}}
        print("W", np.asarray(ck.read_state(ck.manager(), 1, target)["w"]).ravel().tolist())
    """,
        env={**os.environ, "MSMAR_DEVICES": "1"},
    )
    assert read.returncode == 0, read.stderr[-3000:]
    assert f"W {[float(i) for i in range(12)]}" in read.stdout, read.stdout
