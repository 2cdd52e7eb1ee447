"""The predictor: raw configurations in, validated, answered; safety levels and verified mode."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from deepcollide_core.errors import InvalidInput
from deepcollide_core.predictor import Predictor, resolve_device
from deepcollide_core.simulation import CollisionWorld
from tests.helpers import configurations


def test_predictor_answers_raw_configurations(tiny_predictor: Predictor) -> None:
    q = np.random.default_rng(0).uniform(tiny_predictor.lower, tiny_predictor.upper, (50, 7))
    p = tiny_predictor.predict_proba(q)
    assert p.shape == (50,) and p.dtype == np.float32
    assert ((p >= 0) & (p <= 1)).all()
    assert np.array_equal(p, tiny_predictor.predict_proba(q))
    validated = tiny_predictor.validate(q)
    assert np.array_equal(p, tiny_predictor.predict_proba(validated, validated=True))


@pytest.mark.parametrize(
    ("q", "message"),
    [
        (np.zeros((2, 6)), "shape"),
        (np.zeros((0, 7)), "shape"),
        (np.zeros(7), "shape"),
        (np.array([[0, 0, 0, np.nan, 0, 0, 0]]), "configurations[0][3] is not a finite"),
        (np.array([[0, 0, 0, 0, 0, 0, 3.2]]), "configurations[0][6] = 3.2 is outside joint 6"),
        ([["a"] * 7], "must be numbers"),
    ],
)
def test_predictor_rejects_bad_input(tiny_predictor: Predictor, q: object, message: str) -> None:
    with pytest.raises(InvalidInput, match=message.replace("[", r"\[").replace("]", r"\]")):
        tiny_predictor.predict_proba(q)


def test_cuda_is_refused_without_a_gpu() -> None:
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    with pytest.raises(InvalidInput, match="no CUDA"):
        resolve_device("cuda")
    assert resolve_device("auto") == "cpu"


def test_manifest_stores_operating_points_and_band(tiny_predictor: Predictor) -> None:
    targets = [p.target_tpr for p in tiny_predictor.operating_points]
    assert targets == [0.99, 0.995, 0.999]
    for point in tiny_predictor.operating_points:
        extra = point.model_extra or {}
        if point.threshold is None:  # not certifiable: says what would certify it
            assert point.labels_to_certify is not None and point.labels_to_certify > 0
        else:
            assert extra["tpr_lower_bound"] >= point.target_tpr and "test" in extra
    band = tiny_predictor.verification_band
    assert band is not None and band.lower <= band.threshold <= band.upper


def test_verify_returns_pybullet_answers_inside_the_band(tiny_predictor: Predictor) -> None:
    q = configurations(tiny_predictor, 300, seed=5)
    probability = tiny_predictor.predict_proba(q)
    answer = tiny_predictor.decide(q.astype(np.float32), probability, 0.5, verify=True)
    assert answer.verified.any()
    with CollisionWorld(tiny_predictor.scene) as world:  # type: ignore[arg-type]
        truth = world.label(q[answer.verified].astype(np.float32)).collision.astype(bool)
    assert np.array_equal(answer.collision[answer.verified], truth)
    outside = ~answer.verified
    assert np.array_equal(answer.collision[outside], probability[outside] >= 0.5)
    tiny_predictor.close()


def test_segment_answers_carry_their_operating_point_and_raw_ones_are_not_stored(
    tiny_predictor: Predictor,
) -> None:
    """`check_segments` works a stored level out once (a planner asks it for every edge): the
    answer's threshold and uncertified terms are those of the request each time, a caller's
    copy of the terms is its own, a raw threshold is never stored, a refusal always raises."""
    segments = np.stack([configurations(tiny_predictor, 4, seed=8)] * 2, axis=1)
    for _ in range(2):
        for options in ({}, {"threshold": 0.54}, {"safety": 0.995}):
            answer = tiny_predictor.check_segments(segments, **options)  # type: ignore[arg-type]
            safety = options.get("safety")
            assert answer.threshold == tiny_predictor.threshold_for(
                safety, options.get("threshold")
            )
            expected = None if safety is None else tiny_predictor.uncertified_terms(0.995)
            assert answer.uncertified_terms == expected
            if answer.uncertified_terms is not None:
                answer.uncertified_terms.append("a caller's own")
    for threshold in np.linspace(0.2, 0.8, 50):
        tiny_predictor.check_segments(segments, threshold=float(threshold))
    assert len(tiny_predictor._operating_points) <= 2  # the default and the safety level
    for _ in range(2):
        with pytest.raises(InvalidInput, match="0.99999"):
            tiny_predictor.check_segments(segments, safety=0.99999)
