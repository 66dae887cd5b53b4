"""XLA:CPU settings that make a run's numbers the same on every x86-64 machine.

XLA:CPU by default generates code for the host's instruction set (AVX-512 where the CPU
has it), sends dots to YNNPACK / XNNPACK (whose kernels are chosen at run time from the
CPU's features and split over the host's threads), lets Eigen split a matmul's work over
as many threads as the process may use, and picks faster, platform-dependent forms of
some math functions. Each of these changes the last bits of a float32 result with the
machine, the bits grow over a training's updates, and a seed's outcome is chaotic in
them (docs/reliability.md). `PINNED` turns each off:

- `--xla_cpu_max_isa=AVX2`: code for AVX2 (with FMA), whatever newer the CPU has;
- `--xla_cpu_use_xnnpack=false` and `--xla_cpu_experimental_ynn_fusion_type=` (empty):
  dots and their fusions stay in XLA's own, ISA-pinned code;
- `--xla_cpu_multi_thread_eigen=false`: Eigen's FFT and convolution calls run on one
  thread (the thunk runtime's matmul ignores it: `PJRT_NPROC` below);
- `--xla_cpu_enable_platform_dependent_math=false`: the portable math functions;
- `PJRT_NPROC=2` (`POOL_THREADS`): XLA:CPU's thread pool has 2 threads on every machine
  and at 1 or 2 host devices, so Eigen splits a long matmul the same way everywhere (the
  pool would otherwise follow the cores and the devices).

One more choice follows the core count and has no flag: when XLA:CPU compiles, it splits
large loop fusions into as many parallel tasks as the compiling thread may use cores
(`ParallelTaskAssigner`, `outer_dimension_partitions`), and a split fusion's last bits
can differ from the whole one's (measured: the quick profile's stage 3 on 1 core vs 2).
`compile_on_one_core` therefore compiles every program with the process's threads held
to one core (restored right after), so every machine compiles the unsplit programs a
1-core machine does; programs still run on every core (the host devices, one per core).

`configure()` puts them in front of `XLA_FLAGS` (a flag the user sets there wins) when
`msmar_jax` is imported, before JAX starts its CPU backend. `MSMAR_XLA_PIN=0` leaves
XLA's defaults (faster on some machines, numbers then depend on the CPU and the core
count). Measured conditions and cost: docs/reliability.md.

Two more defaults that change no number (docs/performance.md):

- `MSMAR_DEVICES` host devices (a count up to the pool's size, `max_devices`, or `auto`;
  default one per core up to that size; it wins over a count in XLA_FLAGS, which
  otherwise stays): `msmar train`, `sweep` and `reproduce` shard their runs over every
  device (`--devices` chooses). Up to the pool's size the pool keeps its size, so a
  run's numbers are the same at any of those device counts;
- a persistent compilation cache (`MSMAR_XLA_CACHE`: a folder, default
  `$XDG_CACHE_HOME/msmar_jax/xla`; `0` for none; JAX_COMPILATION_CACHE_DIR wins), in which
  a single-device program's entry is keyed without its device (`_device_free_keys`), so
  the same program for host device 1 loads device 0's compile instead of compiling again.
"""

from __future__ import annotations

import contextlib
import functools
import importlib.abc
import importlib.util
import os
import pathlib
import sys
import tempfile
import threading

PINNED = (
    "--xla_cpu_max_isa=AVX2",
    "--xla_cpu_use_xnnpack=false",
    "--xla_cpu_experimental_ynn_fusion_type=",
    "--xla_cpu_multi_thread_eigen=false",
    "--xla_cpu_enable_platform_dependent_math=false",
)
PIN_VARIABLE = "MSMAR_XLA_PIN"
# The size of XLA:CPU's thread pool, fixed on every machine and at every device count.
# Eigen splits a matmul's blocks over that pool whatever --xla_cpu_multi_thread_eigen
# says, so a dot with a long contraction (k = 2048: 128 samples x 16 obstacle slots)
# sums in an order that follows the pool's size; PJRT's CPU client sizes the pool
# max(PJRT_NPROC, host devices), so a fixed PJRT_NPROC of at least the device count
# keeps the order whatever the cores or the devices (docs/reliability.md). Two threads:
# measured fastest of 1, 2 and 8 on 2 cores at 2 devices (8 threads oversubscribe them).
POOL_VARIABLE, POOL_THREADS = "PJRT_NPROC", "2"
DEVICE_FLAG = "--xla_force_host_platform_device_count"
DEVICES_VARIABLE = "MSMAR_DEVICES"
CACHE_VARIABLE = "MSMAR_XLA_CACHE"
JAX_CACHE_VARIABLE = "JAX_COMPILATION_CACHE_DIR"
OFF = ("0", "false", "no", "off")


