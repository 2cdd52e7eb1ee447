"""A conservative geometric collision checker: each link covered by spheres (peers.md §1).

`fit_sphere_model` covers every link of a URDF (its PyBullet convex hulls) once: an OUTER set
that contains the link, so at margin 0 the checker never misses a contact PyBullet reports,
and an INNER set inside it, so an inner overlap is a certain contact. `load_or_fit` caches the
fit as JSON under a key made of the URDF's content hash and the fit options; the package
ships the fits of the robots the generator and the examples use (`SHIPPED_COVERINGS`).

`SphereChecker` answers a scene's configurations in batches with the paper's label rule
(README: robot–obstacle and robot–robot, no self-collision, no floor). Per scene it keeps
only the (link, obstacle) and (link, link) pairs that can ever meet (static reach), tests each
link's bounding sphere first and refines only the pairs whose bounds overlap.
"""

from __future__ import annotations

import bisect
import dataclasses
import hashlib
import json
import math
import os
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from deepcollide_core.errors import IncompatibleModel, InvalidInput
from deepcollide_core.geometry.distances import (
    point_box_distance,
    sphere_box_distance,
    sphere_sphere_distance,
)
from deepcollide_core.geometry.fitting import FitOptions, LinkSpheres, fit_link
from deepcollide_core.geometry.links import link_geometries, mesh_paths
from deepcollide_core.geometry.obstacles import BoundingBox, bounding_boxes
from deepcollide_core.geometry.reach import static_reach
from deepcollide_core.kinematics import SceneKinematics
from deepcollide_core.rotations import rotation_from_quaternion
from deepcollide_core.scene import BoxObstacle, MeshObstacle, Scene, SphereObstacle, resolve_urdf
from deepcollide_core.urdf import JointSpec, parse_urdf

__all__ = [
    "FIT_PRESETS",
    "FORMAT_VERSION",
    "SHIPPED_COVERINGS",
    "SHIPPED_URDFS",
    "SphereChecker",
    "SphereModel",
    "SphereResult",
    "cache_key",
    "fit_sphere_model",
    "load_or_fit",
    "scene_fits",
    "urdf_content_hash",
    "write_fit",
]

FORMAT_VERSION = 1
SHIPPED_COVERINGS = Path(__file__).parent / "geometry" / "coverings"
"""Fits the package ships (`SHIPPED_URDFS` at the `full` preset, `deepcollide coverings`
writes them): a scene of those robots trains without fitting first (≈ 40 s a Kuka on two
cores). `load_or_fit` takes one only if its key, URDF content hash and options all match."""
SHIPPED_URDFS = ("kuka_iiwa/model.urdf", "franka_panda/panda.urdf")
FIT_PRESETS: dict[str, FitOptions] = {
    "full": FitOptions(),
    "quick": FitOptions(
        iterations=60,
        surface_samples=6000,
        interior_samples=2000,
        probe_samples=8000,
        resolution=2.5e-4,
    ),
}
"""Named fit options: `full` is the default fit (≈ 40 s a Kuka on two cores), `quick` a
coarser one (≈ 5 s) that is just as certified, only a little more conservative."""
_ARRAYS = ("outer_centres", "outer_radii", "inner_centres", "inner_radii", "bound_centre")


def urdf_content_hash(urdf: str) -> str:
    """sha256 of a pybullet_data URDF and every collision mesh it names: equal files, equal fit."""
    path = resolve_urdf(urdf)
    digest = hashlib.sha256(path.read_bytes())
    for mesh in mesh_paths(path):
        digest.update(mesh.name.encode())
        digest.update(mesh.read_bytes())
    return digest.hexdigest()


def cache_key(urdf_hash: str, options: FitOptions) -> str:
    """File-name-safe key of one fit: the URDF's content hash plus everything that shapes it."""
    settings = json.dumps({"v": FORMAT_VERSION, **dataclasses.asdict(options)}, sort_keys=True)
    return f"spheres-{urdf_hash[:16]}-{hashlib.sha256(settings.encode()).hexdigest()[:12]}"


