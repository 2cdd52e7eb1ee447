"""Dependencies point one way: service -> deepcollide_core <- worker (DESIGN.md, Layout).

The core must stay usable alone from Python and the CLI, and the two processes meet only through
the queue and the registry. Checked twice: statically (every import statement, at any depth, plus
literal importlib/__import__ calls) and dynamically (what importing every module really loads).
"""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FORBIDDEN = {
    "deepcollide_core": {"fastapi", "starlette", "uvicorn", "redis", "rq", "service", "worker"},
    "service": {"worker"},
    "worker": {"service"},
}

# Imports every module of a package (skipping __main__, which would run the program) and prints
# the top-level packages that ended up in sys.modules.
IMPORT_ALL = """
import importlib, json, pkgutil, sys

def fail(name):
    raise ImportError(f"cannot import {name}")

package = importlib.import_module(sys.argv[1])
names = [
    info.name
    for info in pkgutil.walk_packages(package.__path__, package.__name__ + ".", onerror=fail)
    if not info.name.endswith(".__main__")
]
for name in names:
    importlib.import_module(name)
print(json.dumps({"loaded": sorted({m.split(".")[0] for m in sys.modules})}))
"""


def imported_roots(path: Path) -> dict[str, int]:
    """Top-level package of every absolute import in a file -> first line importing it."""
    tree = ast.parse(path.read_text(), filename=str(path))
    found: dict[str, int] = {}
    for node in ast.walk(tree):
        if not isinstance(node, ast.Import | ast.ImportFrom | ast.Call):
            continue
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        elif (
            isinstance(node, ast.Call)
            and (
                (isinstance(node.func, ast.Name) and node.func.id == "__import__")
                or (isinstance(node.func, ast.Attribute) and node.func.attr == "import_module")
            )
            and node.args
            and isinstance(node.args[0], ast.Constant)
            and isinstance(node.args[0].value, str)
        ):
            names = [node.args[0].value]
        for name in names:
            found.setdefault(name.split(".")[0], node.lineno)
    return found


def test_imported_roots_sees_nested_and_dynamic_imports(tmp_path: Path) -> None:
    source = tmp_path / "sample.py"
    source.write_text(
        "import os.path\n"
        "from . import sibling\n"
        "def f() -> None:\n"
        "    from rq.job import Job\n"
        "    import importlib\n"
        "    importlib.import_module('redis.client')\n"
    )
    assert imported_roots(source) == {"os": 1, "rq": 4, "importlib": 5, "redis": 6}


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_no_forbidden_import_statements(package: str) -> None:
    files = sorted((ROOT / package).rglob("*.py"))
    assert files, f"{package}/ has no Python files"
    violations = [
        f"{path.relative_to(ROOT)}:{line} imports {root}"
        for path in files
        for root, line in imported_roots(path).items()
        if root in FORBIDDEN[package]
    ]
    assert not violations, "\n".join(violations)


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_importing_every_module_loads_nothing_forbidden(package: str) -> None:
    result = subprocess.run(
        [sys.executable, "-c", IMPORT_ALL, package],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout.strip().splitlines()[-1])
    leaked = sorted(FORBIDDEN[package] & set(report["loaded"]))
    assert not leaked, f"importing {package} loads {leaked}"
