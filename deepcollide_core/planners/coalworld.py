"""Coal (the maintained successor of hpp-fcl) as an exact peer: the same geometry PyBullet collides.

PyBullet collides one convex hull per link mesh, inflated by the URDF collision margin
(`geometry.links`, checked there against PyBullet's closest points). Here each of those hulls
is a Coal convex shape with that margin as its swept-sphere radius; the obstacles are Coal
boxes and spheres, a mesh's convex pieces (`geometry.obstacles`) and a sphere per point of a
cloud; and the paper's label rule (an arm against the obstacles or another arm) becomes
broadphase queries: one dynamic AABB tree per arm, one for the obstacles, each arm's tree
against the obstacles' and against every other arm's, stopping at the first contact. Forward
kinematics is the library's (`SceneKinematics.link_frames`), once per batch of configurations.
"""

from __future__ import annotations

import coal
import numpy as np
import torch

from deepcollide_core.errors import InvalidInput
from deepcollide_core.geometry.coalshapes import convex_shape
from deepcollide_core.geometry.links import link_geometries
from deepcollide_core.geometry.obstacles import object_pieces
from deepcollide_core.kinematics import SceneKinematics
from deepcollide_core.planners.edges import DEFAULT_RESOLUTION, ExactEdges
from deepcollide_core.rotations import rotation_from_quaternion
from deepcollide_core.scene import (
    BoxObstacle,
    MeshObstacle,
    Obstacle,
    PointsObstacle,
    Robot,
    Scene,
    resolve_urdf,
)
from deepcollide_core.simulation import LabelOptions

__all__ = ["CoalEdges", "CoalWorld"]


def _transform(rotation: np.ndarray, position: tuple[float, float, float]) -> coal.Transform3s:
    return coal.Transform3s(rotation, np.asarray(position, dtype=np.float64))


def _obstacle_objects(obstacle: Obstacle) -> list[coal.CollisionObject]:
    """An obstacle as placed Coal objects: a box or sphere, a mesh's convex pieces, a cloud's
    points (one sphere each, in the obstacles' AABB tree)."""
    if isinstance(obstacle, PointsObstacle):
        sphere = coal.Sphere(obstacle.radius)
        return [
            coal.CollisionObject(sphere, _transform(np.eye(3), point)) for point in obstacle.points
        ]
    pose = _transform(rotation_from_quaternion(obstacle.orientation), obstacle.position)
    if isinstance(obstacle, MeshObstacle):
        return [
            coal.CollisionObject(convex_shape(piece), pose) for piece in object_pieces(obstacle)
        ]
    if isinstance(obstacle, BoxObstacle):
        return [coal.CollisionObject(coal.Box(*(2.0 * np.asarray(obstacle.half_extents))), pose)]
    return [coal.CollisionObject(coal.Sphere(obstacle.radius), pose)]


class CoalWorld:
    """A scene in Coal, answering configurations with the paper's label rule."""

    def __init__(self, scene: Scene, options: LabelOptions | None = None) -> None:
        if options is not None and (options.self_collision or options.floor):
            raise InvalidInput("the Coal checker answers the paper's label rule only (arms)")
        self.kinematics = SceneKinematics.from_scene(scene)
        self.dof = self.kinematics.dof
        self.lower = self.kinematics.lower.numpy()
        self.upper = self.kinematics.upper.numpy()
        self._moving: list[tuple[coal.CollisionObject, int]] = []  # (object, flat link)
        self._static: list[coal.CollisionObject] = []  # kept alive: the trees hold pointers
        self._arms: list[coal.DynamicAABBTreeCollisionManager] = []
        offset = 0
        for robot in scene.robots:
            offset = self._add_arm(robot, offset)
        self._obstacles = coal.DynamicAABBTreeCollisionManager()
        for obstacle in scene.obstacles:
            for placed in _obstacle_objects(obstacle):
                self._static.append(placed)
                self._obstacles.registerObject(placed)
        self._obstacles.setup()
        arms = self._arms
        self._queries = [(arm, self._obstacles) for arm in arms]
        self._queries += [(a, b) for i, a in enumerate(arms) for b in arms[i + 1 :]]
        self._callback = coal.CollisionCallBackDefault()

    def _add_arm(self, robot: Robot, offset: int) -> int:
        """One arm's convex pieces in a tree of its own; the next arm's first flat link."""
        tree = coal.DynamicAABBTreeCollisionManager()
        base = _transform(rotation_from_quaternion(robot.base_orientation), robot.base_position)
        geometries = link_geometries(resolve_urdf(robot.urdf))
        for geometry in geometries:
            for piece in geometry.pieces:
                shape = convex_shape(piece)
                if geometry.link < 0:  # the base link never moves
                    placed = coal.CollisionObject(shape, base)
                    self._static.append(placed)
                else:
                    placed = coal.CollisionObject(shape)
                    self._moving.append((placed, offset + geometry.link))
                tree.registerObject(placed)
        tree.setup()
        self._arms.append(tree)
        return offset + len(geometries) - 1

    def _frames(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        with torch.inference_mode():
            rotation, position = self.kinematics.link_frames(torch.from_numpy(q))
        return rotation.numpy(), position.numpy()

    def _collides(self, rotation: np.ndarray, position: np.ndarray) -> bool:
        """One configuration, its link frames (L, 3, 3) and (L, 3) given."""
        for placed, link in self._moving:
            placed.setRotation(rotation[link])
            placed.setTranslation(position[link])
            placed.computeAABB()
        for tree in self._arms:
            tree.update()
        callback = self._callback
        for tree, other in self._queries:
            callback.data.clear()
            tree.collide(other, callback)
            if callback.data.result.isCollision():
                return True
        return False

    def label(self, q: np.ndarray) -> np.ndarray:
        """(n,) bool, True where a row of `q` (n, dof) collides."""
        rotation, position = self._frames(np.asarray(q, dtype=np.float64))
        return np.array([self._collides(r, p) for r, p in zip(rotation, position, strict=True)])

    def first_hit(self, q: np.ndarray) -> int | None:
        """The first colliding row of `q` (n, dof), checked in order; None when all are free."""
        rotation, position = self._frames(np.asarray(q, dtype=np.float64))
        for index in range(len(q)):
            if self._collides(rotation[index], position[index]):
                return index
        return None


class CoalEdges(ExactEdges):
    """Coal's answers with early exit (FK once per edge, then point by point)."""

    def __init__(self, world: CoalWorld, resolution: float = DEFAULT_RESOLUTION) -> None:
        super().__init__(world.lower, world.upper, resolution)
        self.world = world

    def first_hit(self, q: np.ndarray) -> int | None:
        hit = self.world.first_hit(q)
        self.configurations += len(q) if hit is None else hit + 1
        return hit
