"""A stored model on one device, answering batches of raw joint configurations.

The predictor is the inference half of LitServe's split: `validate` checks one request's
rows (the service runs it per request, before batching, so a bad request fails alone),
`predict_proba` runs a stacked batch, and `decide` turns probabilities into answers
(`decision.decide`). Validation lives here, not in the HTTP layer, so every caller (service,
CLI, notebooks) gets the same clear errors: wrong shape, non-finite values and out-of-limit
joints raise `InvalidInput` naming the row and joint, before anything reaches torch.
"""

from __future__ import annotations

import math
import threading
from typing import Any

import numpy as np
import torch
from torch import nn

from deepcollide_core import linkskernel
from deepcollide_core.calibration import CERTIFIED_DTYPE
from deepcollide_core.decision import (
    DEFAULT_THRESHOLD,
    Answer,
    decide,
    threshold_for,
    uncertified_terms,
)
from deepcollide_core.errors import IncompatibleModel, InvalidInput
from deepcollide_core.evaluation import model_probabilities
from deepcollide_core.fastlinks import FastLinks
from deepcollide_core.fastpath import BF16_ACCURACY_TOLERANCE, serving_module, warm_up
from deepcollide_core.labeling import label_options
from deepcollide_core.linkedges import EdgeWalk, edge_intervals
from deepcollide_core.manifest import Manifest, OperatingPoint, VerificationBand
from deepcollide_core.models import CollisionModel, import_model
from deepcollide_core.models.links import (
    SETTLING_VERSION,
    LinksHead,
    clearance_of_probability,
    with_term_margins,
)
from deepcollide_core.registry import Registry
from deepcollide_core.scene import Scene
from deepcollide_core.segments import (
    MAX_SEGMENT_POINTS,
    SegmentAnswer,
    interpolate,
    intervals_within,
    summarise,
)
from deepcollide_core.simulation import CollisionWorld

__all__ = ["EVERY_ROW", "LIMIT_TOLERANCE", "Predictor", "resolve_device"]

LIMIT_TOLERANCE = 1e-6
"""Radians a joint may exceed its URDF limit by (float32 round-off of clients' values)."""
EVERY_ROW = VerificationBand(lower=-math.inf, upper=math.inf, threshold=DEFAULT_THRESHOLD)
"""The band verified mode uses when the model stores none: PyBullet answers every row."""


def resolve_device(requested: str) -> str:
    """`auto` → cuda when present; asking for cuda without one is an error, not a fallback."""
    if requested == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if requested == "cuda":
        if not torch.cuda.is_available():
            raise InvalidInput("device 'cuda' was requested but this server has no CUDA device")
        return "cuda"
    if requested == "cpu":
        return "cpu"
    raise InvalidInput(f"device must be one of cpu, cuda, auto; got {requested!r}")


def _within(rows: np.ndarray, low: np.ndarray, high: np.ndarray) -> bool:
    """Every entry of rows (n, dof) in [low[j], high[j]] (NaN fails): one compiled call where
    numba is, numpy otherwise."""
    if linkskernel.available():
        return bool(linkskernel.within(rows, low, high))
    return bool(((rows >= low) & (rows <= high)).all())


