"""Clearance margins per OR-term for `deepcollide-links`, chosen on the calibration rows.

Every operating point certifies each OR-term (each arm against the obstacles, each pair of
arms) for `calibration.TERM_TPR_TARGET` on its own positives. With one threshold for all, the
hardest term sets the margin of every term: on a scene where two arms meet in 0.2 % of
configurations, one of that pair's positives predicted 9 mm clear made every pair of the
model call 9 mm of clearance a collision, and the free-space rate at the 99.5 % point fell to
85 %. The links model scores each pair on its own, so a term can carry its own margin: a term
whose certification needs more than the overall bound at `MARGIN_BASE_TARGET` gets the
difference (`LinksConfig.term_margins`), on its pairs only, and only at the safety levels
(`models.links.with_term_margins`): the default answer keeps its accuracy. The safety levels'
answers are then calibrated as any model's (calibration.py), on the same rows, so every stored
bound is that of the answers a safety request gets. (The 9 mm, 85 % case: seed 2 of the
paper's scenes, README "For motion planners".) Rows the model proves colliding
(`proven_colliding_rows`) are caught at every margin, so, as in calibration.py, margins are
chosen on the others.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from deepcollide_core.calibration import CONFIDENCE, TERM_TPR_TARGET, certified_threshold
from deepcollide_core.dataset import Dataset
from deepcollide_core.evaluation import predict_rows
from deepcollide_core.labeling import TermTopUp
from deepcollide_core.models import CollisionModel
from deepcollide_core.models.links import LinksHead

__all__ = [
    "MARGIN_BASE_TARGET",
    "certified_margin",
    "choose_term_margins",
    "fit_term_margins",
    "proven_colliding_rows",
]

MARGIN_BASE_TARGET = 0.995
"""The overall safety level whose certified margin a term's own margin is added to: the
operating point a planner asks for by default sees each term at exactly what it needs."""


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
    model: CollisionModel, calibration: Dataset | None, top_up: TermTopUp | None
) -> dict[str, float] | None:
    """Choose the term margins of a links model on the calibration split (and its top-up
    positives), leaving out the rows it proves colliding, and set them on it; None for
    other kinds or without a calibration split."""
    head = model.head
    if not isinstance(head, LinksHead) or calibration is None or not len(calibration):
        return None

    def term_clearance(q: np.ndarray) -> np.ndarray:
        def output(x: torch.Tensor) -> torch.Tensor:
            return head.term_clearance(model.features(x))

        return predict_rows(model, output, q).reshape(len(q), len(head.term_names))

    own = term_clearance(calibration.q)
    unproven = ~proven_colliding_rows(model, calibration.q)
    columns = [calibration.term_names.index(name) for name in head.term_names]
    rows = [own[(calibration.terms[:, column] == 1) & unproven] for column in columns]
    overall = own[(calibration.y == 1) & unproven].min(axis=1)
    if top_up is not None:
        extra = term_clearance(top_up.rows.q)
        rows = [
            np.concatenate([positives, extra[top_up.joins[:, column]]])
            for positives, column in zip(rows, columns, strict=True)
        ]
        overall = np.concatenate([overall, extra[top_up.overall].min(axis=1)])
    margins = choose_term_margins(overall, rows, head.term_names)
    head.set_term_margins(margins)
    return margins
