"""The layers go one way: sim and app import core; core imports neither (STYLE.md, rule 1)."""

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FORBIDDEN_IN_CORE = {"sim", "app", "pybullet", "fastapi", "viser", "uvicorn", "torch", "rospy",
                     "rclpy"}
# The learned flow backend may import torch, but only inside its functions (lazily), so
# that `import core` never loads it.
LAZY_TORCH = {"core/flow_cnn.py"}
_FUNCTIONS = (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)


def _names(node: ast.AST) -> set[str]:
    if isinstance(node, ast.Import):
        return {alias.name.split(".")[0] for alias in node.names}
    if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
        return {node.module.split(".")[0]}
    return set()


def imported_modules(path: Path, module_level_only: bool = False) -> set[str]:
    """Top-level package names a source file imports (with `module_level_only`, only the
    imports that run when the module is imported, i.e. outside function bodies)."""
    tree = ast.parse(path.read_text(), str(path))
    names: set[str] = set()

    def visit(node: ast.AST) -> None:
        names.update(_names(node))
        for child in ast.iter_child_nodes(node):
            if not (module_level_only and isinstance(child, _FUNCTIONS)):
                visit(child)

    visit(tree)
    return names


def test_core_sources_import_no_outer_layer():
    offenders = {}
    for path in (ROOT / "core").rglob("*.py"):
        name = str(path.relative_to(ROOT))
        found = imported_modules(path) & FORBIDDEN_IN_CORE
        if name in LAZY_TORCH:
            found = (found - {"torch"}) | (imported_modules(path, True) & FORBIDDEN_IN_CORE)
        offenders[name] = found
    assert not {k: v for k, v in offenders.items() if v}


def test_the_lazy_torch_check_sees_module_level_imports(tmp_path):
    source = tmp_path / "m.py"
    source.write_text("import numpy\nif True:\n    import torch\n"
                      "def f():\n    import torch.nn\n    from sim import x\n")
    assert imported_modules(source) == {"numpy", "torch", "sim"}
    assert imported_modules(source, module_level_only=True) == {"numpy", "torch"}


def test_importing_core_loads_no_outer_layer():
    code = ("import sys, core, core.flow, core.pipeline, core.flow_cnn, core.autonomy, "
            "core.ports; "
            "core.flow.make_flow('cnn'); "
            "print(' '.join(sorted({m.split('.')[0] for m in sys.modules})))")
    loaded = set(subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True,
                                capture_output=True, text=True).stdout.split())
    assert "core" in loaded
    assert not loaded & FORBIDDEN_IN_CORE


def test_sim_does_not_import_app():
    for path in (ROOT / "sim").rglob("*.py"):
        assert "app" not in imported_modules(path), path
