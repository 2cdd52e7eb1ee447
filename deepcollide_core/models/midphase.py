"""A certified mid-phase for the pair networks: sphere coverings settle most pairs exactly.

Each link's sphere coverings (spheres.py, fitted once per URDF) bound the link from outside
(the outer covering contains the hull and PyBullet's margin) and from inside (the inner
spheres lie in the hull). For a candidate pair, the outer spheres' signed distance `lb` and
the inner spheres' `ub` decide its sign for certain: lb > 0 means the pair is free (and lb is
a lower bound on its clearance), ub < 0 means it penetrates. On the paper's scenes that
settles about 85 % of the candidate pairs (benchmarks/precision.py); only the ambiguous rest
— within a few millimetres of contact — reaches a network, and only in a configuration with no
pair proved penetrating (`models.links.LinksHead.pair_values`), so the networks are trained
and evaluated on the boundary alone: fewer products, and no learned error away from it.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import torch
from torch import nn

from deepcollide_core.geometry.distances import point_box_distance
from deepcollide_core.linkpairs import LinkShape, PairLayout
from deepcollide_core.spheres import SphereModel

__all__ = ["NO_SPHERE", "SphereBounds"]

NO_SPHERE = -1.0e3
"""Radius of a padding sphere: its distance to anything is +1 km, never the minimum."""


def _padded(
    types: Sequence[LinkShape], fits: Mapping[str, SphereModel], kind: str
) -> tuple[np.ndarray, np.ndarray]:
    """Centres (T, K, 3) and radii (T, K) of each link type's `kind` covering, padded."""
    spheres = []
    for shape in types:
        link = fits[shape.urdf].links[shape.link + 1]  # fits list the base link first
        spheres.append((getattr(link, f"{kind}_centres"), getattr(link, f"{kind}_radii")))
    count = max(1, max(len(radii) for _, radii in spheres))
    centres = np.zeros((len(types), count, 3))
    radii = np.full((len(types), count), NO_SPHERE)
    for t, (c, r) in enumerate(spheres):
        centres[t, : len(r)], radii[t, : len(r)] = c, r
    return centres, radii


class SphereBounds(nn.Module):
    """Per-pair (lb, ub) from the link types' coverings; batched over pairs and spheres."""

    outer_centres: torch.Tensor
    outer_radii: torch.Tensor
    inner_centres: torch.Tensor
    inner_radii: torch.Tensor

    def __init__(self, types: Sequence[LinkShape], fits: Mapping[str, SphereModel]) -> None:
        super().__init__()
        for kind in ("outer", "inner"):
            centres, radii = _padded(types, fits, kind)
            self.register_buffer(
                f"{kind}_centres", torch.tensor(centres, dtype=torch.float32), persistent=False
            )
            self.register_buffer(
                f"{kind}_radii", torch.tensor(radii, dtype=torch.float32), persistent=False
            )

    def _world(
        self, kind: str, rot: torch.Tensor, pos: torch.Tensor, types: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """World centres (m, K, 3) and radii (m, K) of the pairs' links' `kind` spheres."""
        centres = getattr(self, f"{kind}_centres").to(rot.dtype).index_select(0, types)
        radii = getattr(self, f"{kind}_radii").to(rot.dtype).index_select(0, types)
        return torch.matmul(centres, rot.transpose(1, 2)) + pos[:, None], radii

    def box(
        self,
        rot: torch.Tensor,
        pos: torch.Tensor,
        types: torch.Tensor,
        centre: torch.Tensor,
        rotation: torch.Tensor,
        half: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(lb, ub) (m,) of links (frames rot (m, 3, 3), pos (m, 3), types (m,)) against boxes
        (centre (m, 3), rotation box→world (m, 3, 3), half extents (m, 3))."""
        outer, inner = (self._world(kind, rot, pos, types) for kind in ("outer", "inner"))
        return _box_gap(*outer, centre, rotation, half), _box_gap(*inner, centre, rotation, half)

    def sphere(
        self,
        rot: torch.Tensor,
        pos: torch.Tensor,
        types: torch.Tensor,
        centre: torch.Tensor,
        radius: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(lb, ub) (m,) of links against spheres (centre (m, 3), radius (m,))."""
        outer, inner = (self._world(kind, rot, pos, types) for kind in ("outer", "inner"))
        return _sphere_gap(*outer, centre, radius), _sphere_gap(*inner, centre, radius)

    def objects(
        self,
        rot: torch.Tensor,
        pos: torch.Tensor,
        types: torch.Tensor,
        layout: PairLayout,
        link: torch.Tensor,
        obstacle: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(lb, ub) (m,) of links (global `link`) against meshes or clouds (`obstacle`): lb is
        the outer covering's distance to the object's parts near the link's sphere
        (`PairLayout.near_parts`), each part's the larger of its box's and its sphere's (the
        object lies in both); +∞ without a near part. A lower bound on the pair's clearance up
        to `BROADPHASE_MARGIN` (the parts not near are farther), so lb > 0 proves the pair
        free. No inner covering of an object exists: ub is +∞, so no object pair proves a
        collision."""
        dtype = rot.dtype
        centre = torch.matmul(rot, layout.link_centre.to(dtype)[link][..., None])[..., 0]
        pair, part = layout.near_parts(centre + pos, link, obstacle)
        outer = self._world("outer", rot[pair], pos[pair], types[pair])
        boxes = _box_gap(
            *outer,
            layout.part_box_centre.to(dtype)[part],
            layout.part_box_rotation.to(dtype)[part],
            layout.part_box_half.to(dtype)[part],
        )
        spheres = _sphere_gap(
            *outer, layout.part_centre.to(dtype)[part], layout.part_radius.to(dtype)[part]
        )
        upper = torch.full(link.shape, torch.inf, dtype=dtype, device=rot.device)
        lower = upper.scatter_reduce(0, pair, torch.maximum(boxes, spheres), "amin")
        return lower, upper

    def links(
        self,
        rot_a: torch.Tensor,
        pos_a: torch.Tensor,
        types_a: torch.Tensor,
        rot_b: torch.Tensor,
        pos_b: torch.Tensor,
        types_b: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(lb, ub) (m,) of link pairs: the closest sphere pair of each covering."""
        bounds = []
        for kind in ("outer", "inner"):
            spheres_a, radii_a = self._world(kind, rot_a, pos_a, types_a)
            spheres_b, radii_b = self._world(kind, rot_b, pos_b, types_b)
            gap = torch.cdist(spheres_a, spheres_b) - radii_a[:, :, None] - radii_b[:, None, :]
            bounds.append(gap.flatten(1).amin(dim=1))
        return bounds[0], bounds[1]


def _box_gap(
    spheres: torch.Tensor,
    radii: torch.Tensor,
    centre: torch.Tensor,
    rotation: torch.Tensor,
    half: torch.Tensor,
) -> torch.Tensor:
    """Signed distance (m,) of placed coverings (spheres (m, K, 3), radii (m, K)) to boxes
    (centre (m, 3), rotation box→world (m, 3, 3), half extents (m, 3))."""
    local = torch.matmul(spheres - centre[:, None], rotation)  # (m, K, 3) box frame
    return (point_box_distance(local, half[:, None].expand_as(local)) - radii).amin(dim=1)


def _sphere_gap(
    spheres: torch.Tensor, radii: torch.Tensor, centre: torch.Tensor, radius: torch.Tensor
) -> torch.Tensor:
    """Signed distance (m,) of placed coverings to spheres (centre (m, 3), radius (m,))."""
    return ((spheres - centre[:, None]).norm(dim=2) - radii - radius[:, None]).amin(dim=1)
