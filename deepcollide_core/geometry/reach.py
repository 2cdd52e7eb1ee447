"""Static reach: a fixed point and a radius that contain a link in every configuration.

A scene's checker drops the (link, obstacle) and (link, link) pairs whose reach spheres never
meet. The bound comes from the chain alone: below the deepest frame whose origin no joint can
move, each joint adds at most its origin offset (plus its travel, if prismatic) to the
distance, whatever the angles.
"""

from __future__ import annotations

import numpy as np

from deepcollide_core.rotations import rotation_from_rpy
from deepcollide_core.urdf import JointSpec

__all__ = [
    "static_reach",
]

_AXIS_TOLERANCE = 1e-9


def static_reach(
    joints: list[JointSpec], link: int, centre: np.ndarray, radius: float
) -> tuple[int, np.ndarray, float]:
    """For the sphere (centre (3,) in `link`'s frame, radius) that bounds link `link` (-1: the
    base): (frame, point (3,) in that frame, reach). The point never moves (-1 = base frame)
    and the sphere stays within `reach` of it."""
    chain = []
    k = link
    while k >= 0:
        chain.append(k)
        k = joints[k].parent
    if not any(joints[k].movable for k in chain):
        return link, centre, radius
    extra = float(np.linalg.norm(centre)) + radius
    for k in chain:
        if _origin_fixed(joints, k):
            return k, np.zeros(3), extra
        travel = max(abs(joints[k].lower), abs(joints[k].upper))
        extra += float(np.linalg.norm(joints[k].origin_xyz))
        extra += travel if joints[k].type == "prismatic" else 0.0
    return -1, np.zeros(3), extra


def _origin_fixed(joints: list[JointSpec], link: int) -> bool:
    """Whether no joint angle moves the origin of `link`'s frame: walking to the root, the
    point must lie on every revolute axis it meets and no prismatic joint may carry it."""
    point = np.zeros(3)
    k = link
    while k >= 0:
        joint = joints[k]
        if joint.type == "prismatic":
            return False
        if joint.movable:
            axis = np.asarray(joint.axis, dtype=np.float64)
            if np.linalg.norm(np.cross(point, axis / np.linalg.norm(axis))) > _AXIS_TOLERANCE:
                return False
        point = np.asarray(joint.origin_xyz) + rotation_from_rpy(joint.origin_rpy) @ point
        k = joint.parent
    return True
