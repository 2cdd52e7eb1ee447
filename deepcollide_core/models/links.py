"""`deepcollide-links`: learned narrow-phase networks over the candidate link pairs of a scene.

A configuration collides iff some pair — a robot link and an obstacle, or two links of
different robots — penetrates (the paper's rule, README). Only pairs whose bounding spheres overlap
can (`linkpairs.PairLayout.candidates`, exact), so the model predicts the signed distance of each
candidate pair and answers the configuration's clearance: the smallest predicted distance, in
metres (+`MAX_DISTANCE` with no candidate). Its logit is −clearance / `LOGIT_METRES`, so
P(collision) = 0.5 at zero clearance and every threshold is a clearance margin.

Four networks, each shared by every pair of its type (and so by identical arms):
- box: the link's keypoints in the box's frame. A box is its own image under the rotations of
  its symmetry group, so the keypoints are first rotated into one fundamental domain (the 24
  rotations of a cube, the 4 half-turns of any box): one sample stands for all its images.
- sphere: the sphere's centre in the link's frame (the distance is a function of it alone).
- object (a mesh or a point cloud): the link's keypoints in the object's frame
  (`geometry.obstacles.object_frame`) and the one-hot object shape: it learns the obstacle's
  distance field, so it costs per pair what a box costs, whatever the triangles or points.
  No coverings settle these pairs: the network answers them all.
- link–link: each link's keypoints in the other's frame, the lower link type first.
With sphere coverings in its config, a certified mid-phase (models/midphase.py) settles the
pairs whose sign the coverings decide; the networks answer only the ambiguous rest.
At its certified safety levels (`with_term_margins`) a pair's answer is lowered by its
OR-term's clearance margin (`LinksConfig.term_margins`, set after training from the
calibration rows, termmargins.py): a pair of arms that rarely meets and is hard to learn gets
the margin its own certification needs, without raising the threshold, and so the false
alarms, of every other term. The plain answer (P = 0.5, a raw threshold) has no margins.
Every network also sees the one-hot type of the link(s) and the obstacle's size, encodes its
coordinates with Fourier features [x, sin(2^k x), cos(2^k x)], k < `octaves`, and has two
outputs: a collision logit (trained with BCE, an auxiliary task) and the clearance in units
of `CLEARANCE_UNIT`, which decides.
"""

from __future__ import annotations

import math
import sys
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Literal

import torch
import torch.nn.functional as F
from torch import nn

from deepcollide_core.clearance import MAX_DISTANCE
from deepcollide_core.errors import IncompatibleModel
from deepcollide_core.kinematics import SceneKinematics
from deepcollide_core.linkpairs import KEYPOINTS, LinkShape, PairLayout
from deepcollide_core.models.midphase import SphereBounds
from deepcollide_core.scene import Scene
from deepcollide_core.simulation import LabelOptions, term_names
from deepcollide_core.spheres import SphereModel

__all__ = [
    "CLEARANCE_UNIT",
    "LOGIT_METRES",
    "NET_NAMES",
    "PROVEN_FREE",
    "PROVEN_OFFSET",
    "SETTLING_VERSION",
    "Fourier",
    "LinksConfig",
    "LinksHead",
    "NetName",
    "PairInputs",
    "PairNet",
    "canonical_box_frame",
    "clearance_of_probability",
    "proven_colliding",
    "settled_values",
    "with_term_margins",
]

CLEARANCE_UNIT = 0.05
"""Metres per unit of the clearance output (targets are a few units at most)."""
LOGIT_METRES = 0.0025
"""Clearance (metres) per logit unit: 2.5 mm of clearance is P(collision) = 0.27."""

NetName = Literal["box", "sphere", "object", "link"]
NET_NAMES: tuple[NetName, ...] = ("box", "sphere", "object", "link")
_GEOMETRY_DIM = {"box": 3 * KEYPOINTS, "sphere": 3, "object": 3 * KEYPOINTS, "link": 6 * KEYPOINTS}
_SIZE_DIM = {"box": 3, "sphere": 1, "link": 0}
"""The obstacle-size inputs; an object's is its one-hot shape (`PairLayout.object_shapes`)."""


