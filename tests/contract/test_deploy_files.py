"""The deployment files point at real things.

No Docker engine runs in CI, so compose and the images are never started there; these tests read
the files instead and check every name in them against the repository: entry-point modules,
Dockerfiles, copied paths, make targets, scripts and the torch pin that keeps CI off CUDA builds.
"""

from __future__ import annotations

import ast
import fnmatch
import importlib.util
import json
import re
import subprocess
from pathlib import Path
from typing import Any

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[2]
DOCKERFILES = [ROOT / "docker" / "Dockerfile", ROOT / "docker" / "Dockerfile.cuda"]
TORCH_PIN = "torch==2.13.0"
REDIS_URL = "redis://redis:6379/0"
# Compose services that run DeepCollide itself, and the module each one's command must start.
APP_COMMANDS = {"api": "service", "worker": "worker", "worker-gpu": "worker"}


@pytest.fixture(scope="module")
def compose() -> dict[str, Any]:
    data = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    assert isinstance(data, dict)
    return data


def service(compose: dict[str, Any], name: str) -> dict[str, Any]:
    services = compose["services"]
    assert name in services, f"docker-compose.yml has no service {name!r}"
    spec = services[name]
    assert isinstance(spec, dict)
    return spec


def environment(spec: dict[str, Any]) -> dict[str, str]:
    """Compose allows a mapping or a list of KEY=VALUE; normalise to a mapping."""
    env = spec.get("environment", {})
    if isinstance(env, list):
        return dict(item.split("=", 1) for item in env)
    return {key: str(value) for key, value in env.items()}


def mounts(spec: dict[str, Any]) -> dict[str, str]:
    """Container path -> volume name (or host path), from short or long volume syntax."""
    result = {}
    for volume in spec.get("volumes", []):
        if isinstance(volume, str):
            source, target = volume.split(":")[:2]
        else:
            source, target = volume["source"], volume["target"]
        result[target] = source
    return result


def has_entry_point(module: str) -> bool:
    """`python -m module` works: a package with __main__, or a plain module."""
    spec = importlib.util.find_spec(module)
    if spec is None:
        return False
    is_package = spec.submodule_search_locations is not None
    return not is_package or importlib.util.find_spec(f"{module}.__main__") is not None


