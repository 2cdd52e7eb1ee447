"""Load a stored model onto a device and answer batches of raw joint configurations.

Validation lives here, not in the HTTP layer, so every caller (service, CLI, notebooks) gets
the same clear errors: wrong shape, non-finite values and out-of-limit joints raise
`InvalidInput` naming the row and joint, before anything reaches torch.
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
import torch

from deepcollide_core.errors import IncompatibleModel, InvalidInput
from deepcollide_core.models import CollisionModel, import_model
from deepcollide_core.registry import Registry

Device = Literal["cpu", "cuda", "auto"]
LIMIT_TOLERANCE = 1e-6
"""Radians a joint may exceed its URDF limit by (float32 round-off of clients' values)."""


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


class Predictor:
    """A model on one device, with the joint limits it was trained for."""

    def __init__(
        self, model_id: str, model: CollisionModel, manifest: dict[str, Any], device: str
    ) -> None:
        self.model_id = model_id
        self.manifest = manifest
        self.device = device
        self.model = model.to(device).eval()
        limits = manifest["joint_limits"]
        self.lower = np.asarray(limits["lower"], dtype=np.float64)
        self.upper = np.asarray(limits["upper"], dtype=np.float64)
        self.dof = int(manifest["dof"])
        if self.lower.shape != (self.dof,) or self.upper.shape != (self.dof,):
            raise IncompatibleModel(f"model {model_id}: joint limits do not match dof {self.dof}")

    @classmethod
    def load(cls, registry: Registry, model_id: str, device: str = "cpu") -> Predictor:
        tensors, manifest = registry.load_model(model_id)
        model = import_model(tensors, manifest["model_config"])
        return cls(model_id, model, manifest, resolve_device(device))

    def validate(self, q: Any) -> np.ndarray:
        """`q` as a float32 (n, dof) array, or `InvalidInput` saying what is wrong and where."""
        try:
            array = np.asarray(q, dtype=np.float64)
        except (TypeError, ValueError) as error:
            raise InvalidInput(f"configurations must be numbers: {error}") from error
        if array.ndim != 2 or array.shape[1] != self.dof or array.shape[0] == 0:
            raise InvalidInput(
                f"configurations must have shape (n, {self.dof}) with n >= 1, got {array.shape}"
            )
        bad = ~np.isfinite(array)
        if bad.any():
            row, joint = np.argwhere(bad)[0]
            raise InvalidInput(f"configurations[{row}][{joint}] is not a finite number")
        outside = (array < self.lower - LIMIT_TOLERANCE) | (array > self.upper + LIMIT_TOLERANCE)
        if outside.any():
            row, joint = np.argwhere(outside)[0]
            raise InvalidInput(
                f"configurations[{row}][{joint}] = {array[row, joint]:.6g} is outside joint "
                f"{joint}'s limits [{self.lower[joint]:.6g}, {self.upper[joint]:.6g}] (radians)"
            )
        return array.astype(np.float32)

    def predict_proba(self, q: Any) -> np.ndarray:
        """P(collision) for each row of `q` (validated)."""
        return self.predict_proba_validated(self.validate(q))

    def predict_proba_validated(self, q: np.ndarray) -> np.ndarray:
        """P(collision) for rows already passed through `validate` (the batcher's path)."""
        with torch.inference_mode():
            tensor = torch.from_numpy(np.ascontiguousarray(q, dtype=np.float32)).to(self.device)
            return torch.sigmoid(self.model(tensor)).float().cpu().numpy()
