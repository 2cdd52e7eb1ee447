"""Budgeted training (deepcollide_core/budget.py) on the one-arm scene: rounds of 300 → 1200."""

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pydantic import ValidationError

from deepcollide_core.budget import BudgetResult, active_configurations, train_with_budget
from deepcollide_core.evaluation import model_probabilities
from deepcollide_core.kinematics import SceneKinematics
from deepcollide_core.labeling import label_options
from deepcollide_core.pipeline import label_request, run_training
from deepcollide_core.registry import Registry
from deepcollide_core.sampling import label_rows, uniform
from deepcollide_core.simulation import CollisionWorld
from deepcollide_core.spec import TrainingRequest, resolve_scene
from deepcollide_core.training import fit_model
from tests.helpers import PIPELINE_SIZES, tiny_request

FIRST, MAX = 300, 1200
NEVER_REACHED = {"seconds": 600.0, "plateau": None}
"""A budget that only `max_train` ends: every round runs."""


def budget_request(**budget: Any) -> TrainingRequest:
    """The tiny request with round 0 = 300 rows (20 % validation), growing to 1200; batches of
    32 give the 2-epoch net enough steps to beat the majority rule."""
    body = tiny_request(**PIPELINE_SIZES, batch_size=32).model_dump()
    body["dataset"].update(
        train=FIRST, validation_fraction=0.2, budget={"max_train": MAX, **budget}
    )
    return TrainingRequest.model_validate(body)


def run(request: TrainingRequest, workers: int = 1) -> BudgetResult:
    scene = resolve_scene(request.scene)
    return train_with_budget(request, scene, SceneKinematics.from_scene(scene), workers=workers)


@pytest.fixture(scope="module")
def active_run() -> BudgetResult:
    return run(budget_request(**NEVER_REACHED, active=True))


def test_a_reached_target_stops_after_round_zero() -> None:
    result = run(budget_request(target_accuracy=0.1))
    assert result.stop_reason == "target_accuracy"
    assert [r["labels"] for r in result.rounds] == [FIRST]
    assert result.rounds[0]["validation_accuracy"] >= 0.1
    assert (len(result.train), len(result.validation)) == (240, 60)


def test_a_seconds_budget_starts_no_round_past_its_end() -> None:
    assert run(budget_request(seconds=1e-3)).stop_reason == "seconds"  # round 0 always runs
    seconds = 2.0
    body = budget_request(seconds=seconds, plateau=None).model_dump()
    body["dataset"]["budget"]["max_train"] = 200_000
    result = run(TrainingRequest.model_validate(body))
    assert result.stop_reason == "seconds"
    assert result.rounds[-1]["labels"] < 200_000
    for record in result.rounds[1:]:
        assert record["wall_s"] - record["seconds"] <= seconds  # started within the budget


def test_rounds_grow_and_are_published_with_the_model(tmp_path: Path) -> None:
    request = budget_request(**NEVER_REACHED)
    registry = Registry(tmp_path / "registry")
    stages: list[tuple[str, float]] = []
    model_id = run_training(request, registry, progress=lambda s, f: stages.append((s, f)))
    fractions = [f for _, f in stages]
    assert fractions == sorted(fractions) and stages[-1] == ("done", 1.0)
    manifest = registry.get_manifest(model_id)
    training = manifest.training
    rounds = training["budget_rounds"]
    assert [r["labels"] for r in rounds] == [300, 600, 1200]
    assert [r["train"] for r in rounds] == [240, 540, 1140]
    assert all(r["active"] == 0 and r["test_accuracy"] is not None for r in rounds)
    walls = [r["wall_s"] for r in rounds]
    assert walls == sorted(walls)
    assert training["budget_stop"] == "max_train"
    chosen = rounds[training["budget_chosen_round"]]
    assert chosen["validation_accuracy"] == max(r["validation_accuracy"] for r in rounds)
    assert manifest.sizes.model_dump() == {"train": chosen["train"], "validation": 60, "test": 200}
    budget = manifest.request.dataset.budget
    assert budget is not None and budget.max_train == MAX
    assert run_training(request, registry) == model_id  # the id is the request's hash
    assert len(registry.list_models()) == 1


