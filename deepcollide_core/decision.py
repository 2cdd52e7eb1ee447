"""From P(collision) to answers: the threshold a request asks for, and the decision itself.

The convention everywhere: a configuration collides iff its probability ≥ the threshold,
`DEFAULT_THRESHOLD` unless a request names another or a safety level the model stored (its
operating points, certified on its calibration split: calibration.py). Verified mode hands the
rows inside the model's uncertain band (certified there for 99.95 % agreement with PyBullet)
to an exact labeler (PyBullet) and answers with its labels there.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from deepcollide_core.errors import InvalidInput
from deepcollide_core.manifest import OperatingPoint, VerificationBand

__all__ = [
    "DEFAULT_THRESHOLD",
    "Answer",
    "ExactLabels",
    "collides",
    "decide",
    "threshold_for",
    "uncertified_terms",
]

DEFAULT_THRESHOLD = 0.5
"""The decision threshold when a request names none."""

ExactLabels = Callable[[np.ndarray], np.ndarray]
"""Rows (m, dof) → their exact collision labels (m,) bool."""


@dataclass(frozen=True)
class Answer:
    """Collision flags for a batch, with the probabilities and which rows PyBullet checked."""

    collision: np.ndarray  # (n,) bool
    probability: np.ndarray  # (n,) float32, the model's P(collision)
    verified: np.ndarray  # (n,) bool, rows whose answer is PyBullet's exact label
    threshold: float


def collides(probability: np.ndarray, threshold: float = DEFAULT_THRESHOLD) -> np.ndarray:
    """The decision rule: collision iff P(collision) ≥ threshold."""
    return np.asarray(probability >= threshold)


def _stored_point(points: Sequence[OperatingPoint], safety: float, model: str) -> OperatingPoint:
    """The certified operating point of a safety level; `InvalidInput` for a level the model
    did not store or could not certify, saying what would certify it."""
    for point in points:
        if abs(point.target_tpr - safety) < 1e-9:
            if point.threshold is None:
                raise InvalidInput(
                    f"{model} cannot certify safety {safety}: its calibration split holds "
                    f"{point.positives} colliding configurations, too few for a bound at 95 % "
                    "joint confidence; "
                    f"retrain with dataset.calibration ≥ {point.labels_to_certify}"
                )
            return point
    stored = [point.target_tpr for point in points]
    raise InvalidInput(f"safety {safety} is not a stored operating point; choose one of {stored}")


def threshold_for(
    points: Sequence[OperatingPoint],
    safety: float | None,
    threshold: float | None,
    model: str = "this model",
) -> float:
    """The threshold of a request: a certified safety level, a raw value, or the default.

    A safety level the model's calibration could not certify is refused, never answered
    with a weaker threshold; the error says what would certify it."""
    if safety is not None and threshold is not None:
        raise InvalidInput("give either safety or threshold, not both")
    if safety is None:
        return DEFAULT_THRESHOLD if threshold is None else threshold
    stored = _stored_point(points, safety, model).threshold
    assert stored is not None  # a point without one is refused
    return stored


def uncertified_terms(
    points: Sequence[OperatingPoint],
    safety: float,
    term_names: Sequence[str],
    model: str = "this model",
) -> list[str]:
    """The OR-terms a safety level answers without a certificate of their own (too rare in
    its calibration rows): its overall bound covers them, no bound of theirs does. Every
    term for a point stored before terms were certified; refusals as `threshold_for`'s."""
    point = _stored_point(points, safety, model)
    if point.terms_too_rare_to_certify is None:
        return list(term_names)
    return list(point.terms_too_rare_to_certify)


def decide(
    q: np.ndarray,
    probability: np.ndarray,
    threshold: float,
    *,
    band: VerificationBand | None = None,
    exact: ExactLabels | None = None,
) -> Answer:
    """Threshold the probabilities of rows `q`; given a band and an exact labeler (verified
    mode), the rows whose probability lies in [band.lower, band.upper] get exact labels."""
    collision = collides(probability, threshold)
    verified = np.zeros(len(probability), dtype=bool)
    if band is not None and exact is not None:
        verified = (probability >= band.lower) & (probability <= band.upper)
        if verified.any():
            collision[verified] = exact(q[verified])
    return Answer(collision, probability, verified, threshold)