@dataclass(frozen=True, eq=False)
class SphereModel:
    """The coverings of every link of one URDF: base link first, then PyBullet link order."""

    urdf: str
    urdf_hash: str
    options: FitOptions
    link_names: list[str]
    links: list[LinkSpheres]
    fit_seconds: float

    @property
    def key(self) -> str:
        return cache_key(self.urdf_hash, self.options)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready; floats are written with repr, so `from_dict` restores them bit for bit."""
        return {
            "format_version": FORMAT_VERSION,
            "urdf": self.urdf,
            "urdf_hash": self.urdf_hash,
            "options": dataclasses.asdict(self.options),
            "fit_seconds": self.fit_seconds,
            "links": [
                {"name": name, **_link_to_dict(link)}
                for name, link in zip(self.link_names, self.links, strict=True)
            ],
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> SphereModel:
        """Inverse of `to_dict`; a dict of another format version or shape is refused."""
        try:
            if data["format_version"] != FORMAT_VERSION:
                raise IncompatibleModel(
                    f"sphere model format {data['format_version']}, expected {FORMAT_VERSION}"
                )
            return cls(
                urdf=str(data["urdf"]),
                urdf_hash=str(data["urdf_hash"]),
                options=FitOptions(**data["options"]),
                link_names=[str(link["name"]) for link in data["links"]],
                links=[_link_from_dict(link) for link in data["links"]],
                fit_seconds=float(data["fit_seconds"]),
            )
        except (KeyError, TypeError, ValueError) as error:
            raise IncompatibleModel(f"not a sphere model: {error!r}") from error


def _link_to_dict(link: LinkSpheres) -> dict[str, Any]:
    fields = dataclasses.asdict(link)
    return {k: v.tolist() if isinstance(v, np.ndarray) else float(v) for k, v in fields.items()}


def _link_from_dict(data: dict[str, Any]) -> LinkSpheres:
    values = {k: v for k, v in data.items() if k != "name"}
    for name in _ARRAYS:
        values[name] = np.array(values[name], dtype=np.float64)
    values["outer_centres"] = values["outer_centres"].reshape(-1, 3)
    values["inner_centres"] = values["inner_centres"].reshape(-1, 3)
    return LinkSpheres(**values)


def fit_sphere_model(urdf: str, options: FitOptions | None = None) -> SphereModel:
    """Fit both coverings for every link of a pybullet_data URDF (tens of seconds per arm)."""
    options = options or FitOptions()
    start = time.perf_counter()
    geometries = link_geometries(resolve_urdf(urdf))
    links = [fit_link(geometry, options) for geometry in geometries]
    return SphereModel(
        urdf=urdf,
        urdf_hash=urdf_content_hash(urdf),
        options=options,
        link_names=[g.name for g in geometries],
        links=links,
        fit_seconds=time.perf_counter() - start,
    )


def load_or_fit(
    urdf: str, directory: Path | None, options: FitOptions | None = None
) -> SphereModel:
    """The fit for `urdf` from `directory/<key>.json`; when missing there, the package's own
    fit of that key (`SHIPPED_COVERINGS`) or a new one, written there (`directory` None: no
    cache, the shipped fit or a new one).

    A file that does not parse or belongs to other content is refitted and replaced: the key
    already names the content, so a mismatch can only be a damaged or hand-edited file.
    """
    options = options or FitOptions()
    urdf_hash = urdf_content_hash(urdf)
    name = f"{cache_key(urdf_hash, options)}.json"
    cached = None if directory is None else _read_fit(directory / name, urdf_hash, options)
    if cached is not None:
        return cached
    shipped = _read_fit(SHIPPED_COVERINGS / name, urdf_hash, options)
    model = shipped or fit_sphere_model(urdf, options)
    if directory is not None:
        write_fit(model, directory)
    return model


def scene_fits(
    scene: Scene, directory: Path | None, options: FitOptions | None = None
) -> dict[str, SphereModel]:
    """Each distinct URDF of `scene` → its fit (`load_or_fit`), in name order."""
    urdfs = sorted({robot.urdf for robot in scene.robots})
    return {urdf: load_or_fit(urdf, directory, options) for urdf in urdfs}


def write_fit(model: SphereModel, directory: Path) -> Path:
    """`model` as `directory/<its key>.json`, atomically: concurrent readers see the old file
    or the whole new one."""
    path = directory / f"{cache_key(model.urdf_hash, model.options)}.json"
    directory.mkdir(parents=True, exist_ok=True)
    partial = path.with_suffix(f".{os.getpid()}.tmp")
    partial.write_text(json.dumps(model.to_dict()))
    partial.replace(path)
    return path


def _read_fit(path: Path, urdf_hash: str, options: FitOptions) -> SphereModel | None:
    if not path.is_file():
        return None
    try:
        model = SphereModel.from_dict(json.loads(path.read_text()))
    except (json.JSONDecodeError, IncompatibleModel):
        return None
    return model if model.urdf_hash == urdf_hash and model.options == options else None


@dataclass
class SphereResult:
    """Answers for n configurations, with the paper's term names.

    `clearance` is the signed sphere-surface distance after the margin, minimised over every
    counted pair (negative = overlap; then it is the deepest one, exactly). Pairs decided by
    their links' bounding spheres count with that distance and statically pruned pairs with
    their reach spheres' distance, both lower bounds: a positive clearance is a lower bound on
    the covering's clearance. +inf when no pair can ever meet.
    """

    collision: torch.Tensor  # (n,) bool
    terms: torch.Tensor  # (n, T) bool, columns as `term_names`
    term_names: list[str]
    clearance: torch.Tensor  # (n,) float32, metres


class _Pairs:
    """One kind of pair test, (first, second) index tensors sorted by static slack (the margin
    a pair needs before it could ever meet), so the live pairs at a margin are a prefix found
    by `bisect` on the host: no tensor op, no device sync. `flat` indexes (first, second) in a
    row-major (first × second-count) table; `floor[i, t]` is the least slack of term t among
    pairs i and after, a lower bound on the distance of the pairs a call leaves out."""

    def __init__(
        self,
        first: np.ndarray,
        second: np.ndarray,
        width: int,
        term: np.ndarray,
        slack: np.ndarray,
        terms: int,
    ) -> None:
        order = np.argsort(slack, kind="stable")
        self.slack: list[float] = slack[order].tolist()
        self.first = torch.as_tensor(first[order], dtype=torch.long)
        self.second = torch.as_tensor(second[order], dtype=torch.long)
        self.flat = self.first * width + self.second
        self.term = torch.as_tensor(term[order], dtype=torch.long)
        floor = np.full((len(order) + 1, terms), math.inf)
        for i in range(len(order) - 1, -1, -1):
            floor[i] = floor[i + 1]
            floor[i, term[order[i]]] = min(floor[i, term[order[i]]], slack[order[i]])
        self.floor = torch.as_tensor(floor, dtype=torch.float32)

    def live(self, margin: float) -> int:
        """How many pairs can meet when every robot sphere grows by `margin`."""
        return bisect.bisect_left(self.slack, margin)

    def to(self, device: torch.device) -> None:
        self.first, self.second, self.flat, self.term, self.floor = (
            t.to(device) for t in (self.first, self.second, self.flat, self.term, self.floor)
        )


@dataclass(frozen=True)
class _Link:
    """One link with collision geometry, as the checker orders them: moving links first."""

    spheres: LinkSpheres
    robot: int
    frame: int  # index into the kinematics' links; -1 for a base link
    base_rotation: np.ndarray  # (3, 3) the robot's base pose (used for base links)
    base_position: np.ndarray  # (3,)
    anchor: np.ndarray  # (3,) world point the link never leaves `reach` of
    reach: float


def _boxes_and_spheres(scene: Scene) -> tuple[list[BoundingBox], np.ndarray, np.ndarray]:
    """The scene's obstacles as boxes and spheres (centres (S, 3), radii (S,)): boxes and
    spheres as they are, each point of a cloud a sphere, each convex piece of a mesh its
    bounding box (`geometry.obstacles.bounding_boxes`: conservative)."""
    boxes: list[BoundingBox] = []
    centres: list[np.ndarray] = []
    radii: list[np.ndarray] = []
    for obstacle in scene.obstacles:
        if isinstance(obstacle, BoxObstacle):
            rotation = rotation_from_quaternion(obstacle.orientation)
            half = np.asarray(obstacle.half_extents, dtype=np.float64)
            boxes.append(BoundingBox(rotation, np.asarray(obstacle.position), half))
        elif isinstance(obstacle, MeshObstacle):
            boxes += bounding_boxes(obstacle)
        elif isinstance(obstacle, SphereObstacle):
            centres.append(np.asarray([obstacle.position], dtype=np.float64))
            radii.append(np.array([obstacle.radius]))
        else:
            centres.append(np.asarray(obstacle.points, dtype=np.float64))
            radii.append(np.full(len(obstacle.points), obstacle.radius))
    sphere_centres = np.concatenate(centres) if centres else np.zeros((0, 3))
    return boxes, sphere_centres, np.concatenate(radii) if radii else np.zeros(0)


class SphereChecker(nn.Module):
    """Batched conservative checker of one scene: q (n, dof) radians, robot-major → SphereResult.

    Buffers hold every constant, so `.to(device)` moves it; all work is float32 and vectorised
    over configurations (Python loops only over the three pair kinds). Below, G counts the
    links with collision geometry over all arms (the Gm moving ones first, then the base
    links, whose spheres are stored in world coordinates since they never move), K the spheres
    per link, B the boxes and S the spherical obstacles.
    """

    frames: torch.Tensor  # (Gm,) index into the kinematics' links
    is_base: torch.Tensor  # (G,) bool
    bound_centres: torch.Tensor  # (G, 3) link frame (world for base links)
    outer_centres: torch.Tensor  # (G, K, 3) link frame (world for base links)
    outer_radii: torch.Tensor  # (G, K)
    outer_spread: torch.Tensor  # (G, K) |centre − bound centre|
    inner_centres: torch.Tensor
    inner_radii: torch.Tensor
    inner_spread: torch.Tensor
    box_axes: torch.Tensor  # (3, 3B): columns 3b..3b+2 are box b's axes (x·R_b = local)
    box_offsets: torch.Tensor  # (B, 3) t_b·R_b, so local = x·R_b − offset_b
    box_rotations: torch.Tensor  # (B, 3, 3) box → world
    box_positions: torch.Tensor  # (B, 3)
    box_half_extents: torch.Tensor  # (B, 3)
    obstacle_sphere_positions: torch.Tensor  # (S, 3)
    obstacle_sphere_radii: torch.Tensor  # (S,)

    def __init__(self, scene: Scene, models: Mapping[str, SphereModel]) -> None:
        super().__init__()
        self.scene = scene
        self.num_robots = len(scene.robots)
        self.term_names = [f"arm{r}-env" for r in range(self.num_robots)] + [
            f"arm{i}-arm{j}" for i in range(self.num_robots) for j in range(i + 1, self.num_robots)
        ]
        kinematics = SceneKinematics.from_scene(scene)
        links = _scene_links(scene, models, kinematics)
        self.kinematics = kinematics.to(torch.float32)
        self.dof = kinematics.dof
        self.robot_of_link = np.array([link.robot for link in links])
        moving = [link.frame for link in links if link.frame >= 0]
        self._all_frames = moving == list(range(sum(len(c.joints) for c in kinematics.chains)))
        self._moving = len(moving)
        self._has_bases = len(links) > len(moving)
        f32 = torch.float32
        self.register_buffer("frames", torch.as_tensor(moving, dtype=torch.long))
        self.register_buffer("is_base", torch.as_tensor([link.frame < 0 for link in links]))
        bound = np.array([_placed(link, link.spheres.bound_centre) for link in links])
        self.register_buffer("bound_centres", torch.as_tensor(bound, dtype=f32))
        self._smallest: dict[str, float] = {}
        for kind in ("outer", "inner"):
            centres, radii = _padded([link.spheres for link in links], kind)
            spread = np.linalg.norm(
                centres - np.array([link.spheres.bound_centre for link in links])[:, None], axis=2
            )
            centres = np.array([_placed(link, c) for link, c in zip(links, centres, strict=True)])
            self.register_buffer(f"{kind}_centres", torch.as_tensor(centres, dtype=f32))
            self.register_buffer(f"{kind}_radii", torch.as_tensor(radii, dtype=f32))
            self.register_buffer(f"{kind}_spread", torch.as_tensor(spread, dtype=f32))
            self._smallest[kind] = float(radii.min())
        boxes, sphere_pos, sphere_radii = _boxes_and_spheres(scene)
        box_rot = np.array([b.rotation for b in boxes]).reshape(-1, 3, 3)
        box_pos = np.array([b.centre for b in boxes], dtype=np.float64).reshape(-1, 3)
        box_half = np.array([b.half_extents for b in boxes], dtype=np.float64).reshape(-1, 3)
        axes = np.transpose(box_rot, (1, 0, 2)).reshape(3, -1)
        self.register_buffer("box_axes", torch.as_tensor(axes, dtype=f32))
        offsets = np.einsum("bj,bji->bi", box_pos, box_rot)
        self.register_buffer("box_offsets", torch.as_tensor(offsets, dtype=f32))
        self.register_buffer("box_rotations", torch.as_tensor(box_rot, dtype=f32))
        self.register_buffer("box_positions", torch.as_tensor(box_pos, dtype=f32))
        self.register_buffer("box_half_extents", torch.as_tensor(box_half, dtype=f32))
        self.register_buffer("obstacle_sphere_positions", torch.as_tensor(sphere_pos, dtype=f32))
        self.register_buffer("obstacle_sphere_radii", torch.as_tensor(sphere_radii, dtype=f32))
        anchors = np.array([link.anchor for link in links])
        reaches = np.array([link.reach for link in links])
        self._pairs = self._static_pairs(
            anchors, reaches, box_rot, box_pos, box_half, sphere_pos, sphere_radii
        )

    @classmethod
    def for_scene(
        cls, scene: Scene, options: FitOptions | None = None, cache_dir: Path | None = None
    ) -> SphereChecker:
        """The checker of `scene` with the fit of each of its URDFs (`scene_fits`)."""
        return cls(scene, scene_fits(scene, cache_dir, options))

    def _apply(self, fn: Any, recurse: bool = True) -> SphereChecker:
        """Move the pair index tensors with the buffers (their slack lists stay on the host)."""
        super()._apply(fn, recurse)
        for pairs in self._pairs.values():
            pairs.to(self.frames.device)
        return self

    def _static_pairs(
        self,
        anchors: np.ndarray,
        reaches: np.ndarray,
        box_rot: np.ndarray,
        box_pos: np.ndarray,
        box_half: np.ndarray,
        sphere_pos: np.ndarray,
        sphere_radii: np.ndarray,
    ) -> dict[str, _Pairs]:
        """All (link, box), (link, sphere obstacle) and (link, link of another arm) pairs with
        their static slack: the distance between their reach spheres."""
        links = np.arange(len(reaches))
        local = np.einsum("gbj,bji->gbi", anchors[:, None] - box_pos[None], box_rot)
        box_gap = point_box_distance(torch.as_tensor(local), torch.as_tensor(box_half)).numpy()
        box_gap = box_gap - reaches[:, None]
        sphere_gap = np.linalg.norm(anchors[:, None] - sphere_pos[None], axis=2)
        sphere_gap = sphere_gap - sphere_radii[None] - reaches[:, None]
        first, second = np.triu_indices(len(reaches), k=1)
        apart = self.robot_of_link[first] != self.robot_of_link[second]
        first, second = first[apart], second[apart]
        arm_gap = np.linalg.norm(anchors[first] - anchors[second], axis=1)
        arm_gap = arm_gap - reaches[first] - reaches[second]
        term_of = {name: t for t, name in enumerate(self.term_names)}
        arms = np.sort(np.stack([self.robot_of_link[first], self.robot_of_link[second]]), axis=0)
        arm_term = np.array([term_of[f"arm{i}-arm{j}"] for i, j in arms.T], dtype=np.int64)
        box_links, boxes = (
            g.ravel() for g in np.meshgrid(links, np.arange(len(box_pos)), indexing="ij")
        )
        sphere_links, sphere_index = (
            g.ravel() for g in np.meshgrid(links, np.arange(len(sphere_pos)), indexing="ij")
        )
        terms = len(self.term_names)
        box_terms, sphere_terms = self.robot_of_link[box_links], self.robot_of_link[sphere_links]
        return {
            "boxes": _Pairs(box_links, boxes, len(box_pos), box_terms, box_gap.ravel(), terms),
            "spheres": _Pairs(
                sphere_links, sphere_index, len(sphere_pos), sphere_terms, sphere_gap.ravel(), terms
            ),
            "arms": _Pairs(first, second, len(reaches), arm_term, arm_gap, terms),
        }

    def pair_counts(self, margin: float = 0.0, inner: bool = False) -> dict[str, tuple[int, int]]:
        """(pairs a call tests, pairs there are) per kind ("boxes", "spheres", "arms"): what the
        static reach pruning leaves at this margin."""
        return {
            kind: (pairs.live(self._growth(kind, margin, inner)), len(pairs.slack))
            for kind, pairs in self._pairs.items()
        }

    def _growth(self, kind: str, margin: float, inner: bool) -> float:
        """How much closer than their reach spheres a pair of this kind can come at `margin`:
        the margin, twice for two arms. A sphere shrunk below radius 0 stays a point, so a
        reach shrinks by at most the smallest radius."""
        grown = max(margin, -self._smallest["inner" if inner else "outer"])
        return 2 * grown if kind == "arms" else grown

    def forward(self, q: torch.Tensor, margin: float = 0.0, inner: bool = False) -> SphereResult:
        """Check configurations q (n, dof) radians; `margin` (metres) grows, or if negative
        shrinks, every robot sphere; `inner` uses the inner covering, whose contacts are
        certain. Result tensors live on this module's device."""
        if q.ndim != 2 or q.shape[1] != self.dof:
            raise InvalidInput(
                f"configurations must have shape (n, {self.dof}), got {tuple(q.shape)}"
            )
        q = q.to(device=self.frames.device, dtype=torch.float32)
        rot, pos = self.kinematics.link_frames(q)  # (n, L, 3, 3), (n, L, 3)
        return self.check_frames(rot, pos, margin, inner)

    def check_frames(
        self, rot: torch.Tensor, pos: torch.Tensor, margin: float = 0.0, inner: bool = False
    ) -> SphereResult:
        """`forward` on the link frames `SceneKinematics.link_frames` gives (float32)."""
        n = rot.shape[0]
        if not self._all_frames:
            rot, pos = rot[:, self.frames], pos[:, self.frames]
        placed = _Placed(
            rot,
            pos,
            self.is_base if self._has_bases else None,
            self.inner_centres if inner else self.outer_centres,
            (self.inner_radii if inner else self.outer_radii).add(margin).clamp(min=0),
        )
        bound_radii = (self.inner_spread if inner else self.outer_spread).add(placed.radii)
        bound_radii = bound_radii.amax(dim=1)  # (G,): encloses the grown spheres
        bounds = torch.einsum("ngij,gj->ngi", rot, self.bound_centres[: self._moving]) + pos
        bounds = torch.cat([bounds, self.bound_centres[self._moving :].expand(n, -1, -1)], dim=1)
        clearance = torch.full((n, len(self.term_names)), math.inf, device=rot.device)
        for kind, pairs in self._pairs.items():
            grown = self._growth(kind, margin, inner)
            live = pairs.live(grown)
            if live < len(pairs.slack):  # left-out pairs are at least this far apart
                torch.minimum(clearance, pairs.floor[live] - grown, out=clearance)
            if not live:
                continue
            first, second = pairs.first[:live], pairs.second[:live]
            if kind == "boxes":  # every bound in every box frame by one matrix product
                local = (bounds.reshape(-1, 3) @ self.box_axes).view(n, -1, 3)
                local = local.index_select(1, pairs.flat[:live]) - self.box_offsets[second]
                distance = point_box_distance(local, self.box_half_extents[second])
                distance = distance - bound_radii[first]
            elif kind == "spheres":
                distance = sphere_sphere_distance(
                    bounds[:, first],
                    bound_radii[first],
                    self.obstacle_sphere_positions[second],
                    self.obstacle_sphere_radii[second],
                )
            else:
                distance = sphere_sphere_distance(
                    bounds[:, first], bound_radii[first], bounds[:, second], bound_radii[second]
                )
            self._refine(kind, distance, placed, first, second)
            clearance.scatter_reduce_(1, pairs.term[:live].expand(n, -1), distance, "amin")
        terms = ~(clearance >= 0)  # a NaN (from a NaN q) counts as a collision
        return SphereResult(terms.any(dim=1), terms, list(self.term_names), clearance.amin(dim=1))

    def _refine(
        self,
        kind: str,
        distance: torch.Tensor,
        placed: _Placed,
        first: torch.Tensor,
        second: torch.Tensor,
    ) -> None:
        """Replace, in place, the bound distance (n, P) of every overlapping pair by the
        minimum over its sphere pairs."""
        config, pair = (distance < 0).nonzero(as_tuple=True)
        if not len(config):
            return
        centres, radii = placed.world(config, first[pair])  # (M, K, 3), (M, K)
        other = second[pair]
        if kind == "arms":
            other_centres, other_radii = placed.world(config, other)
            gaps = torch.cdist(centres, other_centres) - radii[:, :, None] - other_radii[:, None]
            distance[config, pair] = gaps.flatten(1).amin(dim=1)
        elif kind == "boxes":
            gaps = sphere_box_distance(
                centres,
                radii,
                self.box_rotations[other, None],
                self.box_positions[other, None],
                self.box_half_extents[other, None],
            )
            distance[config, pair] = gaps.amin(dim=1)
        else:
            gaps = sphere_sphere_distance(
                centres,
                radii,
                self.obstacle_sphere_positions[other, None],
                self.obstacle_sphere_radii[other, None],
            )
            distance[config, pair] = gaps.amin(dim=1)


