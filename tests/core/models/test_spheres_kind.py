"""The `spheres` kind: the geometric checker through the model API, fitted once per URDF."""

from __future__ import annotations

from pathlib import Path

import pytest

from deepcollide_core.pipeline import run_training
from deepcollide_core.registry import Registry
from deepcollide_core.spec import TrainingRequest
from tests.helpers import two_arm_request


def request(margin: float) -> TrainingRequest:
    return two_arm_request(
        {"train": 200, "test": 1500, "calibration": 1000, "seed": 2},
        {"kind": "spheres", "params": {"fit": "quick", "margin": margin}},
    )


@pytest.mark.slow
def test_margin_zero_misses_no_collision_and_the_fit_is_cached(tmp_path: Path) -> None:
    registry = Registry(tmp_path)
    exact = registry.get_manifest(run_training(request(0.0), registry)).evaluation
    assert exact.tpr == 1.0  # the covering contains every link: no contact is missed
    assert exact.tnr is not None and 0.3 < exact.tnr < 1.0
    fits = list(registry.geometry_dir.glob("*.json"))
    assert len(fits) == 1  # one URDF, one fit, kept for every later model
    before = fits[0].stat().st_mtime_ns
    shrunk = registry.get_manifest(run_training(request(-0.01), registry)).evaluation
    assert fits[0].stat().st_mtime_ns == before  # reused, not refitted
    assert shrunk.tnr is not None and shrunk.tnr > exact.tnr
