"""The compositional model on real PyBullet labels of tiny two-arm scenes.

Two Kukas 0.7 m apart with an obstacle beside each arm and two between them: every term
(each arm vs the environment, the pair) collides often enough to get a network. A second
scene puts the arms 4 m apart, where the pair term is provably "never".
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pybullet
import pytest
import torch

from deepcollide_core.dataset import Dataset
from deepcollide_core.errors import IncompatibleModel, InvalidInput
from deepcollide_core.fastpath import FastComposite, serving_module
from deepcollide_core.kinematics import SceneKinematics
from deepcollide_core.models import FitResult, export_model, import_model
from deepcollide_core.models.composite import or_logit
from deepcollide_core.pipeline import label_request, run_training
from deepcollide_core.predictor import Predictor
from deepcollide_core.registry import Registry
from deepcollide_core.scene import BoxObstacle, Robot, Scene, SphereObstacle
from deepcollide_core.simulation import CollisionWorld
from deepcollide_core.spec import TrainingRequest
from deepcollide_core.training import fit_model
from deepcollide_core.training.composite import (
    MIN_TERM_POSITIVES,
    arm_reach,
    arms_can_meet,
    laplace_prior,
    plan_terms,
)

PARAMS = {"epochs": 4, "hidden": 32, "frequencies": 4, "batch_size": 64, "learning_rate": 3e-3}


def two_arm_scene(gap: float) -> Scene:
    return Scene(
        robots=[Robot(), Robot(base_position=(gap, 0.0, 0.0))],
        obstacles=[
            BoxObstacle(half_extents=(0.15, 0.15, 0.15), position=(gap / 2, 0.45, 0.5)),
            SphereObstacle(radius=0.15, position=(gap / 2, -0.45, 0.6)),
            BoxObstacle(half_extents=(0.15, 0.15, 0.15), position=(-0.45, 0.0, 0.5)),
            SphereObstacle(radius=0.15, position=(gap + 0.45, 0.0, 0.6)),
        ],
    )


def request(gap: float, train: int, test: int, **params: object) -> TrainingRequest:
    return TrainingRequest.model_validate(
        {
            "scene": two_arm_scene(gap).model_dump(),
            "dataset": {"train": train, "test": test, "seed": 0},
            "model": {"kind": "deepcollide-composite", "params": {**PARAMS, **params}},
        }
    )


Splits = tuple[Dataset, Dataset, Dataset]


def _label(gap: float, train: int, test: int) -> tuple[SceneKinematics, Splits]:
    req = request(gap, train, test)
    scene = two_arm_scene(gap)
    labelled = label_request(req, scene)
    fit_part, validation = labelled["train"].split(req.dataset.validation_fraction)
    return SceneKinematics.from_scene(scene), (fit_part, validation, labelled["test"])


def _fit(kinematics: SceneKinematics, train: Dataset, val: Dataset, **params: object) -> FitResult:
    return fit_model(request(0.7, 100, 0, **params).model, kinematics, train, val)


@pytest.fixture(scope="module", autouse=True)
def one_thread() -> Iterator[None]:
    """Nets this small gain nothing from a second thread and stall badly on shared cores."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def near() -> tuple[SceneKinematics, Splits]:
    return _label(0.7, 1500, 300)


@pytest.fixture(scope="module")
def trained(near: tuple[SceneKinematics, Splits]) -> FitResult:
    kinematics, (train, val, _) = near
    return _fit(kinematics, train, val)


