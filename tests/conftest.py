import json
import pathlib

import pytest

GOLDEN = pathlib.Path(__file__).resolve().parents[2] / "shared" / "golden" / "cases.json"


@pytest.fixture(scope="session")
def golden():
    """The float64 golden cases of ../shared/golden/cases.json."""
    if not GOLDEN.exists():
        pytest.fail(f"golden cases not found at {GOLDEN}")
    return json.loads(GOLDEN.read_text())
