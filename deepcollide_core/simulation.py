"""Ground-truth labels from PyBullet: a DIRECT-mode world built from a scene.

The label is the paper's rule (the authors' `collision_detection.py`): a configuration collides iff
some robot link penetrates an obstacle or another robot (signed distance < 0). Self-collision and
floor
contact are optional extra terms. Labels come from PyBullet's broadphase pipeline
(`performCollisionDetection` + `getContactPoints`), which agrees with the authors' Python loop
over link pairs on all but 1 of 72 000 samples (measured) and is ~20× faster.

Each call names its physics client explicitly, so several worlds can live in one process.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import pybullet
import pybullet_data

from deepcollide_core.bodies import add_obstacle, show_points
from deepcollide_core.clouds import CloudContacts
from deepcollide_core.dataset import Clearances
from deepcollide_core.errors import InvalidInput
from deepcollide_core.geometry.obstacles import obstacle_size
from deepcollide_core.rotations import rotations_from_quaternions
from deepcollide_core.scene import (
    PointsObstacle,
    Scene,
    resolve_urdf,
)
from deepcollide_core.types import Closing
from deepcollide_core.urdf import parse_urdf

__all__ = [
    "ROBOT_COLOUR",
    "CollisionWorld",
    "LabelOptions",
    "LabelWorld",
    "Labels",
    "term_names",
]

ROBOT_COLOUR = (0.9, 0.9, 0.92, 1.0)


@dataclass(frozen=True)
class LabelOptions:
    """Which contacts count. Both off is the paper's rule."""

    self_collision: bool = False
    floor: bool = False


@dataclass
class Labels:
    """Labels of a batch of configurations, with per-term detail."""

    collision: np.ndarray  # (n,) uint8, 1 = collision
    terms: np.ndarray  # (n, T) uint8, one column per term in `term_names`
    term_names: list[str]
    penetration: np.ndarray  # (n,) float32, deepest counted penetration depth in metres (>= 0)
    obstacle_depth_ratio: np.ndarray  # (n,) float32, max over robot–obstacle contacts of depth/size
    clearances: Clearances | None = None  # candidate pair distances (clearance.ClearanceWorld)


class LabelWorld(Protocol):
    """What sampling and the labeler need of a world: its joint limits and `label`."""

    dof: int
    lower: np.ndarray
    upper: np.ndarray

    def label(self, q: np.ndarray) -> Labels: ...

    def close(self) -> None: ...


def term_names(num_robots: int, options: LabelOptions) -> list[str]:
    """Names of the OR-terms of the label: each arm vs the environment, each pair of arms."""
    names = [f"arm{r}-env" for r in range(num_robots)]
    names += [f"arm{i}-arm{j}" for i in range(num_robots) for j in range(i + 1, num_robots)]
    if options.self_collision:
        names += [f"arm{r}-self" for r in range(num_robots)]
    return names


