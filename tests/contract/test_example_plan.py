"""examples/plan.py as a roboticist runs it: `python -m service` on the tiny model, the
example's RRT-Connect checking every edge over HTTP (`POST /predict/segments`, verified)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from tests.fault.processes import clean_environment, registry_copy, service
from tests.helpers import TinyModel

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_the_planning_example_plans_through_the_service(
    tiny_model: TinyModel, tmp_path: Path
) -> None:
    registry = registry_copy(tiny_model.root, tmp_path / "registry")
    with service(registry, tmp_path / "logs") as api:
        command = [sys.executable, "examples/plan.py", "--url", api.url]
        command += ["--model-id", tiny_model.model_id, "--iterations", "300"]
        run = subprocess.run(
            command, cwd=ROOT, env=clean_environment(), capture_output=True, text=True, timeout=240
        )
        log = api.log()
    assert run.returncode == 0, f"{run.stdout}\n{run.stderr}\n{log[-3000:]}"
    assert "waypoints" in run.stdout and "calls checking" in run.stdout, run.stdout
    assert "re-checked every 0.01 rad by the service: free" in run.stdout, run.stdout
