"""The certificate of a trained links model, checked through the pass that serves it.

A small two-arm links model (every pair to the networks, so most collisions are left to them,
and term margins to fit) is trained and certified by `run_training`; its safety answers are
then taken from the predictor, as `/predict` gets them, margins included, on fresh PyBullet
labels, and on fresh points along planner edges.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from deepcollide_core.calibration import (
    TERM_TPR_TARGET,
    bound_confidence,
    labels_to_certify,
    operating_point,
)
from deepcollide_core.dataset import Dataset
from deepcollide_core.errors import InvalidInput
from deepcollide_core.labeling import Labeler, Rows, label_options
from deepcollide_core.models.links import SETTLING_VERSION
from deepcollide_core.pipeline import planner_points, run_training
from deepcollide_core.predictor import Predictor
from deepcollide_core.registry import MANIFEST_FILE, Registry
from deepcollide_core.sampling import uniform
from deepcollide_core.termmargins import calibration_parts
from tests.helpers import clone_model, two_arm_request

pytestmark = pytest.mark.slow

TARGETS = (0.99, 0.995)
"""The stored levels this model certifies (0.999 needs more rows than a test labels)."""


@pytest.fixture(scope="module")
def certified(tmp_path_factory: pytest.TempPathFactory) -> tuple[Registry, str]:
    request = two_arm_request(
        {
            "train": 2000,
            "test": 500,
            "calibration": 16_000,
            "term_positives": 0,  # no top-up: the halves alone certify 0.99 and 0.995
            "seed": 7,
        },
        {"kind": "deepcollide-links", "params": {"epochs": 3, "hidden": 32, "spheres": "none"}},
    )
    registry = Registry(tmp_path_factory.mktemp("certificate"))
    return registry, run_training(request, registry)


@pytest.fixture(scope="module")
def predictor(certified: tuple[Registry, str]) -> Predictor:
    return Predictor.load(*certified)


@pytest.fixture(scope="module")
def fresh(predictor: Predictor) -> Dataset:
    """60 000 fresh uniform configurations of the scene with their PyBullet labels."""
    assert predictor.scene is not None
    q = uniform(np.random.default_rng(21), predictor.lower, predictor.upper, 60_000)
    with Labeler(predictor.scene, label_options(predictor.manifest.request)) as labeler:
        return labeler.configurations(q)


def _split(predictor: Predictor) -> Dataset:
    dataset = predictor.manifest.request.dataset
    assert predictor.scene is not None
    with Labeler(predictor.scene, label_options(predictor.manifest.request)) as labeler:
        return labeler.rows(Rows.of(dataset, "calibration", 0, dataset.calibration))


def test_margins_and_bounds_come_from_disjoint_rows_scored_as_served(
    predictor: Predictor,
) -> None:
    """The margins were fitted on one half of the split, every stored level is exactly what
    certifying the other half's served safety answers (margins included) gives, at the
    Bonferroni level of the scene's three terms."""
    evaluation = predictor.manifest.evaluation
    assert evaluation.term_margins_m and predictor.safety_module is not predictor.module
    fit, certify = calibration_parts(predictor.model, _split(predictor))
    assert fit is not None and len(fit) + len(certify) == evaluation.calibration_size
    assert not {r.tobytes() for r in fit.q} & {r.tobytes() for r in certify.q}
    record = evaluation.certification or {}
    assert record["fit"]["rows"] == len(fit) and record["certify"]["rows"] == len(certify)
    assert record["dtype"] == "float32" and record["bound_confidence"] == bound_confidence(3)
    served = predictor.predict_proba(certify.q, margined=True)
    names = predictor.manifest.term_names
    for target in TARGETS:
        stored = next(p for p in evaluation.operating_points if p.target_tpr == target)
        again = operating_point(served, certify.y, certify.terms, names, target)
        assert stored.threshold == pytest.approx(again["threshold"], rel=1e-6)
        assert stored.positives == again["positives"] == int(certify.y.sum())
        extra = stored.model_extra or {}
        assert extra["fit_positives"] == int(fit.y.sum())
        assert extra["tpr_lower_bound"] == pytest.approx(again["tpr_lower_bound"])
        assert stored.bound_confidence == bound_confidence(3) and stored.confidence == 0.95
    short = next(p for p in evaluation.operating_points if p.target_tpr == 0.999)
    rate = float(certify.y.mean())  # its refusal counts the split the fit half also takes
    needed = labels_to_certify(0.999, rate, bound_confidence(3))
    assert short.threshold is None and short.labels_to_certify == 2 * needed