def instructions(dockerfile: Path) -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) pairs, with comments dropped and continuation lines joined."""
    logical: list[str] = []
    pending = ""
    for raw in dockerfile.read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        if line.endswith("\\"):
            pending += line[:-1] + " "
            continue
        logical.append(pending + line)
        pending = ""
    assert not pending, f"{dockerfile.name} ends inside a continued line"
    return [(text.split(None, 1)[0].upper(), text.split(None, 1)[1]) for text in logical]


def exec_form(arguments: str) -> list[str]:
    """The JSON argv of CMD/ENTRYPOINT/HEALTHCHECK CMD; shell form is not accepted."""
    argv = json.loads(arguments)
    assert isinstance(argv, list)
    assert all(isinstance(arg, str) for arg in argv)
    return argv


def make(*args: str) -> str:
    result = subprocess.run(
        ["make", "--no-print-directory", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
        timeout=60,
    )
    return result.stdout


def test_compose_runs_redis_api_and_worker(compose: dict[str, Any]) -> None:
    assert {"redis", "api", "worker"} <= set(compose["services"])


def test_redis_keeps_an_append_only_file_on_a_volume(compose: dict[str, Any]) -> None:
    redis = service(compose, "redis")
    command = redis["command"]
    assert isinstance(command, list)
    pairs = dict(zip(command[1::2], command[2::2], strict=False))
    assert pairs.get("--appendonly") == "yes"
    assert pairs.get("--appendfsync") == "everysec"
    data_volume = mounts(redis).get("/data")
    assert data_volume in compose["volumes"], "redis must keep /data on a named volume"
    assert redis["healthcheck"]["test"] == ["CMD", "redis-cli", "ping"]


@pytest.mark.parametrize("name", sorted(APP_COMMANDS))
def test_app_services_share_the_registry_volume_and_redis(
    compose: dict[str, Any], name: str
) -> None:
    spec = service(compose, name)
    env = environment(spec)
    assert env["DEEPCOLLIDE_REDIS_URL"] == REDIS_URL
    registry_path = env["DEEPCOLLIDE_REGISTRY"]
    assert mounts(spec).get(registry_path) == "registry", (
        f"{name} must mount the shared 'registry' volume at {registry_path}"
    )
    assert "registry" in compose["volumes"]
    assert spec["depends_on"]["redis"]["condition"] == "service_healthy"


@pytest.mark.parametrize(("name", "module"), sorted(APP_COMMANDS.items()))
def test_app_commands_are_the_real_entry_points(
    compose: dict[str, Any], name: str, module: str
) -> None:
    assert service(compose, name)["command"] == ["python", "-m", module]
    assert importlib.util.find_spec(f"{module}.__main__") is not None


def published_address(port: str) -> str:
    """The host address a compose `ports` entry binds, with `${VAR:-default}` at its default."""
    resolved = re.sub(r"\$\{[A-Z_]+:-([^}]*)\}", r"\1", port)
    parts = resolved.split(":")
    return parts[0] if len(parts) == 3 else "0.0.0.0"


def test_api_is_published_on_loopback_unless_told_and_checks_readiness(
    compose: dict[str, Any],
) -> None:
    """The deployment rule (README, Deployment): the API port is bound to 127.0.0.1 by
    default, so an empty API key never means "open to the network"; DEEPCOLLIDE_BIND opens it."""
    api = service(compose, "api")
    (port,) = api["ports"]
    assert port.endswith(":8000:8000")
    assert published_address(port) == "127.0.0.1"
    assert "${DEEPCOLLIDE_BIND:-127.0.0.1}" in port
    for spec in compose["services"].values():  # nothing else is published at all
        assert spec is api or "ports" not in spec
    probe = " ".join(api["healthcheck"]["test"])
    assert "/readyz" in probe


def test_published_address_reads_compose_port_syntax() -> None:
    assert published_address("8000:8000") == "0.0.0.0"
    assert published_address("${DEEPCOLLIDE_BIND:-127.0.0.1}:8000:8000") == "127.0.0.1"
    assert published_address("${DEEPCOLLIDE_BIND:-0.0.0.0}:8000:8000") == "0.0.0.0"


def test_the_gpu_worker_trains_on_cuda_and_the_api_can_route_to_it(compose: dict[str, Any]) -> None:
    assert environment(service(compose, "worker-gpu"))["DEEPCOLLIDE_DEVICE"] == "cuda"
    assert "DEEPCOLLIDE_DEVICE" not in environment(service(compose, "worker"))
    routing = environment(service(compose, "api"))["DEEPCOLLIDE_GPU_MIN_TRAIN_ROWS"]
    assert routing == "${DEEPCOLLIDE_GPU_MIN_TRAIN_ROWS:-}"  # off unless the host sets it


def test_only_the_api_receives_the_api_keys(compose: dict[str, Any]) -> None:
    api = environment(service(compose, "api"))
    assert api["DEEPCOLLIDE_API_KEY"].startswith("${DEEPCOLLIDE_API_KEY")
    assert api["DEEPCOLLIDE_READ_API_KEY"].startswith("${DEEPCOLLIDE_READ_API_KEY")
    for name in ("worker", "worker-gpu"):
        env = environment(service(compose, name))
        assert "DEEPCOLLIDE_API_KEY" not in env and "DEEPCOLLIDE_READ_API_KEY" not in env


def test_gpu_worker_is_opt_in_and_reserves_a_gpu(compose: dict[str, Any]) -> None:
    gpu = service(compose, "worker-gpu")
    assert gpu["profiles"] == ["gpu"]
    assert gpu["build"]["dockerfile"] == "docker/Dockerfile.cuda"
    devices = gpu["deploy"]["resources"]["reservations"]["devices"]
    assert any("gpu" in device["capabilities"] for device in devices)


def test_every_compose_build_names_an_existing_dockerfile(compose: dict[str, Any]) -> None:
    builds = [spec["build"] for spec in compose["services"].values() if "build" in spec]
    assert builds
    for build in builds:
        context = ROOT / build["context"]
        assert context.is_dir()
        assert (context / build["dockerfile"]).is_file(), build


@pytest.mark.parametrize("dockerfile", DOCKERFILES, ids=lambda path: path.name)
def test_dockerfile_commands_name_real_modules(dockerfile: Path) -> None:
    commands = [
        exec_form(arguments)
        for instruction, arguments in instructions(dockerfile)
        if instruction in {"CMD", "ENTRYPOINT"}
    ]
    assert commands, f"{dockerfile.name} has no CMD"
    assert commands[-1] == ["python", "-m", "service"]
    for argv in commands:
        assert "-m" in argv, f"{argv} does not start a module"
        module = argv[argv.index("-m") + 1]
        assert has_entry_point(module), f"`python -m {module}` would fail"


@pytest.mark.parametrize("dockerfile", DOCKERFILES, ids=lambda path: path.name)
def test_dockerfile_runs_unprivileged_with_a_python_healthcheck(dockerfile: Path) -> None:
    steps = instructions(dockerfile)
    users = [arguments for instruction, arguments in steps if instruction == "USER"]
    assert users and users[-1] not in {"root", "0"}
    (healthcheck,) = [arguments for instruction, arguments in steps if instruction == "HEALTHCHECK"]
    probe = exec_form(healthcheck[healthcheck.index("CMD") + len("CMD") :].strip())
    assert probe[0] == "python"
    assert "/healthz" in probe[-1]
    env = " ".join(arguments for instruction, arguments in steps if instruction == "ENV")
    assert "DEEPCOLLIDE_HOST=0.0.0.0" in env
    assert "DEEPCOLLIDE_REGISTRY=/data/registry" in env


@pytest.mark.parametrize("dockerfile", DOCKERFILES, ids=lambda path: path.name)
def test_dockerfile_copies_only_paths_that_exist_and_are_not_ignored(dockerfile: Path) -> None:
    ignored = [
        line.strip()
        for line in (ROOT / ".dockerignore").read_text().splitlines()
        if line.strip() and not line.startswith("#")
    ]
    assert ".venv" in ignored
    assert ".git" in ignored
    sources = [
        source
        for instruction, arguments in instructions(dockerfile)
        if instruction == "COPY"
        for source in arguments.split()[:-1]
        if not source.startswith("--")
    ]
    assert {"pyproject.toml", "deepcollide_core", "service", "worker"} <= set(sources)
    for source in sources:
        assert (ROOT / source).exists(), f"{dockerfile.name} copies missing {source}"
        hits = [pattern for pattern in ignored if fnmatch.fnmatch(source, pattern)]
        assert not hits, f"{dockerfile.name} copies {source}, which .dockerignore drops"


def test_make_help_lists_every_target() -> None:
    listed = {line.split()[0] for line in make("help").splitlines() if line.strip()}
    expected = {
        "install",
        "lint",
        "format",
        "test",
        "test-fast",
        "demo",
        "bench",
        "serve",
        "worker",
        "docker-build",
        "compose-up",
    }
    assert expected <= listed


@pytest.mark.parametrize(
    ("target", "expected"),
    [
        ("test", [".venv/bin/python -m pytest -q"]),
        ("test-fast", ['-m pytest -q -m "not slow"']),
        ("lint", ["ruff check .", "ruff format --check .", "mypy"]),
        ("demo", ["benchmarks/demo.py"]),
        (
            "bench",
            [
                "benchmarks/headline.py",
                "benchmarks/beyond.py",
                "benchmarks/serving.py",
                "benchmarks/report.py",
            ],
        ),
        ("serve", [".venv/bin/python -m service"]),
        ("worker", [".venv/bin/python -m worker"]),
        ("docker-build", ["docker build -f docker/Dockerfile "]),
        ("compose-up", ["docker compose up"]),
    ],
)
def test_make_targets_run_the_real_commands(target: str, expected: list[str]) -> None:
    commands = make("-n", target)
    for fragment in expected:
        assert fragment in commands, f"`make {target}` does not run {fragment!r}:\n{commands}"


def test_make_honours_venv_and_pytest_args() -> None:
    commands = make("-n", "test", "VENV=/opt/dc-venv", "PYTEST_ARGS=-x tests/core/test_scene.py")
    assert commands.strip() == "/opt/dc-venv/bin/python -m pytest -q -x tests/core/test_scene.py"


def test_make_install_pins_torch_before_the_package(tmp_path: Path) -> None:
    """A fresh venv gets the pinned torch first, from the CPU index when it answers and from
    pip's configured index otherwise; `-e .[dev]` must then find it installed."""
    commands = make("-n", "install", f"VENV={tmp_path / 'venv'}").splitlines()
    torch_steps = [i for i, line in enumerate(commands) if TORCH_PIN in line and "install" in line]
    package_step = next(i for i, line in enumerate(commands) if line.endswith("-e '.[dev]'"))
    assert commands[0].endswith(f"-m venv {tmp_path / 'venv'}")
    assert len(torch_steps) == 2 and max(torch_steps) < package_step
    cpu_index, fallback = (commands[i] for i in torch_steps)
    assert '--index-url "https://download.pytorch.org/whl/cpu"' in cpu_index
    assert "--index-url" not in fallback and "did not answer" in commands[torch_steps[1] - 1]


