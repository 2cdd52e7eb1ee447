"""Exact contacts between the arms and point-cloud obstacles, answered without PyBullet.

Each point of a `PointsObstacle` is a sphere of the cloud's radius. PyBullet can hold one body
per point, but it pays per body on every query (`benchmarks/clouds.py` measures how much), so
the labeler answers clouds itself, with the same geometry PyBullet collides: each link's
convex pieces (`geometry.links`) inflated by the 1 mm collision margin.

Per batch of link frames (PyBullet's, read by the labeler): a k-d tree query per convex
piece for the points within its bounding sphere plus radius and margin, then per candidate
point the piece's plane test (a point inside is at the negative distance of its largest
plane value; one whose largest plane value exceeds radius + margin is free) and an exact
point-to-triangle distance only for the thin band between the two.

The pair labeler needs more than contacts: each link's signed distance to a cloud, up to a cap
(`CloudDistances`). Coal measures it (each convex piece swept by the margin against the cloud's
spheres in an AABB tree, exact), after a k-d tree query drops the pieces no point comes within
the cap of. Coal's tree query stops at the first penetrating sphere, so a piece in contact is
measured again by the plane test above: its deepest point, exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import coal
import numpy as np
from scipy.spatial import cKDTree

from deepcollide_core.errors import InvalidInput
from deepcollide_core.geometry.coalshapes import convex_shape
from deepcollide_core.geometry.hulls import Hull
from deepcollide_core.geometry.links import ConvexPiece, link_geometries
from deepcollide_core.rotations import rotation_from_quaternion
from deepcollide_core.scene import PointsObstacle, Scene, resolve_urdf

__all__ = ["CloudContacts", "CloudDistances", "point_triangle_distance"]


@dataclass(frozen=True, eq=False)
class _Piece:
    """One convex piece of one arm, in its link frame; `link` is the flat index of its link
    among all arms' non-base links, robot-major in PyBullet's order (−1: the base link, fixed
    at `base`)."""

    robot: int
    link: int
    piece: ConvexPiece
    centre: np.ndarray
    bound: float
    base: tuple[np.ndarray, np.ndarray]


class CloudContacts:
    """Which arm touches a scene's point clouds, and how deep, for batches of configurations."""

    def __init__(self, scene: Scene) -> None:
        clouds = [o for o in scene.obstacles if isinstance(o, PointsObstacle)]
        if not clouds:
            raise InvalidInput("cloud contacts need a scene with a point cloud")
        self.num_robots = len(scene.robots)
        self.points = np.concatenate([np.asarray(c.points, dtype=np.float64) for c in clouds])
        self.radii = np.concatenate([np.full(len(c.points), c.radius) for c in clouds])
        self.tree = cKDTree(self.points)
        self.max_radius = float(self.radii.max())
        self.pieces: list[_Piece] = []
        offset = 0
        for r, robot in enumerate(scene.robots):
            base = (rotation_from_quaternion(robot.base_orientation), np.array(robot.base_position))
            geometries = link_geometries(resolve_urdf(robot.urdf))
            for geometry in geometries:
                link = -1 if geometry.link < 0 else offset + geometry.link
                for piece in geometry.pieces:
                    vertices = piece.outer.vertices
                    centre = 0.5 * (vertices.min(axis=0) + vertices.max(axis=0))
                    bound = float(np.linalg.norm(vertices - centre, axis=1).max())
                    self.pieces.append(_Piece(r, link, piece, centre, bound, base))
            offset += len(geometries) - 1
        self.num_links = offset

    def depths(self, rotation: np.ndarray, position: np.ndarray) -> np.ndarray:
        """(n, robots) deepest penetration of each arm into any cloud point, metres (0: free),
        for n configurations' link frames: rotation (n, L, 3, 3), origin (n, L, 3)."""
        n = len(position)
        depth = np.zeros((n, self.num_robots))
        for item in self.pieces:
            if item.link < 0:
                rot = np.broadcast_to(item.base[0], (n, 3, 3))
                pos = np.broadcast_to(item.base[1], (n, 3))
            else:
                rot, pos = rotation[:, item.link], position[:, item.link]
            centres = np.einsum("nij,j->ni", rot, item.centre) + pos
            reach = item.bound + self.max_radius + item.piece.margin
            found = self.tree.query_ball_point(centres, reach, return_sorted=False)
            counts = np.fromiter((len(f) for f in found), dtype=np.int64, count=n)
            if not counts.any():
                continue
            rows = np.repeat(np.arange(n), counts)
            points = np.concatenate([np.asarray(f, dtype=np.int64) for f in found if f])
            local = np.einsum("mji,mj->mi", rot[rows], self.points[points] - pos[rows])
            gap = _signed_distance(item.piece, local, self.radii[points])
            piece_depth = self.radii[points] + item.piece.margin - gap
            hit = piece_depth > 0
            np.maximum.at(depth[:, item.robot], rows[hit], piece_depth[hit])
        return depth


