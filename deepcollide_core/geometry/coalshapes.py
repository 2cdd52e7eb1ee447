"""Convex pieces as Coal shapes: what the Coal checker and the cloud distances collide.

PyBullet collides each piece's hull inflated by its collision margin; Coal's swept-sphere
radius is that inflation, so Coal's distances are PyBullet's geometry exactly (`geometry.links`
checks the pieces against PyBullet's closest points).
"""

from __future__ import annotations

import coal

from deepcollide_core.geometry.links import ConvexPiece

__all__ = ["convex_shape"]


def convex_shape(piece: ConvexPiece) -> coal.Convex:
    """A convex piece as Coal collides it: its hull, swept by PyBullet's collision margin."""
    vertices = coal.StdVec_Vec3s()
    vertices.extend(list(piece.outer.vertices))
    shape = coal.Convex.convexHull(vertices, False, "Qt")
    shape.setSweptSphereRadius(piece.margin)
    return shape
