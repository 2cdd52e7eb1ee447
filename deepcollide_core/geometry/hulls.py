"""Convex polytopes: the shapes PyBullet collides for links, and seeded samples of them.

A `Hull` keeps its outward face planes `n·x + b` (|n| = 1), so `plane_value` is the signed
distance to the boundary for points inside (negative) and a lower bound on the distance for
points outside; every certificate in `fitting` rests on that 1-Lipschitz function.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy.spatial import ConvexHull, QhullError

from deepcollide_core.errors import InvalidInput

__all__ = [
    "Hull",
    "circle",
    "fibonacci_sphere",
    "sample_inside",
    "union_within",
]

_SCREEN_FACES = 32
"""Faces tried on every point before the full test (see `Hull._screen`)."""
_CHUNK = 4096
"""Points per full plane test: keeps the (points × faces) temporary near 40 MB."""


@dataclass(frozen=True, eq=False)
class Hull:
    """A convex polytope with vertices (m, 3), triangles (F, 3, 3) and planes (F, 4)."""

    vertices: np.ndarray
    triangles: np.ndarray
    planes: np.ndarray
    volume: float

    @classmethod
    def of_points(cls, points: np.ndarray) -> Hull:
        """The convex hull of `points` (N, 3); flat or degenerate sets are refused."""
        try:
            hull = ConvexHull(np.asarray(points, dtype=np.float64))
        except (QhullError, ValueError) as error:
            message = f"cannot take the convex hull of {len(points)} points: {error}"
            raise InvalidInput(message) from error
        return cls(
            vertices=hull.points[hull.vertices],
            triangles=hull.points[hull.simplices],
            planes=hull.equations,
            volume=float(hull.volume),
        )

    @property
    def lower(self) -> np.ndarray:
        return self.vertices.min(axis=0)

    @property
    def upper(self) -> np.ndarray:
        return self.vertices.max(axis=0)

    @property
    def inradius_about_origin(self) -> float:
        """Radius of the largest ball about the origin inside the hull (origin must be inside)."""
        return float(-self.planes[:, 3].max())

    @cached_property
    def _screen(self) -> np.ndarray:
        """A few faces spread over the hull's list (_SCREEN_FACES, 4): most outside points fail
        one of them, so the full test runs on few points."""
        return self.planes[np.linspace(0, len(self.planes) - 1, _SCREEN_FACES).astype(int)]

    def within(self, points: np.ndarray, slack: float = 0.0) -> np.ndarray:
        """Whether n·x + b ≤ slack for every face, for points (N, 3) → (N,) bool: exactly the
        points inside for slack 0; every point within `slack` of the hull (and a few farther,
        off its corners) otherwise."""
        return self.screened_plane_value(points, slack) <= slack

    def screened_plane_value(self, points: np.ndarray, slack: float) -> np.ndarray:
        """`plane_value` (N,) of the points a few faces (`_screen`) leave within `slack`; +inf
        for the others, which some face already puts farther out than `slack`."""
        value = np.full(len(points), np.inf)
        screened = (points @ self._screen[:, :3].T + self._screen[:, 3]).max(axis=1)
        candidates = np.flatnonzero(screened <= slack)
        for start in range(0, len(candidates), _CHUNK):
            rows = candidates[start : start + _CHUNK]
            value[rows] = self.plane_value(points[rows])
        return value

    def plane_value(self, points: np.ndarray) -> np.ndarray:
        """max over faces of n·x + b for points (N, 3) → (N,): ≤ 0 exactly inside the hull."""
        return (points @ self.planes[:, :3].T + self.planes[:, 3]).max(axis=1)

    @cached_property
    def face_areas(self) -> np.ndarray:
        """Area of each triangle (F,), square metres."""
        a, b, c = (self.triangles[:, i] for i in range(3))
        return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)

    def sample_surface(self, rng: np.random.Generator, count: int) -> np.ndarray:
        """Area-weighted uniform points on the boundary, (count, 3)."""
        a, b, c = (self.triangles[:, i] for i in range(3))
        areas = self.face_areas
        face = rng.choice(len(areas), size=count, p=areas / areas.sum())
        u, v = rng.random(count), rng.random(count)
        flip = u + v > 1
        u, v = np.where(flip, 1 - u, u), np.where(flip, 1 - v, v)
        return a[face] + u[:, None] * (b[face] - a[face]) + v[:, None] * (c[face] - a[face])


def sample_inside(hulls: list[Hull], rng: np.random.Generator, count: int) -> np.ndarray:
    """Uniform points in the union of `hulls` by rejection from their bounding box, (count, 3)."""
    lower = np.min([h.lower for h in hulls], axis=0)
    upper = np.max([h.upper for h in hulls], axis=0)
    kept: list[np.ndarray] = []
    found = 0
    while found < count:
        points = rng.uniform(lower, upper, size=(4 * count, 3))
        points = points[union_within(hulls, points)]
        kept.append(points)
        found += len(points)
    return np.concatenate(kept)[:count]


def union_within(hulls: list[Hull], points: np.ndarray, slack: float = 0.0) -> np.ndarray:
    """`Hull.within` for the union of `hulls`: (N,) bool."""
    return np.any([h.within(points, slack) for h in hulls], axis=0)


def fibonacci_sphere(count: int) -> np.ndarray:
    """`count` nearly even unit vectors (count, 3), deterministic."""
    index = np.arange(count) + 0.5
    z = 1 - 2 * index / count
    angle = math.pi * (1 + math.sqrt(5)) * index
    ring = np.sqrt(1 - z * z)
    return np.stack([ring * np.cos(angle), ring * np.sin(angle), z], axis=1)


def circle(count: int) -> np.ndarray:
    """`count` unit vectors evenly around the z axis, (count, 2)."""
    angle = 2 * math.pi * np.arange(count) / count
    return np.stack([np.cos(angle), np.sin(angle)], axis=1)