def _signed_distance(piece: ConvexPiece, local: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """Distance from each point (m, 3, link frame) to the piece's hull, negative inside; exact
    wherever it decides a contact (+inf or a lower bound beyond radius + margin). A screen of a
    few faces (`Hull.screened_plane_value`) drops most candidates before the full plane test."""
    hull = piece.outer
    reach = radii + piece.margin
    value = hull.screened_plane_value(local, float(reach.max()))
    band = np.flatnonzero((value > 0) & (value < reach))
    if len(band):
        value[band] = _hull_distance(hull, local[band])
    return value


@dataclass(frozen=True, eq=False)
class _Cloud:
    """One cloud's points as Coal spheres in an AABB tree, and as a k-d tree."""

    radius: float
    tree: cKDTree
    spheres: coal.DynamicAABBTreeCollisionManager
    objects: list[coal.CollisionObject]  # kept alive: the manager holds pointers

    @classmethod
    def of(cls, cloud: PointsObstacle) -> _Cloud:
        points = np.asarray(cloud.points, dtype=np.float64)
        sphere = coal.Sphere(cloud.radius)
        objects = [coal.CollisionObject(sphere, coal.Transform3s(np.eye(3), p)) for p in points]
        spheres = coal.DynamicAABBTreeCollisionManager()
        for placed in objects:
            spheres.registerObject(placed)
        spheres.setup()
        return cls(cloud.radius, cKDTree(points), spheres, objects)

    def deepest(
        self, piece: ConvexPiece, rot: np.ndarray, pos: np.ndarray, middle: np.ndarray, bound: float
    ) -> float:
        """The signed distance (≤ 0) of a piece in contact, placed at (rot, pos), whose
        bounding sphere (margin included) is at `middle` with radius `bound`."""
        near = np.asarray(self.tree.query_ball_point(middle, bound + self.radius), dtype=np.int64)
        local = (self.tree.data[near] - pos) @ rot
        gap = _signed_distance(piece, local, np.full(len(near), self.radius))
        return float((gap - self.radius - piece.margin).min())


class CloudDistances:
    """Signed distance (metres, negative: penetration) from links to a scene's clouds.

    Links are numbered as `linkpairs.PairLayout` numbers them (robot-major, each base first),
    and so are the obstacles (the scene's order)."""

    def __init__(self, scene: Scene) -> None:
        self.clouds = {
            i: _Cloud.of(o) for i, o in enumerate(scene.obstacles) if isinstance(o, PointsObstacle)
        }
        self.links: list[list[tuple[ConvexPiece, coal.CollisionObject, np.ndarray, float]]] = []
        for robot in scene.robots:
            for geometry in link_geometries(resolve_urdf(robot.urdf)):
                pieces = []
                for piece in geometry.pieces:
                    vertices = piece.outer.vertices
                    centre = 0.5 * (vertices.min(axis=0) + vertices.max(axis=0))
                    bound = float(np.linalg.norm(vertices - centre, axis=1).max()) + piece.margin
                    placed = coal.CollisionObject(convex_shape(piece))
                    pieces.append((piece, placed, centre, bound))
                self.links.append(pieces)
        self._callback = coal.DistanceCallBackDefault()
        self._callback.data.request.enable_signed_distance = True

    def distances(
        self,
        rotation: np.ndarray,
        position: np.ndarray,
        pairs: tuple[np.ndarray, np.ndarray, np.ndarray],
        cap: float,
    ) -> np.ndarray:
        """The distance (m,) of each pair (row, global link, cloud obstacle index), at most
        `cap`, for link frames rotation (n, G, 3, 3) and origin (n, G, 3)."""
        row, link, obstacle = pairs
        distance = np.full(len(row), cap)
        callback = self._callback
        listed = zip(row.tolist(), link.tolist(), obstacle.tolist(), strict=True)
        for k, (r, g, o) in enumerate(listed):
            cloud, rot, pos = self.clouds[o], rotation[r, g], position[r, g]
            for piece, placed, centre, bound in self.links[g]:
                middle = rot @ centre + pos
                nearest, _ = cloud.tree.query(middle)
                if nearest - bound - cloud.radius >= distance[k]:
                    continue  # no point of the cloud comes closer than what is known
                placed.setTransform(coal.Transform3s(rot, pos))
                placed.computeAABB()
                callback.data.result.clear()
                callback.data.done = False
                cloud.spheres.distance(placed, callback)
                found = callback.data.result.min_distance
                if found <= 0:  # in contact: the deepest point by the plane test
                    found = cloud.deepest(piece, rot, pos, middle, bound)
                distance[k] = min(distance[k], found)
        return distance


def _hull_distance(hull: Hull, points: np.ndarray) -> np.ndarray:
    """Exact distance (m,) from points outside the hull to it. The nearest point lies on a
    face whose plane the point is outside of (some normal of its normal cone points at the
    point), so only those (point, face) pairs are measured: one to three per point."""
    row, face = np.nonzero(points @ hull.planes[:, :3].T + hull.planes[:, 3] > 0)
    distance = point_triangle_distance(points[row], hull.triangles[face])
    nearest = np.full(len(points), np.inf)
    np.minimum.at(nearest, row, distance)
    return nearest


def point_triangle_distance(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Euclidean distance from each point (m, 3) to its triangle (m, 3, 3) → (m,): the
    projection onto the triangle's plane where it falls inside, else the nearest edge."""
    a, b, c = (triangles[:, i] for i in range(3))  # (m, 3)
    normal = np.cross(b - a, c - a)
    twice_area = np.linalg.norm(normal, axis=1)
    unit = normal / np.where(twice_area > 0, twice_area, 1.0)[:, None]
    height = np.einsum("mk,mk->m", points - a, unit)
    foot = points - height[:, None] * unit
    inside = twice_area > 0
    for start, end in ((a, b), (b, c), (c, a)):
        inside &= np.einsum("mk,mk->m", np.cross(end - start, foot - start), unit) >= 0
    best = np.where(inside, np.abs(height), np.inf)
    for start, end in ((a, b), (b, c), (c, a)):
        edge = end - start
        length = np.maximum(np.einsum("mk,mk->m", edge, edge), 1e-300)
        along = np.clip(np.einsum("mk,mk->m", points - start, edge) / length, 0, 1)
        best = np.minimum(best, np.linalg.norm(points - start - along[:, None] * edge, axis=1))
    return best
