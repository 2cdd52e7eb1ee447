"""More than one bit per PyBullet call: the signed distance of every candidate link pair.

A configuration's label says only "collides" or not. The pair models learn from the distance
between each candidate pair (`linkpairs.PairLayout.candidates`) — a link and an obstacle, or
two links of different robots — from `getClosestPoints` (negative = penetration depth). The
OR of the pairs' signs is the paper's label rule (the authors' `collision_detection.py`: a
robot–obstacle or robot–robot link pair with signed distance < 0), over the only pairs that can
touch; it agrees
with the contact labeler (`simulation.CollisionWorld`) on every configuration the tests draw.

It is also cheaper: the broadphase runs once per batch in torch, then each configuration is
set once and only its few candidate pairs are queried (≈ 5 µs each). A mesh is a PyBullet
body like a box; a link–cloud pair is measured by Coal against the cloud's spheres
(`clouds.CloudDistances`: PyBullet would need a body per point). Distances above
`MAX_DISTANCE` are not computed: they are stored as `MAX_DISTANCE` ("at least that far").
Self-collision and floor contact are not modelled by the pair models, so they are refused.
"""

from __future__ import annotations

import numpy as np
import pybullet
import torch

from deepcollide_core.clouds import CloudDistances
from deepcollide_core.dataset import Clearances
from deepcollide_core.errors import InvalidInput
from deepcollide_core.geometry.obstacles import obstacle_size
from deepcollide_core.kinematics import SceneKinematics
from deepcollide_core.labeling import WorldFactory
from deepcollide_core.linkpairs import PairLayout
from deepcollide_core.scene import PointsObstacle, Scene
from deepcollide_core.simulation import CollisionWorld, LabelOptions, Labels
from deepcollide_core.spec import TrainingRequest
from deepcollide_core.types import Closing

__all__ = ["CLEARANCE_KINDS", "MAX_DISTANCE", "ClearanceWorld", "world_factory"]

CLEARANCE_KINDS = frozenset({"deepcollide-links"})
"""Kinds that learn from pair distances: their rows are labelled by `ClearanceWorld`."""

MAX_DISTANCE = 0.15
"""Metres; distances beyond are censored. Every candidate pair of the paper's scenes is
closer than twice the largest link radius (≈ 0.35 m), so this covers the useful range."""


