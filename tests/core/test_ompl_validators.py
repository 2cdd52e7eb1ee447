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
from deepcollide_core.segments import interpolate, intervals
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


def after_start(segments: np.ndarray, resolution: float) -> tuple[np.ndarray, np.ndarray]:
    """(each edge from its second point on, its interval count): the points of a motion that
    OMPL asks about (its start is a checked state)."""
    steps = intervals(segments, resolution)
    start, end = segments[:, 0], segments[:, 1]
    return np.stack([start + (end - start) / steps[:, None], end], axis=1), steps


@pytest.mark.parametrize("mode", sorted(MODES))
def test_the_validators_answer_what_the_predictor_answers(
    tiny_predictor: Predictor, mode: str
) -> None:
    options = MODES[mode]
    checker = ModelEdges(tiny_predictor, **options)
    si = space_information(checker)
    segments = edges(tiny_predictor)
    motions, _ = after_start(segments, checker.resolution)
    expected = tiny_predictor.check_segments(motions, checker.resolution, **options)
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
    assert checker.configurations == expected.configurations + EDGES  # a state: one row
    assert (checker.verified > 0) == ("verify" in options)


def test_check_motion_tells_the_last_valid_state_before_the_first_collision(
    tiny_predictor: Predictor,
) -> None:
    checker = ModelEdges(tiny_predictor, verify=True)  # PyBullet's answers: mixed fractions
    si = space_information(checker)
    validator = si.getMotionValidator()
    segments = edges(tiny_predictor, seed=1)
    motions, intervals_of = after_start(segments, checker.resolution)
    answer = tiny_predictor.check_segments(motions, checker.resolution, verify=True)
    blocked = [int(i) for i in np.flatnonzero(~answer.free)]
    assert len(blocked) >= 5 and len(set(answer.first_collision)) > 3
    for index in [*blocked, int(np.flatnonzero(answer.free)[0])]:
        a, b = segments[index]
        last = LastValid(si.allocState(), fraction=-1.0)
        assert validator.checkMotion(state(si, a), state(si, b), last) == answer.free[index]
        assert validator.checkMotion(state(si, a), state(si, b)) == answer.free[index]
        found = answer.first_collision[index]
        if found is None:
            assert last.fraction == -1.0  # a valid motion leaves it alone, as OMPL's does
            continue
        steps = intervals_of[index]
        hit = (1 + found * (steps - 1)) / steps  # along the whole edge: never its start
        assert hit >= 1 / steps - 1e-12
        assert last.fraction == pytest.approx(hit - 1 / steps, abs=1e-9)
        q = vector(last.state, checker.dof)
        np.testing.assert_allclose(q, a + last.fraction * (b - a), atol=1e-12)
        # a checked point before the first collision, or the motion's own start
        assert checker.is_free(q) or last.fraction == pytest.approx(0.0, abs=1e-9)


def test_a_motion_is_the_edge_without_its_start(tiny_predictor: Predictor) -> None:
    """OMPL's motion validators assume the start valid: a motion is answered on the edge's
    other points, the same points (PyBullet's first colliding one among them)."""
    with CollisionWorld(one_arm_scene()) as world:
        exact = PyBulletEdges(world)
        segments = edges(tiny_predictor, seed=2)
        starts_colliding = 0
        for a, b in segments:
            points = interpolate(np.stack([a, b])[None], exact.resolution)
            labels = world.label(points.q).collision.astype(bool)
            colliding = np.flatnonzero(labels[1:])
            expected = None if not len(colliding) else float(points.fraction[1 + colliding[0]])
            found = exact.motion_collision(a, b)
            assert (found is None) == (expected is None)
            if found is not None:
                assert found == pytest.approx(expected, abs=1e-12)
            starts_colliding += bool(labels[0])
        assert starts_colliding > 0  # some edges start in collision: their start is not asked


def test_exact_endpoints_ask_pybullet_and_a_trusted_endpoint_is_not_asked_again(
    tiny_predictor: Predictor,
) -> None:
    """The tiny model calls every state colliding. With `exact_endpoints` a query's start or
    goal is PyBullet's answer; a trusted one is valid and a motion skips it as its end, while
    every other state stays the model's."""
    checker = ModelEdges(tiny_predictor, exact_endpoints=True)
    si = space_information(checker)
    q = configurations(tiny_predictor, 60, seed=3)
    with CollisionWorld(one_arm_scene()) as world:
        truth = world.label(q).collision.astype(bool)
    assert truth.any() and not truth.all()
    assert [checker.endpoint_is_free(row) for row in q] == (~truth).tolist()
    assert checker.verified == len(q)  # each refused by the model, asked of PyBullet
    assert not any(si.isValid(state(si, row)) for row in q)  # explored states: the model's
    start, goal = q[~truth][:2]
    near = goal + (start - goal) * checker.resolution / np.abs(start - goal).max()  # 1 step
    assert not si.checkMotion(state(si, near), state(si, goal))
    checker.trust(start, goal)
    assert si.isValid(state(si, start)) and si.isValid(state(si, goal))
    assert si.checkMotion(state(si, near), state(si, goal))  # no point left to ask about
    assert not si.checkMotion(state(si, start), state(si, goal))  # its middle: the model's
    checker.trust()
    assert not si.isValid(state(si, goal))


def test_plan_trusts_the_endpoints_only_while_it_plans(tiny_predictor: Predictor) -> None:
    checker = ModelEdges(tiny_predictor, exact_endpoints=True)
    si = space_information(checker)
    q = configurations(tiny_predictor, 60, seed=4)
    with CollisionWorld(one_arm_scene()) as world:
        free = q[~world.label(q).collision.astype(bool)]
    result = plan(si, free[0], free[1], budget=0.5)
    assert result.status != "Invalid start" and result.status != "Invalid goal"
    assert result.path is None  # every explored state collides for the tiny model
    assert not checker.trusted
    plain = ModelEdges(tiny_predictor)
    assert plan(space_information(plain), free[0], free[1], budget=0.5).status == "Invalid start"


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
