"""Where every test must run (.ci/run sets DEEPSIM_REQUIRE_ALL_TESTS), a skipped test fails the
run: an environment without an extra cannot pass while testing less."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent


def _run(folder: Path, **env: str) -> int:
    clean = {k: v for k, v in os.environ.items() if k not in ("CI", "DEEPSIM_REQUIRE_ALL_TESTS")}
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(folder)]
    return subprocess.run(cmd, env={**clean, **env}, capture_output=True, cwd=folder).returncode


def test_a_skip_fails_only_where_every_test_must_run(tmp_path):
    shutil.copy(HERE / "conftest.py", tmp_path / "conftest.py")
    (tmp_path / "test_one.py").write_text(
        "import pytest\n\ndef test_runs():\n    pass\n\ndef test_skips():\n    pytest.skip('no extra here')\n"
    )
    assert _run(tmp_path) == 0
    assert _run(tmp_path, DEEPSIM_REQUIRE_ALL_TESTS="1") == 1
    assert _run(tmp_path, CI="true") == 1
    (tmp_path / "test_one.py").write_text("def test_runs():\n    pass\n")
    assert _run(tmp_path, DEEPSIM_REQUIRE_ALL_TESTS="1") == 0