@dataclass(frozen=True)
class _Placed:
    """One call's moving-link frames (n, Gm, 3, 3) / (n, Gm, 3) and grown spheres (G, K, 3) /
    (G, K), placed in the world only for the (configuration, link) pairs that need them."""

    rot: torch.Tensor
    pos: torch.Tensor
    is_base: torch.Tensor | None  # (G,) bool; None when no base link has geometry
    centres: torch.Tensor
    radii: torch.Tensor

    def world(self, config: torch.Tensor, link: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """World centres (M, K, 3) and radii (M, K) of link `link[m]` in configuration
        `config[m]`; base links' centres are already in the world."""
        if not self.rot.shape[1]:  # only base links have geometry
            return self.centres[link], self.radii[link]
        frame = link.clamp(max=self.rot.shape[1] - 1)
        rot, pos = self.rot[config, frame], self.pos[config, frame]
        if self.is_base is not None:
            base = self.is_base[link]
            eye = torch.eye(3, device=rot.device, dtype=rot.dtype)
            rot = torch.where(base[:, None, None], eye, rot)
            pos = torch.where(base[:, None], 0.0, pos)
        centres = torch.einsum("mij,mkj->mki", rot, self.centres[link]) + pos[:, None]
        return centres, self.radii[link]


def _scene_links(
    scene: Scene, models: Mapping[str, SphereModel], kinematics: SceneKinematics
) -> list[_Link]:
    """The links with collision geometry, moving ones first (kinematics order), then the base
    links, each with its static reach."""
    rest_rot, rest_pos = (
        t[0].numpy()
        for t in kinematics.link_frames(torch.zeros(1, kinematics.dof, dtype=torch.float64))
    )
    moving: list[_Link] = []
    bases: list[_Link] = []
    offset = 0
    for r, robot in enumerate(scene.robots):
        joints = _checked_joints(robot.urdf, models)
        base_rot = rotation_from_quaternion(robot.base_orientation)
        base_pos = np.asarray(robot.base_position, dtype=np.float64)
        for index, spheres in enumerate(models[robot.urdf].links):
            if not len(spheres.outer_radii):
                continue  # no collision geometry: never collides
            frame, point, reach = static_reach(
                joints, index - 1, spheres.bound_centre, spheres.bound_radius
            )
            if frame < 0:
                anchor = base_rot @ point + base_pos
            else:
                anchor = rest_rot[offset + frame] @ point + rest_pos[offset + frame]
            link = _Link(
                spheres,
                r,
                offset + index - 1 if index else -1,
                base_rot,
                base_pos,
                anchor,
                reach,
            )
            (moving if index else bases).append(link)
        offset += len(joints)
    if not moving and not bases:
        raise InvalidInput("no robot link has collision geometry")
    return moving + bases


def _placed(link: _Link, points: np.ndarray) -> np.ndarray:
    """Points (..., 3) of a link's frame, moved into the world if the link is a base link."""
    if link.frame >= 0:
        return points
    return points @ link.base_rotation.T + link.base_position


def _checked_joints(urdf: str, models: Mapping[str, SphereModel]) -> list[JointSpec]:
    """The URDF's joints, once its model is known to belong to it."""
    model = models.get(urdf)
    if model is None:
        raise InvalidInput(f"no sphere model for {urdf!r}")
    if model.urdf_hash != urdf_content_hash(urdf):
        raise InvalidInput(f"the sphere model for {urdf!r} was fitted to other file contents")
    _, joints = parse_urdf(resolve_urdf(urdf))
    if len(model.links) != len(joints) + 1:
        raise InvalidInput(f"the sphere model for {urdf!r} has the wrong number of links")
    return joints


def _padded(links: list[LinkSpheres], kind: str) -> tuple[np.ndarray, np.ndarray]:
    """Centres (G, K, 3) and radii (G, K) with K the largest count; shorter links repeat their
    first sphere, which leaves their union unchanged."""
    sets = [(getattr(s, f"{kind}_centres"), getattr(s, f"{kind}_radii")) for s in links]
    count = max(len(r) for _, r in sets)
    centres = np.array([np.concatenate([c, np.repeat(c[:1], count - len(c), 0)]) for c, _ in sets])
    radii = np.array([np.concatenate([r, np.repeat(r[:1], count - len(r))]) for _, r in sets])
    return centres, radii