def pinned(environ=None) -> bool:
    """Whether the pinned settings are asked for (the default; MSMAR_XLA_PIN=0: not)."""
    environ = os.environ if environ is None else environ
    return environ.get(PIN_VARIABLE, "1").strip().lower() not in OFF


def cores() -> int:
    """The cores this process may run on (its affinity mask where the OS has one)."""
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return max(1, os.cpu_count() or 1)


def max_devices(environ=None) -> int:
    """The most host devices whose numbers equal one device's: the thread pool's size
    (PJRT_NPROC, `POOL_THREADS` unless the user sets it); more would grow the pool."""
    environ = os.environ if environ is None else environ
    given = environ.get(POOL_VARIABLE, POOL_THREADS).strip()
    return int(given) if given.isdigit() and int(given) >= 1 else int(POOL_THREADS)


def default_devices(environ=None) -> int:
    """How many host devices msmar_jax asks XLA:CPU for: MSMAR_DEVICES (a count up to
    `max_devices`, or `auto`), else one per core the process may use, at most
    `max_devices` (up to it the numbers do not depend on the device count).
    ValueError (naming the variable) for anything else."""
    environ = os.environ if environ is None else environ
    most = max_devices(environ)
    given = environ.get(DEVICES_VARIABLE, "").strip()
    if not given or given.lower() == "auto":
        return min(cores(), most)
    if not given.isdigit() or not 1 <= int(given) <= most:
        pool = f"the XLA thread pool's size, {POOL_VARIABLE}"
        raise ValueError(f"{DEVICES_VARIABLE}={given!r}: must be a whole number from 1 to "
                         f"{most} ({pool}) or auto")  # fmt: skip
    return int(given)


def host_devices_in(flags: str) -> int | None:
    """The host device count an XLA_FLAGS value asks for (None: not set)."""
    for f in flags.split():
        if _flag_name(f) == DEVICE_FLAG and "=" in f:
            return int(f.split("=", 1)[1])
    return None


def with_host_devices(flags: str, n: int) -> str:
    """`flags` asking for n host devices (replacing a count it held)."""
    rest = [f for f in flags.split() if _flag_name(f) != DEVICE_FLAG]
    return " ".join([*rest, f"{DEVICE_FLAG}={n}"])


def host_devices(n: int, environ=None) -> bool:
    """Ask XLA:CPU for n host devices; False when JAX's backend already started with
    another count (XLA_FLAGS then no longer act)."""
    environ = os.environ if environ is None else environ
    flags = environ.get("XLA_FLAGS", "")
    if host_devices_in(flags) == n:
        return True
    if backend_started():
        return False
    environ["XLA_FLAGS"] = with_host_devices(flags, n)
    return True


def child_devices(env: dict, n: int) -> dict:
    """`env` (a child process's environment) asking for n host devices: MSMAR_DEVICES
    and the XLA flag both, so neither an inherited flag nor an inherited MSMAR_DEVICES
    decides."""
    env[DEVICES_VARIABLE] = str(n)
    env["XLA_FLAGS"] = with_host_devices(env.get("XLA_FLAGS", ""), n)
    return env


def cache_dir(environ=None) -> str | None:
    """The persistent compilation cache's folder (None: off)."""
    environ = os.environ if environ is None else environ
    if environ.get(JAX_CACHE_VARIABLE):
        return environ[JAX_CACHE_VARIABLE]
    given = environ.get(CACHE_VARIABLE, "").strip()
    if given.lower() in OFF:
        return None
    if given:
        return given
    base = environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "msmar_jax", "xla")


def _flag_name(flag: str) -> str:
    return flag.split("=", 1)[0]


def with_pinned(flags: str) -> str:
    """`flags` (an XLA_FLAGS value) with every pinned flag it does not set itself in front."""
    given = {_flag_name(f) for f in flags.split()}
    ours = [f for f in PINNED if _flag_name(f) not in given]
    return " ".join([*ours, *flags.split()])


def without_pinned(flags: str) -> str:
    """`flags` without the pinned flags (as a process under MSMAR_XLA_PIN=0 gets them)."""
    names = {_flag_name(f) for f in PINNED}
    return " ".join(f for f in flags.split() if _flag_name(f) not in names)