def test_or_combination_by_hand() -> None:
    p = torch.tensor([[0.2, 0.5, 0.0], [0.0, 0.0, 0.0], [1e-13, 2e-13, 0.0]], dtype=torch.float64)
    z = torch.log(p) - torch.log1p(-p)  # p = 0 → logit −inf, a "never" term
    combined = torch.sigmoid(or_logit(z))
    assert combined[0] == pytest.approx(1 - 0.8 * 0.5)
    assert combined[1] == 0.0
    assert combined[2] == pytest.approx(3e-13, rel=1e-6)  # no 1 − p round-off
    # Near-certain terms: 1 − P = sigmoid(−40)² ≈ e^−80, so logit(P) ≈ 80, not inf.
    certain = float(or_logit(torch.tensor([[40.0, 40.0]])))
    assert math.isfinite(certain) and certain == pytest.approx(80.0, rel=1e-6)


def test_composite_learns_every_term_and_beats_the_majority(
    near: tuple[SceneKinematics, Splits], trained: FitResult
) -> None:
    _, (train, _, test) = near
    history = trained.history
    assert {name: t["mode"] for name, t in history["terms"].items()} == {
        "arm0-env": "net",
        "arm1-env": "net",
        "arm0-arm1": "net",
    }
    assert all(t["positives"] >= MIN_TERM_POSITIVES for t in history["terms"].values())
    # The two arm terms share one stacked group; the pair has its own.
    assert [g["terms"] for g in history["groups"]] == [["arm0-env", "arm1-env"], ["arm0-arm1"]]
    assert trained.epochs_run == 4 and not trained.model.training
    q = torch.from_numpy(test.q).float()
    with torch.no_grad():
        logit = trained.model(q)
        terms = trained.model.term_probabilities(q)
    majority = max(test.collision_rate, 1 - test.collision_rate)
    assert np.mean((logit > 0).numpy() == test.y) > majority + 0.15
    assert terms.shape == (len(test), 3) and bool(((terms >= 0) & (terms <= 1)).all())
    assert torch.allclose(torch.sigmoid(logit), 1 - (1 - terms).prod(dim=1), atol=1e-5)


def test_composite_needs_consistent_term_labels(near: tuple[SceneKinematics, Splits]) -> None:
    kinematics, (train, val, _) = near
    spec = request(0.7, 100, 0).model
    no_terms = Dataset(train.q, train.y, train.terms[:, :0], [], train.penetration)
    with pytest.raises(InvalidInput, match="per-term labels"):
        fit_model(spec, kinematics, no_terms, val)
    cleared = train.terms.copy()
    cleared[np.flatnonzero(train.y)[0]] = 0  # a collision no term explains
    unexplained = Dataset(train.q, train.y, cleared, train.term_names, train.penetration)
    with pytest.raises(InvalidInput, match="OR of the term labels"):
        fit_model(spec, kinematics, unexplained, val)
    renamed = Dataset(val.q, val.y, val.terms, [*val.term_names[:-1], "arm0-self"], val.penetration)
    with pytest.raises(InvalidInput, match="validation set: terms"):
        fit_model(spec, kinematics, train, renamed)


def test_reach_bound_covers_pybullet_geometry() -> None:
    """No link AABB corner of a Kuka gets further from its base than `arm_reach` says."""
    scene = Scene(robots=[Robot()])
    kinematics = SceneKinematics.from_scene(scene)
    reach = arm_reach(kinematics.chains[0])
    furthest = 0.0
    with CollisionWorld(scene) as world:
        rng = np.random.default_rng(0)
        for q in rng.uniform(world.lower, world.upper, size=(300, world.dof)):
            world.set_configuration(q)
            for link in range(-1, pybullet.getNumJoints(world.robots[0], world.client)):
                lo, hi = pybullet.getAABB(world.robots[0], link, physicsClientId=world.client)
                corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                                    for z in (lo[2], hi[2])])  # fmt: skip
                furthest = max(furthest, float(np.linalg.norm(corners, axis=1).max()))
    assert furthest < reach < furthest + 0.5