class Fourier(nn.Module):
    """x (m, d) → (m, d·(1 + 2K)): x, then sin and cos of 2^k·x for k < K (radians per metre)."""

    frequencies: torch.Tensor

    def __init__(self, octaves: int) -> None:
        super().__init__()
        frequencies = 2.0 ** torch.arange(octaves, dtype=torch.float32)
        self.register_buffer("frequencies", frequencies, persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        angles = (x[:, :, None] * self.frequencies.to(x.dtype)).flatten(1)  # (m, d·K)
        return torch.cat([x, torch.sin(angles), torch.cos(angles)], dim=1)


class PairNet(nn.Module):
    """(geometry (m, g), extra (m, e)) → (m, 2): collision logit, clearance / CLEARANCE_UNIT."""

    def __init__(self, geometry: int, extra: int, octaves: int, hidden: int, depth: int) -> None:
        super().__init__()
        self.encoding = Fourier(octaves)
        width = geometry * (1 + 2 * octaves) + extra
        layers: list[nn.Module] = []
        for i in range(depth):
            layers += [nn.Linear(width if i == 0 else hidden, hidden), nn.ReLU()]
        self.body = nn.Sequential(*layers)
        self.out = nn.Linear(hidden, 2)

    def forward(self, geometry: torch.Tensor, extra: torch.Tensor) -> torch.Tensor:
        return self.out(self.body(torch.cat([self.encoding(geometry), extra], dim=1)))


@dataclass(frozen=True)
class PairInputs:
    """One network's inputs for m pairs, and the configuration each pair belongs to."""

    row: torch.Tensor  # (m,)
    geometry: torch.Tensor  # (m, g) metres
    extra: torch.Tensor  # (m, e): one-hot link type(s) and the obstacle's size


def canonical_box_frame(points: torch.Tensor, cube: torch.Tensor) -> torch.Tensor:
    """Rotate each sample's points (m, P, 3) by the box symmetry that puts its first point
    into the fundamental domain: x ≥ y ≥ |z| for a cube (24 rotations), x, y ≥ 0 otherwise
    (the identity and the three half-turns). Distances to the box are unchanged."""
    first = points[:, 0]
    sign = torch.where(first < 0, -1.0, 1.0).to(points.dtype)  # a reflection into x, y, z ≥ 0
    sign_xy = sign[:, :2].prod(dim=1, keepdim=True)
    half_turn = torch.cat([sign[:, :2], sign_xy], dim=1)  # x, y ≥ 0 with determinant +1
    signs = torch.where(cube[:, None], sign, half_turn)
    flipped = points * signs[:, None]
    order = torch.argsort(flipped[:, 0], dim=1, descending=True)
    order = torch.where(cube[:, None], order, torch.arange(3, device=points.device))
    permuted = torch.gather(flipped, 2, order[:, None].expand(-1, points.shape[1], -1))
    inversions = (
        (order[:, 0] > order[:, 1]).long()
        + (order[:, 0] > order[:, 2]).long()
        + (order[:, 1] > order[:, 2]).long()
    )
    parity = torch.where(inversions % 2 == 1, -1.0, 1.0).to(points.dtype)
    determinant = signs.prod(dim=1) * parity  # −1 for a cube left reflected: flip z back
    z = permuted[:, :, 2] * determinant[:, None]
    return torch.cat([permuted[:, :, :2], z[:, :, None]], dim=2)


def _local(rot: torch.Tensor, origin: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """World points (m, P, 3) in the frames (rot (m, 3, 3), origin (m, 3))."""
    return torch.einsum("mji,mpj->mpi", rot, points - origin[:, None])


def _world(rot: torch.Tensor, origin: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Frame points (m, P, 3) in the world."""
    return torch.einsum("mij,mpj->mpi", rot, points) + origin[:, None]


@dataclass(frozen=True)
class LinksConfig:
    """Everything `import_model` needs besides the tensors: scene, link shapes, net sizes."""

    scene: dict[str, Any]
    link_types: list[dict[str, Any]]
    trained: dict[str, bool]  # which networks had training pairs; the others answer 0 m
    octaves: int
    sphere_octaves: int
    hidden: int
    depth: int
    spheres: dict[str, dict[str, Any]] = field(default_factory=dict)
    """URDF → `SphereModel.to_dict()` of the mid-phase coverings; empty: no mid-phase."""
    term_margins: dict[str, float] = field(default_factory=dict)
    """OR-term name (`simulation.term_names`) → metres its pairs' clearances are lowered by;
    a term not named has none."""

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> LinksConfig:
        try:
            # Models stored before object obstacles existed have no object network.
            trained = {"object": False, **data.get("trained", {})}
            config = cls(**{**data, "trained": trained})
            if set(config.trained) != set(NET_NAMES):
                raise ValueError(f"trained must name {NET_NAMES}, got {sorted(config.trained)}")
            if any(not math.isfinite(m) or m < 0 for m in config.term_margins.values()):
                raise ValueError(f"term margins must be finite and >= 0: {config.term_margins}")
        except (TypeError, ValueError) as exc:
            raise IncompatibleModel(f"links config cannot be built: {exc!r}") from exc
        return config


class LinksHead(nn.Module):
    """Link frames (n, 12·L) from `FeatureMap("frames")` → collision logits (n,)."""

    link_term: torch.Tensor
    term_margin: torch.Tensor

    def __init__(self, config: LinksConfig, kinematics: SceneKinematics) -> None:
        super().__init__()
        types = [LinkShape.from_dict(t) for t in config.link_types]
        self.layout = PairLayout(Scene.model_validate(config.scene), kinematics, types)
        robots = self.num_robots = len(kinematics.chains)
        self.term_names = term_names(robots, LabelOptions())
        # Term of a pair: link_term[robot(a), robot(b)] (either order), robot(b) = R for an
        # obstacle; the diagonal (no term: links of one arm are never a pair) is unused.
        index = {name: t for t, name in enumerate(self.term_names)}
        table = torch.zeros(robots, robots + 1, dtype=torch.long)
        for r in range(robots):
            table[r, robots] = index[f"arm{r}-env"]
            for other in range(r + 1, robots):
                table[r, other] = table[other, r] = index[f"arm{r}-arm{other}"]
        self.register_buffer("link_term", table, persistent=False)
        self.register_buffer("term_margin", torch.zeros(len(self.term_names)), persistent=False)
        self.config = config
        self.set_term_margins(config.term_margins)
        self.in_dim = 12 * sum(len(chain.joints) for chain in kinematics.chains)
        fits = {urdf: SphereModel.from_dict(fit) for urdf, fit in config.spheres.items()}
        self.bounds = SphereBounds(types, fits) if fits else None
        num_types = len(types)
        size = {**_SIZE_DIM, "object": len(self.layout.object_shapes)}
        extra = {"box": num_types, "sphere": num_types, "object": num_types, "link": 2 * num_types}
        self.nets = nn.ModuleDict(
            {
                name: PairNet(
                    _GEOMETRY_DIM[name],
                    size[name] + extra[name],
                    config.sphere_octaves if name == "sphere" else config.octaves,
                    config.hidden,
                    config.depth,
                )
                for name in NET_NAMES
                if name != "object" or self.layout.object_shapes
            }
        )  # no object network without meshes or clouds: such models store what they did

    def to_config(self) -> dict[str, Any]:
        return self.config.to_dict()

    @classmethod
    def from_config(cls, config: dict[str, Any], kinematics: SceneKinematics) -> LinksHead:
        return cls(LinksConfig.from_dict(config), kinematics)

    def set_term_margins(self, term_margins: dict[str, float]) -> None:
        """The margin (metres) each named OR-term's pairs are lowered by at the safety levels
        (`clearance(margins=True)`); the config, and so the stored model, records them."""
        unknown = set(term_margins) - set(self.term_names)
        if unknown:
            raise IncompatibleModel(f"term margins name terms the scene lacks: {sorted(unknown)}")
        self.config = LinksConfig.from_dict(
            replace(self.config, term_margins=dict(term_margins)).to_dict()
        )
        margins = [term_margins.get(name, 0.0) for name in self.term_names]
        self.term_margin.copy_(torch.tensor(margins, dtype=self.term_margin.dtype))

    def pair_terms(self, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        """The OR-term index (m,) of pairs (a, b) (`Candidates.pairs` coding)."""
        robot = self.layout.link_robot
        other = torch.where(b < 0, self.num_robots, robot[b.clamp(min=0)])
        return self.link_term[robot[a], other]

    def link_margins(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The serving paths' lookup tables: the margin of each global link's pairs with the
        obstacles (G,) and of each pair of links of different arms (G, G)."""
        robot = self.layout.link_robot
        env = self.term_margin[self.link_term[robot, self.num_robots]]
        return env, self.term_margin[self.link_term[robot[:, None], robot[None, :]]]

    def frames(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Features (n, 12·L) → every link's rotation (n, G, 3, 3) and origin (n, G, 3)."""
        n = features.shape[0]
        moving = features.reshape(n, -1, 12)
        rot = moving[:, :, :9].reshape(n, -1, 3, 3)
        return self.layout.with_bases(rot, moving[:, :, 9:])

    def inputs(
        self,
        rot: torch.Tensor,
        pos: torch.Tensor,
        row: torch.Tensor,
        a: torch.Tensor,
        b: torch.Tensor,
    ) -> dict[NetName, tuple[torch.Tensor, PairInputs]]:
        """Each network's inputs for pairs (row, a, b) (`Candidates.pairs` coding), with the
        positions of those pairs in the given order."""
        layout = self.layout
        types = layout.link_type
        num_types = len(layout.types)
        out: dict[NetName, tuple[torch.Tensor, PairInputs]] = {}
        o = (-1 - b).clamp(min=0)
        for name, where in self.kinds(b).items():
            r, ga, gb = row[where], a[where], b[where]
            rot_a, pos_a = rot[r, ga], pos[r, ga]
            type_a = types[ga]
            if name == "link":
                type_b = types[gb]
                swap = type_a > type_b
                ga, gb = torch.where(swap, gb, ga), torch.where(swap, ga, gb)
                type_a, type_b = types[ga], types[gb]
                rot_a, pos_a, rot_b, pos_b = rot[r, ga], pos[r, ga], rot[r, gb], pos[r, gb]
                points_a = _world(rot_a, pos_a, layout.type_keypoints[type_a].to(rot.dtype))
                points_b = _world(rot_b, pos_b, layout.type_keypoints[type_b].to(rot.dtype))
                geometry = torch.cat(
                    [
                        _local(rot_a, pos_a, points_b).flatten(1),
                        _local(rot_b, pos_b, points_a).flatten(1),
                    ],
                    dim=1,
                )
                extra = torch.cat(
                    [F.one_hot(type_a, num_types), F.one_hot(type_b, num_types)], dim=1
                )
            else:
                ob = o[where]
                centre = layout.obstacle_position[ob].to(rot.dtype)
                if name == "sphere":
                    geometry = _local(rot_a, pos_a, centre[:, None]).flatten(1)
                    size = layout.obstacle_radius[ob, None].to(rot.dtype)
                else:  # the link's keypoints in the box's or the object's frame
                    points = _world(rot_a, pos_a, layout.type_keypoints[type_a].to(rot.dtype))
                    local = _local(layout.obstacle_rotation[ob].to(rot.dtype), centre, points)
                    if name == "box":
                        geometry = canonical_box_frame(local, layout.obstacle_is_cube[ob])
                        size = layout.obstacle_half_extents[ob].to(rot.dtype)
                    else:
                        geometry = local
                        shapes = torch.eye(len(layout.object_shapes), dtype=rot.dtype)
                        size = shapes.to(rot.device)[layout.obstacle_shape[ob]]  # one-hot
                    geometry = geometry.flatten(1)
                extra = torch.cat([size, F.one_hot(type_a, num_types).to(rot.dtype)], dim=1)
            out[name] = (where, PairInputs(r, geometry, extra.to(rot.dtype)))
        return out

    def kinds(self, b: torch.Tensor) -> dict[NetName, torch.Tensor]:
        """The positions of each network's pairs in a pair list (its `b` column)."""
        obstacle = b < 0
        o = (-1 - b).clamp(min=0)
        is_box = obstacle & self.layout.obstacle_is_box[o]
        is_object = obstacle & self.layout.obstacle_is_object[o]
        masks = {
            "box": is_box,
            "sphere": obstacle & ~is_box & ~is_object,
            "object": is_object,
            "link": ~obstacle,
        }
        return {name: mask.nonzero().flatten() for name, mask in masks.items()}  # type: ignore[misc]

    def pair_bounds(
        self,
        rot: torch.Tensor,
        pos: torch.Tensor,
        row: torch.Tensor,
        a: torch.Tensor,
        b: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The mid-phase's (lb, ub) (m,) of pairs (row, a, b); (−∞, +∞) without coverings."""
        lb = torch.full(row.shape, -math.inf, dtype=rot.dtype, device=rot.device)
        ub = torch.full(row.shape, math.inf, dtype=rot.dtype, device=rot.device)
        if self.bounds is None:
            return lb, ub
        layout, types = self.layout, self.layout.link_type
        for name, where in self.kinds(b).items():
            r, ga = row[where], a[where]
            if name == "object":
                low, high = self.bounds.objects(
                    rot[r, ga], pos[r, ga], types[ga], layout, ga, -1 - b[where]
                )
            elif name == "link":
                gb = b[where]
                low, high = self.bounds.links(
                    rot[r, ga], pos[r, ga], types[ga], rot[r, gb], pos[r, gb], types[gb]
                )
            else:
                o = -1 - b[where]
                centre = layout.obstacle_position[o].to(rot.dtype)
                if name == "box":
                    rotation = layout.obstacle_rotation[o].to(rot.dtype)
                    half = layout.obstacle_half_extents[o].to(rot.dtype)
                    low, high = self.bounds.box(
                        rot[r, ga], pos[r, ga], types[ga], centre, rotation, half
                    )
                else:
                    radius = layout.obstacle_radius[o].to(rot.dtype)
                    low, high = self.bounds.sphere(
                        rot[r, ga], pos[r, ga], types[ga], centre, radius
                    )
            lb[where], ub[where] = low, high
        return lb, ub

    def pair_clearance(self, name: NetName, inputs: PairInputs) -> torch.Tensor:
        """Predicted clearance (m,) in metres of one network's pairs."""
        if not self.config.trained[name]:
            return torch.zeros(
                len(inputs.row), dtype=inputs.geometry.dtype, device=inputs.row.device
            )
        return self.nets[name](inputs.geometry, inputs.extra)[:, 1] * CLEARANCE_UNIT

    def _bounded_pairs(self, features: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """(rot, pos, row, a, b, lb, ub): the link frames, every candidate pair and its
        mid-phase bounds."""
        rot, pos = self.frames(features)
        row, a, b = self.layout.candidates(rot, pos).pairs()
        return (rot, pos, row, a, b, *self.pair_bounds(rot, pos, row, a, b))

    def proven(self, features: torch.Tensor) -> torch.Tensor:
        """(n,) bool: the configurations the mid-phase proves colliding, which every threshold
        calls colliding (`pair_values`); all False without coverings."""
        _, _, row, _, _, _, ub = self._bounded_pairs(features)
        return proven_colliding(row, ub, features.shape[0])

    def pair_values(
        self, features: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """(row, a, b, clearance) of every candidate pair of configurations `features`, metres,
        before term margins: the mid-phase's where it is certain, a network's elsewhere.

        A configuration the mid-phase proves colliding (a pair with ub < 0) asks no network:
        its ambiguous pairs answer their upper bound ub ≥ 0, and the proof's pair answers
        below every threshold's margin (`settled_values`), so the configuration is called
        colliding at every threshold. About nine in ten of the ambiguous pairs on the paper's
        scenes sit in such configurations (`proven_colliding`)."""
        rot, pos, row, a, b, lb, ub = self._bounded_pairs(features)
        value = settled_values(lb, ub)
        proven = proven_colliding(row, ub, features.shape[0])
        ambiguous = ((lb <= 0) & (ub >= 0) & ~proven[row]).nonzero().flatten()
        picked = (row[ambiguous], a[ambiguous], b[ambiguous])
        for name, (where, inputs) in self.inputs(rot, pos, *picked).items():
            if len(inputs.row):
                values = self.pair_clearance(name, inputs).to(value.dtype)
                value = value.index_put((ambiguous[where],), values)
        return row, a, b, value

    def clearance(self, features: torch.Tensor, margins: bool = False) -> torch.Tensor:
        """Predicted clearance (n,) of each configuration, metres, with `margins` less its
        terms' margins; MAX_DISTANCE when free for certain (no candidate pair)."""
        row, a, b, value = self.pair_values(features)
        if margins:
            value = value - self.term_margin.to(value.dtype)[self.pair_terms(a, b)]
        result = torch.full(
            (features.shape[0],), MAX_DISTANCE, dtype=features.dtype, device=features.device
        )
        return result.scatter_reduce(0, row, value.to(result.dtype), "amin")

    def term_clearance(self, features: torch.Tensor) -> torch.Tensor:
        """Predicted clearance (n, T) of each OR-term (`term_names`), before its margin;
        MAX_DISTANCE where the term has no candidate pair."""
        row, a, b, value = self.pair_values(features)
        terms = len(self.term_names)
        result = torch.full(
            (features.shape[0] * terms,), MAX_DISTANCE, dtype=features.dtype, device=features.device
        )
        flat = row * terms + self.pair_terms(a, b)
        result = result.scatter_reduce(0, flat, value.to(result.dtype), "amin")
        return result.reshape(-1, terms)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return -self.clearance(features) / LOGIT_METRES


class _WithTermMargins(nn.Module):
    """A links model answering with its term margins (`with_term_margins`)."""

    def __init__(self, features: nn.Module, head: LinksHead) -> None:
        super().__init__()
        self.features, self.head = features, head

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        return -self.head.clearance(self.features(q), margins=True) / LOGIT_METRES


def with_term_margins(model: nn.Module) -> nn.Module:
    """What a model's safety levels are certified on and answer with: a links model with term
    margins lowers its pairs' clearances by them; any other model is itself."""
    head = getattr(model, "head", None)
    if isinstance(head, LinksHead) and head.config.term_margins:
        features = model.features
        assert isinstance(features, nn.Module)  # a CollisionModel's FeatureMap
        return _WithTermMargins(features, head)
    return model


SETTLING_VERSION = 3
"""Which rule the mid-phase's settled pairs answer by (`settled_values`), recorded with a links
model's certificate: 3 since link–object pairs are proved free by the objects' parts
(`SphereBounds.objects`) and a pair proved free answers `PROVEN_FREE`, whatever its lb (2:
its lb plus `PROVEN_OFFSET`; 1: its lb). A certificate computed under another rule is not one
of the pass that serves."""

PROVEN_OFFSET = MAX_DISTANCE
"""Metres a pair proved penetrating answers below its coverings' ub: below every threshold's
clearance margin, so a proof outranks any calibration — a certified threshold may sit at a
negative margin (an accurate model's 99.5 % point was at −0.17 mm) or at several millimetres
— while a proved collision keeps the coverings' gradient, pointing out of it."""

PROVEN_FREE = math.inf
"""What a pair proved free answers: never a configuration's nearest pair, so one whose every
candidate pair is proved free answers `MAX_DISTANCE`, free at every threshold and safety level,
as one with no candidate pair does (its term margins buy no recall: the outer coverings
contain the links). As the answer does not depend on lb, the compiled pass drops a pair its
bounding spheres alone prove free (a lower bound of lb, linkskernel._settle) without
computing lb."""


def settled_values(lb: torch.Tensor, ub: torch.Tensor) -> torch.Tensor:
    """The mid-phase's answer of each pair (metres): `PROVEN_FREE` where proved free (lb > 0),
    ub − `PROVEN_OFFSET` where proved penetrating, ub where ambiguous (a network's where
    asked)."""
    free = torch.full_like(lb, PROVEN_FREE)
    return torch.where(lb > 0, free, torch.where(ub < 0, ub - PROVEN_OFFSET, ub))


def proven_colliding(row: torch.Tensor, ub: torch.Tensor, configurations: int) -> torch.Tensor:
    """(n,) bool: the configurations with a pair whose inner coverings penetrate (ub < 0)."""
    proven = torch.zeros(configurations, dtype=torch.bool, device=row.device)
    return proven.index_fill(0, row[ub < 0], True)


def clearance_of_probability(probability: float) -> float:
    """The clearance margin (metres) a probability threshold means for a model whose logit is
    −clearance / `LOGIT_METRES` (this kind and `spheres`): a threshold p calls a configuration
    colliding when its predicted clearance is below the margin. Only 0 and 1 are clipped
    (to the nearest probabilities a float64 logit exists for): a certified threshold can lie
    far below 1e-12 when a model's positives all sit deep in their coverings."""
    p = min(max(probability, sys.float_info.min), 1 - sys.float_info.epsilon)
    return -LOGIT_METRES * math.log(p / (1 - p))