def test_the_stored_levels_hold_on_fresh_configurations(
    predictor: Predictor, fresh: Dataset
) -> None:
    """One draw, the model's own: the served answers at each stored level catch at least the
    target overall and every certified term's target, on 60 000 fresh labels."""
    for target in TARGETS:
        threshold = predictor.threshold_for(target, None)
        collision = predictor.predict_proba(fresh.q, margined=True) >= threshold
        assert collision[fresh.y == 1].mean() >= target
        uncertified = predictor.uncertified_terms(target)
        for t, name in enumerate(fresh.term_names):
            if name not in uncertified:
                assert collision[fresh.terms[:, t] == 1].mean() >= min(target, TERM_TPR_TARGET)


def test_the_joint_statement_holds_on_fresh_resamples(predictor: Predictor, fresh: Dataset) -> None:
    """The issue's check, through the served pass with the stored margins (fitted on rows
    none of these are): over 60 certify-sized draws from one half of the fresh rows, the
    share whose certificate fails on the other half — the overall TPR, or any certified
    term's, below the bound it stored — is at most 5 % (+ sampling slack)."""
    prob = predictor.predict_proba(fresh.q, margined=True)
    half = len(fresh) // 2
    held_prob, held_y, held_terms = prob[half:], fresh.y[half:], fresh.terms[half:]
    size = predictor.manifest.request.dataset.calibration // 2  # a certify half
    names = fresh.term_names
    rng = np.random.default_rng(22)
    failures, draws, certified_terms = 0, 60, 0
    for _ in range(draws):
        rows = rng.choice(half, size, replace=False)
        point = operating_point(prob[rows], fresh.y[rows], fresh.terms[rows], names, 0.995)
        assert point["threshold"] is not None
        caught = held_prob >= point["threshold"]
        fails = caught[held_y == 1].mean() < point["tpr_lower_bound"]
        for t, name in enumerate(names):
            bound = point["calibration"]["terms"][name]["tpr_lower_bound"]
            if bound is not None:
                certified_terms += 1
                fails |= caught[held_terms[:, t] == 1].mean() < bound
        failures += bool(fails)
    assert certified_terms >= draws * 2  # the terms are in the statement, not left out
    assert failures / draws <= 0.05 + 0.05


def test_the_planner_edge_bounds_hold_on_fresh_planner_edges(
    predictor: Predictor, fresh: Dataset
) -> None:
    """Each level's bounds on the planner distribution (one point along an edge from each of
    the split's free rows) hold on fresh points drawn the same way from fresh free
    configurations, answered by the served pass: overall and per term."""
    evaluation = predictor.manifest.evaluation
    record = (evaluation.certification or {})["planner_edges"]
    assert record["rows"] == int((_split(predictor).y == 0).sum())
    assert predictor.scene is not None
    points = planner_points(predictor.manifest.request, predictor.scene, fresh.rows(slice(20_000)))
    prob = predictor.predict_proba(points.q, margined=True)
    for target in TARGETS:
        stored = next(p for p in evaluation.operating_points if p.target_tpr == target)
        assert stored.threshold is not None
        edges = (stored.model_extra or {})["planner_edges"]
        caught = prob >= stored.threshold
        assert edges["positives"] > 500 and caught[points.y == 1].mean() >= edges["tpr_lower_bound"]
        for t, name in enumerate(points.term_names):
            bound = edges["terms"][name]["tpr_lower_bound"]
            assert caught[points.terms[:, t] == 1].mean() >= bound


@pytest.mark.parametrize("settling", [None, 1, 2])
def test_levels_certified_under_another_settling_rule_are_refused(
    certified: tuple[Registry, str], settling: int | None
) -> None:
    """A links model certified under an older settling rule (no `settling`: before pairs
    proved free answered free; 1; 2: before object pairs were settled) answers no safety
    level: its bounds are not of the pass that serves. Thresholds still answer, and the model
    retrained today certifies (the fixture's own levels answer)."""
    registry, model_id = certified
    served = Predictor.load(registry, model_id)
    assert served.manifest.evaluation.certification is not None
    assert served.manifest.evaluation.certification["settling"] == SETTLING_VERSION
    assert served.threshold_for(0.995, None) > 0
    older = {None: "m-00000000000005e7", 1: "m-00000000000005e1", 2: "m-00000000000005e2"}[settling]
    target = clone_model(registry.root, model_id, older)
    manifest = json.loads((target / MANIFEST_FILE).read_text())
    if settling is None:
        manifest["evaluation"]["certification"].pop("settling")
    else:
        manifest["evaluation"]["certification"]["settling"] = settling
    (target / MANIFEST_FILE).write_text(json.dumps(manifest))
    stale = Predictor.load(registry, older)
    for ask in (
        lambda: stale.threshold_for(0.995, None),
        lambda: stale.uncertified_terms(0.995),
        lambda: stale.check_segments(np.zeros((1, 2, stale.dof)), 0.1, safety=0.995),
    ):
        with pytest.raises(InvalidInput, match="earlier serving pass.*retrain"):
            ask()
    assert stale.threshold_for(None, 0.3) == 0.3
    assert stale.check_segments(np.zeros((1, 2, stale.dof)), 0.1).configurations >= 2
