"""examples/ompl_plan.py as a roboticist runs it: `python -m service` on the tiny model, OMPL's
RRTConnect checking every state and edge over HTTP (`POST /predict/segments`, verified), and
in-process with AORRTC. Edges are checked every 0.01 rad, the example's re-check resolution:
the tiny model's every free answer is PyBullet's (verified), so the path re-checks free."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

if os.environ.get("CI") != "true":  # CI installs the extra (ompl, coal): there a missing one fails
    pytest.importorskip("ompl")
    pytest.importorskip("coal")

from tests.fault.processes import clean_environment, registry_copy, service
from tests.helpers import TinyModel

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_the_planning_example_plans_through_the_service(
    tiny_model: TinyModel, tmp_path: Path
) -> None:
    registry = registry_copy(tiny_model.root, tmp_path / "registry")
    with service(registry, tmp_path / "logs") as api:
        command = [sys.executable, "examples/ompl_plan.py", "--url", api.url]
        command += ["--model-id", tiny_model.model_id, "--budget", "5", "--resolution", "0.01"]
        run = subprocess.run(
            command, cwd=ROOT, env=clean_environment(), capture_output=True, text=True, timeout=240
        )
        log = api.log()
    assert run.returncode == 0, f"{run.stdout}\n{run.stderr}\n{log[-3000:]}"
    assert "waypoints" in run.stdout and "edges checked" in run.stdout, run.stdout
    assert "re-checked every 0.01 rad by the model: free" in run.stdout, run.stdout


def test_the_planning_example_plans_in_process(tiny_model: TinyModel) -> None:
    command = [sys.executable, "examples/ompl_plan.py", "--registry", str(tiny_model.root)]
    command += ["--model-id", tiny_model.model_id, "--budget", "3", "--planner", "AORRTC"]
    command += ["--resolution", "0.01"]
    run = subprocess.run(
        command, cwd=ROOT, env=clean_environment(), capture_output=True, text=True, timeout=240
    )
    assert run.returncode == 0, f"{run.stdout}\n{run.stderr}"
    assert "Exact solution by AORRTC" in run.stdout, run.stdout
    assert "re-checked every 0.01 rad by the model: free" in run.stdout, run.stdout