def test_make_install_without_a_torch_index_uses_the_configured_one(tmp_path: Path) -> None:
    commands = make("-n", "install", f"VENV={tmp_path / 'venv'}", "TORCH_INDEX=")
    assert "TORCH_INDEX is empty" in commands


@pytest.mark.parametrize("dockerfile", DOCKERFILES, ids=lambda path: path.name)
def test_runtime_images_leave_the_dev_tools_out(dockerfile: Path) -> None:
    runs = [args for instruction, args in instructions(dockerfile) if instruction == "RUN"]
    installs = [run for run in runs if "pip install" in run]
    assert installs
    for run in installs:
        assert "[dev]" not in run and "pytest" not in run and "ruff" not in run, run


def test_the_cuda_image_matches_the_cuda_build_torch_pulls() -> None:
    """torch 2.13.0 on PyPI is the CUDA 13.0 build (its nvidia-cuda-runtime is 13.0.x, by
    `pip install --isolated --dry-run --report - torch==2.13.0`): the base image says 13.0."""
    (base,) = [args for instruction, args in instructions(DOCKERFILES[1]) if instruction == "ARG"]
    assert re.fullmatch(r"CUDA_IMAGE=nvidia/cuda:13\.0\.\d+-runtime-ubuntu22\.04", base), base


