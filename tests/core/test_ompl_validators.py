"""The OMPL adapters on the tiny model: OMPL's validators answer what the predictor answers,
the space has the model's joint limits, and a path planned on the model is free in PyBullet."""

from __future__ import annotations

import os
from typing import Any

import numpy as np
import pytest

if os.environ.get("CI") != "true":  # CI installs the extra (ompl, coal): there a missing one fails
    pytest.importorskip("ompl")
    pytest.importorskip("coal")

from deepcollide_core.errors import InvalidInput
from deepcollide_core.planners import (
    LastValid,
    ModelEdges,
    PyBulletEdges,
    plan,
    recheck,
    space_information,
    state,
    vector,
)
from deepcollide_core.predictor import Predictor
from deepcollide_core.segments import points_needed
from deepcollide_core.simulation import CollisionWorld
from tests.helpers import configurations, one_arm_scene

EDGES = 40
RECHECK = 0.01


MODES: dict[str, dict[str, Any]] = {
    "threshold 0.54": {"threshold": 0.54},  # the tiny model's median P(collision)
    "default threshold": {},
    "certified safety": {"safety": 0.995},
    "verified": {"verify": True},
}
"""The operating points a planner asks at (the tiny model certifies 0.995; its one epoch puts
every P(collision) in 0.51..0.56, so at 0.5 and at its safety levels everything collides)."""


def edges(predictor: Predictor, seed: int = 0) -> np.ndarray:
    """Edges of ~0.3–1.5 rad from random configurations, clipped to the joint limits."""
    rng = np.random.default_rng(seed)
    start = configurations(predictor, EDGES, seed)
    end = np.clip(start + rng.normal(0.0, 0.4, start.shape), predictor.lower, predictor.upper)
    return np.stack([start, end], axis=1)


@pytest.mark.parametrize("mode", sorted(MODES))
def test_the_validators_answer_what_the_predictor_answers(
    tiny_predictor: Predictor, mode: str
) -> None:
    options = MODES[mode]
    checker = ModelEdges(tiny_predictor, **options)
    si = space_information(checker)
    segments = edges(tiny_predictor)
    expected = tiny_predictor.check_segments(segments, checker.resolution, **options)
    motion = [si.checkMotion(state(si, a), state(si, b)) for a, b in segments]
    np.testing.assert_array_equal(motion, expected.free)
    q = segments[:, 0].astype(np.float32)
    cut = tiny_predictor.threshold_for(options.get("safety"), options.get("threshold"))
    probability = tiny_predictor.predict_proba(q, margined="safety" in options)
    answer = tiny_predictor.decide(q, probability, cut, options.get("verify", False))
    valid = [si.isValid(state(si, row)) for row in segments[:, 0]]
    np.testing.assert_array_equal(valid, ~answer.collision)
    validator = si.getMotionValidator()
    assert (validator.motions, validator.invalid) == (EDGES, int((~expected.free).sum()))
    assert checker.configurations == expected.configurations + 2 * EDGES  # a state: 2 points
    assert (checker.verified > 0) == ("verify" in options)


def test_check_motion_tells_the_last_valid_state_before_the_first_collision(
    tiny_predictor: Predictor,
) -> None:
    checker = ModelEdges(tiny_predictor, verify=True)  # PyBullet's answers: mixed fractions
    si = space_information(checker)
    validator = si.getMotionValidator()
    segments = edges(tiny_predictor, seed=1)
    answer = tiny_predictor.check_segments(segments, checker.resolution, verify=True)
    blocked = [int(i) for i in np.flatnonzero(~answer.free)]
    assert len(blocked) >= 5 and len(set(answer.first_collision)) > 3
    for index in [*blocked, int(np.flatnonzero(answer.free)[0])]:
        a, b = segments[index]
        last = LastValid(si.allocState(), fraction=-1.0)
        assert validator.checkMotion(state(si, a), state(si, b), last) == answer.free[index]
        assert validator.checkMotion(state(si, a), state(si, b)) == answer.free[index]
        hit = answer.first_collision[index]
        if hit is None:
            assert last.fraction == -1.0  # a valid motion leaves it alone, as OMPL's does
            continue
        steps = points_needed(segments[index][None], checker.resolution) - 1
        assert last.fraction == pytest.approx(max(hit - 1 / steps, 0.0))
        assert last.fraction < hit or hit == 0.0
        q = vector(last.state, checker.dof)
        np.testing.assert_allclose(q, a + last.fraction * (b - a), atol=1e-12)
        assert checker.is_free(q) or hit == 0.0  # a checked point before the first collision


def test_the_space_has_the_models_joint_limits_and_resolution(tiny_predictor: Predictor) -> None:
    checker = ModelEdges(tiny_predictor, resolution=0.02)
    si = space_information(checker)
    space = si.getStateSpace()
    bounds = space.getBounds()
    assert si.getStateDimension() == tiny_predictor.dof == 7
    np.testing.assert_array_equal(bounds.low, tiny_predictor.lower)
    np.testing.assert_array_equal(bounds.high, tiny_predictor.upper)
    assert si.getStateValidityChecker().checker is checker
    assert si.getMotionValidator().checker is checker
    assert space.getLongestValidSegmentLength() == pytest.approx(0.02)
    outside = tiny_predictor.upper + 0.1
    assert not si.satisfiesBounds(state(si, outside))


def test_a_safety_level_the_model_cannot_certify_is_refused_up_front(
    tiny_predictor: Predictor,
) -> None:
    with pytest.raises(InvalidInput, match="0.99999"):
        ModelEdges(tiny_predictor, safety=0.99999)


def test_a_path_planned_on_the_model_is_free_in_pybullet(tiny_predictor: Predictor) -> None:
    with CollisionWorld(one_arm_scene()) as world:
        exact = PyBulletEdges(world)
        rng = np.random.default_rng(5)
        while True:
            start, goal = rng.uniform(world.lower, world.upper, (2, world.dof))
            if exact.is_free(start) and exact.is_free(goal) and exact.first_collision(start, goal):
                break
        # Checked at the re-check's resolution: the tiny model's free answers are all PyBullet's
        # (verified), so the path is free at every point it was checked at, whatever OMPL drew.
        checker = ModelEdges(tiny_predictor, RECHECK, verify=True)
        result = plan(space_information(checker), start, goal, budget=10.0)
        assert result.path is not None, result.status
        labels = recheck(result.path, world, RECHECK)
    assert len(labels.collision) > len(result.path)
    assert not labels.collision.any(), f"{labels.collision.sum()} dense points collide"
    assert checker.verified > 0
