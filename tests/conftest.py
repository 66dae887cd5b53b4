import atexit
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

GOLDEN = pathlib.Path(__file__).resolve().parents[2] / "shared" / "golden" / "cases.json"


@pytest.fixture(scope="session")
def golden():
    """The float64 golden cases of ../shared/golden/cases.json."""
    if not GOLDEN.exists():
        pytest.fail(f"golden cases not found at {GOLDEN}")
    return json.loads(GOLDEN.read_text())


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


GROUPS = {"finished": "train", "swept": "sweep"}  # expensive fixtures -> one xdist worker


def pytest_collection_modifyitems(config, items):
    """Under `pytest -n 2 --dist loadgroup` (make test) the tests that use an expensive
    run fixture go to one worker, which builds it once; every other test is free to run
    on either worker."""
    for item in items:
        for fixture, group in GROUPS.items():
            if fixture in getattr(item, "fixturenames", ()):
                item.add_marker(pytest.mark.xdist_group(group))
                break
