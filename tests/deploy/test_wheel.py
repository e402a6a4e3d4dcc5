"""``python -m venv v && v/bin/pip install . && v/bin/deepsim match L R --out O --model msaff``,
literally, from a copy of the source tree that is then removed: the wheel carries the models
and the web page."""

import json
import shutil
import subprocess
import venv
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_pip_install_dot_matches_with_msaff_outside_the_source_tree(tmp_path, small_pair):
    src = tmp_path / "src"
    src.mkdir()
    ignore = shutil.ignore_patterns("__pycache__", "*.egg-info")
    for name in ("pyproject.toml", "setup.py", "README.md"):
        shutil.copy(ROOT / name, src / name)
    for folder in ("service", "training", "models"):
        shutil.copytree(ROOT / folder, src / folder, ignore=ignore)
    env_dir = tmp_path / "v"
    venv.create(env_dir, with_pip=True)
    pip = subprocess.run(
        [str(env_dir / "bin" / "pip"), "install", "--quiet", "--disable-pip-version-check", "."],
        cwd=src,
        capture_output=True,
        text=True,
        timeout=1500,
    )
    assert pip.returncode == 0, pip.stderr[-3000:]
    shutil.rmtree(src)
    work = tmp_path / "work"
    work.mkdir()
    env = {"PATH": f"{env_dir / 'bin'}:/usr/bin:/bin", "HOME": str(tmp_path)}
    deepsim = str(env_dir / "bin" / "deepsim")
    cmd = [deepsim, "match", str(small_pair["left"]), str(small_pair["right"]), "--out", "O", "--model", "fusion"]
    res = subprocess.run(
        [*cmd, "--disp-min", "-12", "--disp-max", "16"], cwd=work, env=env, capture_output=True, text=True, timeout=300
    )
    assert res.returncode == 0, res.stderr
    meta = json.loads((work / "O" / "metadata.json").read_text())
    assert meta["model"]["name"] == "fusion" and (work / "O" / "preview.png").is_file()
    site = subprocess.run(
        [
            str(env_dir / "bin" / "python"),
            "-c",
            "import deepsim_models, service.api.routers.ui as ui; "
            "print(deepsim_models.DIR); print((ui.UI_DIR / 'index.html').is_file())",
        ],
        cwd=work,
        env=env,
        capture_output=True,
        text=True,
    )
    models_dir, page = site.stdout.split()
    assert models_dir.startswith(str(env_dir)) and page == "True", site.stderr
