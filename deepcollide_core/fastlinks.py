"""The serving path of `deepcollide-links`: few, fat tensor operations per call.

At the batch sizes a planner sends (1–20 configurations) a call's cost is the number of
tensor operations, not their size (each costs microseconds of dispatch), so this path is
written for op count; at large batches it is written for the matrix products:
- link frames from `SceneKinematics.link_frames` (identical arms walked together), the bases
  joined by one concatenation and one gather;
- one broadphase per obstacle kind against that kind's own bounds (no mask splitting later);
- every per-pair constant gathered per global link up front (keypoints, one-hot rows of the
  first layer), so a pair's first layer is one product plus one gathered bias;
- the Fourier phases in float32, every product in `dtype` (bfloat16 on AMX CPUs and GPUs
  when the pipeline measured it as accurate: a third of the work is the first layer, so it
  must not stay in float32), only the clearance output row.
Numerically it is `LinksHead` up to the dtype's rounding (tests/core/test_fastlinks.py).
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import torch
from torch import nn

from deepcollide_core import linkskernel
from deepcollide_core.clearance import MAX_DISTANCE
from deepcollide_core.linkpairs import Candidates
from deepcollide_core.models import CollisionModel
from deepcollide_core.models.links import (
    CLEARANCE_UNIT,
    LOGIT_METRES,
    LinksHead,
    PairNet,
    canonical_box_frame,
)

__all__ = ["SMALL_ROWS", "FastLinks", "kernel_tables"]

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


def _frozen_list(tensors: list[torch.Tensor], dtype: torch.dtype) -> nn.ParameterList:
    return nn.ParameterList(nn.Parameter(t.contiguous().to(dtype), False) for t in tensors)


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
        self.ball = _FastNet(nets["sphere"], 3, count, False, dtype)  # type: ignore[arg-type]
        self.link = _FastNet(nets["link"], 2 * points, count, True, dtype)  # type: ignore[arg-type]
        self.tables = kernel_tables(self) if linkskernel.available() else None

    def frames(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Every link's rotation (n, G, 3, 3) and origin (n, G, 3), bases included."""
        rot, pos = self.kinematics.link_frames(q)
        n = q.shape[0]
        rot = torch.cat([rot, self.base_rot.expand(n, -1, -1, -1)], 1).index_select(1, self.order)
        pos = torch.cat([pos, self.base_pos.expand(n, -1, -1)], 1).index_select(1, self.order)
        return rot, pos

    def clearance(self, q: torch.Tensor) -> torch.Tensor:
        """Predicted clearance (n,) in metres, as `LinksHead.clearance`."""
        q = q.float()
        rot, pos = self.frames(q)
        found = self.layout.candidates(rot, pos)
        links = rot.shape[1]
        rot, pos = rot.reshape(-1, 3, 3), pos.reshape(-1, 3)  # flat: configuration·G + link
        result = torch.full((q.shape[0],), MAX_DISTANCE, device=q.device)
        for kind in (self._boxes, self._balls, self._links):
            row, value = kind(found, rot, pos, links)
            result = result.scatter_reduce(0, row, value, "amin")
        return result

    def _boxes(
        self, found: Candidates, rot: torch.Tensor, pos: torch.Tensor, links: int
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(rows, clearances) of the link–box candidates."""
        layout = self.layout
        row, g, o = found.box_row, found.box_link, found.box_obstacle
        flat = row * links + g
        r, p, types = rot.index_select(0, flat), pos.index_select(0, flat), self.types[g]
        centre = layout.obstacle_position.index_select(0, o)
        rotation = layout.obstacle_rotation.index_select(0, o)
        half = layout.obstacle_half_extents.index_select(0, o)
        value, ambiguous = self._settle(
            None if self.bounds is None else self.bounds.box(r, p, types, centre, rotation, half)
        )
        if ambiguous is not None:
            r, p, g, o = r[ambiguous], p[ambiguous], g[ambiguous], o[ambiguous]
            centre, rotation, half = centre[ambiguous], rotation[ambiguous], half[ambiguous]
        points = torch.matmul(self.keypoints.index_select(0, g), r.transpose(1, 2))
        local = torch.matmul(points + (p - centre)[:, None], rotation)  # box frame
        geometry = canonical_box_frame(local, layout.obstacle_is_cube.index_select(0, o))
        bias = self.box.type_rows.index_select(0, self.types.index_select(0, g))
        values = self._answer("box", self.box, geometry.flatten(1), half, bias)
        return row, self._less_margin(self._merge(value, ambiguous, values), found.box_link)

    def _balls(
        self, found: Candidates, rot: torch.Tensor, pos: torch.Tensor, links: int
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(rows, clearances) of the link–sphere candidates."""
        layout = self.layout
        row, g, o = found.ball_row, found.ball_link, found.ball_obstacle
        flat = row * links + g
        r, p, types = rot.index_select(0, flat), pos.index_select(0, flat), self.types[g]
        centre = layout.obstacle_position.index_select(0, o)
        radius = layout.obstacle_radius.index_select(0, o)
        value, ambiguous = self._settle(
            None if self.bounds is None else self.bounds.ball(r, p, types, centre, radius)
        )
        if ambiguous is not None:
            r, p, g, centre, radius = (t[ambiguous] for t in (r, p, g, centre, radius))
        geometry = torch.matmul((centre - p)[:, None], r).squeeze(1)  # centre, link frame
        bias = self.ball.type_rows.index_select(0, self.types.index_select(0, g))
        values = self._answer("sphere", self.ball, geometry, radius[:, None], bias)
        return row, self._less_margin(self._merge(value, ambiguous, values), found.ball_link)

    def _links(
        self, found: Candidates, rot: torch.Tensor, pos: torch.Tensor, links: int
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(rows, clearances) of the link–link candidates."""
        row, a, b = found.link_row, found.link_a, found.link_b
        type_a, type_b = self.types.index_select(0, a), self.types.index_select(0, b)
        swap = type_a > type_b  # the lower link type first, as the net was trained
        a, b = torch.where(swap, b, a), torch.where(swap, a, b)
        type_a, type_b = torch.where(swap, type_b, type_a), torch.where(swap, type_a, type_b)
        ra, pa = rot.index_select(0, row * links + a), pos.index_select(0, row * links + a)
        rb, pb = rot.index_select(0, row * links + b), pos.index_select(0, row * links + b)
        value, ambiguous = self._settle(
            None if self.bounds is None else self.bounds.links(ra, pa, type_a, rb, pb, type_b)
        )
        if ambiguous is not None:
            ra, pa, rb, pb, a, b, type_a, type_b = (
                t[ambiguous] for t in (ra, pa, rb, pb, a, b, type_a, type_b)
            )
        wa = torch.matmul(self.keypoints.index_select(0, a), ra.transpose(1, 2))
        wb = torch.matmul(self.keypoints.index_select(0, b), rb.transpose(1, 2))
        b_in_a = torch.matmul(wb + (pb - pa)[:, None], ra)  # b's keypoints in a's frame
        a_in_b = torch.matmul(wa + (pa - pb)[:, None], rb)
        geometry = torch.cat([b_in_a.flatten(1), a_in_b.flatten(1)], dim=1)
        bias = self.link.type_rows.index_select(0, type_a)
        bias = bias + self.link.type_rows_b.index_select(0, type_b)
        values = self._answer("link", self.link, geometry, geometry[:, :0], bias)
        merged = self._merge(value, ambiguous, values)
        if self.margined:
            merged = merged - self.pair_margin[found.link_a, found.link_b]
        return row, merged

    @staticmethod
    def _settle(
        bounds: tuple[torch.Tensor, torch.Tensor] | None,
    ) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """The mid-phase's certain values and the positions of the ambiguous pairs; (None,
        None) without coverings: every pair goes to the network."""
        if bounds is None:
            return None, None
        lb, ub = bounds
        return torch.where(lb > 0, lb, ub), ((lb <= 0) & (ub >= 0)).nonzero().flatten()

    @staticmethod
    def _merge(
        value: torch.Tensor | None, ambiguous: torch.Tensor | None, values: torch.Tensor
    ) -> torch.Tensor:
        """Every pair's clearance: the network's where ambiguous, the mid-phase's elsewhere."""
        if value is None or ambiguous is None:
            return values
        return value.index_put((ambiguous,), values)

    def _less_margin(self, values: torch.Tensor, links: torch.Tensor) -> torch.Tensor:
        """Obstacle pairs' clearances less their arm's term margin."""
        return values - self.env_margin.index_select(0, links) if self.margined else values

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
        small = q.shape[0] <= linkskernel.KERNEL_MAX_BATCH and q.device.type == "cpu"
        if small and self.tables is not None and not torch.is_grad_enabled():
            return -self.small_batch_clearance(q) / LOGIT_METRES
        return -self.clearance(q) / LOGIT_METRES

    def small_batch_clearance(self, q: torch.Tensor) -> torch.Tensor:
        """`clearance` by the compiled pass (linkskernel.py): the mid-phase and the networks'
        inputs in one call, then each network's products on its ambiguous rows."""
        assert self.tables is not None
        result, ambiguous = linkskernel.certain_and_ambiguous(
            self.tables, q.detach().cpu().numpy(), MAX_DISTANCE
        )
        for name, net in (("box", self.box), ("sphere", self.ball), ("link", self.link)):
            found = ambiguous[name]
            if not len(found.rows):
                continue
            if name == "link":
                bias = net.type_rows.index_select(0, found.types[:, 0])
                bias = bias + net.type_rows_b.index_select(0, found.types[:, 1])
            else:
                bias = net.type_rows.index_select(0, found.types)
            if self.trained[name]:
                values = net.layers(found.x, bias)
            else:
                values = torch.zeros(len(found.rows))
            if self.margined:
                values = values - found.margin
            result = result.scatter_reduce(0, found.rows, values, "amin")
        return result.to(q.device)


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
        ball_pairs=i64(layout.ball_pairs),
        ball_reach2=f64(layout.ball_reach) ** 2,
        link_pairs=i64(layout.link_pairs),
        link_reach2=f64(layout.link_reach) ** 2,
        box_margin=f64(fast.env_margin[layout.box_pairs[:, 0]]),
        ball_margin=f64(fast.env_margin[layout.ball_pairs[:, 0]]),
        link_margin=f64(fast.pair_margin[layout.link_pairs[:, 0], layout.link_pairs[:, 1]]),
        obstacle_position=f64(layout.obstacle_position),
        obstacle_rotation=f64(layout.obstacle_rotation),
        obstacle_half=f64(layout.obstacle_half_extents),
        obstacle_radius=f64(layout.obstacle_radius),
        obstacle_cube=layout.obstacle_is_cube.cpu().numpy().astype(np.bool_),
        outer_centres=f64(bounds.outer_centres) if bounds else empty[0],
        outer_radii=f64(bounds.outer_radii) if bounds else empty[1],
        inner_centres=f64(bounds.inner_centres) if bounds else empty[0],
        inner_radii=f64(bounds.inner_radii) if bounds else empty[1],
        has_bounds=bounds is not None,
        keypoints=f64(layout.type_keypoints),
        frequencies=f64(fast.box.frequencies),
        sphere_frequencies=f64(fast.ball.frequencies),
    )