class CollisionWorld(Closing):
    """A PyBullet world for one scene. Use as a context manager; it disconnects on exit."""

    def __init__(self, scene: Scene, options: LabelOptions | None = None, visual: bool = False):
        self.scene = scene
        self.options = options or LabelOptions()
        self.client = pybullet.connect(pybullet.DIRECT)
        try:
            self._build(visual)
        except Exception:
            pybullet.disconnect(self.client)
            raise
        self.term_names = term_names(len(scene.robots), self.options)
        self._term_index = {name: i for i, name in enumerate(self.term_names)}

    def _build(self, visual: bool) -> None:
        c = self.client
        pybullet.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=c)
        self.plane = pybullet.loadURDF("plane.urdf", physicsClientId=c)
        flags = pybullet.URDF_USE_SELF_COLLISION if self.options.self_collision else 0
        self.robots: list[int] = []
        self.movable: list[list[int]] = []
        for robot in self.scene.robots:
            body = pybullet.loadURDF(
                str(resolve_urdf(robot.urdf)),
                robot.base_position,
                robot.base_orientation,
                useFixedBase=True,
                flags=flags,
                physicsClientId=c,
            )
            joints = range(pybullet.getNumJoints(body, physicsClientId=c))
            self.movable.append(
                [
                    j
                    for j in joints
                    if pybullet.getJointInfo(body, j, physicsClientId=c)[2] != pybullet.JOINT_FIXED
                ]
            )
            if visual:
                for link in range(-1, pybullet.getNumJoints(body, physicsClientId=c)):
                    pybullet.changeVisualShape(
                        body, link, rgbaColor=ROBOT_COLOUR, physicsClientId=c
                    )
            self.robots.append(body)
        self.dof = sum(len(m) for m in self.movable)
        self._links = [
            list(range(pybullet.getNumJoints(body, physicsClientId=c))) for body in self.robots
        ]  # every non-base link of each arm, in PyBullet's order
        limits = [
            (joint.lower, joint.upper)
            for robot in self.scene.robots
            for joint in parse_urdf(resolve_urdf(robot.urdf))[1]
            if joint.movable
        ]
        self.lower = np.array([lo for lo, _ in limits])
        self.upper = np.array([hi for _, hi in limits])
        self.obstacles: list[int] = []
        self.obstacle_sizes: dict[int, float] = {}
        for obstacle in self.scene.obstacles:
            if isinstance(obstacle, PointsObstacle):
                if visual:
                    show_points(c, obstacle)
                continue
            body = add_obstacle(c, obstacle, visual)
            self.obstacles.append(body)
            self.obstacle_sizes[body] = obstacle_size(obstacle)
        self._robot_index = {body: r for r, body in enumerate(self.robots)}
        has_clouds = any(isinstance(o, PointsObstacle) for o in self.scene.obstacles)
        self.clouds = CloudContacts(self.scene) if has_clouds else None  # reads every link hull
        self._cloud_size = min(
            (o.size for o in self.scene.obstacles if isinstance(o, PointsObstacle)), default=1.0
        )

    def close(self) -> None:
        if self.client >= 0 and pybullet.isConnected(self.client):
            pybullet.disconnect(self.client)
        self.client = -1

    def set_configuration(self, q: np.ndarray) -> None:
        """Put every joint of every arm at `q` (dof,), radians, robot-major.

        One `resetJointStatesMultiDof` call per arm: 5× cheaper than a call per joint, which
        made setting the joints the largest part of a label's cost."""
        c = self.client
        values = np.asarray(q, dtype=np.float64).tolist()
        column = 0
        for body, joints in zip(self.robots, self.movable, strict=True):
            targets = [[v] for v in values[column : column + len(joints)]]
            pybullet.resetJointStatesMultiDof(body, joints, targets, physicsClientId=c)
            column += len(joints)

    def _check(self, q: np.ndarray) -> np.ndarray:
        q = np.asarray(q, dtype=np.float64)
        if q.ndim != 2 or q.shape[1] != self.dof:
            raise InvalidInput(f"configurations must have shape (n, {self.dof}), got {q.shape}")
        return q

    def label(self, q: np.ndarray) -> Labels:
        """Label every row of `q` (n, dof)."""
        q = self._check(q)
        n = q.shape[0]
        terms = np.zeros((n, len(self.term_names)), dtype=np.uint8)
        penetration = np.zeros(n, dtype=np.float32)
        ratio = np.zeros(n, dtype=np.float32)
        clouds = self.clouds
        frames = None if clouds is None else np.zeros((n, clouds.num_links, 7))
        for i in range(n):
            self.set_configuration(q[i])
            penetration[i], ratio[i] = self._contacts(terms[i])
            if frames is not None:
                frames[i] = self._link_frames()
        if clouds is not None and frames is not None:
            self._cloud_contacts(clouds, frames, terms, penetration, ratio)
        collision = terms.max(axis=1) if terms.shape[1] else np.zeros(n, dtype=np.uint8)
        return Labels(collision, terms, list(self.term_names), penetration, ratio)

    def _contacts(self, row: np.ndarray) -> tuple[float, float]:
        """Fill one row of term labels; return (deepest depth, deepest obstacle depth ratio)."""
        c = self.client
        pybullet.performCollisionDetection(physicsClientId=c)
        deepest, deepest_ratio = 0.0, 0.0
        for contact in pybullet.getContactPoints(physicsClientId=c):
            distance = contact[8]
            if distance >= 0:
                continue
            term = self._term_of(contact[1], contact[2])
            if term is None:
                continue
            row[self._term_index[term]] = 1
            deepest = max(deepest, -distance)
            for body in (contact[1], contact[2]):
                if body in self.obstacle_sizes:
                    deepest_ratio = max(deepest_ratio, -distance / self.obstacle_sizes[body])
        return deepest, deepest_ratio

    def _link_frames(self) -> np.ndarray:
        """(L, 7) every arm's non-base link frame as PyBullet placed it: origin, quaternion."""
        c = self.client
        rows = []
        for body, links in zip(self.robots, self._links, strict=True):
            states = pybullet.getLinkStates(
                body, links, computeForwardKinematics=True, physicsClientId=c
            )
            rows += [[*state[4], *state[5]] for state in states]
        return np.asarray(rows, dtype=np.float64).reshape(-1, 7)

    def _cloud_contacts(
        self,
        clouds: CloudContacts,
        frames: np.ndarray,
        terms: np.ndarray,
        penetration: np.ndarray,
        ratio: np.ndarray,
    ) -> None:
        """Add the point clouds' contacts (clouds.py: exact, without a PyBullet body each) for
        the rows' link frames (n, L, 7)."""
        n, links = frames.shape[:2]
        rotation = rotations_from_quaternions(frames[..., 3:].reshape(-1, 4)).reshape(
            n, links, 3, 3
        )
        depth = clouds.depths(rotation, frames[..., :3])
        for r in range(len(self.robots)):
            terms[depth[:, r] > 0, self._term_index[f"arm{r}-env"]] = 1
        deepest = depth.max(axis=1).astype(np.float32)
        np.maximum(penetration, deepest, out=penetration)
        np.maximum(ratio, deepest / self._cloud_size, out=ratio)

    def _term_of(self, body_a: int, body_b: int) -> str | None:
        robot_a = self._robot_index.get(body_a)
        robot_b = self._robot_index.get(body_b)
        if robot_a is None and robot_b is None:
            return None  # obstacle–obstacle or obstacle–floor: never counted
        if robot_a is not None and robot_b is not None:
            if robot_a == robot_b:
                return f"arm{robot_a}-self" if self.options.self_collision else None
            i, j = sorted((robot_a, robot_b))
            return f"arm{i}-arm{j}"
        robot = robot_a if robot_a is not None else robot_b
        other = body_b if robot_a is not None else body_a
        if other == self.plane and not self.options.floor:
            return None
        return f"arm{robot}-env"

    def seconds_per_configuration(self, q: np.ndarray) -> float:
        """Wall-clock labeling time per configuration on these configurations, one thread."""
        q = self._check(q)
        start = time.perf_counter()
        self.label(q)
        return (time.perf_counter() - start) / max(len(q), 1)