def test_scripts_the_makefile_runs_exist() -> None:
    commands = make("-n", "demo", "bench")
    scripts = set(re.findall(r"benchmarks/\S+\.py", commands))
    assert scripts == {
        "benchmarks/demo.py",
        "benchmarks/precision.py",
        "benchmarks/latency.py",
        "benchmarks/planning.py",
        "benchmarks/headline.py",
        "benchmarks/beyond.py",
        "benchmarks/serving.py",
        "benchmarks/edges.py",
        "benchmarks/clouds.py",
        "benchmarks/report.py",
    }
    for script in scripts:
        assert (ROOT / script).is_file(), f"make runs {script}, which does not exist"


def test_torch_pins_agree() -> None:
    """CI, developers and both images install the same torch release."""
    constraints = (ROOT / "requirements" / "ci.txt").read_text().splitlines()
    assert TORCH_PIN in constraints
    assert "TORCH_VERSION := 2.13.0" in (ROOT / "Makefile").read_text()
    for dockerfile in DOCKERFILES:
        runs = [args for instruction, args in instructions(dockerfile) if instruction == "RUN"]
        assert any("pip install" in run and TORCH_PIN in run for run in runs), dockerfile.name


def test_ci_runs_install_lint_and_test_strictly() -> None:
    script = (ROOT / ".ci" / "run").read_text()
    subprocess.run(["bash", "-n", str(ROOT / ".ci" / "run")], check=True, timeout=30)
    assert "set -euo pipefail" in script
    steps = re.findall(r"^phase \S+ make (\S+)", script, flags=re.MULTILINE)
    assert steps == ["install", "lint", "test"]
    assert "redis-cli" in script
    assert "ping" in script


