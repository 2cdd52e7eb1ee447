"""Which link pairs of a scene can touch: an exact, conservative broadphase over link spheres.

The learned `deepcollide-links` model and its labeler reason about pairs — a robot link and an
obstacle, or two links of different robots — instead of whole configurations. A pair can only
be in contact when the bounding spheres of its two shapes overlap, so every other pair is free
for certain and is never labelled, learned or evaluated.

Each link is summarised once per URDF (`link_shapes`): a bounding sphere that contains its
PyBullet hulls inflated by the collision margin, and `KEYPOINTS` points in the link frame (the
centre of its bounding box and the two extremes along each principal axis) that the pair
networks read the link's pose from. `PairLayout` holds a scene's links and obstacles as tensors
and finds the candidate pairs of a batch of link frames (`candidates`). A mesh or a point cloud
is an "object": a frame of its own (`geometry.obstacles.object_frame`) and, for the broadphase,
a few dozen parts (`geometry.obstacles.covering_parts`: a sphere and a box each), whatever its
triangles or points: a link is a candidate of an object while its sphere nears one of them.

Global link indices run robot-major with each robot's base link first, then PyBullet's link
order (`SceneKinematics.link_frames` plus the base), so global link g of robot r is local
link g − offset[r] and PyBullet link g − offset[r] − 1.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from deepcollide_core.errors import InvalidInput
from deepcollide_core.geometry.links import link_geometries
from deepcollide_core.geometry.obstacles import ObjectParts, covering_parts, object_frame
from deepcollide_core.geometry.reach import static_reach
from deepcollide_core.kinematics import SceneKinematics
from deepcollide_core.rotations import rotation_from_quaternion
from deepcollide_core.scene import (
    BoxObstacle,
    MeshObstacle,
    PointsObstacle,
    Scene,
    SphereObstacle,
    resolve_urdf,
)

__all__ = [
    "BROADPHASE_MARGIN",
    "KEYPOINTS",
    "Candidates",
    "LinkShape",
    "PairLayout",
    "link_shapes",
    "obstacle_code",
]

BROADPHASE_MARGIN = 0.01
"""Metres added to the sum of two bounding radii: a pair is a candidate while its bounding
spheres are closer than this, so float32 round-off near the bound never drops a contact."""

KEYPOINTS = 7
"""Points per link the pair networks see: the bounding-box centre and 2 extremes per axis."""


@dataclass(frozen=True)
class LinkShape:
    """One link of a URDF as the pair networks and the broadphase see it (link frame, metres).

    `link` is PyBullet's index (−1 for the base). A link without collision geometry has
    `collides` False, a zero radius and its frame origin as every keypoint.
    """

    urdf: str
    link: int
    collides: bool
    centre: tuple[float, float, float]
    radius: float
    keypoints: tuple[tuple[float, float, float], ...]

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> LinkShape:
        centre = tuple(float(v) for v in data["centre"])
        points = tuple(tuple(float(v) for v in p) for p in data["keypoints"])
        if len(centre) != 3 or len(points) != KEYPOINTS or any(len(p) != 3 for p in points):
            raise InvalidInput(f"link shape needs a 3-D centre and {KEYPOINTS} 3-D keypoints")
        return cls(
            str(data["urdf"]),
            int(data["link"]),
            bool(data["collides"]),
            (centre[0], centre[1], centre[2]),
            float(data["radius"]),
            tuple((p[0], p[1], p[2]) for p in points),
        )


def _principal_axes(points: np.ndarray) -> np.ndarray:
    """Rows = principal axes of `points` (3, 3), each signed so its largest entry is positive
    (the SVD's sign is arbitrary; stored keypoints must not depend on it)."""
    _, _, axes = np.linalg.svd(points - points.mean(axis=0), full_matrices=False)
    if axes.shape[0] < 3:  # flat or degenerate sets: complete with an orthonormal basis
        axes = np.linalg.qr(np.vstack([axes, np.eye(3)]).T)[0].T[:3]
    signs = np.sign(axes[np.arange(3), np.abs(axes).argmax(axis=1)])
    return axes * signs[:, None]


@functools.lru_cache(maxsize=32)
def link_shapes(urdf: str) -> tuple[LinkShape, ...]:
    """Every link of a URDF (base first, then PyBullet's order), summarised for pair checks."""
    shapes = []
    for geometry in link_geometries(resolve_urdf(urdf)):
        if not geometry.pieces:
            origin = (0.0, 0.0, 0.0)
            shapes.append(LinkShape(urdf, geometry.link, False, origin, 0.0, (origin,) * KEYPOINTS))
            continue
        points = np.concatenate([piece.outer.vertices for piece in geometry.pieces])
        margin = max(piece.margin for piece in geometry.pieces)
        centre = 0.5 * (points.min(axis=0) + points.max(axis=0))
        radius = float(np.linalg.norm(points - centre, axis=1).max()) + margin
        keypoints = [centre]
        for axis in _principal_axes(points):
            along = (points - centre) @ axis
            keypoints += [centre + axis * along.max(), centre + axis * along.min()]
        shapes.append(
            LinkShape(
                urdf,
                geometry.link,
                True,
                (float(centre[0]), float(centre[1]), float(centre[2])),
                radius,
                tuple((float(p[0]), float(p[1]), float(p[2])) for p in keypoints),
            )
        )
    return tuple(shapes)


def obstacle_code(obstacle: int) -> int:
    """The `b` of a link–obstacle pair: obstacles are coded −1 − index, links are ≥ 0."""
    return -1 - obstacle


@dataclass(frozen=True)
class Candidates:
    """The candidate pairs of a batch, as index tensors (all on the frames' device).

    Per kind of pair: the configuration (`*_row`) and the pair. Link–box, link–sphere and
    link–object (mesh or cloud) pairs: global link `*_link`, obstacle `*_obstacle` (its index
    in the scene). Link–link pairs: global links `link_a`, `link_b` of different robots, a's
    robot first.
    """

    box_row: torch.Tensor
    box_link: torch.Tensor
    box_obstacle: torch.Tensor
    sphere_row: torch.Tensor
    sphere_link: torch.Tensor
    sphere_obstacle: torch.Tensor
    object_row: torch.Tensor
    object_link: torch.Tensor
    object_obstacle: torch.Tensor
    link_row: torch.Tensor
    link_a: torch.Tensor
    link_b: torch.Tensor

    def pairs(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(row, a, b) of every pair, obstacles coded as `b` < 0 (`obstacle_code`)."""
        row = torch.cat([self.box_row, self.sphere_row, self.object_row, self.link_row])
        a = torch.cat([self.box_link, self.sphere_link, self.object_link, self.link_a])
        obstacles = (self.box_obstacle, self.sphere_obstacle, self.object_obstacle)
        b = torch.cat([*(-1 - o for o in obstacles), self.link_b])
        return row, a, b


class PairLayout(nn.Module):
    """A scene's links and obstacles as buffers, and the broadphase over them.

    `with_bases` completes `SceneKinematics.link_frames` with the base links; `candidates`
    finds the pairs whose bounding spheres overlap. Every buffer derives from the scene and the
    link shapes (a model's config), so none is stored with a model's weights. The link types
    (distinct (URDF, link) shapes) index the pair networks' one-hot inputs, so identical arms
    share what they learn; so do the object shapes (`object_shapes`, `obstacle_shape`).
    """

    link_type: torch.Tensor
    link_centre: torch.Tensor
    link_robot: torch.Tensor
    type_centre: torch.Tensor
    type_radius: torch.Tensor
    type_keypoints: torch.Tensor
    obstacle_position: torch.Tensor
    obstacle_rotation: torch.Tensor
    obstacle_half_extents: torch.Tensor
    obstacle_radius: torch.Tensor
    obstacle_is_box: torch.Tensor
    obstacle_is_cube: torch.Tensor
    obstacle_is_object: torch.Tensor
    obstacle_shape: torch.Tensor
    box_pairs: torch.Tensor
    box_reach: torch.Tensor
    sphere_pairs: torch.Tensor
    sphere_reach: torch.Tensor
    object_pairs: torch.Tensor
    part_pairs: torch.Tensor
    part_reach: torch.Tensor
    part_centre: torch.Tensor
    part_radius: torch.Tensor
    part_box_rotation: torch.Tensor
    part_box_centre: torch.Tensor
    part_box_half: torch.Tensor
    object_pair_of: torch.Tensor
    pair_part_start: torch.Tensor
    pair_part_count: torch.Tensor
    link_pairs: torch.Tensor
    link_reach: torch.Tensor
    base_rotation: torch.Tensor
    base_position: torch.Tensor

    def __init__(
        self,
        scene: Scene,
        kinematics: SceneKinematics,
        shapes: Sequence[LinkShape] | None = None,
    ) -> None:
        """`shapes`: the link types to use (a stored model's), in type order; by default
        `link_shapes` of the scene's URDFs in order of first appearance."""
        super().__init__()
        obstacles = scene.obstacles
        if shapes is None:
            found = {(s.urdf, s.link): s for r in scene.robots for s in link_shapes(r.urdf)}
            shapes = list(found.values())
        types = list(shapes)
        type_of = {(shape.urdf, shape.link): t for t, shape in enumerate(types)}
        link_type: list[int] = []
        link_robot: list[int] = []
        self.offsets: list[int] = []
        for r, (robot, chain) in enumerate(zip(scene.robots, kinematics.chains, strict=True)):
            self.offsets.append(len(link_type))
            for link in range(-1, len(chain.joints)):
                if (robot.urdf, link) not in type_of:
                    raise InvalidInput(f"no link shape for {robot.urdf} link {link}")
                link_type.append(type_of[(robot.urdf, link)])
                link_robot.append(r)
        self.types = types
        self.num_links = len(link_type)
        self.num_obstacles = len(obstacles)
        f32 = torch.float32
        self._constant("link_type", torch.tensor(link_type, dtype=torch.long))
        centres = [types[t].centre for t in link_type]
        self._constant("link_centre", torch.tensor(centres, dtype=f32))
        self._constant("link_robot", torch.tensor(link_robot, dtype=torch.long))
        self._constant("type_centre", torch.tensor([t.centre for t in types], dtype=f32))
        self._constant("type_radius", torch.tensor([t.radius for t in types], dtype=f32))
        self._constant(
            "type_keypoints",
            torch.tensor([t.keypoints for t in types], dtype=f32),
        )
        kind = [_kind(obstacle) for obstacle in obstacles]
        self.object_shapes: list[str] = []  # distinct object shapes, in order of appearance
        rotation, half, bound, positions, shape = [], [], [], [], []
        for i, obstacle in enumerate(obstacles):
            if isinstance(obstacle, BoxObstacle):
                rotation.append(rotation_from_quaternion(obstacle.orientation))
                half.append(list(obstacle.half_extents))
                bound.append(math.hypot(*obstacle.half_extents))
                positions.append(list(obstacle.position))
                shape.append(-1)
            elif isinstance(obstacle, SphereObstacle):
                rotation.append(rotation_from_quaternion(obstacle.orientation))
                half.append([obstacle.radius] * 3)
                bound.append(obstacle.radius)
                positions.append(list(obstacle.position))
                shape.append(-1)
            else:
                frame = object_frame(obstacle, i)
                if frame.shape not in self.object_shapes:
                    self.object_shapes.append(frame.shape)
                rotation.append(frame.rotation)
                half.append([0.0] * 3)
                bound.append(frame.bound)
                positions.append(frame.origin.tolist())
                shape.append(self.object_shapes.index(frame.shape))
        is_cube = [k == "box" and max(h) - min(h) <= 1e-9 for k, h in zip(kind, half, strict=True)]
        self._constant("obstacle_position", torch.tensor(positions, dtype=f32).reshape(-1, 3))
        self._constant(
            "obstacle_rotation", torch.tensor(np.array(rotation), dtype=f32).reshape(-1, 3, 3)
        )
        self._constant("obstacle_half_extents", torch.tensor(half, dtype=f32).reshape(-1, 3))
        self._constant("obstacle_radius", torch.tensor(bound, dtype=f32))
        self._constant("obstacle_is_box", torch.tensor([k == "box" for k in kind]).bool())
        self._constant("obstacle_is_cube", torch.tensor(is_cube, dtype=torch.bool))
        self._constant("obstacle_is_object", torch.tensor([k == "object" for k in kind]).bool())
        self._constant("obstacle_shape", torch.tensor(shape, dtype=torch.long))
        collides = [types[t].collides for t in link_type]
        anchors, reaches = _static_reach(kinematics, link_type, link_robot, self.offsets, types)
        obstacle_at = np.array(positions, dtype=np.float64).reshape(-1, 3)
        for wanted in ("box", "sphere"):
            pairs, reach = [], []
            for g in range(self.num_links):
                for o in range(self.num_obstacles):
                    if not collides[g] or kind[o] != wanted:
                        continue
                    gap = float(np.linalg.norm(anchors[g] - obstacle_at[o]))
                    if gap <= reaches[g] + bound[o] + BROADPHASE_MARGIN:  # can ever meet
                        pairs.append((g, o))
                        reach.append(types[link_type[g]].radius + bound[o] + BROADPHASE_MARGIN)
            self._constant(f"{wanted}_pairs", torch.tensor(pairs, dtype=torch.long).reshape(-1, 2))
            self._constant(f"{wanted}_reach", torch.tensor(reach, dtype=f32))
        self._object_parts(obstacles, kind, collides, anchors, reaches)
        links, link_reach = [], []
        for a in range(self.num_links):
            for b in range(self.num_links):
                if link_robot[a] >= link_robot[b] or not (collides[a] and collides[b]):
                    continue
                gap = float(np.linalg.norm(anchors[a] - anchors[b]))
                if gap <= reaches[a] + reaches[b] + BROADPHASE_MARGIN:
                    links.append((a, b))
                    radius = types[link_type[a]].radius + types[link_type[b]].radius
                    link_reach.append(radius + BROADPHASE_MARGIN)
        self._constant("link_pairs", torch.tensor(links, dtype=torch.long).reshape(-1, 2))
        self._constant("link_reach", torch.tensor(link_reach, dtype=f32))
        self._constant("base_rotation", kinematics.base_rot.to(f32).clone())
        self._constant("base_position", kinematics.base_pos.to(f32).clone())
        self.moving_links = [
            g for g in range(self.num_links) if g - self.offsets[link_robot[g]] > 0
        ]  # global index of each row of link_frames

    def _object_parts(
        self,
        obstacles: Sequence[object],
        kind: list[str],
        collides: list[bool],
        anchors: np.ndarray,
        reaches: np.ndarray,
    ) -> None:
        """The objects' parts (`part_centre`, `part_radius`; their boxes `part_box_*`) and the
        link–part pairs that can ever meet (`part_pairs`: link, part, index of its link–object
        pair in `object_pairs`), each with the distance of centres below which it is a
        candidate (`part_reach`). Each link–object pair's link–part pairs are contiguous:
        `pair_part_start`, `pair_part_count`; `object_pair_of` (G, O) is a pair's index, −1
        where a link never meets the object."""
        covers: list[ObjectParts] = []
        owner: list[int] = []
        for o, obstacle in enumerate(obstacles):
            if kind[o] == "object":
                assert isinstance(obstacle, MeshObstacle | PointsObstacle)
                covers.append(covering_parts(obstacle))
                owner += [o] * len(covers[-1].radii)

        def stacked(field: str, shape: tuple[int, ...]) -> np.ndarray:
            arrays = [getattr(cover, field) for cover in covers]
            return np.concatenate(arrays) if arrays else np.zeros((0, *shape))

        centre, radius = stacked("centres", (3,)), stacked("radii", ())
        object_pairs: dict[tuple[int, int], int] = {}
        parts, reach = [], []
        for g in range(self.num_links):
            if not collides[g]:
                continue
            link_radius = self.types[int(self.link_type[g])].radius
            gap = np.linalg.norm(centre - anchors[g], axis=1)
            for part in np.flatnonzero(gap <= reaches[g] + radius + BROADPHASE_MARGIN).tolist():
                pair = object_pairs.setdefault((g, owner[part]), len(object_pairs))
                parts.append((g, part, pair))
                reach.append(link_radius + radius[part] + BROADPHASE_MARGIN)
        pair_of = np.full((self.num_links, self.num_obstacles), -1, dtype=np.int64)
        for (g, o), pair in object_pairs.items():
            pair_of[g, o] = pair
        owners = np.array([pair for _, _, pair in parts], dtype=np.int64)
        count = np.bincount(owners, minlength=len(object_pairs))
        assert (np.diff(owners) >= 0).all()  # a pair's parts are contiguous (g-major loop)
        f32 = torch.float32
        self._constant("object_pairs", torch.tensor(list(object_pairs)).long().reshape(-1, 2))
        self._constant("part_pairs", torch.tensor(parts, dtype=torch.long).reshape(-1, 3))
        self._constant("part_reach", torch.tensor(reach, dtype=f32))
        self._constant("part_centre", torch.tensor(centre, dtype=f32).reshape(-1, 3))
        self._constant("part_radius", torch.tensor(radius, dtype=f32))
        rotation = stacked("rotations", (3, 3))
        self._constant("part_box_rotation", torch.tensor(rotation, dtype=f32).reshape(-1, 3, 3))
        box_centre = stacked("box_centres", (3,))
        self._constant("part_box_centre", torch.tensor(box_centre, dtype=f32).reshape(-1, 3))
        half = stacked("half_extents", (3,))
        self._constant("part_box_half", torch.tensor(half, dtype=f32).reshape(-1, 3))
        self._constant("object_pair_of", torch.from_numpy(pair_of))
        self._constant("pair_part_start", torch.from_numpy(np.cumsum(count) - count))
        self._constant("pair_part_count", torch.from_numpy(count))

    def near_parts(
        self, centre: torch.Tensor, link: torch.Tensor, obstacle: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(pair, part): for link–object pairs whose link sphere is centred at `centre` (m, 3),
        global `link` (m,) and `obstacle` (m,), each of the object's parts near the link's
        sphere (the broadphase's test, `_object_candidates`): its pair's position in the m
        and its index in `part_*`."""
        index = self.object_pair_of[link, obstacle]
        known = index.clamp(min=0)  # −1: a pair that never meets, with no parts
        count = torch.where(index >= 0, self.pair_part_count[known], 0)
        pair = torch.repeat_interleave(torch.arange(len(index), device=index.device), count)
        first = torch.cumsum(count, 0) - count  # each pair's first entry among the expanded
        entry = self.pair_part_start[known][pair] + (
            torch.arange(len(pair), device=index.device) - first[pair]
        )
        part = self.part_pairs[entry, 1]
        gap = centre[pair] - self.part_centre.to(centre.dtype)[part]
        near = (gap * gap).sum(dim=1) < self.part_reach.to(centre.dtype)[entry] ** 2
        return pair[near], part[near]

    def _constant(self, name: str, value: torch.Tensor) -> None:
        """A buffer that moves with the module but is not saved: it derives from the config."""
        self.register_buffer(name, value, persistent=False)

    def with_bases(self, rot: torch.Tensor, pos: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """`SceneKinematics.link_frames` (moving links) → rotation (n, G, 3, 3) and origin
        (n, G, 3) of every link, each robot's base link first."""
        n = rot.shape[0]
        dtype = rot.dtype
        all_rot = self.base_rotation.to(dtype)[self.link_robot].expand(n, -1, -1, -1).clone()
        all_pos = self.base_position.to(dtype)[self.link_robot].expand(n, -1, -1).clone()
        all_rot[:, self.moving_links] = rot
        all_pos[:, self.moving_links] = pos
        return all_rot, all_pos

    def candidates(self, rot: torch.Tensor, pos: torch.Tensor) -> Candidates:
        """Pairs whose bounding spheres are within `BROADPHASE_MARGIN` of touching, among the
        pairs that can ever meet (static reach, worked out once per scene). A handful of
        tensor operations per kind of pair, whatever the batch: what small calls pay for."""
        dtype = pos.dtype
        centres = torch.matmul(rot, self.link_centre.to(dtype)[..., None]).squeeze(-1) + pos
        found = []
        for pairs, reach in (
            (self.box_pairs, self.box_reach),
            (self.sphere_pairs, self.sphere_reach),
        ):
            points = self.obstacle_position.to(dtype).index_select(0, pairs[:, 1])
            gap = centres.index_select(1, pairs[:, 0]) - points  # (n, P, 3)
            row, p = ((gap * gap).sum(dim=2) < reach.to(dtype) ** 2).nonzero(as_tuple=True)
            picked = pairs.index_select(0, p)
            found += [row, picked[:, 0], picked[:, 1]]
        found += self._object_candidates(centres)
        pairs = self.link_pairs
        gap = centres.index_select(1, pairs[:, 0]) - centres.index_select(1, pairs[:, 1])
        row, p = ((gap * gap).sum(dim=2) < self.link_reach.to(dtype) ** 2).nonzero(as_tuple=True)
        picked = pairs.index_select(0, p)
        found += [row, picked[:, 0], picked[:, 1]]
        return Candidates(*found)

    def _object_candidates(self, centres: torch.Tensor) -> list[torch.Tensor]:
        """(row, link, obstacle) of the link–object pairs with a part near the link's sphere
        (once each, however many of its parts are)."""
        parts, count = self.part_pairs, len(self.object_pairs)
        points = self.part_centre.to(centres.dtype).index_select(0, parts[:, 1])
        gap = centres.index_select(1, parts[:, 0]) - points
        near = (gap * gap).sum(dim=2) < self.part_reach.to(centres.dtype) ** 2
        row, p = near.nonzero(as_tuple=True)
        key = torch.unique(row * count + parts[p, 2])  # sorted: configuration-major
        picked = self.object_pairs.index_select(0, key % max(count, 1))
        return [key // max(count, 1), picked[:, 0], picked[:, 1]]

    def robot_link(self, g: int) -> tuple[int, int]:
        """(robot, PyBullet link index) of global link g."""
        robot = int(self.link_robot[g])
        return robot, g - self.offsets[robot] - 1


def _kind(obstacle: object) -> str:
    """Which pair network an obstacle meets: "box", "sphere" or "object" (a mesh or cloud)."""
    if isinstance(obstacle, BoxObstacle):
        return "box"
    return "sphere" if isinstance(obstacle, SphereObstacle) else "object"


def _static_reach(
    kinematics: SceneKinematics,
    link_type: list[int],
    link_robot: list[int],
    offsets: list[int],
    types: list[LinkShape],
) -> tuple[np.ndarray, np.ndarray]:
    """Per global link: a world point (G, 3) its bounding sphere never gets further from than
    its reach (G,), whatever the joint angles (`geometry.reach.static_reach`)."""
    with torch.no_grad():
        zero = torch.zeros(1, kinematics.dof, dtype=torch.float64)
        rot0, pos0 = kinematics.link_frames(zero)
    link_start = np.cumsum([0] + [len(c.joints) for c in kinematics.chains])
    anchors, reaches = [], []
    for g, (t, r) in enumerate(zip(link_type, link_robot, strict=True)):
        chain, shape = kinematics.chains[r], types[t]
        frame, point, reach = static_reach(
            chain.joints, g - offsets[r] - 1, np.array(shape.centre), shape.radius
        )
        if frame < 0:  # a point of the base frame
            rotation = kinematics.base_rot[r].numpy()
            origin = kinematics.base_pos[r].numpy()
        else:  # a frame whose origin no joint moves: where it is at q = 0 is where it always is
            k = int(link_start[r]) + frame
            rotation, origin = rot0[0, k].numpy(), pos0[0, k].numpy()
        anchors.append(rotation @ point + origin)
        reaches.append(reach)
    return np.array(anchors).reshape(-1, 3), np.array(reaches)
