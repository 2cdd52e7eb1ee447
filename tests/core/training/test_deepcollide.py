"""The two DeepCollide recipes on a small but real problem: one KUKA arm and a keep-out sphere.

Labels come from a geometric rule on the arm's link COMs (any COM within 0.45 m of a point in
front of the arm), which the FK features can express, so a working recipe must beat the
majority rule clearly within three epochs.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from deepcollide_core.dataset import Dataset
from deepcollide_core.errors import InvalidInput
from deepcollide_core.kinematics import SceneKinematics
from deepcollide_core.models import FitResult
from deepcollide_core.spec import DeepCollideParams
from deepcollide_core.training.context import FitJob
from deepcollide_core.training.deepcollide import train_deepcollide
from deepcollide_core.training.recipes import (
    EARLY_STOPPING_PATIENCE,
)
from tests.helpers import labelled

KEEP_OUT_CENTRE = np.array([0.4, 0.0, 0.6])
KEEP_OUT_RADIUS = 0.45


@pytest.fixture(scope="module")
def data(kinematics: SceneKinematics) -> dict[str, Dataset]:
    rng = np.random.default_rng(0)
    q = rng.uniform(kinematics.lower.numpy(), kinematics.upper.numpy(), size=(1600, 7))
    coms = kinematics(torch.from_numpy(q)).numpy().reshape(len(q), -1, 3)
    distance = np.linalg.norm(coms - KEEP_OUT_CENTRE, axis=2).min(axis=1)
    y = (distance < KEEP_OUT_RADIUS).astype(np.uint8)
    return {
        "train": labelled(q[:1000], y[:1000]),
        "val": labelled(q[1000:1200], y[1000:1200]),
        "test": labelled(q[1200:], y[1200:]),
    }


def _fit(
    params: DeepCollideParams, kinematics: SceneKinematics, data: dict[str, Dataset]
) -> FitResult:
    return train_deepcollide(params, FitJob(kinematics, data["train"], data["val"]))


@pytest.mark.parametrize("recipe", ["default", "paper"])
def test_recipe_learns_the_keep_out_rule(
    recipe: str, kinematics: SceneKinematics, data: dict[str, Dataset]
) -> None:
    params = DeepCollideParams(
        recipe=recipe,
        frequencies=4,
        hidden=64,
        epochs=3,
        batch_size=64,
    )
    seen: list[float] = []
    result = train_deepcollide(
        params, FitJob(kinematics, data["train"], data["val"], progress=seen.append)
    )
    q_test, y_test = data["test"].q, data["test"].y
    with torch.no_grad():
        predicted = (result.model(torch.from_numpy(q_test).float()) > 0).numpy()
    majority = max(y_test.mean(), 1 - y_test.mean())
    assert np.mean(predicted == y_test) > majority + 0.15
    assert seen[:3] == pytest.approx([1 / 3, 2 / 3, 1.0]) and seen[-1] == 1.0
    assert result.epochs_run == 3 and result.train_seconds > 0
    assert not result.model.training
    assert all(p.device.type == "cpu" for p in result.model.parameters())
    history = result.history
    assert len(history["val_loss"]) == len(history["train_loss"]) == 3
    assert history["recipe"]["name"] == recipe
    # The checkpoint kept is the epoch with the best full validation loss.
    assert history["best_epoch"] == int(np.argmin(history["val_loss"])) + 1
    best_accuracy = history["val_accuracy"][history["best_epoch"] - 1]
    q_val, y_val = data["val"].q, data["val"].y
    with torch.no_grad():
        val_pred = (result.model(torch.from_numpy(q_val).float()) > 0).numpy()
    assert np.mean(val_pred == y_val) == pytest.approx(best_accuracy)


def test_same_seed_same_model_and_caller_rng_untouched(
    kinematics: SceneKinematics, data: dict[str, Dataset]
) -> None:
    params = DeepCollideParams(frequencies=2, hidden=32, epochs=2, batch_size=128, seed=7)
    before = torch.random.get_rng_state()
    first = _fit(params, kinematics, data).model.state_dict()
    assert torch.equal(torch.random.get_rng_state(), before)
    second = _fit(params, kinematics, data).model.state_dict()
    assert all(torch.equal(first[k], second[k]) for k in first)
    other = _fit(params.model_copy(update={"seed": 8}), kinematics, data).model.state_dict()
    assert not torch.equal(first["head.block1.0.weight"], other["head.block1.0.weight"])


def test_early_stopping_on_noise(kinematics: SceneKinematics, data: dict[str, Dataset]) -> None:
    # Random labels: the validation loss can only get worse once the net starts memorising.
    q = data["train"].q
    noise = np.random.default_rng(1).integers(0, 2, size=400).astype(np.uint8)
    params = DeepCollideParams(
        frequencies=4, hidden=64, epochs=60, batch_size=32, learning_rate=1e-2
    )
    result = train_deepcollide(
        params,
        FitJob(kinematics, labelled(q[:300], noise[:300]), labelled(q[300:400], noise[300:])),
    )
    history = result.history
    assert history["stopped_early"] and result.epochs_run < 60
    assert result.epochs_run == history["best_epoch"] + EARLY_STOPPING_PATIENCE


def test_rejects_bad_shapes(kinematics: SceneKinematics, data: dict[str, Dataset]) -> None:
    train, val = data["train"], data["val"]
    params = DeepCollideParams(epochs=1)
    with pytest.raises(InvalidInput, match="training set"):
        train_deepcollide(params, FitJob(kinematics, labelled(train.q[:, :6], train.y), val))
    with pytest.raises(InvalidInput, match="validation set"):
        train_deepcollide(params, FitJob(kinematics, train, labelled(val.q[:, :6], val.y)))
    with pytest.raises(InvalidInput, match="rows"):
        labelled(val.q[:5], val.y[:4])  # a split whose labels do not match its rows
    with pytest.raises(InvalidInput, match="at least"):
        train_deepcollide(params, FitJob(kinematics, train, val.rows(slice(0, 0))))
