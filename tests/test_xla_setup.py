"""The pinned XLA:CPU settings (msmar_jax.xla_setup): the flags and the pool size a child
process gets, the compile held to one core, and the case that made both necessary: a dot
with a long contraction, bitwise the same on 1 core as on 2 and on 1 host device as on 2."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from msmar_jax import xla_setup

# m x k x n with k = 2048 (the recovery critic's 128 samples x 16 obstacle slots): Eigen
# splits its blocks over the thread pool, so the sums' order followed the pool's size
DOT = """
import sys
import msmar_jax, jax, jax.numpy as jnp, numpy as np
a, b = (jax.random.normal(k, s) for k, s in
        zip(jax.random.split(jax.random.PRNGKey(0)), [(64, 2048), (2048, 64)]))
np.save(sys.argv[1], np.asarray(jax.jit(jnp.dot)(a, b)))
"""


def test_a_child_gets_the_pinned_flags_and_the_fixed_pool_size_or_neither():
    env = {"XLA_FLAGS": "--xla_cpu_max_isa=SSE4_2 --xla_force_host_platform_device_count=2"}
    on = xla_setup.environment(True, env)
    assert on["PJRT_NPROC"] == "2" and on["MSMAR_XLA_PIN"] == "1"
    flags = on["XLA_FLAGS"].split()
    assert "--xla_cpu_max_isa=SSE4_2" in flags and "--xla_cpu_max_isa=AVX2" not in flags
    assert set(xla_setup.PINNED) - {"--xla_cpu_max_isa=AVX2"} <= set(flags)
    off = xla_setup.environment(False, on)
    assert "PJRT_NPROC" not in off and off["MSMAR_XLA_PIN"] == "0"
    assert off["XLA_FLAGS"].split() == ["--xla_force_host_platform_device_count=2"]
    assert xla_setup.environment(True, {"PJRT_NPROC": "4"})["PJRT_NPROC"] == "4"  # the user's


def test_this_process_compiles_unsplit_programs_and_gives_the_cores_back():
    """A large elementwise program compiles without parallel-task partitions (what a
    1-core machine compiles), and every thread keeps its cores after the compile."""
    before = os.sched_getaffinity(0)
    x = jnp.ones((4096, 512))
    text = jax.jit(lambda v: jnp.tanh(v) * 2 + jnp.exp(v)).lower(x).compile().as_text()
    assert "outer_dimension_partitions" not in text
    assert os.sched_getaffinity(0) == before
    with xla_setup.compile_on_one_core():
        held = os.sched_getaffinity(0)
        assert len(held) == 1 and held <= before
    assert os.sched_getaffinity(0) == before


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity") or xla_setup.cores() < 2,
                    reason="needs 2 cores and sched_setaffinity")  # fmt: skip
def test_a_compile_takes_a_core_no_other_compile_holds(tmp_path, monkeypatch):
    # the oracle: the lock files themselves (another process's compile holds its core's),
    # in a folder of this test's own (the suite's other processes lock the shared one)
    import fcntl

    monkeypatch.setattr(xla_setup, "LOCK_DIR", str(tmp_path))
    mine = os.sched_getaffinity(0)
    with xla_setup.compile_on_one_core():
        (free,) = os.sched_getaffinity(0)
    held = []
    for core in [free, *sorted(mine - {free})]:
        fd = os.open(tmp_path / xla_setup.CORE_LOCKS.format(core), os.O_RDWR | os.O_CREAT)
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # as a compile elsewhere would
        held.append(fd)
        with xla_setup.compile_on_one_core():
            (got,) = os.sched_getaffinity(0)
        if len(held) < len(mine):  # a free core is left: never one that is held
            assert got in mine and got not in [free, *sorted(mine - {free})][: len(held)]
        else:  # every core held elsewhere: the caller's own (no lock, no wait)
            assert got in mine
    for fd in held:
        os.close(fd)
    assert os.sched_getaffinity(0) == mine


@pytest.mark.skipif(shutil.which("taskset") is None or len(os.sched_getaffinity(0)) < 2,
                    reason="needs taskset and 2 cores")  # fmt: skip
def test_a_long_dot_is_bitwise_the_same_on_one_core_as_on_all(tmp_path):
    env = xla_setup.environment(True)
    outs = []
    for cpus in (None, str(min(os.sched_getaffinity(0)))):
        out = tmp_path / f"dot_{cpus}.npy"
        cmd = [sys.executable, "-c", DOT, str(out)]
        subprocess.run(cmd if cpus is None else ["taskset", "-c", cpus, *cmd], env=env,
                       check=True, timeout=120)  # fmt: skip
        outs.append(np.load(out))
    np.testing.assert_array_equal(outs[0], outs[1])


def test_a_long_dot_is_bitwise_the_same_on_one_host_device_as_on_two(tmp_path):
    """PJRT's CPU client sizes its thread pool max(PJRT_NPROC, host devices) and Eigen
    splits this dot over the pool: with one pool thread the two answers differ in their
    last bits; with the fixed pool (2 threads) they do not."""
    outs = []
    for devices in (1, 2):
        env = xla_setup.child_devices(xla_setup.environment(True), devices)
        out = tmp_path / f"dot_{devices}.npy"
        subprocess.run([sys.executable, "-c", DOT, str(out)], env=env, check=True, timeout=120)
        outs.append(np.load(out))
    np.testing.assert_array_equal(outs[0], outs[1])


def test_one_host_device_per_core_up_to_the_pool_and_a_given_count_is_replaced():
    assert xla_setup.cores() == len(os.sched_getaffinity(0))
    one_per_core = min(xla_setup.cores(), 2)
    assert xla_setup.max_devices({}) == 2 and xla_setup.max_devices({"PJRT_NPROC": "4"}) == 4
    assert xla_setup.default_devices({}) == one_per_core
    assert xla_setup.default_devices({"MSMAR_DEVICES": "auto"}) == one_per_core
    assert xla_setup.default_devices({"MSMAR_DEVICES": " 2 "}) == 2
    assert xla_setup.default_devices({"MSMAR_DEVICES": "3", "PJRT_NPROC": "4"}) == 3
    for bad in ("0", "two", "-1", "1.5", "3"):
        with pytest.raises(ValueError, match=f"MSMAR_DEVICES={bad!r}: must be a whole number"):
            xla_setup.default_devices({"MSMAR_DEVICES": bad})
    flags = "--xla_cpu_max_isa=AVX2 --xla_force_host_platform_device_count=2"
    assert xla_setup.host_devices_in(flags) == 2 and xla_setup.host_devices_in("") is None
    assert xla_setup.with_host_devices(flags, 4).split() == [
        "--xla_cpu_max_isa=AVX2", "--xla_force_host_platform_device_count=4"]  # fmt: skip
    env = {"XLA_FLAGS": flags}  # this process's backend has started: no change
    assert not xla_setup.host_devices(4, env) and env["XLA_FLAGS"] == flags
    assert xla_setup.host_devices(2, env)
    child = xla_setup.child_devices({"MSMAR_DEVICES": "1", "XLA_FLAGS": flags}, 3)
    assert child["MSMAR_DEVICES"] == "3" and xla_setup.host_devices_in(child["XLA_FLAGS"]) == 3


def test_a_bad_msmar_devices_or_more_devices_than_the_pool_is_one_line_and_exit_2(tmp_path):
    env = {**os.environ, "MSMAR_DEVICES": "two"}
    done = subprocess.run([sys.executable, "-m", "msmar_jax", "train", "--seeds", "1", "--out",
                           str(tmp_path / "run")], env=env, capture_output=True, text=True,
                          timeout=120)  # fmt: skip
    assert done.returncode == 2
    assert done.stderr.strip() == (
        "msmar train: error: MSMAR_DEVICES='two': must be a whole number from 1 to 2 (the XLA "
        "thread pool's size, PJRT_NPROC) or auto"
    )
    env = {k: v for k, v in os.environ.items() if k != "MSMAR_DEVICES"}
    env["XLA_FLAGS"] = "--xla_force_host_platform_device_count=3"  # a count that stays
    done = subprocess.run([sys.executable, "-m", "msmar_jax", "train", "--seeds", "1", "--out",
                           str(tmp_path / "run")], env=env, capture_output=True, text=True,
                          timeout=120)  # fmt: skip
    assert done.returncode == 2 and not (tmp_path / "run").exists()
    assert done.stderr.strip() == (
        "msmar train: error: JAX has 3 host devices: at most 2, the XLA thread pool's size "
        "(PJRT_NPROC), keep a run's numbers (more grow the pool); set MSMAR_DEVICES=1..2"
    )


def test_the_compilation_cache_folder_and_how_to_turn_it_off():
    home = os.path.expanduser("~")
    assert xla_setup.cache_dir({}) == os.path.join(home, ".cache", "msmar_jax", "xla")
    assert xla_setup.cache_dir({"XDG_CACHE_HOME": "/c"}) == "/c/msmar_jax/xla"
    assert xla_setup.cache_dir({"MSMAR_XLA_CACHE": "/mine"}) == "/mine"
    assert xla_setup.cache_dir({"MSMAR_XLA_CACHE": "off"}) is None
    both = {"MSMAR_XLA_CACHE": "0", "JAX_COMPILATION_CACHE_DIR": "/jax"}
    assert xla_setup.cache_dir(both) == "/jax"  # JAX's own variable wins


# one program on host devices 0 and 1 of a fresh process with a fresh cache: the second
# device's compile is a cache hit and its numbers are bitwise the first's
TWO_DEVICES = """
import sys
import msmar_jax, jax, jax.numpy as jnp, numpy as np
from jax._src import monitoring
events = []
monitoring.register_event_listener(lambda e, **k: events.append(e))
def f(x):
    return jax.lax.fori_loop(0, 50, lambda i, c: jnp.tanh(c @ c.T @ c) * 0.5, x)
