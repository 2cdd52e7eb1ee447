"""Coal as an exact peer: it agrees with PyBullet's labels on random configurations of a
two-arm scene (arm against obstacles and arm against arm), up to PyBullet's collision margin,
and its edges stop at their first colliding point."""

from __future__ import annotations

import os
from collections.abc import Iterator

import numpy as np
import pybullet
import pytest

if os.environ.get("CI") != "true":  # CI installs the extra (ompl, coal): there a missing one fails
    pytest.importorskip("ompl")
    pytest.importorskip("coal")

from deepcollide_core.errors import InvalidInput
from deepcollide_core.geometry.links import HULL_MARGIN
from deepcollide_core.planners import CoalEdges, CoalWorld, PyBulletEdges
from deepcollide_core.segments import interpolate
from deepcollide_core.simulation import CollisionWorld, LabelOptions
from tests.helpers import two_arm_scene

ROWS = 1_500


@pytest.fixture(scope="module")
def worlds() -> Iterator[tuple[CollisionWorld, CoalWorld]]:
    scene = two_arm_scene()
    with CollisionWorld(scene) as world:
        yield world, CoalWorld(scene)


def closest_distance(world: CollisionWorld, q: np.ndarray) -> float:
    """PyBullet's smallest signed distance between an arm and anything its label counts
    (obstacles, the other arm), within 1 cm; 1 cm when nothing is that close."""
    world.set_configuration(q)
    others = world.obstacles + world.robots
    distances = [
        point[8]
        for arm in world.robots
        for other in others
        if other != arm
        for point in pybullet.getClosestPoints(arm, other, 0.01, physicsClientId=world.client)
    ]
    return min(distances, default=0.01)


def test_coal_agrees_with_pybullet_up_to_its_collision_margin(
    worlds: tuple[CollisionWorld, CoalWorld],
) -> None:
    world, coal_world = worlds
    q = np.random.default_rng(0).uniform(world.lower, world.upper, (ROWS, world.dof))
    labels = world.label(q)
    exact = labels.collision.astype(bool)
    answer = coal_world.label(q)
    terms = dict(zip(labels.term_names, labels.terms.T, strict=True))
    assert terms["arm0-arm1"].sum() > 20 and terms["arm0-env"].sum() > 20  # both kinds met
    disagree = np.flatnonzero(answer != exact)
    assert len(disagree) <= ROWS // 200, f"{len(disagree)} of {ROWS} disagree"
    # PyBullet reports hull distance minus one margin per link (two for arm–arm): a
    # disagreement can only sit within those margins of contact.
    near = [abs(closest_distance(world, q[i])) <= 2 * HULL_MARGIN for i in disagree]
    assert all(near), [(int(i), closest_distance(world, q[i])) for i in disagree]


def test_coal_edges_stop_at_their_first_colliding_point(
    worlds: tuple[CollisionWorld, CoalWorld],
) -> None:
    _, coal_world = worlds
    rng = np.random.default_rng(1)
    checker = CoalEdges(coal_world)
    starts = rng.uniform(checker.lower, checker.upper, (30, checker.dof))
    ends = np.clip(starts + rng.normal(0.0, 0.5, starts.shape), checker.lower, checker.upper)
    hits = 0
    for start, end in zip(starts, ends, strict=True):
        points = interpolate(np.stack([start, end])[None], checker.resolution)
        colliding = np.flatnonzero(coal_world.label(points.q))
        before = checker.configurations
        found = checker.first_collision(start, end)
        if len(colliding):
            hits += 1
            assert found == points.fraction[colliding[0]]
            assert checker.configurations - before == colliding[0] + 1  # early exit
        else:
            assert found is None and checker.configurations - before == len(points.q)
        assert checker.is_free(start) == (not coal_world.label(start[None])[0])
    assert 5 <= hits <= 25


def test_coal_and_pybullet_edges_mostly_agree(worlds: tuple[CollisionWorld, CoalWorld]) -> None:
    world, coal_world = worlds
    rng = np.random.default_rng(2)
    coal_edges, pybullet_edges = CoalEdges(coal_world), PyBulletEdges(world)
    starts = rng.uniform(world.lower, world.upper, (20, world.dof))
    ends = np.clip(starts + rng.normal(0.0, 0.3, starts.shape), world.lower, world.upper)
    same = [
        coal_edges.first_collision(a, b) == pybullet_edges.first_collision(a, b)
        for a, b in zip(starts, ends, strict=True)
    ]
    assert sum(same) >= 18


@pytest.mark.parametrize(
    "options", [LabelOptions(floor=True), LabelOptions(self_collision=True)], ids=str
)
def test_only_the_papers_label_rule_is_answered(options: LabelOptions) -> None:
    with pytest.raises(InvalidInput, match="paper's label rule"):
        CoalWorld(two_arm_scene(), options)