class ClearanceWorld(Closing):
    """A scene's PyBullet world that labels configurations with their pair distances.

    A `simulation.LabelWorld`: `label(q)` returns the usual labels plus `Labels.clearances`.
    """

    def __init__(self, scene: Scene, options: LabelOptions | None = None) -> None:
        options = options or LabelOptions()
        if options.self_collision or options.floor:
            raise InvalidInput(
                "pair clearances cover robot–obstacle and robot–robot contacts only: "
                "self_collision and floor need the contact labeler"
            )
        self.scene = scene
        self.kinematics = SceneKinematics.from_scene(scene)
        self.layout = PairLayout(scene, self.kinematics)
        self.world = CollisionWorld(scene, options)
        self.dof, self.lower, self.upper = self.world.dof, self.world.lower, self.world.upper
        self.term_names = self.world.term_names
        self._bodies = [self.layout.robot_link(g) for g in range(self.layout.num_links)]
        bodies = iter(self.world.obstacles)  # every obstacle but a cloud is a PyBullet body
        self._obstacle_body = [
            -1 if isinstance(o, PointsObstacle) else next(bodies) for o in scene.obstacles
        ]
        self._is_cloud = np.array(
            [isinstance(o, PointsObstacle) for o in scene.obstacles] + [False]
        )
        self._clouds = CloudDistances(scene) if self._is_cloud.any() else None
        self._sizes = np.array([obstacle_size(o) for o in scene.obstacles], dtype=np.float32)

    def close(self) -> None:
        self.world.close()

    def clearances(self, q: np.ndarray) -> Clearances:
        """Candidate pairs of every row of `q` (n, dof) and their PyBullet signed distances."""
        q = np.asarray(q, dtype=np.float64)
        if q.ndim != 2 or q.shape[1] != self.dof:
            raise InvalidInput(f"configurations must have shape (n, {self.dof}), got {q.shape}")
        with torch.no_grad():
            rot, pos = self.layout.with_bases(*self.kinematics.link_frames(torch.from_numpy(q)))
            row_t, a_t, b_t = self.layout.candidates(rot, pos).pairs()
        order = torch.argsort(row_t, stable=True)
        row = row_t[order].numpy().astype(np.int64)
        a = a_t[order].numpy().astype(np.int32)
        b = b_t[order].numpy().astype(np.int32)
        distance = np.full(len(row), MAX_DISTANCE, dtype=np.float32)
        cloud = self._is_cloud[np.where(b < 0, -1 - b, -1)]  # a link–link pair reads the False
        if self._clouds is not None and cloud.any():
            pairs = (row[cloud], a[cloud].astype(np.int64), (-1 - b[cloud]).astype(np.int64))
            measured = self._clouds.distances(rot.numpy(), pos.numpy(), pairs, MAX_DISTANCE)
            distance[cloud] = measured
        starts = np.searchsorted(row, np.arange(len(q) + 1))
        world, c = self.world, self.world.client
        for i in range(len(q)):
            world.set_configuration(q[i])
            for k in range(starts[i], starts[i + 1]):
                robot_a, link_a = self._bodies[a[k]]
                if cloud[k]:
                    continue
                if b[k] < 0:
                    body_b, link_b = self._obstacle_body[-1 - b[k]], -1
                else:
                    robot_b, link_b = self._bodies[b[k]]
                    body_b = world.robots[robot_b]
                points = pybullet.getClosestPoints(
                    world.robots[robot_a],
                    body_b,
                    MAX_DISTANCE,
                    linkIndexA=link_a,
                    linkIndexB=link_b,
                    physicsClientId=c,
                )
                if points:
                    distance[k] = min(MAX_DISTANCE, min(point[8] for point in points))
        return Clearances(len(q), row, a, b, distance)

    def label(self, q: np.ndarray) -> Labels:
        """Labels of every row of `q` (n, dof), with the pair distances they come from."""
        clearances = self.clearances(q)
        n, hit = len(q), clearances.distance < 0
        term_of = {name: t for t, name in enumerate(self.term_names)}
        robot_a = np.array([r for r, _ in self._bodies])[clearances.a]
        robot_b = np.where(
            clearances.b >= 0, np.array([r for r, _ in self._bodies])[clearances.b.clip(0)], -1
        )
        column = np.array(
            [
                term_of[f"arm{i}-env" if j < 0 else f"arm{min(i, j)}-arm{max(i, j)}"]
                for i, j in zip(robot_a.tolist(), robot_b.tolist(), strict=True)
            ],
            dtype=np.int64,
        )
        terms = np.zeros((n, len(self.term_names)), dtype=np.uint8)
        terms[clearances.row[hit], column[hit]] = 1
        depth = np.where(hit, -clearances.distance, 0.0).astype(np.float32)
        penetration = np.zeros(n, dtype=np.float32)
        np.maximum.at(penetration, clearances.row, depth)
        obstacle = hit & (clearances.b < 0)
        ratio = np.zeros(n, dtype=np.float32)
        sizes = self._sizes[(-1 - clearances.b[obstacle])] if obstacle.any() else np.zeros(0)
        np.maximum.at(ratio, clearances.row[obstacle], depth[obstacle] / sizes)
        collision = clearances.collision()
        return Labels(collision, terms, list(self.term_names), penetration, ratio, clearances)


def world_factory(request: TrainingRequest) -> WorldFactory:
    """What labels a request's rows: pair distances for the pair kinds, contacts otherwise."""
    return ClearanceWorld if request.model.kind in CLEARANCE_KINDS else CollisionWorld