x = jnp.linspace(0.0, 0.01, 128 * 128).reshape(128, 128)
d0, d1 = jax.devices()[:2]
outs = [jax.jit(f).lower(jax.device_put(x, d)).compile()(jax.device_put(x, d)) for d in (d0, d1)]
assert outs[1].devices() == {d1}
np.testing.assert_array_equal(np.asarray(outs[0]), np.asarray(outs[1]))
hits = sum(e == "/jax/compilation_cache/cache_hits" for e in events)
misses = sum(e == "/jax/compilation_cache/cache_misses" for e in events)
print(len(jax.devices()), hits, misses)
"""


def test_host_device_1_loads_device_0s_compile_from_the_cache(tmp_path):
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_")}
    env.update({"MSMAR_DEVICES": "2", "MSMAR_XLA_CACHE": str(tmp_path / "cache"),
                "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
                "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0"})  # fmt: skip
    # this process's XLA_FLAGS ask for 1 host device (conftest: MSMAR_DEVICES=1); the
    # child's MSMAR_DEVICES=2 wins over that inherited count
    assert xla_setup.host_devices_in(env["XLA_FLAGS"]) == 1
    done = subprocess.run([sys.executable, "-c", TWO_DEVICES], env=env, capture_output=True,
                          text=True, timeout=120)  # fmt: skip
    assert done.returncode == 0, done.stderr
    devices, hits, misses = map(int, done.stdout.split())
    assert devices == 2 and hits == 1 and misses >= 1  # the misses: f and the inputs' ops