def test_far_arms_are_never_and_rare_terms_get_a_prior(
    near: tuple[SceneKinematics, Splits],
) -> None:
    far_kinematics, (far_train, far_val, far_test) = _label(4.0, 600, 100)
    assert not arms_can_meet(far_kinematics, 0, 1)
    near_kinematics, (train, val, _) = near
    assert arms_can_meet(near_kinematics, 0, 1)
    # Only 5 of the pair's real collisions kept: too few to train on.
    terms = train.terms.copy()
    pair = train.term_names.index("arm0-arm1")
    terms[np.flatnonzero(terms[:, pair])[5:], pair] = 0
    rare = Dataset(train.q, terms.max(axis=1), terms, train.term_names, train.penetration)
    plans = {t.name: t for t in plan_terms(near_kinematics, rare.term_names, rare.terms)}
    assert plans["arm0-arm1"].mode == "prior" and plans["arm0-arm1"].positives == 5
    assert plans["arm0-arm1"].prior == pytest.approx(laplace_prior(5, len(rare)))
    assert laplace_prior(5, len(rare)) == (5 + 1) / (len(rare) + 2)

    fit = _fit(far_kinematics, far_train, far_val, epochs=1, hidden=16)
    modes = {t["name"]: t["mode"] for t in export_model(fit.model)[1]["head"]["terms"]}
    assert modes["arm0-arm1"] == "never" and fit.history["terms"]["arm0-arm1"]["positives"] == 0
    with torch.no_grad():
        p = fit.model.term_probabilities(torch.from_numpy(far_test.q).float())
    assert bool((p[:, pair] == 0).all())


def test_export_import_round_trip_is_bitwise(
    near: tuple[SceneKinematics, Splits], trained: FitResult
) -> None:
    _, (_, _, test) = near
    tensors, config = export_model(trained.model)
    config = json.loads(json.dumps(config))  # what the registry stores
    rebuilt = import_model(tensors, config)
    assert tensors.keys() == export_model(rebuilt)[0].keys()
    assert all(torch.equal(tensors[k], v) for k, v in export_model(rebuilt)[0].items())
    q = torch.from_numpy(test.q).float()
    with torch.no_grad():
        assert torch.equal(rebuilt(q), trained.model(q))

    with pytest.raises(IncompatibleModel, match="missing"):
        import_model({k: v for k, v in tensors.items() if "block2" not in k}, config)
    bad_mode = json.loads(json.dumps(config))
    bad_mode["head"]["terms"][0]["mode"] = "sometimes"
    with pytest.raises(IncompatibleModel, match="mode"):
        import_model(tensors, bad_mode)
    bad_layout = json.loads(json.dumps(config))
    bad_layout["head"]["arm_links"] = [6, 8]
    with pytest.raises(IncompatibleModel, match="links per arm"):
        import_model(tensors, bad_layout)


@pytest.mark.slow
def test_run_training_publishes_a_model_the_predictor_serves(tmp_path: Path) -> None:
    registry = Registry(tmp_path)
    req = request(0.7, 600, 100, epochs=2, hidden=16)
    model_id = run_training(req, registry)
    manifest = registry.get_manifest(model_id)
    assert manifest.kind == "deepcollide-composite"
    assert [t["name"] for t in manifest.architecture["head"]["terms"]] == manifest.term_names
    predictor = Predictor.load(registry, model_id)
    q = np.random.default_rng(1).uniform(predictor.lower, predictor.upper, size=(40, 14))
    p = predictor.predict_proba(q)
    assert p.shape == (40,) and p.dtype == np.float32 and ((p >= 0) & (p <= 1)).all()


def test_fast_path_answers_like_the_trained_composite(
    near: tuple[SceneKinematics, Splits], trained: FitResult
) -> None:
    q = torch.from_numpy(near[1][2].q).float()
    with torch.inference_mode():
        expected = trained.model(q)
        folded = FastComposite(trained.model, torch.float32)(q)
        bf16 = serving_module(trained.model, "bfloat16")(q)
    assert torch.allclose(folded, expected, atol=1e-3, rtol=1e-3)
    assert ((bf16 > 0) == (expected > 0)).float().mean() > 0.95