def environment(pin: bool, environ=None) -> dict:
    """A copy of the environment for a child process with the pinned settings on or off."""
    env = dict(os.environ if environ is None else environ)
    env[PIN_VARIABLE] = "1" if pin else "0"
    flags = env.get("XLA_FLAGS", "")
    env["XLA_FLAGS"] = with_pinned(flags) if pin else without_pinned(flags)
    if pin:
        env.setdefault(POOL_VARIABLE, POOL_THREADS)
    else:
        env.pop(POOL_VARIABLE, None)
    return env


def backend_started() -> bool:
    """Whether JAX has already created its backends (then XLA_FLAGS no longer act)."""
    xb = sys.modules.get("jax._src.xla_bridge")
    return bool(getattr(xb, "_backends", None))


def configure(environ=None) -> None:
    """Before JAX starts: MSMAR_DEVICES host devices, or one per core unless XLA_FLAGS
    asks for a count (a child process inherits this process's count: `child_devices`),
    the persistent compilation cache, and the pinned flags unless MSMAR_XLA_PIN=0
    (idempotent)."""
    environ = os.environ if environ is None else environ
    flags = environ.get("XLA_FLAGS", "")
    asked = environ.get(DEVICES_VARIABLE, "").strip()
    if (asked or host_devices_in(flags) is None) and not backend_started():
        try:
            n = default_devices(environ)
        except ValueError:  # the commands say so in one line (cli.use_devices)
            n = 1
        environ["XLA_FLAGS"] = with_host_devices(flags, n)
    where = cache_dir(environ)
    if where is not None:
        environ.setdefault(JAX_CACHE_VARIABLE, where)
        _device_free_keys()
    if not pinned(environ):
        return
    _hold_compiles_to_one_core()
    environ.setdefault(POOL_VARIABLE, POOL_THREADS)
    flags = environ.get("XLA_FLAGS", "")
    new = with_pinned(flags)
    if new == flags.strip() or new == flags:
        return
    if backend_started():
        print("msmar_jax: JAX started before msmar_jax was imported, so its pinned XLA "
              "settings do not act in this process (import msmar_jax first)",
              file=sys.stderr)  # fmt: skip
    environ["XLA_FLAGS"] = new


_COMPILER = "jax._src.compiler"
_LOCK = threading.Lock()


def _threads() -> list[int]:
    try:
        return [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        return []


def _set_affinity(tid: int, cpus) -> None:
    try:
        os.sched_setaffinity(tid, cpus)
    except OSError:  # the thread ended meanwhile
        pass


def _running_on() -> int | None:
    """The core the calling thread last ran on (/proc/thread-self/stat, field 39)."""
    try:
        with open("/proc/thread-self/stat") as f:
            return int(f.read().rsplit(")", 1)[1].split()[36])
    except (OSError, ValueError, IndexError):
        return None


CORE_LOCKS = "msmar-compile-core-{}.lock"  # one per core, held by a compile, in LOCK_DIR
LOCK_DIR = tempfile.gettempdir()


@contextlib.contextmanager
def _claimed_core(mine: set[int], here: int | None):
    """A core of `mine` that no other process of this machine is compiling on, as far as
    they say: the first of (the caller's current core, then the others) whose lock file
    (`CORE_LOCKS` in `LOCK_DIR`, flock) is free, held until the block ends; the current
    core when all are taken or a lock cannot be made. Two processes that compile at once would
    otherwise share a core whenever the OS had them on the same one when they started
    (each pinned there, so the OS can no longer move them): each compile at half speed
    while the other core idles."""
    import fcntl  # POSIX, as sched_setaffinity (the caller's condition)

    first = here if here in mine else min(mine)
    for core in [first, *sorted(mine - {first})]:
        path = os.path.join(LOCK_DIR, CORE_LOCKS.format(core))
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
        except OSError:
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            continue
        try:
            yield core
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)
            os.close(fd)
        return
    yield first


@contextlib.contextmanager
def compile_on_one_core():
    """Every thread of the process held to one of its cores while the block runs (an XLA
    compile: its parallel-task split then is the same on every machine), each thread's
    own cores restored after; threads started meanwhile get the caller's. The core is one
    that no other msmar_jax process is compiling on (`_claimed_core`), the caller's own
    where it can be, so processes that compile at once (test workers, Ray workers) keep
    to separate cores (which one changes no compiled program). Not on systems without
    sched_setaffinity (there: no change)."""
    if not hasattr(os, "sched_setaffinity"):
        yield
        return
    with _LOCK:
        mine = os.sched_getaffinity(0)
        with _claimed_core(mine, _running_on()) as core:
            before = {}
            for tid in _threads():
                try:
                    before[tid] = os.sched_getaffinity(tid)
                except OSError:
                    continue
                _set_affinity(tid, {core})
            try:
                yield
            finally:
                for tid in _threads():
                    _set_affinity(tid, before.get(tid, mine))


