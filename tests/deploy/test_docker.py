"""The container without a Docker engine: the Dockerfile's user, healthcheck, entrypoint and
dependency set are checked, its healthcheck command is run against a real server, and the
image's dependency set is installed into a clean virtual environment and serves from there."""

import json
import os
import re
import shutil
import subprocess
import sys
import venv
from pathlib import Path

from benchmarks.server_process import Server, free_port

ROOT = Path(__file__).resolve().parents[2]
DOCKERFILE = ROOT / "Dockerfile"


def _instructions() -> list[tuple[str, str]]:
    text = re.sub(r"\\\n\s*", " ", DOCKERFILE.read_text())
    out = []
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            word, _, rest = line.partition(" ")
            out.append((word.upper(), rest.strip()))
    return out


def _final_stage() -> list[tuple[str, str]]:
    ins = _instructions()
    last_from = max(i for i, (w, _) in enumerate(ins) if w == "FROM")
    return ins[last_from:]


def _healthcheck_cmd() -> list[str]:
    rest = next(r for w, r in _final_stage() if w == "HEALTHCHECK")
    return json.loads(rest[rest.index("CMD") + 3 :].strip())


def _pip_spec() -> str:
    run = next(r for w, r in _instructions() if w == "RUN" and "pip install" in r)
    return re.search(r"pip install\s+--no-deps\s+'([^']+)'", run).group(1)


def _pip_commands(pip: str, context: Path) -> list[list[str]]:
    """The build stage's pip commands, run with ``pip`` on the build ``context``."""
    run = next(r for w, r in _instructions() if w == "RUN" and "pip install" in r)
    out = []
    for part in run.split("&&"):
        words = part.split()
        if "pip" in (words[0] if words else "") and "install" in words:
            args = [w.strip("'") for w in words[1:]]
            args = [str(context / a) if a.startswith("requirements/") else a for a in args]
            args = [a.replace(".", str(context), 1) if a.startswith(".[") or a == "." else a for a in args]
            out.append([pip, *args])
    return out


def test_dockerfile_contract():
    final = _final_stage()
    words = dict(final)
    assert final[0][1].startswith("python:3.11-slim-bookworm")
    users = [r for w, r in final if w == "USER"]
    assert users and users[-1] not in ("root", "0")
    assert any("useradd" in r and users[-1] in r for w, r in final if w == "RUN")
    assert json.loads(words["ENTRYPOINT"]) == ["tini", "--", "deepsim"]
    assert json.loads(words["CMD"]) == ["serve"]
    assert any("tini" in r for w, r in final if w == "RUN")
    hc = _healthcheck_cmd()
    assert hc[0] == "python" and "/healthz" in hc[-1]
    env = words["ENV"]
    for item in (
        "DEEPSIM_DATA_DIR=/data",
        "DEEPSIM_HOST=0.0.0.0",
        "TMPDIR=/data/tmp",
    ):
        assert item in env
    assert json.loads(words["VOLUME"]) == ["/data"]
    assert "DEEPSIM_MODELS_DIR" not in words["ENV"], "the models come with the package"
    assert any(w == "COPY" and "models/" in r for w, r in _instructions()), "the build context carries models/"
    spec = _pip_spec()
    assert "--require-hashes -r requirements/service.lock" in DOCKERFILE.read_text()
    assert "training" not in spec and "torch" not in DOCKERFILE.read_text().split("FROM")[1]
    ignore = (ROOT / ".dockerignore").read_text().split()
    for entry in (".git", ".venv", "runs", "training", "tests"):
        assert entry in ignore


def test_healthcheck_command_against_a_server(server):
    cmd = _healthcheck_cmd()
    cmd[0] = sys.executable
    ok = subprocess.run(cmd, env={**os.environ, "DEEPSIM_PORT": str(server.port)}, timeout=30)
    assert ok.returncode == 0
    dead = subprocess.run(cmd, env={**os.environ, "DEEPSIM_PORT": str(free_port())}, timeout=30, capture_output=True)
    assert dead.returncode != 0


def test_image_dependency_set_in_a_clean_venv(tmp_path, small_pair):
    """What the image installs (the Dockerfile's pip lines on its build context: the hashed lock,
    then a non-editable ``pip install --no-deps``) carries the models and, outside the source
    tree, lists them, matches with ``--model msaff`` and serves, all without torch and without
    DEEPSIM_MODELS_DIR."""
    context = tmp_path / "context"
    context.mkdir()
    for name in ("pyproject.toml", "setup.py", "README.md"):
        shutil.copy(ROOT / name, context / name)
    shutil.copytree(ROOT / "requirements", context / "requirements")
    shutil.copytree(ROOT / "service", context / "service", ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copytree(ROOT / "models", context / "models", ignore=shutil.ignore_patterns("__pycache__"))
    env_dir = tmp_path / "venv"
    venv.create(env_dir, with_pip=True)
    py = env_dir / "bin" / "python"
    commands = _pip_commands(str(env_dir / "bin" / "pip"), context)
    assert len(commands) == 2, commands
    for cmd in commands:
        res = subprocess.run(
            [*cmd, "--quiet", "--disable-pip-version-check"], capture_output=True, text=True, timeout=1500
        )
        assert res.returncode == 0, res.stderr[-3000:]
    no_torch = subprocess.run([str(py), "-c", "import torch"], capture_output=True)
    assert no_torch.returncode != 0, "torch must not be in the service image"
    shutil.rmtree(context)  # nothing may still read the build context
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("DEEPSIM_MODELS_DIR", "PYTHONPATH")}
    deepsim = str(env_dir / "bin" / "deepsim")
    listed = subprocess.run([deepsim, "models", "--json"], cwd=outside, env=env, capture_output=True, text=True)
    assert listed.returncode == 0, listed.stderr
    rep = json.loads(listed.stdout)
    assert str(env_dir) in rep["folder"] and [m["name"] for m in rep["models"]] == ["fusion", "msaff"]
    assert all(m["ok"] for m in rep["models"])
    cmd = [deepsim, "match", str(small_pair["left"]), str(small_pair["right"]), "--out", "O", "--model", "fusion"]
    matched = subprocess.run(
        [*cmd, "--disp-min", "-12", "--disp-max", "16"],
        cwd=outside,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert matched.returncode == 0, matched.stderr
    assert json.loads((outside / "O" / "metadata.json").read_text())["model"]["name"] == "fusion"
    assert (outside / "O" / "preview.png").is_file()
    srv = Server(tmp_path / "data")
    srv.env.pop("DEEPSIM_MODELS_DIR", None)
    srv.env["PATH"] = f"{env_dir / 'bin'}{os.pathsep}{srv.env.get('PATH', '')}"
    srv.env.pop("PYTHONPATH", None)
    srv.command = [str(env_dir / "bin" / "deepsim"), "serve"]
    srv.cwd = tmp_path
    srv.start()
    try:
        with srv.client() as c:
            files = {n: (small_pair[n].name, small_pair[n].read_bytes()) for n in ("left", "right")}
            r = c.post(
                "/v1/match",
                files=files,
                data={"disp_min": "-12", "disp_max": "16", "model": "msaff", "similarity": "cosine"},
            )
            assert r.status_code == 200, r.text
    finally:
        srv.stop()