def test_seeded_rows_and_test_split_are_the_unbudgeted_ones(active_run: BudgetResult) -> None:
    rounds = active_run.rounds
    assert [r["labels"] for r in rounds] == [300, 600, 1200]
    assert [r["active"] for r in rounds] == [0, 150, 450]  # half of each later round's rows
    # Same scene and seed, no budget: the first 1200 rows, all seeded.
    plain = tiny_request(**PIPELINE_SIZES)
    plain = plain.model_copy(update={"dataset": plain.dataset.model_copy(update={"train": MAX})})
    labelled = label_request(plain, resolve_scene(plain.scene))
    test = active_run.test
    assert test is not None and np.array_equal(test.q, labelled["test"].q)
    assert np.array_equal(test.y, labelled["test"].y)
    seeded = labelled["train"]
    assert np.array_equal(active_run.validation.q, seeded.q[240:300])
    assert np.array_equal(active_run.train.q[:240], seeded.q[:240])
    position, cursor = 240, 300  # each round appends its seeded rows, then its chosen ones
    for before, after in zip(rounds, rounds[1 : active_run.chosen_round + 1], strict=False):
        chosen = after["active"] - before["active"]
        count = after["labels"] - before["labels"] - chosen
        got = active_run.train.q[position : position + count]
        assert np.array_equal(got, seeded.q[cursor : cursor + count])
        position, cursor = position + count + chosen, cursor + count
    assert position == len(active_run.train)


def test_active_configurations_are_nearer_the_boundary() -> None:
    request = tiny_request(**PIPELINE_SIZES, batch_size=32)
    scene = resolve_scene(request.scene)
    kinematics = SceneKinematics.from_scene(scene)
    with CollisionWorld(scene, label_options(request)) as world:
        data = label_rows(
            world,
            sampling="uniform",
            seed=1,
            split="train",
            start=0,
            stop=600,
            lower=world.lower,
            upper=world.upper,
            max_penetration=0.075,
        )
    train, validation = data.split(0.2)
    model = fit_model(request.model, kinematics, train, validation).model
    lower, upper = world.lower, world.upper
    rng = np.random.default_rng(5)
    chosen = active_configurations(model, train, 200, lower, upper, rng, perturbation=0.1)
    assert chosen.shape == (200, 7)
    assert ((chosen >= lower) & (chosen <= upper)).all()
    margin_chosen = np.abs(model_probabilities(model, chosen) - 0.5).mean()
    margin_uniform = np.abs(
        model_probabilities(model, uniform(rng, lower, upper, 2000)) - 0.5
    ).mean()
    assert margin_chosen < margin_uniform


def test_a_request_without_budget_keeps_its_json_and_id() -> None:
    request = tiny_request(**PIPELINE_SIZES)
    assert "budget" not in request.model_dump()["dataset"]
    assert "budget" not in request.model_dump_json()
    budgeted = budget_request(seconds=5.0)
    assert TrainingRequest.model_validate_json(budgeted.model_dump_json()) == budgeted
    assert budgeted.model_id != budget_request(seconds=6.0).model_id


@pytest.mark.parametrize(
    ("budget", "message"),
    [
        ({}, "needs `seconds`, `target_accuracy` or both"),
        ({"seconds": 0.0}, "greater than 0"),
        ({"seconds": float("inf")}, "finite"),
        ({"target_accuracy": 1.5}, "less than or equal to 1"),
        ({"seconds": 5.0, "max_train": 100}, "below train"),
        ({"seconds": 5.0, "growth": 1.0}, "greater than or equal to 1.1"),
        ({"seconds": 5.0, "active_fraction": 0.0}, "greater than 0"),
        ({"seconds": 5.0, "perturbation": 4.0}, "less than or equal to 3.14"),
        ({"seconds": 5.0, "patience": 2}, "Extra inputs are not permitted"),
        ({"seconds": "5"}, "valid number"),
    ],
)
def test_invalid_budgets_are_rejected(budget: dict[str, Any], message: str) -> None:
    body = tiny_request(**PIPELINE_SIZES).model_dump()
    body["dataset"].update(train=FIRST, budget={"max_train": MAX, **budget})
    with pytest.raises(ValidationError, match=message.replace("(", r"\(")):
        TrainingRequest.model_validate(body)
