"""Batched forward kinematics of a whole scene in torch (CPU or GPU).

The paper's features are the world positions of every moving link's centre of mass
(PyBullet's `getLinkState(...)[0]`), which sit off the joint axes and therefore carry the
link orientations that frame origins lose (findings.md). `SceneKinematics` computes them
from joint angles so that a stored model answers raw configurations.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from deepcollide_core.rotations import rotation_from_quaternion, rotation_from_rpy
from deepcollide_core.scene import Scene, resolve_urdf
from deepcollide_core.urdf import JointSpec, parse_urdf

SMALL_BATCH = 256
"""Batches up to this many configurations take the homogeneous-transform walk."""

__all__ = [
    "SMALL_BATCH",
    "RobotChain",
    "SceneKinematics",
]

SMALL_BATCH = 256
"""Batches up to this many configurations take the homogeneous-transform walk."""


def _skew(axis: np.ndarray) -> np.ndarray:
    """K with K·v = axis × v."""
    x, y, z = axis
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


class RobotChain:
    """One arm: base pose plus its joints in PyBullet link order."""

    def __init__(
        self,
        base_position: tuple[float, float, float],
        base_orientation: tuple[float, float, float, float],
        joints: list[JointSpec],
        urdf: str = "",
    ) -> None:
        self.base_position = base_position
        self.base_orientation = base_orientation
        self.joints = joints
        self.urdf = urdf

    @property
    def movable(self) -> list[JointSpec]:
        return [j for j in self.joints if j.movable]

    def to_config(self) -> dict[str, Any]:
        return {
            "urdf": self.urdf,
            "base_position": list(self.base_position),
            "base_orientation": list(self.base_orientation),
            "joints": [j.to_dict() for j in self.joints],
        }

    @classmethod
    def from_config(cls, cfg: dict[str, Any]) -> RobotChain:
        bp = [float(v) for v in cfg["base_position"]]
        bo = [float(v) for v in cfg["base_orientation"]]
        return cls(
            (bp[0], bp[1], bp[2]),
            (bo[0], bo[1], bo[2], bo[3]),
            [JointSpec.from_dict(j) for j in cfg["joints"]],
            str(cfg.get("urdf", "")),
        )


@dataclass(frozen=True)
class _Step:
    """One joint of a chain walk: its flat link index (in the first robot of the group), its
    parent's step (−1: the base), its column among the robot's joint angles (−1: fixed)."""

    link: int
    parent: int
    column: int
    prismatic: bool


@dataclass(frozen=True)
class _ChainGroup:
    """Robots with identical joint chains, walked together by `SceneKinematics._walk`."""

    robots: list[int]
    steps: list[_Step]
    columns: torch.Tensor  # (R_g · J_movable,) columns of q, robot-major
    robot_index: torch.Tensor  # (R_g,)
    links: list[int]  # flat link indices of the walk's output, robot-major
    in_order: bool  # the group is every robot, in scene order
    angle_of_joint: torch.Tensor  # (J,) column of each joint among the angles; J_movable: fixed
    revolute_mask: torch.Tensor  # (J,) 1.0 for revolute joints
    prismatic_mask: torch.Tensor  # (J,) 1.0 for prismatic joints
    fixed: bool  # some joint is fixed
    revolute: bool  # some joint is revolute
    prismatic: bool  # some joint is prismatic


def _chain_groups(chains: list[RobotChain]) -> list[_ChainGroup]:
    """Group identical chains (same joints, in order), keeping each robot's flat indices."""
    link_start = np.cumsum([0] + [len(c.joints) for c in chains])
    column_start = np.cumsum([0] + [len(c.movable) for c in chains])
    keyed: dict[tuple[JointSpec, ...], list[int]] = {}
    for r, chain in enumerate(chains):
        keyed.setdefault(tuple(chain.joints), []).append(r)
    groups = []
    for joints, robots in keyed.items():
        first, steps, column = int(link_start[robots[0]]), [], 0
        for j, joint in enumerate(joints):
            moving = joint.movable
            steps.append(
                _Step(first + j, joint.parent, column if moving else -1, joint.type == "prismatic")
            )
            column += int(moving)
        columns = [int(column_start[r]) + c for r in robots for c in range(column)]
        links = [int(link_start[r]) + j for r in robots for j in range(len(joints))]
        kinds = [joint.type for joint in joints]
        revolute = [float(k in ("revolute", "continuous")) for k in kinds]
        prismatic = [float(k == "prismatic") for k in kinds]
        groups.append(
            _ChainGroup(
                robots,
                steps,
                torch.tensor(columns, dtype=torch.long),
                torch.tensor(robots, dtype=torch.long),
                links,
                robots == list(range(len(chains))),
                torch.tensor([s.column if s.column >= 0 else column for s in steps]),
                torch.tensor(revolute),
                torch.tensor(prismatic),
                any(k == "fixed" for k in kinds),
                any(revolute),
                any(prismatic),
            )
        )
    return groups


