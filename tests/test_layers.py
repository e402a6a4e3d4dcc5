"""The service's layers import downward only, and no module imports itself back through others."""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: what each part of ``service`` may import from the rest of it (besides itself)
ALLOWED = {
    "errors": set(),
    "core": {"errors"},
    "io": {"errors", "core"},
    "inference": {"errors", "core"},
    "pipeline": {"errors", "core", "inference", "io"},
    "synthetic": {"errors", "core"},
    "plan": {"errors", "core", "inference", "io", "pipeline"},
    "run": {"errors", "core", "inference", "io", "pipeline", "plan", "__init__"},
    "jobs": {"errors", "core", "inference", "io", "pipeline", "plan", "run"},
    "api": {"errors", "core", "inference", "io", "pipeline", "plan", "run", "jobs", "__init__"},
    "client": {"errors", "core"},
    "cli": {"errors", "core", "inference", "io", "pipeline", "plan", "run", "jobs", "api", "client", "__init__"},
    "__init__": set(),
}


def _modules():
    for path in sorted((ROOT / "service").rglob("*.py")):
        parts = path.relative_to(ROOT).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        yield name, path


def _is_module(name: str) -> bool:
    base = ROOT.joinpath(*name.split("."))
    return base.with_suffix(".py").is_file() or (base / "__init__.py").is_file()


def _imports(path: Path, top_level_only: bool = False) -> set[str]:
    """``service.*`` modules imported by ``path`` (all of them, or only at module level)."""
    tree = ast.parse(path.read_text())
    nodes = tree.body if top_level_only else list(ast.walk(tree))
    out = set()
    for node in nodes:
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module)
            out.update(f"{node.module}.{a.name}" for a in node.names if _is_module(f"{node.module}.{a.name}"))
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
    return {m for m in out if m == "service" or m.startswith("service.")}


def _part(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


@pytest.mark.parametrize("name, path", list(_modules()), ids=lambda v: str(v))
def test_imports_go_downward(name, path):
    part = _part(name)
    wrong = sorted(m for m in _imports(path) if _part(m) not in ALLOWED[part] | {part})
    assert not wrong, f"{name} ({part}) imports {wrong}; {part} may use {sorted(ALLOWED[part])}"


def test_no_import_cycles_at_module_level():
    known = dict(_modules())
    graph = {
        name: {m for m in _imports(path, top_level_only=True) if m in known and m != name}
        for name, path in known.items()
    }
    state: dict[str, int] = {}

    def visit(node, stack):
        state[node] = 1
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                # a package importing its own submodule (``__init__`` re-exports) is not a cycle
                cycle = stack[stack.index(nxt) :] + [nxt] if nxt in stack else [node, nxt]
                if not all(a.startswith(b + ".") or b.startswith(a + ".") for a, b in zip(cycle, cycle[1:])):
                    raise AssertionError(" -> ".join(cycle))
            elif nxt not in state:
                visit(nxt, stack + [nxt])
        state[node] = 2

    for node in sorted(graph):
        if node not in state:
            visit(node, [node])


def test_importing_the_celery_module_builds_no_application():
    code = (
        "import os; os.environ['DEEPSIM_REDIS_URL'] = 'redis://127.0.0.1:1/0'\n"
        "import service.jobs.celery_app as m\n"
        "assert m.get_app.cache_info().currsize == 0, 'built at import'\n"
        "app = m.app\n"
        "assert 'deepsim.run_job' in app.tasks and 'deepsim.match_sync' in app.tasks\n"
        "assert m.get_app.cache_info().currsize == 1\n"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert res.returncode == 0, res.stderr
