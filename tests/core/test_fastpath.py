"""The folded serving network answers like the trained one, for every ablation switch."""

import numpy as np
import pytest
import torch

from deepcollide_core.fastpath import (
    FastDeepCollide,
    choose_dtype,
    pick_dtype,
    serving_module,
    warm_up,
)
from deepcollide_core.kinematics import SceneKinematics
from deepcollide_core.models import CollisionModel
from deepcollide_core.spec import DeepCollideSpec
from deepcollide_core.training import fit_model
from tests.helpers import labelled, one_arm_scene


def trained(**params: object) -> tuple[CollisionModel, np.ndarray]:
    kinematics = SceneKinematics.from_scene(one_arm_scene())
    rng = np.random.default_rng(0)
    q = rng.uniform(kinematics.lower.numpy(), kinematics.upper.numpy(), (256, 7))
    y = (q[:, 1] > 0).astype(np.uint8)
    spec = DeepCollideSpec.model_validate(
        {"params": {"epochs": 2, "hidden": 32, "frequencies": 3, **params}}
    )
    return fit_model(
        spec, kinematics, labelled(q[:200], y[:200]), labelled(q[200:], y[200:])
    ).model, q


@pytest.mark.parametrize(
    "params",
    [
        {},
        {"recipe": "paper"},
        {"skip": False},
        {"positional_encoding": False},
        {"output_bn": True, "features": "joints"},
        {"standardize": True},
    ],
)
def test_folded_network_matches_the_trained_one(params: dict) -> None:
    model, q = trained(**params)
    tensor = torch.from_numpy(q).float()
    with torch.inference_mode():
        expected = model(tensor)
        folded = FastDeepCollide(model)(tensor)
    assert torch.allclose(folded, expected, atol=1e-4, rtol=1e-4)
    bf16 = serving_module(model, "bfloat16")
    with torch.inference_mode():
        agree = ((bf16(tensor) > 0) == (expected > 0)).float().mean()
    assert agree > 0.95


def test_choose_dtype_reports_both_and_picks_one() -> None:
    model, q = trained()
    y = (q[:, 1] > 0).astype(np.uint8)
    report = choose_dtype(model, q, y)
    assert report["dtype"] in ("float32", "bfloat16")
    for name in ("float32", "bfloat16"):
        assert 0 <= report[name]["accuracy"] <= 1 and report[name]["seconds_per_config"] > 0
    warm_up(serving_module(model, report["dtype"]), 7, "cpu")


@pytest.mark.parametrize(
    ("bf16_accuracy", "bf16_seconds", "expected"),
    [
        (0.99, 1.0, "float32"),  # a tie: noise, not a gain
        (0.99, 0.95, "float32"),  # 5 % faster: within the noise
        (0.99, 0.8, "bfloat16"),
        (0.9885, 0.5, "float32"),  # faster but 0.15 points less accurate
    ],
)
def test_bfloat16_serves_only_when_clearly_faster_and_as_accurate(
    bf16_accuracy: float, bf16_seconds: float, expected: str
) -> None:
    fp32 = {"accuracy": 0.99, "seconds_per_config": 1.0}
    bf16 = {"accuracy": bf16_accuracy, "seconds_per_config": bf16_seconds}
    assert pick_dtype(fp32, bf16) == expected