class SceneKinematics(nn.Module):
    """q (n, dof) → link COM world positions (n, feature_dim), robot-major, link, xyz.

    Every constant (joint origins, axes, COM offsets, base poses) is a buffer, so `.to(device)`
    and `.to(dtype)` move the whole chain; the Python loop runs over links, each step batched.
    """

    lower: torch.Tensor
    upper: torch.Tensor
    chain_mats: torch.Tensor
    axes: torch.Tensor
    coms: torch.Tensor
    base_rot: torch.Tensor
    base_pos: torch.Tensor

    def __init__(self, chains: list[RobotChain]) -> None:
        super().__init__()
        self.chains = chains
        self.num_robots = len(chains)
        self._joint_counts = [len(c.movable) for c in chains]
        self._link_counts = [len(c.joints) for c in chains]
        self.dof = sum(self._joint_counts)
        self.feature_dim = 3 * sum(self._link_counts)
        lower = [j.lower for c in chains for j in c.movable]
        upper = [j.upper for c in chains for j in c.movable]
        self.register_buffer("lower", torch.tensor(lower, dtype=torch.float64))
        self.register_buffer("upper", torch.tensor(upper, dtype=torch.float64))
        # Per link of the flat list (robot-major): its joint type and constant transforms.
        kinds: list[str] = []
        origin_rot, origin_pos, axes, coms = [], [], [], []
        base_rot, base_pos = [], []
        for chain in chains:
            base_rot.append(rotation_from_quaternion(chain.base_orientation))
            base_pos.append(chain.base_position)
            for joint in chain.joints:
                kinds.append(joint.type)
                origin_rot.append(rotation_from_rpy(joint.origin_rpy))
                origin_pos.append(joint.origin_xyz)
                axis = np.asarray(joint.axis, dtype=np.float64)
                axes.append(axis / max(float(np.linalg.norm(axis)), 1e-12))
                coms.append(joint.com_xyz)
        self._groups = _chain_groups(chains)
        # Every flat link's transform as constant parts: P0 + sin q·P1 + (1 − cos q)·P2 + q·P3.
        self.link_parts = np.zeros((len(kinds), 4, 4, 4))
        for link, (rot, axis, kind) in enumerate(zip(origin_rot, axes, kinds, strict=True)):
            skew = np.zeros((3, 3)) if kind in ("fixed", "prismatic") else _skew(axis)
            self.link_parts[link, 0, :3, :3] = rot
            self.link_parts[link, 0, :3, 3] = origin_pos[link]
            self.link_parts[link, 0, 3, 3] = 1.0
            self.link_parts[link, 1, :3, :3] = rot @ skew
            self.link_parts[link, 2, :3, :3] = rot @ skew @ skew
            self.link_parts[link, 3, :3, 3] = rot @ axis if kind == "prismatic" else 0.0
        self.base_transforms = np.zeros((len(chains), 4, 4))
        self.base_transforms[:, :3, :3] = np.array(base_rot).reshape(-1, 3, 3)
        self.base_transforms[:, :3, 3] = np.array(base_pos, dtype=np.float64).reshape(-1, 3)
        self.base_transforms[:, 3, 3] = 1.0
        for index, group in enumerate(self._groups):
            steps = [step.link for step in group.steps]
            parts = self.link_parts[steps].transpose(1, 0, 2, 3)  # (4, J, 4, 4)
            base = self.base_transforms[group.robots]
            self.register_buffer(f"_parts_{index}", torch.tensor(parts, dtype=torch.float64))
            self.register_buffer(f"_base_{index}", torch.tensor(base, dtype=torch.float64))
        walked = [link for group in self._groups for link in group.links]
        self._group_order = torch.tensor(np.argsort(walked), dtype=torch.long)
        f64 = torch.float64
        chain_mats: list[np.ndarray] = []
        for rot, axis, kind in zip(origin_rot, axes, kinds, strict=True):
            skew = np.zeros((3, 3)) if kind in ("fixed", "prismatic") else _skew(axis)
            offset = np.asarray(origin_pos[len(chain_mats)], dtype=np.float64)[:, None]
            chain_mats.append(np.concatenate([rot, rot @ skew, rot @ skew @ skew, offset], axis=1))
        self.register_buffer("chain_mats", torch.tensor(np.array(chain_mats), dtype=f64))
        self.register_buffer("axes", torch.tensor(np.array(axes), dtype=f64))
        self.register_buffer("coms", torch.tensor(np.array(coms), dtype=f64))
        self.register_buffer("base_rot", torch.tensor(np.array(base_rot), dtype=f64))
        self.register_buffer("base_pos", torch.tensor(np.array(base_pos), dtype=f64))

    @classmethod
    def from_scene(cls, scene: Scene) -> SceneKinematics:
        chains = []
        for robot in scene.robots:
            _, joints = parse_urdf(resolve_urdf(robot.urdf))
            chains.append(
                RobotChain(robot.base_position, robot.base_orientation, joints, robot.urdf)
            )
        return cls(chains)

    def to_config(self) -> dict[str, Any]:
        return {"robots": [c.to_config() for c in self.chains]}

    @classmethod
    def from_config(cls, cfg: dict[str, Any]) -> SceneKinematics:
        return cls([RobotChain.from_config(c) for c in cfg["robots"]])

    def joint_slice(self, robot: int) -> slice:
        start = sum(self._joint_counts[:robot])
        return slice(start, start + self._joint_counts[robot])

    def feature_slice(self, robot: int) -> slice:
        start = 3 * sum(self._link_counts[:robot])
        return slice(start, start + 3 * self._link_counts[robot])

    def link_frames(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """World rotation (n, L, 3, 3) and origin (n, L, 3) of every link frame.

        A revolute link's rotation is R_parent · O · (I + sin q·K + (1 − cos q)·K²) (Rodrigues
        with the axis' skew matrix K) and its origin p_parent + R_parent · t, computed as ONE
        product of R_parent with the constant [O | O·K | O·K² | t]: batched 3×3 products are
        slow, a (·, 3) × (3, 10) matrix product is not. Robots with the same chain (identical
        arms) are walked together, one step per joint for all of them: the Python loop, and with
        it the per-call cost at small batches, does not grow with the number of identical arms.
        Up to `SMALL_BATCH` configurations, where a call costs its number of tensor operations,
        the same frames come from 4×4 homogeneous products instead (`_walk_small`): a third of
        the operations, and slower than the walk above only at large batches.
        """
        n, dtype = q.shape[0], q.dtype
        walk = self._walk_small if n <= SMALL_BATCH else self._walk
        rots, poss = [], []
        for index, group in enumerate(self._groups):
            rot, pos = walk(q, group, index, dtype)  # (n, R_g, J, 3, 3), (n, R_g, J, 3)
            rots.append(rot.reshape(n, -1, 3, 3))
            poss.append(pos.reshape(n, -1, 3))
        if len(self._groups) == 1 and self._groups[0].in_order:
            return rots[0], poss[0]
        order = self._group_order.to(q.device)
        return torch.cat(rots, 1).index_select(1, order), torch.cat(poss, 1).index_select(1, order)

    def _walk_small(
        self, q: torch.Tensor, group: _ChainGroup, index: int, dtype: torch.dtype
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """`_walk` by homogeneous transforms: every joint's 4×4 transform built at once from
        constant parts weighted by sin q, 1 − cos q and q, then one product per joint."""
        n, count = q.shape[0], len(group.robots)
        parts = getattr(self, f"_parts_{index}").to(dtype)  # (4, J, 4, 4)
        angles = q.index_select(1, group.columns.to(q.device)).reshape(n, count, -1)
        if group.fixed:  # a zero angle for every fixed joint
            angles = torch.cat([angles, angles.new_zeros(n, count, 1)], dim=2)
            angles = angles.index_select(2, group.angle_of_joint.to(q.device))
        transform = parts[0]
        if group.revolute:
            weight = group.revolute_mask.to(dtype=dtype, device=q.device)
            transform = torch.addcmul(
                transform, (torch.sin(angles) * weight)[..., None, None], parts[1]
            )
            cosine = ((1.0 - torch.cos(angles)) * weight)[..., None, None]
            transform = torch.addcmul(transform, cosine, parts[2])
        if group.prismatic:
            weight = group.prismatic_mask.to(dtype=dtype, device=q.device)
            transform = torch.addcmul(transform, (angles * weight)[..., None, None], parts[3])
        transform = transform.expand(n, count, -1, 4, 4)
        base = getattr(self, f"_base_{index}").to(dtype)[None]  # (1, R_g, 4, 4)
        frames: list[torch.Tensor] = []
        for j, step in enumerate(group.steps):
            parent = base if step.parent < 0 else frames[step.parent]
            frames.append(torch.matmul(parent, transform[:, :, j]).expand(n, count, 4, 4))
        stacked = torch.stack(frames, dim=2)  # (n, R_g, J, 4, 4)
        return stacked[..., :3, :3], stacked[..., :3, 3]

    def _walk(
        self, q: torch.Tensor, group: _ChainGroup, index: int, dtype: torch.dtype
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Frames of every link of a group of identical robots, one joint at a time."""
        n, count = q.shape[0], len(group.robots)
        angles = q.index_select(1, group.columns.to(q.device)).reshape(n, count, -1)
        sin, cos = torch.sin(angles), 1.0 - torch.cos(angles)
        base = group.robot_index.to(q.device)
        base_rot = self.base_rot.to(dtype).index_select(0, base)[None]  # (1, R_g, 3, 3)
        base_pos = self.base_pos.to(dtype).index_select(0, base)[None]
        chain = self.chain_mats.to(dtype)  # (L, 3, 10): [O | O·K | O·K² | origin offset]
        axes = self.axes.to(dtype)
        rots: list[torch.Tensor] = []
        poss: list[torch.Tensor] = []
        for step in group.steps:
            p_rot = base_rot if step.parent < 0 else rots[step.parent]
            p_pos = base_pos if step.parent < 0 else poss[step.parent]
            products = torch.matmul(p_rot, chain[step.link])  # (·, R_g, 3, 10)
            rot = products[..., 0:3]
            pos = p_pos + products[..., 9]
            if step.column >= 0 and step.prismatic:
                pos = pos + torch.matmul(rot, axes[step.link]) * angles[:, :, step.column, None]
            elif step.column >= 0:
                s = sin[:, :, step.column, None, None]
                c = cos[:, :, step.column, None, None]
                rot = torch.addcmul(
                    torch.addcmul(rot, s, products[..., 3:6]), c, products[..., 6:9]
                )
            rots.append(rot.expand(n, count, 3, 3))
            poss.append(pos.expand(n, count, 3))
        return torch.stack(rots, dim=2), torch.stack(poss, dim=2)

    def chain_table(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per flat link: its parent (flat link, or −1 − robot for the robot's base), the
        column of q that drives it (−1 if fixed) and its kind (0 fixed, 1 revolute or
        continuous, 2 prismatic): with `link_parts` and `base_transforms`, the whole chain as
        arrays for compiled code."""
        parents, columns, kinds = [], [], []
        link_offset, column = 0, 0
        for r, chain in enumerate(self.chains):
            for joint in chain.joints:
                parents.append(-1 - r if joint.parent < 0 else link_offset + joint.parent)
                columns.append(column if joint.movable else -1)
                column += int(joint.movable)
                kinds.append({"fixed": 0, "prismatic": 2}.get(joint.type, 1))
            link_offset += len(chain.joints)
        return np.array(parents), np.array(columns), np.array(kinds)

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        rot, pos = self.link_frames(q)
        com = pos + (rot @ self.coms.to(q.dtype)[None, :, :, None]).squeeze(-1)
        return com.reshape(q.shape[0], self.feature_dim)
