import atexit
import hashlib
import json
import os
import pathlib
import shutil
import tempfile

import pytest

# One XLA compilation cache for the whole test session: the xdist controller makes it
# before it starts its workers (they inherit the environment), every worker and every
# subprocess of a test (msmar train/sweep/reproduce, Ray's workers) reads and writes it,
# so a graph compiled by one of them is not compiled again by another. A cached
# executable is the compiled program itself: numbers are unchanged. A new folder per
# session (CI starts from nothing, and so does every local run).
if "MSMAR_TEST_XLA_CACHE" not in os.environ:
    os.environ["MSMAR_TEST_XLA_CACHE"] = tempfile.mkdtemp(prefix="msmar-test-xla-")
    atexit.register(shutil.rmtree, os.environ["MSMAR_TEST_XLA_CACHE"], True)
XLA_CACHE = {
    "JAX_COMPILATION_CACHE_DIR": os.environ["MSMAR_TEST_XLA_CACHE"],
    "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
    "JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES": "0",
}
os.environ.update(XLA_CACHE)
# One host device unless a test asks for more: msmar_jax's default (one per core) would
# compile every sharded program once per device in every test; the tests of the
# default (tests/test_train_cli.py, test_sweep_cli.py) set MSMAR_DEVICES themselves.
os.environ.setdefault("MSMAR_DEVICES", "1")

import msmar_jax  # noqa: E402,F401  (first: it pins XLA's machine-dependent settings)

HERE = pathlib.Path(__file__).resolve().parent
GOLDEN = HERE / "golden" / "cases.json"  # the repository's own cases (tests/golden/README.md)
EXTRA_GOLDEN = HERE.parents[1] / "shared" / "golden"  # optional: more cases where present


def golden_files() -> list[pathlib.Path]:
    """tests/golden/cases.json, then every other cases.json under ../shared/golden/ (if
    that folder exists beside the repository) whose content is not the same file."""
    files, seen = [GOLDEN], {hashlib.sha256(GOLDEN.read_bytes()).hexdigest()}
    if EXTRA_GOLDEN.is_dir():
        for f in sorted(EXTRA_GOLDEN.rglob("cases.json")):
            digest = hashlib.sha256(f.read_bytes()).hexdigest()
            if digest not in seen:
                files.append(f)
                seen.add(digest)
    return files


class Cases(dict):
    """One golden file's checks; a check the file does not hold skips its test."""

    def __missing__(self, key):
        pytest.skip(f"{self.source}: no {key!r} cases")


@pytest.fixture(scope="session", params=golden_files(), ids=lambda p: str(p.parent.name))
def golden(request):
    """The float64 golden cases: each test that takes them runs once per golden file."""
    cases = Cases(json.loads(request.param.read_text()))
    cases.source = request.param
    return cases


@pytest.fixture(scope="session")
def work(tmp_path_factory):
    """A folder with tiny.toml (test_train_cli.TINY) and the environment of the
    subprocesses (the session's XLA compilation cache, `XLA_CACHE`)."""
    from test_train_cli import TINY

    root = tmp_path_factory.mktemp("train_cli")
    (root / "tiny.toml").write_text(TINY)
    env = dict(os.environ)
    env.update(XLA_CACHE)
    return root, env


@pytest.fixture(scope="session")
def finished(work):
    """An uninterrupted tiny run (`msmar train tiny.toml`, 2 seeds)."""
    from test_train_cli import _train

    out = work[0] / "uninterrupted"
    proc = _train(work, out)
    _, stderr = proc.communicate(timeout=600)
    assert proc.returncode == 0, stderr
    return out


# expensive fixtures -> one xdist worker; make test's sweep shares the tiny run's worker,
# so the programs both compile (stages 1-2, stage 3 at 2 runs) come from the XLA cache
GROUPS = {"finished": "train", "swept": "train", "swept_2x2": "sweep"}


def pytest_collection_modifyitems(config, items):
    """Under `pytest -n 2 --dist loadgroup` (make test) the tests that use an expensive
    run fixture go to one worker, which builds it once; every other test is free to run
    on either worker."""
    for item in items:
        for fixture, group in GROUPS.items():
            if fixture in getattr(item, "fixturenames", ()):
                item.add_marker(pytest.mark.xdist_group(group))
                break
