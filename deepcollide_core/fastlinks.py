"""The serving modules of `deepcollide-links`: the compiled CPU pass, and a torch path.

On the CPU without gradients a call runs the compiled pass (linkskernel.py: kinematics,
mid-phase and the four networks, float32), and edges are walked in it (linkedges.py). The
torch path (`FastLinks.clearance`) serves GPUs, gradients and machines without numba; it is
written for few, fat tensor operations:
- link frames from `SceneKinematics.link_frames` (identical arms walked together), the bases
  joined by one concatenation and one gather;
- one broadphase per obstacle kind against that kind's own bounds (no mask splitting later);
- every kind of pair settled by the mid-phase before any network runs, so that no network is
  asked about a configuration the mid-phase proved colliding;
- every per-pair constant gathered per global link up front (keypoints, one-hot rows of the
  first layer), so a pair's first layer is one product plus one gathered bias;
- the Fourier phases in float32, every product in `dtype` (bfloat16 on GPUs when the
  pipeline measured it as accurate: a third of the work is the first layer, so it must not
  stay in float32), only the clearance output row.
Numerically both are `LinksHead` up to the dtype's rounding (tests/core/models/test_links.py).
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from deepcollide_core import linkedges, linkskernel
from deepcollide_core.clearance import MAX_DISTANCE
from deepcollide_core.linkpairs import Candidates, PairLayout
from deepcollide_core.models import CollisionModel
from deepcollide_core.models.links import (
    CLEARANCE_UNIT,
    LOGIT_METRES,
    PROVEN_OFFSET,
    LinksHead,
    PairNet,
    canonical_box_frame,
    proven_colliding,
    settled_values,
)

__all__ = ["SMALL_ROWS", "FastLinks", "kernel_nets", "kernel_tables"]

SMALL_ROWS = 512
"""Pairs below which a network runs in float32: a bfloat16 (oneDNN) product has a fixed cost
of tens of µs that a handful of rows never earns back."""


class _FastNet(nn.Module):
    """A `PairNet` for serving: x (m, g) + gathered first-layer bias (m, h) → clearance (m,).

    The first layer's columns for the one-hot link types become per-link bias rows (gathered,
    not multiplied); the output keeps only the clearance row, scaled to metres. The products
    run in float32 for fewer than `SMALL_ROWS` pairs (where a bfloat16 product's fixed cost
    dominates) and in `dtype` above.
    """

    frequencies: torch.Tensor

    def __init__(self, net: PairNet, geometry: int, types: int, pair: bool, dtype: torch.dtype):
        super().__init__()
        self.dtype = dtype
        self.register_buffer("frequencies", net.encoding.frequencies.clone(), persistent=False)
        first = net.body[0]
        assert isinstance(first, nn.Linear)
        weight = first.weight.detach()  # (h, features)
        encoded = geometry * (1 + 2 * len(net.encoding.frequencies))
        size = weight.shape[1] - encoded - (2 if pair else 1) * types
        rows = weight[:, encoded + size :].T  # (types or 2·types, h)
        self.type_rows = nn.Parameter((rows[:types] + first.bias.detach()).contiguous(), False)
        self.type_rows_b = nn.Parameter(rows[types:].contiguous(), False)
        hidden = [m for m in list(net.body)[1:] if isinstance(m, nn.Linear)]
        weights = [weight[:, : encoded + size].T] + [m.weight.detach().T for m in hidden]
        weights.append(net.out.weight.detach()[1:2].T * CLEARANCE_UNIT)
        biases = [m.bias.detach() for m in hidden] + [net.out.bias.detach()[1:2] * CLEARANCE_UNIT]
        # Two copies: float32 for small calls, `dtype` for big ones (parameters: `.to` moves them).
        self.weights32 = _frozen_list(weights, torch.float32)
        self.biases32 = _frozen_list(biases, torch.float32)
        self.weights = _frozen_list(weights, dtype)
        self.biases = _frozen_list(biases, dtype)
        self._lists: dict[bool, tuple[list[torch.Tensor], list[torch.Tensor]]] = {}

    def forward(
        self, geometry: torch.Tensor, size: torch.Tensor, bias: torch.Tensor
    ) -> torch.Tensor:
        angles = (geometry[:, :, None] * self.frequencies).flatten(1)
        return self.layers(
            torch.cat([geometry, torch.sin(angles), torch.cos(angles), size], 1), bias
        )

    def layers(self, x: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        """The products, from the encoded input rows x (m, features) and their gathered bias."""
        small = x.shape[0] < SMALL_ROWS
        dtype = torch.float32 if small else self.dtype
        weights, biases = self._plain(small)
        h = torch.addmm(bias.to(dtype), x.to(dtype), weights[0]).relu_()
        for w, b in zip(weights[1:-1], biases[:-1], strict=True):
            h = torch.addmm(b, h, w).relu_()
        return torch.addmm(biases[-1], h, weights[-1]).squeeze(1).float()

    def _plain(self, small: bool) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """The weight copy a call uses, as plain lists (a ParameterList's indexing costs µs a
        step, which small calls feel); rebuilt after `.to`."""
        if small not in self._lists:
            pair = (self.weights32, self.biases32) if small else (self.weights, self.biases)
            self._lists[small] = (list(pair[0]), list(pair[1]))
        return self._lists[small]

    def _apply(self, fn: Any, recurse: bool = True) -> _FastNet:
        self._lists = {}
        return super()._apply(fn, recurse)

    def kernel_net(self, trained: bool) -> linkskernel.KernelNet:
        """These float32 weights as the compiled edge walk reads them."""
        weights, biases = self._plain(small=True)

        def f32(tensor: torch.Tensor) -> np.ndarray:
            return np.ascontiguousarray(tensor.detach().cpu().numpy(), dtype=np.float32)

        width = weights[0].shape[1]
        hidden = [f32(w) for w in weights[1:-1]]
        return linkskernel.KernelNet(
            first=f32(weights[0]),
            type_rows=f32(self.type_rows),
            type_rows_b=f32(self.type_rows_b),
            hidden=np.stack(hidden) if hidden else np.zeros((0, width, width), np.float32),
            hidden_bias=(
                np.stack([f32(b) for b in biases[:-1]])
                if hidden
                else np.zeros((0, width), np.float32)
            ),
            out=f32(weights[-1][:, 0]),
            out_bias=float(biases[-1][0]),
            trained=trained,
        )


def _frozen_list(tensors: list[torch.Tensor], dtype: torch.dtype) -> nn.ParameterList:
    return nn.ParameterList(nn.Parameter(t.contiguous().to(dtype), False) for t in tensors)


def _picked(at: torch.Tensor | None, *tensors: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """The rows `at` of each tensor (all of them for None)."""
    return tensors if at is None else tuple(t.index_select(0, at) for t in tensors)


@dataclass(frozen=True)
class _Settled:
    """One kind of candidate pair after the mid-phase: its configurations, the coverings'
    (lb, ub) (None without coverings), its network on chosen pairs, its term margins."""

    row: torch.Tensor
    bounds: tuple[torch.Tensor, torch.Tensor] | None
    network: Callable[[torch.Tensor | None], torch.Tensor]  # pair positions (None: all) → m
    margin: torch.Tensor | None

    def values(self, proven: torch.Tensor | None) -> torch.Tensor:
        """Every pair's clearance: the mid-phase's (`settled_values`) where certain, or where
        its configuration is `proven` colliding; the network's elsewhere; less the term
        margins."""
        if self.bounds is None or proven is None:
            values = self.network(None)
        else:
            lb, ub = self.bounds
            ambiguous = ((lb <= 0) & (ub >= 0) & ~proven[self.row]).nonzero().flatten()
            values = settled_values(lb, ub).index_put((ambiguous,), self.network(ambiguous))
        return values if self.margin is None else values - self.margin


class FastLinks(nn.Module):
    """q (n, dof) → collision logits (n,) of a `deepcollide-links` model."""

    order: torch.Tensor
    base_rot: torch.Tensor
    base_pos: torch.Tensor
    keypoints: torch.Tensor
    types: torch.Tensor
    env_margin: torch.Tensor
    pair_margin: torch.Tensor

    def __init__(
        self, model: CollisionModel, dtype: torch.dtype = torch.float32, margins: bool = False
    ) -> None:
        """`margins`: answer with the model's term margins (`with_term_margins`)."""
        super().__init__()
        head = model.head
        if not isinstance(head, LinksHead):
            raise TypeError("the links fast path applies to deepcollide-links models only")
        layout = self.layout = head.layout
        # A float32 copy: the model's chain is float64, and converting it costs every call.
        self.kinematics = copy.deepcopy(model.features.kinematics).float()
        self.trained = dict(head.config.trained)
        types = layout.link_type  # (G,)
        count = len(layout.types)
        moving = layout.moving_links
        bases = [g for g in range(layout.num_links) if g not in set(moving)]
        order = torch.argsort(torch.tensor(moving + bases))  # [moving, bases] → global order
        self.register_buffer("order", order, persistent=False)
        base_robot = layout.link_robot[bases]
        self.register_buffer("base_rot", layout.base_rotation[base_robot].clone(), persistent=False)
        self.register_buffer("base_pos", layout.base_position[base_robot].clone(), persistent=False)
        self.register_buffer("keypoints", layout.type_keypoints[types].clone(), persistent=False)
        self.register_buffer("types", types.clone(), persistent=False)
        env_margin, pair_margin = (
            m.float() if margins else torch.zeros_like(m, dtype=torch.float32)
            for m in head.link_margins()
        )
        self.register_buffer("env_margin", env_margin, persistent=False)
        self.register_buffer("pair_margin", pair_margin, persistent=False)
        self.margined = margins and bool(head.config.term_margins)  # else no op spent on them
        self.bounds = head.bounds
        points = 3 * self.keypoints.shape[1]
        nets = head.nets
        self.box = _FastNet(nets["box"], points, count, False, dtype)  # type: ignore[arg-type]
        self.sphere = _FastNet(nets["sphere"], 3, count, False, dtype)  # type: ignore[arg-type]
        self.link = _FastNet(nets["link"], 2 * points, count, True, dtype)  # type: ignore[arg-type]
        self.object = (
            _FastNet(nets["object"], points, count, False, dtype)  # type: ignore[arg-type]
            if "object" in nets
            else None
        )
        self.tables = kernel_tables(self) if linkskernel.available() else None
        self.compiled = (
            None if self.tables is None else linkskernel.compiled(self.tables, kernel_nets(self))
        )

    def frames(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Every link's rotation (n, G, 3, 3) and origin (n, G, 3), bases included."""
        rot, pos = self.kinematics.link_frames(q)
        n = q.shape[0]
        rot = torch.cat([rot, self.base_rot.expand(n, -1, -1, -1)], 1).index_select(1, self.order)
        pos = torch.cat([pos, self.base_pos.expand(n, -1, -1)], 1).index_select(1, self.order)
        return rot, pos

    def clearance(self, q: torch.Tensor) -> torch.Tensor:
        """Predicted clearance (n,) in metres, as `LinksHead.clearance`: every kind of pair
        is settled by the mid-phase first, so that no network is asked about a configuration
        it proved colliding (`LinksHead.pair_values`)."""
        q = q.float()
        rot, pos = self.frames(q)
        found = self.layout.candidates(rot, pos)
        links = rot.shape[1]
        rot, pos = rot.reshape(-1, 3, 3), pos.reshape(-1, 3)  # flat: configuration·G + link
        kinds = [
            kind(found, rot, pos, links)
            for kind in (self._boxes, self._spheres, self._objects, self._links)
        ]
        proven = None
        if self.bounds is not None:
            rows = torch.cat([kind.row for kind in kinds])
            upper = torch.cat([kind.bounds[1] for kind in kinds if kind.bounds is not None])
            proven = proven_colliding(rows, upper, q.shape[0])
        result = torch.full((q.shape[0],), MAX_DISTANCE, device=q.device)
        for kind in kinds:
            result = result.scatter_reduce(0, kind.row, kind.values(proven), "amin")
        return result

    def _boxes(
        self, found: Candidates, rot: torch.Tensor, pos: torch.Tensor, links: int
    ) -> _Settled:
        """The link–box candidates."""
        layout = self.layout
        row, g, o = found.box_row, found.box_link, found.box_obstacle
        flat = row * links + g
        r, p = rot.index_select(0, flat), pos.index_select(0, flat)
        centre = layout.obstacle_position.index_select(0, o)
        rotation = layout.obstacle_rotation.index_select(0, o)
        half = layout.obstacle_half_extents.index_select(0, o)
        bounds = (
            None
            if self.bounds is None
            else self.bounds.box(r, p, self.types[g], centre, rotation, half)
        )

        def network(at: torch.Tensor | None) -> torch.Tensor:
            rr, pp, gg, oo, cc, turn, hh = _picked(at, r, p, g, o, centre, rotation, half)
            points = torch.matmul(self.keypoints.index_select(0, gg), rr.transpose(1, 2))
            local = torch.matmul(points + (pp - cc)[:, None], turn)  # box frame
            geometry = canonical_box_frame(local, layout.obstacle_is_cube.index_select(0, oo))
            bias = self.box.type_rows.index_select(0, self.types.index_select(0, gg))
            return self._answer("box", self.box, geometry.flatten(1), hh, bias)

        return _Settled(row, bounds, network, self._env_margins(g))

    def _spheres(
        self, found: Candidates, rot: torch.Tensor, pos: torch.Tensor, links: int
    ) -> _Settled:
        """The link–sphere candidates."""
        layout = self.layout
        row, g, o = found.sphere_row, found.sphere_link, found.sphere_obstacle
        flat = row * links + g
        r, p = rot.index_select(0, flat), pos.index_select(0, flat)
        centre = layout.obstacle_position.index_select(0, o)
        radius = layout.obstacle_radius.index_select(0, o)
        bounds = (
            None if self.bounds is None else self.bounds.sphere(r, p, self.types[g], centre, radius)
        )

        def network(at: torch.Tensor | None) -> torch.Tensor:
            rr, pp, gg, cc, size = _picked(at, r, p, g, centre, radius)
            geometry = torch.matmul((cc - pp)[:, None], rr).squeeze(1)  # centre, link frame
            bias = self.sphere.type_rows.index_select(0, self.types.index_select(0, gg))
            return self._answer("sphere", self.sphere, geometry, size[:, None], bias)

        return _Settled(row, bounds, network, self._env_margins(g))

    def _objects(
        self, found: Candidates, rot: torch.Tensor, pos: torch.Tensor, links: int
    ) -> _Settled:
        """The link–object (mesh or cloud) candidates: the outer coverings against the
        object's parts prove some free (`SphereBounds.objects`); none is proved colliding."""
        layout = self.layout
        row, g, o = found.object_row, found.object_link, found.object_obstacle
        flat = row * links + g
        r, p = rot.index_select(0, flat), pos.index_select(0, flat)
        bounds = (
            None if self.bounds is None else self.bounds.objects(r, p, self.types[g], layout, g, o)
        )

        def network(at: torch.Tensor | None) -> torch.Tensor:
            if self.object is None:  # no object in the scene: there are no such pairs
                return torch.zeros(0, device=rot.device)
            rr, pp, gg, oo = _picked(at, r, p, g, o)
            points = torch.matmul(self.keypoints.index_select(0, gg), rr.transpose(1, 2))
            centre = layout.obstacle_position.index_select(0, oo)
            local = torch.matmul(points + (pp - centre)[:, None], layout.obstacle_rotation[oo])
            shape = layout.obstacle_shape.index_select(0, oo)
            size = torch.nn.functional.one_hot(shape, len(layout.object_shapes)).float()
            bias = self.object.type_rows.index_select(0, self.types.index_select(0, gg))
            return self._answer("object", self.object, local.flatten(1), size, bias)

        return _Settled(row, bounds, network, self._env_margins(g))

    def _links(
        self, found: Candidates, rot: torch.Tensor, pos: torch.Tensor, links: int
    ) -> _Settled:
        """The link–link candidates."""
        row, a, b = found.link_row, found.link_a, found.link_b
        type_a, type_b = self.types.index_select(0, a), self.types.index_select(0, b)
        swap = type_a > type_b  # the lower link type first, as the net was trained
        a, b = torch.where(swap, b, a), torch.where(swap, a, b)
        type_a, type_b = torch.where(swap, type_b, type_a), torch.where(swap, type_a, type_b)
        ra, pa = rot.index_select(0, row * links + a), pos.index_select(0, row * links + a)
        rb, pb = rot.index_select(0, row * links + b), pos.index_select(0, row * links + b)
        bounds = None if self.bounds is None else self.bounds.links(ra, pa, type_a, rb, pb, type_b)

        def network(at: torch.Tensor | None) -> torch.Tensor:
            rot_a, pos_a, rot_b, pos_b, ga, gb, ta, tb = _picked(
                at, ra, pa, rb, pb, a, b, type_a, type_b
            )
            wa = torch.matmul(self.keypoints.index_select(0, ga), rot_a.transpose(1, 2))
            wb = torch.matmul(self.keypoints.index_select(0, gb), rot_b.transpose(1, 2))
            b_in_a = torch.matmul(wb + (pos_b - pos_a)[:, None], rot_a)  # b's keypoints, a's frame
            a_in_b = torch.matmul(wa + (pos_a - pos_b)[:, None], rot_b)
            geometry = torch.cat([b_in_a.flatten(1), a_in_b.flatten(1)], dim=1)
            bias = self.link.type_rows.index_select(0, ta)
            bias = bias + self.link.type_rows_b.index_select(0, tb)
            return self._answer("link", self.link, geometry, geometry[:, :0], bias)

        margin = self.pair_margin[found.link_a, found.link_b] if self.margined else None
        return _Settled(row, bounds, network, margin)

    def _env_margins(self, links: torch.Tensor) -> torch.Tensor | None:
        """Obstacle pairs' term margins (by their link), None without margins."""
        return self.env_margin.index_select(0, links) if self.margined else None

    def _answer(
        self,
        name: str,
        net: _FastNet,
        geometry: torch.Tensor,
        size: torch.Tensor,
        bias: torch.Tensor,
    ) -> torch.Tensor:
        """A network's clearances; 0 m for a network that had no training pairs."""
        if not self.trained[name]:
            return torch.zeros(geometry.shape[0], device=geometry.device)
        return net(geometry, size, bias)

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        compiled = self.tables is not None and q.device.type == "cpu"
        if compiled and not torch.is_grad_enabled():
            return -self.compiled_clearance(q) / LOGIT_METRES
        return -self.clearance(q) / LOGIT_METRES

    def compiled_clearance(self, q: torch.Tensor) -> torch.Tensor:
        """`clearance` by the compiled CPU pass (linkskernel.py), in float32 whatever the
        module's dtype, on as many threads as torch uses."""
        assert self.compiled is not None
        values = linkskernel.clearances(
            self.compiled,
            q.detach().cpu().numpy(),
            MAX_DISTANCE,
            PROVEN_OFFSET,
            torch.get_num_threads(),
        )
        return torch.from_numpy(values.astype(np.float32)).to(q.device)

    def probability(self, q: np.ndarray) -> np.ndarray:
        """P(collision) (n,) float32 of rows q (n, dof) by the compiled CPU pass, numpy in and
        out: what a CPU predictor answers with (no tensor is made)."""
        assert self.compiled is not None
        return linkskernel.probabilities(
            self.compiled, q, LOGIT_METRES, MAX_DISTANCE, PROVEN_OFFSET, torch.get_num_threads()
        )

    def walk_edges(
        self,
        segments: np.ndarray,
        steps: np.ndarray,
        cut: float,
        band: tuple[float, float] | None,
        earliest: bool,
    ) -> linkedges.EdgeWalk | None:
        """Edges (m, 2, dof) walked in the compiled pass (linkedges.py), a point colliding at
        clearance ≤ `cut` metres; None where that pass is not there (no numba)."""
        if self.compiled is None:
            return None
        return linkedges.walk_edges(
            self.compiled,
            segments,
            steps,
            cut,
            band,
            earliest,
            MAX_DISTANCE,
            PROVEN_OFFSET,
        )


def kernel_nets(fast: FastLinks) -> linkskernel.KernelNets:
    """The four pair networks' float32 weights for the compiled pass."""
    return linkskernel.KernelNets(
        box=fast.box.kernel_net(fast.trained["box"]),
        sphere=fast.sphere.kernel_net(fast.trained["sphere"]),
        link=fast.link.kernel_net(fast.trained["link"]),
        object=(
            linkskernel.unused_net(len(fast.layout.types))
            if fast.object is None
            else fast.object.kernel_net(fast.trained["object"])
        ),
    )


def _flat_pairs(layout: PairLayout) -> np.ndarray:
    """(P, 4): kind, index in its kind, global link, other end (a link, links + obstacle, or
    links + obstacles + part: an object pair once per part)."""
    box, sphere, link, parts = (
        t.cpu().numpy()
        for t in (layout.box_pairs, layout.sphere_pairs, layout.link_pairs, layout.part_pairs)
    )
    links, obstacles = layout.num_links, layout.num_obstacles
    rows = [
        np.column_stack([np.full(len(pairs), kind), index, pairs[:, 0], other])
        for kind, pairs, index, other in (
            (0, box, np.arange(len(box)), box[:, 1] + links),
            (1, sphere, np.arange(len(sphere)), sphere[:, 1] + links),
            (2, link, np.arange(len(link)), link[:, 1]),
            (3, parts, parts[:, 2], parts[:, 1] + links + obstacles),
        )
    ]
    return np.ascontiguousarray(np.concatenate(rows).astype(np.int64).reshape(-1, 4))


def _outer_reach(
    link_type: torch.Tensor, link_centre: torch.Tensor, bounds: Any | None
) -> np.ndarray:
    """(G,) metres: the farthest any outer covering sphere of each link reaches from the link's
    bounding-sphere centre (0 without coverings)."""
    types = link_type.cpu().numpy()
    if bounds is None:
        return np.zeros(len(types))
    centres = bounds.outer_centres.detach().cpu().double().numpy()[types]  # (G, K, 3)
    radii = bounds.outer_radii.detach().cpu().double().numpy()[types]  # (G, K)
    offset = centres - link_centre.detach().cpu().double().numpy()[:, None]
    return np.ascontiguousarray((np.linalg.norm(offset, axis=2) + radii).max(axis=1))


def kernel_tables(fast: FastLinks) -> linkskernel.KernelTables:
    """The compiled pass's constants of a model (geometry in float64)."""
    layout, kinematics = fast.layout, fast.kinematics
    parent, column, kind = kinematics.chain_table()

    def f64(t: torch.Tensor) -> np.ndarray:
        return np.ascontiguousarray(t.detach().cpu().numpy(), dtype=np.float64)

    def i64(t: torch.Tensor) -> np.ndarray:
        return np.ascontiguousarray(t.detach().cpu().numpy(), dtype=np.int64)

    bounds = fast.bounds
    empty = np.zeros((len(layout.types), 1, 3)), np.full((len(layout.types), 1), -1e3)
    return linkskernel.KernelTables(
        parent=parent.astype(np.int64),
        column=column.astype(np.int64),
        kind=kind.astype(np.int64),
        parts=np.ascontiguousarray(kinematics.link_parts),
        base=np.ascontiguousarray(kinematics.base_transforms),
        moving_global=np.array(layout.moving_links, dtype=np.int64),
        base_global=np.array(layout.offsets, dtype=np.int64),
        link_centre=f64(layout.link_centre),
        link_type=i64(layout.link_type),
        box_pairs=i64(layout.box_pairs),
        box_reach2=f64(layout.box_reach) ** 2,
        sphere_pairs=i64(layout.sphere_pairs),
        sphere_reach2=f64(layout.sphere_reach) ** 2,
        link_pairs=i64(layout.link_pairs),
        link_reach2=f64(layout.link_reach) ** 2,
        object_pairs=i64(layout.object_pairs),
        part_centre=f64(layout.part_centre),
        part_radius=f64(layout.part_radius),
        part_box_rotation=f64(layout.part_box_rotation),
        part_box_centre=f64(layout.part_box_centre),
        part_box_half=f64(layout.part_box_half),
        flat_pairs=_flat_pairs(layout),
        flat_reach2=np.concatenate(
            [
                f64(r) ** 2
                for r in (
                    layout.box_reach,
                    layout.sphere_reach,
                    layout.link_reach,
                    layout.part_reach,
                )
            ]
        ),
        flat_margin=np.concatenate(  # in `_flat_pairs` order
            [
                f64(fast.env_margin[layout.box_pairs[:, 0]]),
                f64(fast.env_margin[layout.sphere_pairs[:, 0]]),
                f64(fast.pair_margin[layout.link_pairs[:, 0], layout.link_pairs[:, 1]]),
                f64(fast.env_margin[layout.object_pairs[layout.part_pairs[:, 2], 0]]),
            ]
        ),
        obstacle_position=f64(layout.obstacle_position),
        obstacle_rotation=f64(layout.obstacle_rotation),
        obstacle_half=f64(layout.obstacle_half_extents),
        obstacle_radius=f64(layout.obstacle_radius),
        obstacle_cube=layout.obstacle_is_cube.cpu().numpy().astype(np.bool_),
        obstacle_shape=i64(layout.obstacle_shape),
        shapes=len(layout.object_shapes),
        outer_centres=f64(bounds.outer_centres) if bounds else empty[0],
        outer_radii=f64(bounds.outer_radii) if bounds else empty[1],
        inner_centres=f64(bounds.inner_centres) if bounds else empty[0],
        inner_radii=f64(bounds.inner_radii) if bounds else empty[1],
        outer_reach=_outer_reach(layout.link_type, layout.link_centre, bounds),
        has_bounds=bounds is not None,
        keypoints=f64(layout.type_keypoints),
        frequencies=f64(fast.box.frequencies),
        sphere_frequencies=f64(fast.sphere.frequencies),
    )
