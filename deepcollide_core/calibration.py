"""Operating points that hold: thresholds and a verify band certified on a calibration split.

A planner asks for a safety level — "call at least 99.5 % of colliding configurations
colliding". The pipeline labels a dedicated calibration split of fresh uniform configurations
(`DatasetSpec.calibration`), never trained or selected on. At a threshold t the model catches
k of its P colliding rows; the one-sided Clopper–Pearson bound turns (k, P) into a lower bound
on the true TPR that holds with probability ≥ `CONFIDENCE` over the draw of the split. The
stored threshold of a target is the highest one whose bound reaches it overall and whose
bound for every OR-term (each arm against the obstacles, each pair of arms) with enough
positives to certify on its own reaches `TERM_TPR_TARGET` (or the target, if lower); terms too
rare to certify are reported as such. A term's own bound rests on far fewer positives than the
overall one, so certifying each term at the overall target would lower the threshold much
more than the term's TPR needs. Top-up rows (`labeling.term_top_up`, fresh uniform rows
labelled after the split) join the certifications that were short of positives when they were
drawn: a rare term's own, and the overall one while it has fewer than `OVERALL_POSITIVES`. A
target no threshold can certify stores `threshold: None` and the number of calibration labels
that would certify it (`labels_to_certify`), which is what the predictor's refusal says.

Rows the model proves colliding (`proven`: a links model's inner sphere coverings penetrate,
so every threshold calls them colliding) are left out of every certification: the bound is on
the collisions left to the networks, which sit near contact, where a planner's queries go. On
the paper's scenes two in three uniform configurations are proved colliding; certified among
all positives, the 0.5 % a 99.5 % point may miss all fell among the rest, within a millimetre
of contact, and a planner at that point returned colliding paths 7 times in 64. A bound on the
unproven positives is also one on all of them. With two in three proved, a 20 000-row split
holds ~650 unproven positives, hence the overall top-up.

The verify band [lower, upper] around the decision threshold is chosen the same way: the
narrowest band outside which the Clopper–Pearson upper bound on the rate of wrong answers is at
most 1 − `VERIFY_TARGET_AGREEMENT`, so that answers re-checked by PyBullet inside it and kept
outside agree with PyBullet at the target rate, with the same confidence.

Every figure is also reported on the test split, once. The decision rule is
`decision.collides`: collision iff probability ≥ threshold.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy.stats import beta

from deepcollide_core.decision import DEFAULT_THRESHOLD, collides

__all__ = [
    "CONFIDENCE",
    "OVERALL_POSITIVES",
    "SAFETY_TARGETS",
    "TERM_TPR_TARGET",
    "TermRows",
    "VERIFY_TARGET_AGREEMENT",
    "band_performance",
    "calibrate",
    "certified_band",
    "certified_threshold",
    "labels_to_certify",
    "lower_bound",
    "operating_point",
    "rates",
    "term_scores",
    "unproven_tpr",
    "upper_bound",
]

CONFIDENCE = 0.95
"""Probability over the calibration draw that a certified bound holds."""
SAFETY_TARGETS = (0.99, 0.995, 0.999)
"""Target TPRs every model certifies (or says what certifying them would take)."""
TERM_TPR_TARGET = 0.99
"""The TPR every certifiable OR-term is certified for at each operating point (at most the
point's own target): no arm, and no pair of arms, may be missed more than 1 % of the time."""
VERIFY_TARGET_AGREEMENT = 0.9995
"""Agreement with PyBullet the verify band is certified for."""

TermRows = tuple[np.ndarray, np.ndarray, np.ndarray]
"""(probabilities (m,), joins (m, T) bool, overall (m,) bool) of top-up rows: `joins[i, t]`
says row i is a positive of term t that joins t's certification, `overall[i]` that it joins
the overall one (`labeling.TermTopUp`)."""
OVERALL_POSITIVES = 5_000
"""The positives the overall certification wants at least (topped up, `labeling.term_top_up`,
where the split holds fewer that count): 0.999 needs 2 995 with no miss, 0.995 with 5 000
allows 14 misses, so the stored threshold sits near the model's true quantile rather than at
its lowest-scored positive."""


def lower_bound(successes: int, trials: int, confidence: float = CONFIDENCE) -> float:
    """One-sided Clopper–Pearson lower bound on a rate with `successes` of `trials`."""
    if trials == 0 or successes == 0:
        return 0.0
    return float(beta.ppf(1.0 - confidence, successes, trials - successes + 1))


def upper_bound(failures: int, trials: int, confidence: float = CONFIDENCE) -> float:
    """One-sided Clopper–Pearson upper bound on a rate with `failures` of `trials`."""
    if trials == 0 or failures >= trials:
        return 1.0
    return float(beta.ppf(confidence, failures + 1, trials - failures))


def labels_to_certify(target: float, positive_rate: float, confidence: float = CONFIDENCE) -> int:
    """Calibration rows a perfect threshold needs to certify `target`: the P positives with
    target^P ≤ 1 − confidence, over the rate at which rows are positive."""
    positives = math.ceil(math.log(1.0 - confidence) / math.log(target))
    return math.ceil(positives / max(positive_rate, 1e-9))


def _most_misses(positives: int, target: float, confidence: float) -> int | None:
    """The largest m with lower_bound(P − m, P) ≥ target; None if even m = 0 fails."""
    if lower_bound(positives, positives, confidence) < target:
        return None
    low, high = 0, positives  # the bound falls as m grows: bisect for the last m that holds
    while low < high:
        mid = (low + high + 1) // 2
        if lower_bound(positives - mid, positives, confidence) >= target:
            low = mid
        else:
            high = mid - 1
    return low


def certified_threshold(
    prob: np.ndarray, positive: np.ndarray, target: float, confidence: float = CONFIDENCE
) -> float | None:
    """The highest threshold whose Clopper–Pearson TPR bound on the rows `positive` of `prob`
    reaches `target`, or None when there are too few positives to certify it."""
    scores = np.sort(np.asarray(prob, dtype=np.float64)[np.asarray(positive, dtype=bool)])
    misses = _most_misses(len(scores), target, confidence)
    if misses is None:
        return None
    return float(scores[min(misses, len(scores) - 1)])


def rates(prob: np.ndarray, y: np.ndarray, threshold: float) -> dict[str, float | None]:
    """TPR and TNR at a threshold (None where a class is absent)."""
    predicted = collides(prob, threshold)
    positives, negatives = y == 1, y == 0
    tpr = float(predicted[positives].mean()) if positives.any() else None
    tnr = float((~predicted[negatives]).mean()) if negatives.any() else None
    return {"tpr": tpr, "tnr": tnr}


def term_scores(
    prob: np.ndarray, terms: np.ndarray, extra: TermRows | None = None
) -> list[np.ndarray]:
    """Per OR-term, the probabilities of its positive rows, with those `extra` adds."""
    scores = [prob[terms[:, t] == 1] for t in range(terms.shape[1])]
    if extra is not None:
        extra_prob, joins, _ = extra
        scores = [np.concatenate([own, extra_prob[joins[:, t]]]) for t, own in enumerate(scores)]
    return scores


def _term_rates(
    scores: Sequence[np.ndarray], names: Sequence[str], threshold: float
) -> dict[str, dict[str, Any]]:
    """Per OR-term: its positives and the share of them called colliding (for any reason)."""
    out: dict[str, dict[str, Any]] = {}
    for positives, name in zip(scores, names, strict=True):
        caught = int(collides(positives, threshold).sum())
        out[name] = {
            "positives": len(positives),
            "tpr": caught / len(positives) if len(positives) else None,
            "tpr_lower_bound": lower_bound(caught, len(positives)),
        }
    return out


def operating_point(
    prob: np.ndarray,
    y: np.ndarray,
    terms: np.ndarray,
    names: Sequence[str],
    target: float,
    confidence: float = CONFIDENCE,
    extra: TermRows | None = None,
    proven: np.ndarray | None = None,
) -> dict[str, Any]:
    """One certified safety level on calibration rows (prob, y, per-term labels): `target`
    overall, `TERM_TPR_TARGET` (at most `target`) for each term, each on its positives and
    those `extra` adds to it, every bound on the positives not `proven` colliding."""
    unproven = np.ones(len(y), bool) if proven is None else ~np.asarray(proven, dtype=bool)
    certified = (y == 1) & unproven
    positives = prob[certified]
    if extra is not None:
        positives = np.concatenate([positives, extra[0][extra[2]]])
    overall = certified_threshold(positives, np.ones(len(positives), bool), target, confidence)
    point: dict[str, Any] = {
        "target_tpr": target,
        "confidence": confidence,
        "positives": len(positives),
        "proven_positives": int(((y == 1) & ~unproven).sum()),
        "labels_to_certify": labels_to_certify(target, float(certified.mean()) if len(y) else 0),
    }
    if overall is None:
        return {**point, "threshold": None}
    candidates = [overall]
    uncertified = []
    scores = term_scores(prob[unproven], terms[unproven], extra)
    term_target = min(target, TERM_TPR_TARGET)
    for own, name in zip(scores, names, strict=True):
        term = certified_threshold(own, np.ones(len(own), bool), term_target, confidence)
        if term is None:
            uncertified.append(name)
        else:
            candidates.append(term)
    threshold = min(candidates)
    caught = int(collides(positives, threshold).sum())
    return {
        **point,
        "threshold": threshold,
        "misses": point["positives"] - caught,
        "tpr_lower_bound": lower_bound(caught, point["positives"], confidence),
        "term_target_tpr": term_target,
        "terms_too_rare_to_certify": uncertified,
        "calibration": {
            **rates(prob, y, threshold),
            "unproven_tpr": caught / point["positives"],
            "terms": _term_rates(scores, names, threshold),
        },
    }


def unproven_tpr(
    prob: np.ndarray, y: np.ndarray, proven: np.ndarray | None, threshold: float
) -> float | None:
    """The TPR on the positives not `proven` colliding (what a point certifies)."""
    positives = (y == 1) if proven is None else (y == 1) & ~np.asarray(proven, dtype=bool)
    return float(collides(prob[positives], threshold).mean()) if positives.any() else None


def certified_band(
    prob: np.ndarray,
    y: np.ndarray,
    threshold: float = DEFAULT_THRESHOLD,
    target_agreement: float = VERIFY_TARGET_AGREEMENT,
    confidence: float = CONFIDENCE,
) -> tuple[float, float] | None:
    """The narrowest [lower, upper] ∋ threshold such that the answers kept outside it are
    wrong at a rate whose Clopper–Pearson upper bound (over all n rows) is at most
    1 − target_agreement; None if the split is too small to certify even with no error."""
    prob = np.asarray(prob, dtype=np.float64)
    truth = np.asarray(y) == 1
    n = len(prob)
    if upper_bound(0, n, confidence) > 1.0 - target_agreement:
        return None
    allowed = 0  # the most wrong answers outside the band that still certify
    while upper_bound(allowed + 1, n, confidence) <= 1.0 - target_agreement:
        allowed += 1
    misses = np.sort(prob[truth & (prob < threshold)])  # wrong "free" answers, ascending
    alarms = np.sort(prob[~truth & (prob >= threshold)])[::-1]  # wrong "collides", descending
    ordered = np.sort(prob)
    best: tuple[float, float, int] | None = None
    for k in range(min(allowed, len(misses)) + 1):  # k errors left below, the rest above
        rest = allowed - k
        lower = float(misses[k]) if k < len(misses) else threshold
        upper = float(alarms[rest]) if rest < len(alarms) else threshold
        upper = max(upper, lower)
        inside = int(
            np.searchsorted(ordered, upper, "right") - np.searchsorted(ordered, lower, "left")
        )
        if best is None or inside < best[2]:
            best = (lower, upper, inside)
    assert best is not None
    return best[0], best[1]


def band_performance(
    prob: np.ndarray, y: np.ndarray, lower: float, upper: float, threshold: float
) -> dict[str, float]:
    """Agreement with the exact labels and fraction verified if [lower, upper] is re-checked."""
    inside = (prob >= lower) & (prob <= upper)
    answer = np.where(inside, y == 1, collides(prob, threshold))
    return {
        "agreement": float((answer == (y == 1)).mean()) if len(y) else 1.0,
        "fraction_verified": float(inside.mean()) if len(y) else 0.0,
    }


def calibrate(
    calibration: tuple[np.ndarray, np.ndarray, np.ndarray],
    names: Sequence[str],
    test: tuple[np.ndarray, np.ndarray, np.ndarray] | None,
    extra: TermRows | None = None,
    default: tuple[np.ndarray, np.ndarray | None] | None = None,
    proven: tuple[np.ndarray, np.ndarray | None] | None = None,
) -> dict[str, Any]:
    """Everything the manifest stores: the certified operating points and verify band, from
    (probabilities, labels, per-term labels) of the calibration split and the rare terms'
    top-up rows `extra`, with test figures. `default`: the probabilities (calibration, test)
    of the model's default answers, if the safety levels answer otherwise (term margins):
    the verify band, around the default threshold, is certified on those. `proven`: the
    (calibration, test) rows the model proves colliding, left out of the operating points'
    certification (`extra` must not mark them); the band is about every answer, so it
    keeps them."""
    prob, y, terms = calibration
    proven_calibration, proven_test = (None, None) if proven is None else proven
    points = [
        operating_point(prob, y, terms, names, target, extra=extra, proven=proven_calibration)
        for target in SAFETY_TARGETS
    ]
    band_prob, band_test = default if default is not None else (prob, None)
    limits = certified_band(band_prob, y)
    band: dict[str, Any] | None = None
    if limits is not None:
        band = {
            "lower": limits[0],
            "upper": limits[1],
            "threshold": DEFAULT_THRESHOLD,
            "target_agreement": VERIFY_TARGET_AGREEMENT,
            "confidence": CONFIDENCE,
            "calibration": band_performance(band_prob, y, *limits, DEFAULT_THRESHOLD),
        }
    if test is not None and len(test[1]):
        test_prob, test_y, test_terms = test
        for point in points:
            if point["threshold"] is not None:
                point["test"] = {
                    **rates(test_prob, test_y, point["threshold"]),
                    "unproven_tpr": unproven_tpr(
                        test_prob, test_y, proven_test, point["threshold"]
                    ),
                    "terms": _term_rates(
                        term_scores(test_prob, test_terms), names, point["threshold"]
                    ),
                }
        if band is not None:
            band["test"] = band_performance(
                test_prob if band_test is None else band_test,
                test_y,
                band["lower"],
                band["upper"],
                DEFAULT_THRESHOLD,
            )
    return {
        "calibration_size": len(y),
        "operating_points": points,
        "verification_band": band,
    }
