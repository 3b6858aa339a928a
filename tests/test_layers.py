"""The layers go one way: sim and app import core; core imports neither (STYLE.md, rule 1)."""

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FORBIDDEN_IN_CORE = {"sim", "app", "pybullet", "fastapi", "viser", "uvicorn", "torch"}


def imported_modules(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), str(path))
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
    return names


def test_core_sources_import_no_outer_layer():
    offenders = {str(p.relative_to(ROOT)): imported_modules(p) & FORBIDDEN_IN_CORE
                 for p in (ROOT / "core").rglob("*.py")}
    assert not {k: v for k, v in offenders.items() if v}


def test_importing_core_loads_no_outer_layer():
    code = ("import sys, core, core.flow, core.pipeline; "
            "print(' '.join(sorted({m.split('.')[0] for m in sys.modules})))")
    loaded = set(subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True,
                                capture_output=True, text=True).stdout.split())
    assert "core" in loaded
    assert not loaded & FORBIDDEN_IN_CORE


def test_sim_does_not_import_app():
    for path in (ROOT / "sim").rglob("*.py"):
        assert "app" not in imported_modules(path), path
