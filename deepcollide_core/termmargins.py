"""Clearance margins per OR-term for `deepcollide-links`, chosen on half the calibration rows.

Every operating point certifies each OR-term (each arm against the obstacles, each pair of
arms) for `calibration.TERM_TPR_TARGET` on its own positives. With one threshold for all, the
hardest term sets the margin of every term: on a scene where two arms meet in 0.2 % of
configurations, one of that pair's positives predicted 9 mm clear made every pair of the
model call 9 mm of clearance a collision, and the free-space rate at the 99.5 % point fell to
85 %. The links model scores each pair on its own, so a term can carry its own margin: a term
whose certification needs more than the overall bound at `MARGIN_BASE_TARGET` gets the
difference (`LinksConfig.term_margins`), on its pairs only, and only at the safety levels
(`models.links.with_term_margins`): the default answer keeps its accuracy. (The 9 mm, 85 %
case: seed 2 of the paper's scenes, README "For motion planners".)

Margins chosen on the rows they are then certified on would make the bound optimistic, so
the calibration stream is cut in two by position (`calibration_parts`): the margins are fitted
on the first half of the split and its own top-up rows, and the safety levels' answers are
certified, as any model's (calibration.py), on the second half and its own top-up rows, which
chose nothing. Each half's top-up looks only at its own rows (`labeling.term_top_up` parts),
so the halves, and the margins and the certificate, are independent. Rows the model proves
colliding (`proven_colliding_rows`) are caught at every margin, so, as in calibration.py,
margins are chosen on the others.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from deepcollide_core.calibration import (
    CONFIDENCE,
    TERM_TPR_TARGET,
    FitPositives,
    certified_threshold,
)
from deepcollide_core.dataset import Dataset
from deepcollide_core.evaluation import predict_rows
from deepcollide_core.labeling import TermTopUp
from deepcollide_core.models import CollisionModel
from deepcollide_core.models.links import LinksHead

__all__ = [
    "MARGIN_BASE_TARGET",
    "FittedMargins",
    "calibration_parts",
    "certified_margin",
    "choose_term_margins",
    "fit_term_margins",
    "proven_colliding_rows",
]

MARGIN_BASE_TARGET = 0.995
"""The overall safety level whose certified margin a term's own margin is added to: the
operating point a planner asks for by default sees each term at exactly what it needs."""


@dataclass(frozen=True)
class FittedMargins:
    """The margins set on a links model (term name → metres) and the positives they were
    fitted on."""

    margins: dict[str, float]
    positives: FitPositives


def calibration_parts(
    model: CollisionModel, calibration: Dataset
) -> tuple[Dataset | None, Dataset]:
    """(rows the term margins are fitted on, rows the safety levels are certified on): the
    two halves of the split for a links model, none and all of it for a model without
    margins. Cut by position, never by label or score, so the halves are independent draws."""
    if not isinstance(model.head, LinksHead):
        return None, calibration
    half = len(calibration) // 2
    return calibration.rows(slice(0, half)), calibration.rows(slice(half, None))


def certified_margin(
    clearance: np.ndarray, target: float, confidence: float = CONFIDENCE
) -> float | None:
    """The smallest margin m such that calling "clearance ≤ m" colliding certifies `target`
    TPR on these positives' predicted clearances (metres); None if too few to certify."""
    positives = np.ones(len(clearance), dtype=bool)
    score = certified_threshold(-np.asarray(clearance), positives, target, confidence)
    return None if score is None else -score


def choose_term_margins(
    overall: np.ndarray,
    rows: Sequence[np.ndarray],
    names: Sequence[str],
    confidence: float = CONFIDENCE,
) -> dict[str, float]:
    """Term name → margin (metres, > 0) for the terms whose certification needs more than the
    overall one: `overall`, the predicted clearance of the colliding calibration rows;
    `rows[t]`, every term's predicted clearance (P_t, T) on term t's positives.

    A positive another term already catches needs nothing of its own term, so each margin is
    chosen, in term order, with those chosen before it in place and the rest at none. One pass
    is enough: a margin chosen later only catches more, so no earlier term falls short."""
    base = certified_margin(overall, MARGIN_BASE_TARGET, confidence)
    if base is None:
        return {}
    term_target = min(MARGIN_BASE_TARGET, TERM_TPR_TARGET)
    margins = np.zeros(len(names))

    def needed(t: int) -> float:
        clearance = rows[t] - margins  # each term's pairs less its margin, this term's too
        others = np.delete(clearance, t, axis=1).min(axis=1, initial=np.inf)
        own = np.where(others <= base, -np.inf, rows[t][:, t] - base)  # caught by others
        extra = certified_margin(own, term_target, confidence)
        return 0.0 if extra is None else max(extra, 0.0)

    for t in range(len(names)):
        margins[t] = needed(t)
    return {name: float(m) for name, m in zip(names, margins, strict=True) if m > 0}


def proven_colliding_rows(model: CollisionModel, q: np.ndarray) -> np.ndarray:
    """(n,) bool: the configurations q a links model's mid-phase proves colliding (called
    colliding at every threshold and margin); all False for a model that proves nothing."""
    head = model.head
    if not isinstance(head, LinksHead) or head.bounds is None:
        return np.zeros(len(q), dtype=bool)
    return predict_rows(model, lambda x: head.proven(model.features(x)), q).astype(bool)


def fit_term_margins(
    model: CollisionModel, fit: Dataset | None, top_up: TermTopUp | None
) -> FittedMargins | None:
    """Choose the term margins of a links model on the fit rows of the calibration stream
    (`calibration_parts`, and their top-up positives), leaving out the rows it proves
    colliding, and set them on it; None for other kinds or without fit rows."""
    head = model.head
    if not isinstance(head, LinksHead) or fit is None or not len(fit):
        return None

    def term_clearance(q: np.ndarray) -> np.ndarray:
        def output(x: torch.Tensor) -> torch.Tensor:
            return head.term_clearance(model.features(x))

        return predict_rows(model, output, q).reshape(len(q), len(head.term_names))

    own = term_clearance(fit.q)
    unproven = ~proven_colliding_rows(model, fit.q)
    columns = [fit.term_names.index(name) for name in head.term_names]
    rows = [own[(fit.terms[:, column] == 1) & unproven] for column in columns]
    overall = own[(fit.y == 1) & unproven].min(axis=1)
    if top_up is not None:
        extra = term_clearance(top_up.rows.q)
        rows = [
            np.concatenate([positives, extra[top_up.joins[:, column]]])
            for positives, column in zip(rows, columns, strict=True)
        ]
        overall = np.concatenate([overall, extra[top_up.overall].min(axis=1)])
    margins = choose_term_margins(overall, rows, head.term_names)
    head.set_term_margins(margins)
    counts = {name: len(positives) for name, positives in zip(head.term_names, rows, strict=True)}
    return FittedMargins(margins, FitPositives(len(overall), counts))