def test_readme_documents_the_test_command() -> None:
    readme = ROOT / "README.md"
    assert readme.is_file(), "README.md is missing"
    assert any("make test" in line for line in readme.read_text().splitlines())


DOCS = ["README.md", "docs/API.md", "docs/PERFORMANCE.md", "docs/RESULTS.md", "docs/RELIABILITY.md"]


def test_readme_is_a_front_door_that_links_the_docs() -> None:
    """At most 300 lines; the two commands; links to the four docs; every make target it names
    exists; every relative link and image in it and the docs points at a file that exists."""
    readme = (ROOT / "README.md").read_text()
    assert len(readme.splitlines()) <= 300
    assert "make demo" in readme and "make test" in readme
    for doc in DOCS[1:]:
        assert f"]({doc})" in readme, f"README.md does not link {doc}"
    targets = {line.split()[0] for line in make("help").splitlines() if line.strip()}
    named = set(re.findall(r"`make ([a-z][a-z-]*)", readme))
    assert named <= targets, f"README names make targets that do not exist: {named - targets}"
    for doc in DOCS:
        path = ROOT / doc
        for target in re.findall(r"\]\(([^)#\s]+)\)", path.read_text()):
            if "://" in target:
                continue
            assert (path.parent / target).exists(), f"{doc} links {target}, which does not exist"


def test_each_figure_appears_once() -> None:
    """A figure is shown in one place (README or one doc), so it comes from one run."""
    shown: dict[str, list[str]] = {}
    for doc in DOCS:
        path = ROOT / doc
        for target in re.findall(r"!\[[^\]]*\]\(([^)\s]+)\)", path.read_text()):
            figure = (path.parent / target).resolve().relative_to(ROOT).as_posix()
            shown.setdefault(figure, []).append(doc)
    assert shown, "no figure shown at all"
    twice = {figure: docs for figure, docs in shown.items() if len(docs) > 1}
    assert not twice, f"figures shown more than once: {twice}"


def test_readme_python_examples_are_valid_python() -> None:
    readme = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", readme, flags=re.DOTALL)
    assert blocks
    for block in blocks:
        ast.parse(block)


def test_no_file_cites_documents_a_user_of_the_repository_does_not_have() -> None:
    """The specification and design notes this project was built from are not shipped: code and
    docs cite the paper, the authors' code or the repository's own docs instead."""
    private = ("method" + ".md", "DESIGN" + ".md")
    tracked = subprocess.run(
        ["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True, timeout=30
    ).stdout.split()
    citing = [
        path
        for path in tracked
        if path.endswith((".py", ".md", ".yml", ".toml", "Makefile", ".txt"))
        and (ROOT / path).is_file()
        and any(name in (ROOT / path).read_text(errors="replace") for name in private)
    ]
    assert citing == []