class Predictor:
    """A model on one device, with the joint limits and operating points it was trained for.

    `scene` enables verified mode: configurations whose probability falls in the model's
    uncertain band (chosen on validation) are re-checked by a PyBullet world of that scene.
    """

    def __init__(
        self,
        model_id: str,
        model: CollisionModel,
        manifest: Manifest,
        device: str,
        scene: Scene | None = None,
    ) -> None:
        self.model_id = model_id
        self.manifest = manifest
        self.device = device
        self.scene = scene
        self._world: CollisionWorld | None = None
        self._world_lock = threading.Lock()
        self.dof = manifest.dof
        self.lower = np.asarray(manifest.joint_limits.lower, dtype=np.float64)
        self.upper = np.asarray(manifest.joint_limits.upper, dtype=np.float64)
        if self.lower.shape != (self.dof,) or self.upper.shape != (self.dof,):
            raise IncompatibleModel(f"model {model_id}: joint limits do not match dof {self.dof}")
        self._accepted = (self.lower - LIMIT_TOLERANCE, self.upper + LIMIT_TOLERANCE)
        if model.dof != self.dof:
            raise IncompatibleModel(
                f"model {model_id}: the network takes {model.dof} joints, the manifest {self.dof}"
            )
        self.model = model.to(device).eval()  # eager float32: gradients, clearance
        # Safety levels certified under an earlier settling rule (models.links.SETTLING_VERSION)
        # are not bounds of the pass that answers now: read once, refused at every safety call.
        self._stale_certificate = isinstance(model.head, LinksHead) and (
            (manifest.evaluation.certification or {}).get("settling") != SETTLING_VERSION
        )
        self._operating_points: dict[
            tuple[float | None, float | None], tuple[float, float, tuple[str, ...] | None]
        ] = {}
        self.module = self.inference_module(model, manifest, device)
        self.safety_module = self.module  # what the safety levels answer with: the model
        certified = Predictor.serving_dtype(manifest, device) == CERTIFIED_DTYPE
        if with_term_margins(model) is not model or not certified:  # ... less its margins,
            # in the dtype the levels are certified in
            self.safety_module = self.inference_module(model, manifest, device, margins=True)

    @classmethod
    def load(cls, registry: Registry, model_id: str, device: str = "cpu") -> Predictor:
        tensors, manifest = registry.load_model(model_id)
        model = import_model(tensors, manifest.architecture)
        # Uploaded labels came with robots only: no scene PyBullet could verify against.
        uploaded = manifest.request.dataset.source is not None
        scene = None if uploaded else registry.get_scene(manifest.scene_id)
        return cls(model_id, model, manifest, resolve_device(device), scene)

    @staticmethod
    def inference_module(
        model: CollisionModel, manifest: Manifest, device: str, margins: bool = False
    ) -> nn.Module:
        """What answers queries: the model's serving path in its serving dtype, on `device`,
        run once per warm-up bucket size; with `margins`, the safety levels' (its term
        margins, in `CERTIFIED_DTYPE`, the dtype their certificate was computed in). The one
        place a model is prepared for inference."""
        dtype = CERTIFIED_DTYPE if margins else Predictor.serving_dtype(manifest, device)
        module = serving_module(model, dtype, margins).to(device)
        warm_up(module, manifest.dof, device)
        return module

    @staticmethod
    def serving_dtype(manifest: Manifest, device: str) -> str:
        """bfloat16 where training found it as accurate (and, on CPU, faster); else float32."""
        report = manifest.evaluation.serving_dtype
        if report is None:
            return "float32"
        if device == "cuda" and report.bfloat16 is not None and report.float32 is not None:
            tolerance = report.float32.accuracy - BF16_ACCURACY_TOLERANCE
            return "bfloat16" if report.bfloat16.accuracy >= tolerance else "float32"
        return report.dtype

    @property
    def operating_points(self) -> list[OperatingPoint]:
        return self.manifest.evaluation.operating_points

    @property
    def verification_band(self) -> VerificationBand | None:
        return self.manifest.evaluation.verification_band

    def threshold_for(self, safety: float | None, threshold: float | None) -> float:
        """The decision threshold of a request: a stored safety level, a raw value, or 0.5."""
        if safety is not None:
            self._refuse_stale_certificate(safety)
        return threshold_for(self.operating_points, safety, threshold, f"model {self.model_id}")

    def _operating_point(
        self, safety: float | None, threshold: float | None
    ) -> tuple[float, float, tuple[str, ...] | None]:
        """(threshold, the clearance it means, uncertified terms or None without a safety
        level) of a request, worked out once per stored safety level (and the default): the
        operating points never change, and a planner asks the same one for every edge. A raw
        threshold is worked out each time (clients choose it, so storing it is unbounded);
        refusals raise every time."""
        key = (safety, threshold)
        found = self._operating_points.get(key)
        if found is None:
            cut = self.threshold_for(safety, threshold)
            terms = None if safety is None else tuple(self.uncertified_terms(safety))
            clearance = clearance_of_probability(cut) if 0.0 < cut < 1.0 else math.nan
            found = (cut, clearance, terms)
            if threshold is None:
                self._operating_points[key] = found
        return found

    def _refuse_stale_certificate(self, safety: float) -> None:
        """`InvalidInput` when the safety levels are stale (`_stale_certificate`): a silently
        different certificate is no certificate."""
        if self._stale_certificate:
            raise InvalidInput(
                f"model {self.model_id} cannot answer safety {safety}: its levels were certified "
                "on an earlier serving pass (an older settling rule of the mid-phase); retrain it "
                "(the same request) to certify them on the pass that serves"
            )

    def uncertified_terms(self, safety: float) -> list[str]:
        """The OR-terms safety level `safety` answers without a certificate of their own
        (`decision.uncertified_terms`); `InvalidInput` for a level it cannot answer."""
        self._refuse_stale_certificate(safety)
        names = self.manifest.term_names
        return uncertified_terms(self.operating_points, safety, names, f"model {self.model_id}")

    def validate(self, q: Any) -> np.ndarray:
        """`q` as a float32 (n, dof) array, or `InvalidInput` saying what is wrong and where."""
        return self._checked_rows(q).astype(np.float32)

    def _checked_rows(self, q: Any) -> np.ndarray:
        """`q` as a float64 (n, dof) array that `validate` accepts (the compiled pass reads it
        as float32 itself), or `InvalidInput`."""
        try:
            array = np.asarray(q, dtype=np.float64)
        except (TypeError, ValueError) as error:
            raise InvalidInput(f"configurations must be numbers: {error}") from error
        if array.ndim != 2 or array.shape[1] != self.dof or array.shape[0] == 0:
            raise InvalidInput(
                f"configurations must have shape (n, {self.dof}) with n >= 1, got {array.shape}"
            )
        self._check_limits(array)
        return array

    def _check_limits(self, array: np.ndarray) -> None:
        """`InvalidInput` naming the first entry of `array` (…, dof) that is not a finite
        number inside its joint's limits."""
        low, high = self._accepted
        rows = array.reshape(-1, self.dof)
        # One pass for the usual case: NaN and ±inf fail a comparison too, so only a bad
        # request pays for telling them apart.
        if _within(rows, low, high):
            return
        bad = ~np.isfinite(rows)
        if bad.any():
            row, joint = np.argwhere(bad)[0]
            raise InvalidInput(f"configurations[{row}][{joint}] is not a finite number")
        row, joint = np.argwhere((rows < low) | (rows > high))[0]
        raise InvalidInput(
            f"configurations[{row}][{joint}] = {rows[row, joint]:.6g} is outside joint "
            f"{joint}'s limits [{self.lower[joint]:.6g}, {self.upper[joint]:.6g}] (radians)"
        )

    def predict_proba(
        self, q: Any, *, validated: bool = False, margined: bool = False
    ) -> np.ndarray:
        """P(collision) (n,) float32 for each row of `q`, in one forward pass; `margined`: as
        the certified safety levels answer (a links model less its term margins).

        `validated=True` skips `validate` for rows that went through it already (the
        service's micro-batches, stacked from requests validated one by one).
        """
        module = self.safety_module if margined else self.module
        if self.device == "cpu" and isinstance(module, FastLinks) and module.compiled is not None:
            # the compiled pass, numpy in and out, reading float64 rows as float32 itself
            return module.probability(q if validated else self._checked_rows(q))
        rows = np.asarray(q, dtype=np.float32) if validated else self.validate(q)
        return model_probabilities(module, rows, device=self.device, batch_size=None)

    def decide(
        self, q: np.ndarray, probability: np.ndarray, threshold: float, verify: bool = False
    ) -> Answer:
        """Answers for rows `q` and their probabilities; with `verify`, PyBullet's labels in
        the uncertain band."""
        if not verify:
            return decide(q, probability, threshold)
        if self.scene is None:
            raise InvalidInput(f"model {self.model_id} has no scene for PyBullet to re-check")
        # Without a certified band (a calibration split too small to certify the agreement)
        # every row is re-checked: slower, never less exact.
        band = self.verification_band or EVERY_ROW
        return decide(q, probability, threshold, band=band, exact=self.exact_labels)

    def check_segments(
        self,
        segments: Any,
        resolution: float = 0.05,
        *,
        threshold: float | None = None,
        safety: float | None = None,
        verify: bool = False,
        earliest: bool = True,
        max_points: int = MAX_SEGMENT_POINTS,
    ) -> SegmentAnswer:
        """Edge checks for planners: each straight segment (m, 2, dof) sampled at most
        `resolution` rad apart per joint (endpoints included); free iff every point is.
        Validation as strict as `validate`; `max_points` caps the points a call may need.

        A links model on the CPU walks the edges in its compiled pass, coarse to fine,
        stopping at the first colliding point (linkedges.py); `configurations` then counts the
        points it answered. With `earliest` the first collision reported is the smallest
        colliding fraction; without, the first one found (a planner that only asks "free?").
        Other models answer every point in one batch."""
        try:
            array = np.asarray(segments, dtype=np.float64)
        except (TypeError, ValueError) as error:
            raise InvalidInput(f"segments must be numbers: {error}") from error
        if array.ndim != 3 or array.shape[1:] != (2, self.dof) or not len(array):
            raise InvalidInput(
                f"segments must have shape (m, 2, {self.dof}) with m >= 1, got {array.shape}"
            )
        self._check_limits(array)  # endpoints in limits ⇒ every point is
        cut, clearance, terms = self._operating_point(safety, threshold)
        uncertified = None if terms is None else list(terms)
        module = self.safety_module if safety is not None else self.module
        if self.device == "cpu" and isinstance(module, FastLinks) and 0.0 < cut < 1.0:
            steps = edge_intervals(array, resolution, max_points)
            if steps is None:  # refused: `intervals_within` says why
                steps = intervals_within(array, resolution, max_points)
            walk = module.walk_edges(
                array, steps, clearance, self._clearance_band() if verify else None, earliest
            )
            if walk is not None:
                return self._walked(array, steps, walk, cut, earliest, uncertified)
        points = interpolate(array, resolution, max_points)
        q = points.q.astype(np.float32)
        probability = self.predict_proba(q, validated=True, margined=safety is not None)
        answer = self.decide(q, probability, cut, verify)
        free, first = summarise(points, answer.collision)
        return SegmentAnswer(free, first, len(q), int(answer.verified.sum()), cut, uncertified)

    def _clearance_band(self) -> tuple[float, float]:
        """Verified mode's band as clearances (metres): P in [lower, upper] ⇔ clearance in
        [c(upper), c(lower)]; a bound at 0 or 1 (or none stored: every point) is open."""
        if self.scene is None:
            raise InvalidInput(f"model {self.model_id} has no scene for PyBullet to re-check")
        band = self.verification_band or EVERY_ROW
        low = clearance_of_probability(band.upper) if band.upper < 1.0 else -math.inf
        high = clearance_of_probability(band.lower) if band.lower > 0.0 else math.inf
        return low, high

    def _walked(
        self,
        segments: np.ndarray,
        steps: np.ndarray,
        walk: EdgeWalk,
        cut: float,
        earliest: bool,
        uncertified: list[str] | None,
    ) -> SegmentAnswer:
        """The answer of a compiled edge walk, PyBullet deciding its uncertain points (in the
        order walked, or by fraction with `earliest`), each edge stopping at its first exact
        collision."""
        hit = walk.hit.copy()
        verified = 0
        for edge in np.unique(walk.uncertain[:, 0]) if len(walk.uncertain) else ():
            indices = walk.uncertain[walk.uncertain[:, 0] == edge, 1]
            if hit[edge] >= 0:
                indices = indices[indices < hit[edge]]
            for k in np.sort(indices) if earliest else indices:
                start, end = segments[edge]
                point = start + (k / steps[edge]) * (end - start)
                verified += 1
                if self.exact_labels(point[None].astype(np.float32))[0]:
                    hit[edge] = k
                    break
        first = [
            None if h < 0 else h / n for h, n in zip(hit.tolist(), steps.tolist(), strict=True)
        ]
        return SegmentAnswer(hit < 0, first, walk.checked, verified, cut, uncertified)

    def logit_gradient(self, q: Any) -> tuple[np.ndarray, np.ndarray]:
        """(collision logits (n,), d logit / dq (n, dof)) for rows of `q`, by autograd through
        the model's kinematics (what trajectory optimisers descend on)."""
        rows = torch.from_numpy(self.validate(q)).to(self.device).requires_grad_(True)
        with torch.enable_grad():
            logits = self.model(rows)
            if logits.requires_grad:
                (gradient,) = torch.autograd.grad(logits.sum(), rows)
            else:  # every row free for certain (no candidate pair): a constant logit
                gradient = torch.zeros_like(rows)
        return logits.detach().float().cpu().numpy(), gradient.float().cpu().numpy()

    def exact_labels(self, q: np.ndarray) -> np.ndarray:
        """PyBullet's labels (the model's own label rule) for rows of `q`; one world, locked."""
        with self._world_lock:
            if self._world is None:
                assert self.scene is not None
                self._world = CollisionWorld(self.scene, label_options(self.manifest.request))
            return self._world.label(np.asarray(q, dtype=np.float64)).collision.astype(bool)

    def close(self) -> None:
        """Release the PyBullet world of verified mode, if one was opened."""
        with self._world_lock:
            if self._world is not None:
                self._world.close()
                self._world = None
