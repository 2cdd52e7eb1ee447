"""Dependencies point one way: service -> deepcollide_core <- worker (README, Layout).

The core must stay usable alone from Python and the CLI, and the two processes meet only through
the queue and the registry. Checked twice: statically (every import statement, at any depth, plus
literal importlib/__import__ calls) and dynamically (what importing every module really loads).

Inside the core the direction is one way too: `CORE_LAYERS`, lowest first; a module imports only
from its own layer or lower ones, the imports between core modules form no cycle, and no import
hides inside a function to dodge one. The worker alone imports some core modules in its job
functions, to keep torch and pybullet out of its parent process (RQ forks every job from it).
"""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
CORE = ROOT / "deepcollide_core"
CORE_LAYERS: list[set[str]] = [
    {"errors", "types", "segments", "timing"},
    {"rotations"},
    {"urdf", "scene", "kinematics", "progress", "geometry", "meshfiles"},
    {"cells", "spec", "manifest", "decision"},
    {
        "simulation",
        "bodies",
        "clouds",
        "spheres",
        "dataset",
        "sampling",
        "labeling",
        "linkpairs",
        "clearance",
        "registry",
        "render",
        "uploads",
    },
    {"models"},
    {"training"},
    {"evaluation", "calibration", "termmargins"},
    {"linkskernel", "linkedges", "fastlinks", "fastpath", "predictor"},
    {"budget", "pipeline", "sweep", "planners"},
    {"cli"},
]
"""Core modules (packages by their top name), lowest layer first."""
WORKER_LAZY_IMPORTS = {
    "deepcollide_core.clearance",
    "deepcollide_core.labeling",
    "deepcollide_core.pipeline",
    "deepcollide_core.registry",
}
"""What `worker/` may import inside its job functions: they pull in torch or pybullet."""
TORCH_FREE = {
    "deepcollide_core.labeling": "spawned labeling processes import it",
    "deepcollide_core.meshfiles": "the worker parent imports it",
    "deepcollide_core.progress": "the worker parent imports it",
    "deepcollide_core.spec": "the worker parent imports it",
    "deepcollide_core.sweep": "sweeps are defined and expanded without torch",
}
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


@pytest.mark.slow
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


def core_name(path: Path) -> str:
    """`models/base.py` -> "models.base", `models/__init__.py` -> "models"."""
    parts = path.relative_to(CORE).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def core_imports(path: Path) -> dict[str, int]:
    """Core modules a file imports (at any depth, TYPE_CHECKING too) -> first line."""
    tree = ast.parse(path.read_text(), filename=str(path))
    found: dict[str, int] = {}
    for node in ast.walk(tree):
        if not isinstance(node, ast.Import | ast.ImportFrom):
            continue
        targets: list[str] = []
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        elif node.level == 0 and node.module:
            targets = [node.module]
            if node.module == "deepcollide_core":
                targets = [f"deepcollide_core.{alias.name}" for alias in node.names]
        for target in targets:
            if target.startswith("deepcollide_core."):
                found.setdefault(target.removeprefix("deepcollide_core."), node.lineno)
    return found


def layer(name: str) -> int:
    top = name.split(".")[0]
    matches = [index for index, members in enumerate(CORE_LAYERS) if top in members]
    assert matches, f"deepcollide_core.{top} is in no layer of CORE_LAYERS: place it"
    return matches[0]


def function_level_imports(path: Path) -> list[tuple[int, str]]:
    """(line, module) of every import inside a function body."""
    tree = ast.parse(path.read_text(), filename=str(path))
    found = []
    for function in ast.walk(tree):
        if isinstance(function, ast.FunctionDef | ast.AsyncFunctionDef):
            for node in ast.walk(function):
                if isinstance(node, ast.Import):
                    found += [(node.lineno, alias.name) for alias in node.names]
                elif isinstance(node, ast.ImportFrom) and node.module == "deepcollide_core":
                    found += [(node.lineno, f"deepcollide_core.{a.name}") for a in node.names]
                elif isinstance(node, ast.ImportFrom):
                    found.append((node.lineno, node.module or "."))
    return found


def core_files() -> list[Path]:
    return sorted(CORE.rglob("*.py"))


def test_every_core_module_has_a_layer_and_imports_only_downwards() -> None:
    violations = []
    for path in core_files():
        importer = core_name(path)
        for imported, line in core_imports(path).items():
            if layer(imported) > layer(importer):
                violations.append(f"{path.relative_to(ROOT)}:{line} imports {imported} (higher)")
    assert not violations, "\n".join(violations)


def import_graph() -> dict[str, set[str]]:
    """Core module -> the core modules importing it runs (its packages' `__init__` included)."""
    graph: dict[str, set[str]] = {}
    for path in core_files():
        importer = core_name(path)
        edges = graph.setdefault(importer, set())
        for imported in core_imports(path):
            parts = imported.split(".")
            # Importing a submodule runs its packages first, unless the importer is inside.
            for depth in range(1, len(parts) + 1):
                target = ".".join(parts[:depth])
                if target != importer and not importer.startswith(target + "."):
                    edges.add(target)
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of a directed graph as [a, b, ..., a], or None."""
    done: set[str] = set()

    def visit(node: str, path: list[str]) -> list[str] | None:
        if node in path:
            return [*path[path.index(node) :], node]
        if node in done:
            return None
        for target in sorted(graph.get(node, ())):
            if (cycle := visit(target, [*path, node])) is not None:
                return cycle
        done.add(node)
        return None

    for node in sorted(graph):
        if (cycle := visit(node, [])) is not None:
            return cycle
    return None


def test_core_imports_form_no_cycle() -> None:
    cycle = find_cycle(import_graph())
    assert cycle is None, "import cycle: " + " -> ".join(cycle or [])


def test_the_checks_see_nested_imports_and_cycles(tmp_path: Path) -> None:
    source = tmp_path / "sample.py"
    source.write_text(
        "from deepcollide_core import training\n"
        "def f() -> None:\n"
        "    from deepcollide_core.models.base import CollisionModel\n"
    )
    assert core_imports(source) == {"training": 1, "models.base": 3}
    assert function_level_imports(source) == [(3, "deepcollide_core.models.base")]
    graph = {"models": {"models.base"}, "models.base": {"training"}, "training": {"models"}}
    assert find_cycle(graph) == ["models", "models.base", "training", "models"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


@pytest.mark.parametrize("package", ["deepcollide_core", "service"])
def test_no_import_hides_in_a_function(package: str) -> None:
    hidden = [
        f"{path.relative_to(ROOT)}:{line} imports {module} inside a function"
        for path in sorted((ROOT / package).rglob("*.py"))
        for line, module in function_level_imports(path)
    ]
    assert not hidden, "\n".join(hidden)


def test_the_worker_imports_only_torch_heavy_modules_in_its_functions() -> None:
    hidden = [
        f"{path.relative_to(ROOT)}:{line} imports {module} inside a function"
        for path in sorted((ROOT / "worker").rglob("*.py"))
        for line, module in function_level_imports(path)
        if module not in WORKER_LAZY_IMPORTS
    ]
    assert not hidden, "\n".join(hidden)


@pytest.mark.parametrize(("module", "why"), sorted(TORCH_FREE.items()))
def test_torch_free_modules_load_no_torch(module: str, why: str) -> None:
    code = f"import sys, {module}; print('torch' in sys.modules)"
    result = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip().splitlines()[-1] == "False", f"{module} loads torch ({why})"