def _wrap_compiler(module) -> None:
    """JAX's one compile entry (`backend_compile_and_load`) under compile_on_one_core."""
    compile_fn = module.backend_compile_and_load
    if getattr(compile_fn, "_msmar_one_core", False):
        return

    @functools.wraps(compile_fn)
    def compile_one_core(*args, **kwargs):
        with compile_on_one_core():
            return compile_fn(*args, **kwargs)

    compile_one_core._msmar_one_core = True
    module.backend_compile_and_load = compile_one_core


class _AfterImport(importlib.abc.MetaPathFinder):
    """Patches one of JAX's modules as soon as JAX imports it (msmar_jax itself stays
    light to import: JAX is loaded only by what uses it)."""

    def __init__(self, name: str, patch):
        self.name, self.patch = name, patch

    def find_spec(self, name, path, target=None):
        if name != self.name:
            return None
        sys.meta_path.remove(self)
        spec = importlib.util.find_spec(name)
        run = spec.loader.exec_module

        def exec_module(module):
            run(module)
            self.patch(module)

        spec.loader.exec_module = exec_module
        return spec


def _after_import(name: str, patch) -> None:
    """`patch(module)` once the module is imported (now, if it is)."""
    if name in sys.modules:
        patch(sys.modules[name])
    elif not any(isinstance(f, _AfterImport) and f.name == name for f in sys.meta_path):
        sys.meta_path.insert(0, _AfterImport(name, patch))


def _hold_compiles_to_one_core() -> None:
    _after_import(_COMPILER, _wrap_compiler)


_CACHE_KEY = "jax._src.cache_key"


def _strip_single_device(module) -> None:
    """JAX keys a CPU program's cache entry with its device assignment (only a GPU's is
    stripped), so one program on host devices 0 and 1 compiled twice. A single-device
    program's code does not depend on which host device runs it (a device's buffers are
    plain host memory), so its key is made without the device: the second device loads
    the first's entry, JAX deserialising it with the caller's own device assignment
    (tests/test_xla_setup.py: bitwise the compiled one)."""
    hash_options = module._hash_serialized_compile_options
    if getattr(hash_options, "_msmar_device_free", False):
        return

    @functools.wraps(hash_options)
    def device_free(hash_obj, compile_options, strip_device_assignment=False):
        assignment = compile_options.device_assignment
        one = assignment is not None and (
            assignment.replica_count() * assignment.computation_count() == 1
        )
        return hash_options(hash_obj, compile_options,
                            strip_device_assignment=strip_device_assignment or one)  # fmt: skip

    device_free._msmar_device_free = True
    module._hash_serialized_compile_options = device_free


def _device_free_keys() -> None:
    _after_import(_CACHE_KEY, _strip_single_device)


def cpu_class(cpuinfo: str | None = None) -> str:
    """The class of x86-64 CPU a bitwise record holds for (docs/reliability.md 6.1):
    "avx512" where the CPU has AVX-512F, "avx2" where it has AVX2 and FMA only, else
    "other". The pinned settings generate the same AVX2 code on both, but the two
    classes measured so far (AMD EPYC with and without AVX-512) give other last bits from
    the first learning step, so a record names its class. From /proc/cpuinfo's flags
    ("other" where it cannot be read)."""
    if cpuinfo is None:
        try:
            cpuinfo = pathlib.Path("/proc/cpuinfo").read_text()
        except OSError:
            return "other"
    flags = next((line.split(":", 1)[1].split() for line in cpuinfo.splitlines()
                  if line.startswith("flags")), [])  # fmt: skip
    if "avx512f" in flags:
        return "avx512"
    return "avx2" if {"avx2", "fma"} <= set(flags) else "other"


def describe() -> dict:
    """What a record needs to say about the numbers' conditions."""
    import jax
    import jaxlib

    return {
        "xla_pinned": pinned(),
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "jax": jax.__version__,
        "jaxlib": jaxlib.__version__,
        "cpu_class": cpu_class(),
    }
