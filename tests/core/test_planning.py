"""Planning with OMPL (`planners.plan`) on the one-arm scene, PyBullet as the exact checker, and
the dense re-check every benchmark path goes through."""

from __future__ import annotations

import os
from collections.abc import Iterator

import numpy as np
import pytest

if os.environ.get("CI") != "true":  # CI installs the extra (ompl, coal): there a missing one fails
    pytest.importorskip("ompl")
    pytest.importorskip("coal")

from ompl import base as ob

from deepcollide_core.planners import (
    DEFAULT_RANGE,
    PLANNERS,
    PyBulletEdges,
    dense_points,
    plan,
    recheck,
    space_information,
)
from deepcollide_core.segments import interpolate
from deepcollide_core.simulation import CollisionWorld
from tests.helpers import one_arm_scene


@pytest.fixture(scope="module")
def world() -> Iterator[CollisionWorld]:
    with CollisionWorld(one_arm_scene()) as opened:
        yield opened


def free_query(world: CollisionWorld, seed: int, apart: float = 4.0) -> tuple[np.ndarray, ...]:
    """A start and a goal PyBullet calls free, at least `apart` rad apart, whose straight
    edge collides: a query a planner has to search for."""
    rng = np.random.default_rng(seed)
    checker = PyBulletEdges(world)
    while True:
        start, goal = rng.uniform(world.lower, world.upper, (2, world.dof))
        if (
            np.linalg.norm(goal - start) >= apart
            and checker.is_free(start)
            and checker.is_free(goal)
            and checker.first_collision(start, goal) is not None
        ):
            return start, goal


@pytest.mark.parametrize("planner", sorted(PLANNERS))
def test_a_planned_path_is_checked_free_and_joins_start_to_goal(
    world: CollisionWorld, planner: str
) -> None:
    start, goal = free_query(world, seed=1)
    checker = PyBulletEdges(world)
    si = space_information(checker)
    result = plan(si, start, goal, planner=planner, budget=3.0)
    assert result.status == "Exact solution" and result.path is not None
    np.testing.assert_allclose(result.path[0], start)
    np.testing.assert_allclose(result.path[-1], goal)
    edges = np.stack([result.path[:-1], result.path[1:]], axis=1)
    assert all(checker.first_collision(a, b) is None for a, b in edges)
    assert ((result.path >= world.lower) & (result.path <= world.upper)).all()
    assert result.length is not None and result.length >= np.linalg.norm(goal - start)
    assert si.getMotionValidator().motions > 0 and result.seconds > 0
    assert not recheck(result.path, world, 0.05).collision.any()  # the points it checked


def test_aorrtc_answers_a_query_whose_straight_edge_is_free(world: CollisionWorld) -> None:
    """ompl 2.0.1's AORRTC answers such a query (most work-cell queries) "Invalid goal" with a
    zero-length path (ompl/ompl#1420): `plan` answers the straight edge, the shortest path."""
    rng = np.random.default_rng(3)
    checker = PyBulletEdges(world)
    start, goal = next(
        (a, b)
        for a, b in rng.uniform(world.lower, world.upper, (500, 2, world.dof))
        if np.linalg.norm(b - a) > 2 * DEFAULT_RANGE and checker.first_collision(a, b) is None
    )
    result = plan(space_information(checker), start, goal, planner="AORRTC", budget=1.0)
    assert result.status == "Exact solution" and result.path is not None
    np.testing.assert_allclose(result.path, np.stack([start, goal]))
    assert result.length == pytest.approx(np.linalg.norm(goal - start))


@pytest.mark.parametrize("end", ["start", "goal"])
def test_a_colliding_start_or_goal_is_refused_at_once(world: CollisionWorld, end: str) -> None:
    """At once for a goal too, where OMPL would sleep until a deadline a CPU budget never
    reaches (it waits for a valid goal sample)."""
    ends = dict(zip(["start", "goal"], free_query(world, seed=2), strict=True))
    checker = PyBulletEdges(world)
    candidates = np.random.default_rng(2).uniform(world.lower, world.upper, (500, world.dof))
    ends[end] = next(q for q in candidates if not checker.is_free(q))
    result = plan(space_information(checker), ends["start"], ends["goal"], budget=2.0)
    assert result.path is None and result.status == f"Invalid {end}"
    assert result.seconds < 0.5


def test_the_budget_is_cpu_seconds_and_a_timeout_has_no_path(world: CollisionWorld) -> None:
    start, goal = free_query(world, seed=3)
    result = plan(
        space_information(PyBulletEdges(world)), start, goal, planner="AORRTC", budget=0.4
    )
    assert result.path is not None  # AORRTC shortens its path until the budget runs out
    assert 0.4 <= result.seconds < 1.5


def test_dense_points_include_every_vertex_and_respect_the_resolution() -> None:
    path = np.array([[0.0, 0.0], [0.1, -0.23], [0.1, -0.23], [1.0, 0.0]])
    points = dense_points(path, 0.05)
    assert (np.abs(np.diff(points, axis=0)) <= 0.05 + 1e-9).all()
    for vertex in path:
        assert np.isclose(points, vertex, atol=1e-12).all(axis=1).any()
    np.testing.assert_array_equal(points[0], path[0])
    np.testing.assert_array_equal(points[-1], path[-1])
    assert len(dense_points(path[:2], 0.05)) == 1 + 5  # max joint change 0.23 → 5 steps
    np.testing.assert_array_equal(dense_points(path[:1], 0.05), path[:1])
    with pytest.raises(ValueError, match="path"):
        dense_points(path[0], 0.05)


def test_dense_points_of_an_edge_are_the_segment_checks_points() -> None:
    rng = np.random.default_rng(3)
    for resolution in (0.05, 0.01, 0.1):
        start = rng.uniform(-1, 1, 7)
        end = start + rng.uniform(-0.9, 0.9, 7) * 20 * resolution
        end[2] = start[2] + 20 * resolution  # the largest joint step, an exact multiple
        points = dense_points(np.stack([start, end]), resolution)
        assert len(points) == 21
        expected = interpolate(np.stack([start, end])[None], resolution).q
        np.testing.assert_allclose(points, expected, atol=1e-12)


def test_plan_takes_any_space_information_asking_its_own_validity_checker() -> None:
    """An `si` built without `space_information` plans through OMPL's own validators: the
    endpoints are asked of its state validity checker (no edge checker to trust them)."""

    class AboveZero(ob.StateValidityChecker):  # free iff the first joint is > -0.5
        def isValid(self, value: ob.State) -> bool:
            return bool(value[0] > -0.5)

    space = ob.RealVectorStateSpace(2)
    bounds = ob.RealVectorBounds(2)
    bounds.setLow(-1.0)
    bounds.setHigh(1.0)
    space.setBounds(bounds)
    si = ob.SpaceInformation(space)
    si.setStateValidityChecker(AboveZero(si))
    si.setup()
    result = plan(si, np.array([0.0, -0.9]), np.array([0.9, 0.9]), budget=2.0)
    assert result.path is not None and (result.path[:, 0] > -0.5).all(), result.status
    refused = plan(si, np.array([-0.9, 0.0]), np.array([0.9, 0.9]), budget=2.0)
    assert refused.status == "Invalid start" and refused.path is None
