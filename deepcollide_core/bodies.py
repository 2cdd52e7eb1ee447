"""Static PyBullet bodies for a scene's obstacles, collision and visual (`CollisionWorld`)."""

from __future__ import annotations

import pybullet

from deepcollide_core.scene import (
    BoxObstacle,
    MeshObstacle,
    PointsObstacle,
    SphereObstacle,
    resolve_mesh,
    resolve_urdf,
)

__all__ = ["MAX_SHOWN_POINTS", "OBSTACLE_COLOUR", "add_obstacle", "show_points"]

OBSTACLE_COLOUR = (0.85, 0.35, 0.25, 1.0)


def add_obstacle(
    client: int, obstacle: BoxObstacle | SphereObstacle | MeshObstacle, visual: bool
) -> int:
    """A static PyBullet body for one obstacle (not a point cloud: `clouds.py` answers those)."""
    if isinstance(obstacle, MeshObstacle) and obstacle.urdf is not None:
        return int(
            pybullet.loadURDF(
                str(resolve_urdf(obstacle.urdf)),
                obstacle.position,
                obstacle.orientation,
                useFixedBase=True,
                globalScaling=obstacle.scale,
                physicsClientId=client,
            )
        )
    shape: dict[str, object]
    if isinstance(obstacle, BoxObstacle):
        shape = {"shapeType": pybullet.GEOM_BOX, "halfExtents": obstacle.half_extents}
    elif isinstance(obstacle, SphereObstacle):
        shape = {"shapeType": pybullet.GEOM_SPHERE, "radius": obstacle.radius}
    else:
        path = resolve_mesh(obstacle.source)
        shape = {"shapeType": pybullet.GEOM_MESH, "fileName": str(path)}
        shape["meshScale"] = [obstacle.scale] * 3
    collision = pybullet.createCollisionShape(physicsClientId=client, **shape)
    visual_shape = -1
    if visual:
        visual_shape = pybullet.createVisualShape(
            rgbaColor=OBSTACLE_COLOUR, physicsClientId=client, **shape
        )
    return int(
        pybullet.createMultiBody(
            baseMass=0,
            baseCollisionShapeIndex=collision,
            baseVisualShapeIndex=visual_shape,
            basePosition=obstacle.position,
            baseOrientation=obstacle.orientation,
            physicsClientId=client,
        )
    )


def show_points(client: int, cloud: PointsObstacle) -> None:
    """Visual-only spheres for a cloud (a rendered scene shows it; nothing collides with them):
    at most `MAX_SHOWN_POINTS`, evenly strided, since PyBullet builds each as a body."""
    shape = pybullet.createVisualShape(
        pybullet.GEOM_SPHERE, radius=cloud.radius, rgbaColor=OBSTACLE_COLOUR, physicsClientId=client
    )
    stride = -(-len(cloud.points) // MAX_SHOWN_POINTS)  # ceiling division
    points = [list(p) for p in cloud.points[::stride]]
    for start in range(0, len(points), _BATCH_BODIES):
        pybullet.createMultiBody(
            baseMass=0,
            baseVisualShapeIndex=shape,
            batchPositions=points[start : start + _BATCH_BODIES],
            physicsClientId=client,
        )


MAX_SHOWN_POINTS = 20_000
"""Points a rendered cloud shows: PyBullet builds each as a body, in time linear in their number,
and a denser picture looks no different."""
_BATCH_BODIES = 4096
"""Bodies per `createMultiBody(batchPositions=...)` call."""
