from pathlib import Path

import pytest

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
MIDDLEBURY = SHARED / "data" / "middlebury-v2"


@pytest.fixture(scope="session")
def middlebury_root() -> Path:
    if not (MIDDLEBURY / "cones" / "imL.png").is_file():
        pytest.fail(f"Middlebury data not found at {MIDDLEBURY}: ../shared must sit beside the clone")
    return MIDDLEBURY
