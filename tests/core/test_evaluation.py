"""Confusion counts, TNR at a fixed TPR, probabilities and inference timing."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from deepcollide_core.errors import InvalidInput
from deepcollide_core.evaluation import (
    Confusion,
    confusion,
    model_probabilities,
    time_inference,
    tnr_at_tpr,
)
from deepcollide_core.kinematics import SceneKinematics
from deepcollide_core.models import CollisionModel
from deepcollide_core.models.deepcollide import DeepCollideConfig, DeepCollideNet
from deepcollide_core.models.features import FeatureMap
from deepcollide_core.scene import Robot, Scene


def test_confusion_by_hand() -> None:
    y_true = np.array([1, 1, 1, 0, 0, 0, 0, 1], dtype=np.uint8)
    y_pred = np.array([1, 1, 0, 0, 0, 1, 0, 1], dtype=bool)
    c = confusion(y_true, y_pred)
    assert c == Confusion(tp=3, tn=3, fp=1, fn=1)
    assert c.to_dict() == {"tp": 3, "tn": 3, "fp": 1, "fn": 1}
    assert (c.total, c.accuracy, c.tpr, c.tnr) == (8, 0.75, 0.75, 0.75)
    lopsided = Confusion(tp=9, tn=0, fp=1, fn=0)
    assert lopsided.accuracy == 0.9 and lopsided.balanced_accuracy == 0.5
    no_collisions = confusion(np.zeros(3), np.array([0, 1, 0]))
    assert math.isnan(no_collisions.tpr) and no_collisions.tnr == pytest.approx(2 / 3)
    with pytest.raises(InvalidInput):
        confusion(np.zeros(3), np.zeros(4))


def test_tnr_at_tpr_by_hand() -> None:
    prob = np.array([0.9, 0.8, 0.3, 0.7, 0.2, 0.1])
    y = np.array([1, 1, 1, 0, 0, 0])
    # Catching all three collisions needs threshold 0.3; then 0.2 and 0.1 are passed.
    assert tnr_at_tpr(prob, y, 1.0) == (0.3, pytest.approx(2 / 3))
    # Two of three (⌈0.6·3⌉ = 2) only need 0.8, which passes every free configuration.
    assert tnr_at_tpr(prob, y, 0.6) == (0.8, 1.0)
    # 0.07 · 100 is 7.000000000000001 in floating point: still the 7th best positive.
    positives = np.linspace(1.0, 0.01, 100)
    threshold, _ = tnr_at_tpr(np.concatenate([positives, [0.5]]), np.r_[np.ones(100), 0], 0.07)
    assert threshold == positives[6]
    with pytest.raises(InvalidInput):
        tnr_at_tpr(prob, np.zeros(6), 0.99)
    with pytest.raises(InvalidInput):
        tnr_at_tpr(prob, y, 0.0)


@pytest.fixture(scope="module")
def model() -> CollisionModel:
    kinematics = SceneKinematics.from_scene(Scene(robots=[Robot()]))
    net = DeepCollideNet(DeepCollideConfig(in_dim=kinematics.feature_dim, frequencies=2, hidden=32))
    return CollisionModel("deepcollide", FeatureMap(kinematics), net, {}).eval()


@pytest.fixture(scope="module")
def q(model: CollisionModel) -> np.ndarray:
    lower, upper = model.kinematics.lower.numpy(), model.kinematics.upper.numpy()
    return np.random.default_rng(0).uniform(lower, upper, size=(50, 7))


def test_model_probabilities_is_sigmoid_of_logits(model: CollisionModel, q: np.ndarray) -> None:
    prob = model_probabilities(model, q, batch_size=7)
    assert prob.shape == (50,) and prob.dtype == np.float32
    with torch.no_grad():
        expected = torch.sigmoid(model(torch.from_numpy(q).float())).numpy()
    np.testing.assert_allclose(prob, expected, rtol=1e-6)
    assert model_probabilities(model, q[:0]).shape == (0,)


def test_time_inference_reports_what_it_measured(model: CollisionModel, q: np.ndarray) -> None:
    model.train()
    timing = time_inference(model, q, batch_size=32, warmup=1, repeats=3)
    assert 0 < timing.seconds_per_config < 0.1
    assert (timing.batch_size, timing.device, timing.dtype) == (32, "cpu", "float32")
    assert timing.threads == torch.get_num_threads()
    assert model.training  # restored as it was
    model.eval()
    assert time_inference(model, q, batch_size=1000, repeats=1).batch_size == 50
    with pytest.raises(InvalidInput):
        time_inference(model, q, repeats=0)


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_time_inference_on_cuda(model: CollisionModel, q: np.ndarray) -> None:
    timing = time_inference(model, q, device="cuda", batch_size=50)
    assert timing.device.startswith("cuda") and timing.seconds_per_config > 0
    assert next(model.parameters()).device.type == "cpu"
    np.testing.assert_allclose(
        model_probabilities(model, q, device="cuda"), model_probabilities(model, q), atol=1e-4
    )
