"""The dependency rules of the tree, checked on the imports each package really makes."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
LEAVES = {"api.schemas", "api.errors"}
FORBIDDEN = {
    "graph": {"torch", "gpc_server", "frontend_model", "fastapi"},
    "frontend_model": {"gtsam", "gpc_server", "graph", "fastapi"},
    "gpc_server": {"fastapi"},
}


def _imports(package: str) -> set[str]:
    names: set[str] = set()
    for path in (REPO / package).rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names.add(node.module)
    return names


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_package_imports_point_one_way(package: str) -> None:
    for name in _imports(package):
        top = name.split(".")[0]
        assert top not in FORBIDDEN[package], f"{package} imports {name}"
        if top == "api" and package != "api":
            assert name in LEAVES or name == "api", f"{package} may only use {LEAVES}, not {name}"


def test_contract_leaves_import_nothing_of_the_project() -> None:
    for leaf in LEAVES:
        path = REPO / (leaf.replace(".", "/") + ".py")
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module:
                assert node.module.split(".")[0] not in {"gpc_server", "graph", "frontend_model"}


@pytest.mark.parametrize(("package", "heavy"), [("graph", "torch"), ("frontend_model", "gtsam")])
def test_importing_a_package_does_not_load_the_other_engine(package: str, heavy: str) -> None:
    modules = [p.stem for p in (REPO / package).glob("*.py") if p.stem != "__init__"]
    code = (
        "import importlib, sys\n"
        f"for m in {modules!r}: importlib.import_module('{package}.' + m)\n"
        f"print('{heavy}' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"
