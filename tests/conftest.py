from pathlib import Path

import pytest

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
MIDDLEBURY = SHARED / "data" / "middlebury-v2"


@pytest.fixture(scope="session")
def middlebury_root() -> Path:
    if not (MIDDLEBURY / "cones" / "imL.png").is_file():
        pytest.fail(f"Middlebury data not found at {MIDDLEBURY}: ../shared must sit beside the clone")
    return MIDDLEBURY


@pytest.fixture(scope="session")
def small_pair(tmp_path_factory) -> dict[str, Path]:
    """A 96 x 96 random-dot pair (range -12..16) as PNG files, with full masks."""
    import imagecodecs
    import numpy as np

    from service.synthetic import random_dot_scene

    d = tmp_path_factory.mktemp("small-pair")
    left, right = random_dot_scene(96, seed=2).as_uint(8)
    files = {"left": d / "left.png", "right": d / "right.png", "left_mask": d / "left_mask.png"}
    imagecodecs.imwrite(str(files["left"]), left)
    imagecodecs.imwrite(str(files["right"]), right)
    imagecodecs.imwrite(str(files["left_mask"]), np.full(left.shape, 255, np.uint8))
    return files


@pytest.fixture(scope="session")
def slow_pair(tmp_path_factory) -> dict[str, Path]:
    """A 768 x 768 pair that takes a few seconds: for cancellation and restart tests."""
    import tifffile

    from service.synthetic import random_dot_scene

    d = tmp_path_factory.mktemp("slow-pair")
    left, right = random_dot_scene(768, seed=5, depth=3.0).as_uint(8)
    files = {"left": d / "left.tif", "right": d / "right.tif"}
    tifffile.imwrite(files["left"], left)
    tifffile.imwrite(files["right"], right)
    return files


@pytest.fixture(scope="session")
def server(tmp_path_factory):
    """One service for the tests that do not need their own settings."""
    from benchmarks.server_process import Server

    root = tmp_path_factory.mktemp("service")
    (root / "inputs").mkdir()
    srv = Server(root / "data", input_root=root / "inputs", queue_size=8).start()
    srv.input_root = root / "inputs"
    yield srv
    srv.stop()


#: set by .ci/run (and by CI=true): a test skipped there fails the run, so that an environment
#: without an extra (torch, rasterio, selenium, numba, Chromium) cannot pass while testing less
REQUIRE_ALL = "DEEPSIM_REQUIRE_ALL_TESTS"
_SKIPPED: list[str] = []


def _require_all() -> bool:
    import os

    return bool(os.environ.get(REQUIRE_ALL) or os.environ.get("CI"))


def pytest_collectreport(report):
    if report.skipped:
        _SKIPPED.append(f"{report.nodeid}: {report.longrepr}")


def pytest_runtest_logreport(report):
    if report.skipped and not hasattr(report, "wasxfail"):
        _SKIPPED.append(f"{report.nodeid}: {report.longrepr}")


def pytest_sessionfinish(session, exitstatus):
    if _SKIPPED and _require_all() and exitstatus == 0:
        session.exitstatus = 1


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    if _SKIPPED and _require_all():
        terminalreporter.section(f"{len(_SKIPPED)} test(s) skipped where every test must run ({REQUIRE_ALL})")
        for line in _SKIPPED:
            terminalreporter.write_line(line)
