"""Operating points that hold: thresholds and a verify band certified on a calibration split.

A planner asks for a safety level — "call at least 99.5 % of colliding configurations
colliding". The pipeline labels a dedicated calibration split of fresh uniform configurations
(`DatasetSpec.calibration`), never trained or selected on. At a threshold t the model catches
k of its P colliding rows; the one-sided Clopper–Pearson bound turns (k, P) into a lower bound
on the true TPR. The stored threshold of a target is the highest one whose bound reaches it
overall and whose bound for every OR-term (each arm against the obstacles, each pair of arms)
with enough positives to certify on its own reaches `TERM_TPR_TARGET` (or the target, if
lower); terms too rare to certify are reported as such, and answers at that level name them
(`decision.uncertified_terms`). A term's own bound rests on far fewer positives than the
overall one, so certifying each term at the overall target would lower the threshold much
more than the term's TPR needs.

One statement, one confidence: with probability ≥ `CONFIDENCE` over the draw of the rows a
level is certified on, its overall bound and every per-term bound hold together. Each of the
1 + T bounds is at `bound_confidence` = 1 − (1 − CONFIDENCE)/(1 + T) (Bonferroni), T the
scene's OR-terms, all of them: fixed before any row is drawn, the level does not depend on
which terms turn out certifiable.

Why a bound holds at a threshold chosen on its own rows (`_certify`): the number of misses m
allowed depends on P alone, so a term's threshold is the (m + 1)-th lowest of P i.i.d. scores;
the chance a fresh positive scores below it is then at most the (m + 1)-th of P uniform order
statistics, Beta(m + 1, P − m), which is exactly what the Clopper–Pearson bound of P − m
successes in P inverts (the conformal argument; ties only help). The stored threshold is the
lowest of the overall and term thresholds, so it catches at least what each of them does:
every stored `tpr_lower_bound` is that of its own order statistic, valid at the stored one.

The rows a level is certified on chose nothing else: term margins (termmargins.py) are fitted
on a disjoint part of the calibration stream, and the scores are those of the pass that
answers safety requests (`fastpath.serving_module` with margins, in `CERTIFIED_DTYPE`).

Top-up rows (`labeling.term_top_up`, fresh uniform rows labelled after the split) join the
certifications that were short of positives when they were drawn: a rare term's own, and the
overall one while it has fewer than `OVERALL_POSITIVES`. Whether a row joins term t depends
only on how many positives of t came before, so t's positives stay i.i.d. given their number.
A target no threshold can certify stores `threshold: None` and the number of calibration labels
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
outside agree with PyBullet at the target rate, with confidence `CONFIDENCE` (a statement of
its own, about the default answers, which no margin changes: certified on the whole split).

Certified on uniform rows, each level also states what its threshold is certified for on the
planner distribution (`planner_bounds`, `EDGE_RAD`): points along straight edges from free
configurations, where near-contact points are common. The guarantee covers those two
distributions, per configuration; not others, and for a model trained on uploaded labels only
the random split of the user's own rows.

Every figure is also reported on the test split, once, and on the validation split. The
decision rule is `decision.collides`: collision iff probability ≥ threshold.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.stats import beta

from deepcollide_core.decision import DEFAULT_THRESHOLD, collides

__all__ = [
    "CERTIFIED_DTYPE",
    "CONFIDENCE",
    "EDGE_RAD",
    "EDGE_RESOLUTION",
    "OVERALL_POSITIVES",
    "SAFETY_TARGETS",
    "TERM_TPR_TARGET",
    "VERIFY_TARGET_AGREEMENT",
    "FitPositives",
    "TermRows",
    "band_performance",
    "bound_confidence",
    "calibrate",
    "certified_band",
    "certified_threshold",
    "labels_to_certify",
    "lower_bound",
    "operating_point",
    "planner_bounds",
    "rates",
    "term_scores",
    "unproven_tpr",
    "upper_bound",
]

CONFIDENCE = 0.95
"""Probability over the calibration draw that a certificate holds: a safety level's overall
bound and all its per-term bounds together (each at `bound_confidence`), or the verify band's."""
CERTIFIED_DTYPE = "float32"
"""The dtype safety levels are certified, and so answered, in (`Predictor`): the served pass
in bfloat16 is not certified."""
SAFETY_TARGETS = (0.99, 0.995, 0.999)
"""Target TPRs every model certifies (or says what certifying them would take)."""
TERM_TPR_TARGET = 0.99
"""The TPR every certifiable OR-term is certified for at each operating point (at most the
point's own target): no arm, and no pair of arms, may be missed more than 1 % of the time."""
VERIFY_TARGET_AGREEMENT = 0.9995
"""Agreement with PyBullet the verify band is certified for."""
EDGE_RAD = 1.5
"""The planner distribution (`planner_bounds`): points along straight edges from free uniform
configurations toward targets this far (largest joint move, radians; clipped to the limits)."""
EDGE_RESOLUTION = 0.05
"""... checked at this joint step, as `check_segments` does by default: one point an edge,
uniform over the edge's checked points (endpoints included)."""

TermRows = tuple[np.ndarray, np.ndarray, np.ndarray]
"""(probabilities (m,), joins (m, T) bool, overall (m,) bool) of top-up rows: `joins[i, t]`
says row i is a positive of term t that joins t's certification, `overall[i]` that it joins
the overall one (`labeling.TermTopUp`)."""
OVERALL_POSITIVES = 5_000
"""The positives the overall certification wants at least (topped up, `labeling.term_top_up`,
where the split holds fewer that count): 0.999 needs 2 995 with no miss at 95 %, 0.995 with
5 000 allows 14, so the stored threshold sits near the model's true quantile rather than at
its lowest-scored positive (fewer at the Bonferroni level of a scene with many terms)."""


@dataclass(frozen=True)
class FitPositives:
    """The positives the term margins were fitted on (`termmargins.fit_term_margins`),
    overall and per OR-term: reported beside the certify rows' own."""

    overall: int
    terms: Mapping[str, int]


def bound_confidence(terms: int, confidence: float = CONFIDENCE) -> float:
    """The level of each of a safety level's 1 + `terms` bounds (overall, one per OR-term of
    the scene) for all of them to hold together with `confidence` (Bonferroni)."""
    return 1.0 - (1.0 - confidence) / (terms + 1)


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


def _certify(scores: np.ndarray, target: float, confidence: float) -> tuple[float, float] | None:
    """(threshold, TPR bound) on these positives' scores: the (m + 1)-th lowest score, m the
    most misses that still bound the TPR at `target`, and that bound, which holds at the
    threshold with `confidence` because m depends on the number of scores alone (module
    docstring); None when even no miss would not reach `target`."""
    ordered = np.sort(np.asarray(scores, dtype=np.float64))
    misses = _most_misses(len(ordered), target, confidence)
    if misses is None:
        return None
    return float(ordered[misses]), lower_bound(len(ordered) - misses, len(ordered), confidence)


def certified_threshold(
    prob: np.ndarray, positive: np.ndarray, target: float, confidence: float = CONFIDENCE
) -> float | None:
    """The highest threshold whose Clopper–Pearson TPR bound on the rows `positive` of `prob`
    reaches `target`, or None when there are too few positives to certify it."""
    certified = _certify(np.asarray(prob)[np.asarray(positive, dtype=bool)], target, confidence)
    return None if certified is None else certified[0]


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
    scores: Sequence[np.ndarray],
    names: Sequence[str],
    threshold: float,
    bounds: Sequence[float | None] | None = None,
    fit: FitPositives | None = None,
) -> dict[str, dict[str, Any]]:
    """Per OR-term: its positives and the share of them called colliding (for any reason);
    with `bounds`, its certified TPR bound (None: not certified), with `fit`, the positives
    its margin was fitted on."""
    out: dict[str, dict[str, Any]] = {}
    for t, (positives, name) in enumerate(zip(scores, names, strict=True)):
        caught = int(collides(positives, threshold).sum())
        out[name] = {
            "positives": len(positives),
            "tpr": caught / len(positives) if len(positives) else None,
        }
        if bounds is not None:
            out[name]["tpr_lower_bound"] = bounds[t]
        if fit is not None:
            out[name]["fit_positives"] = fit.terms.get(name, 0)
    return out


def operating_point(
    prob: np.ndarray,
    y: np.ndarray,
    terms: np.ndarray,
    names: Sequence[str],
    target: float,
    extra: TermRows | None = None,
    proven: np.ndarray | None = None,
    fit: FitPositives | None = None,
    share: float = 1.0,
) -> dict[str, Any]:
    """One certified safety level on calibration rows (prob, y, per-term labels): `target`
    overall, `TERM_TPR_TARGET` (at most `target`) for each term, each on its positives and
    those `extra` adds to it, every bound on the positives not `proven` colliding, all 1 + T
    of them together at `CONFIDENCE`. `fit`: the positives the margins were fitted on;
    `share`: the part of the calibration split these rows are (for `labels_to_certify`)."""
    confidence = bound_confidence(len(names))
    unproven = np.ones(len(y), bool) if proven is None else ~np.asarray(proven, dtype=bool)
    certified = (y == 1) & unproven
    positives = prob[certified]
    if extra is not None:
        positives = np.concatenate([positives, extra[0][extra[2]]])
    overall = _certify(positives, target, confidence)
    rate = float(certified.mean()) if len(y) else 0.0
    point: dict[str, Any] = {
        "target_tpr": target,
        "confidence": CONFIDENCE,
        "bound_confidence": confidence,
        "bounds": len(names) + 1,
        "positives": len(positives),
        "proven_positives": int(((y == 1) & ~unproven).sum()),
        "labels_to_certify": math.ceil(labels_to_certify(target, rate, confidence) / share),
    }
    if fit is not None:
        point["fit_positives"] = fit.overall
    if overall is None:
        return {**point, "threshold": None}
    scores = term_scores(prob[unproven], terms[unproven], extra)
    term_target = min(target, TERM_TPR_TARGET)
    own = [_certify(s, term_target, confidence) for s in scores]
    threshold = min([overall[0], *(term[0] for term in own if term is not None)])
    caught = int(collides(positives, threshold).sum())
    return {
        **point,
        "threshold": threshold,
        "misses": point["positives"] - caught,
        "tpr_lower_bound": overall[1],
        "term_target_tpr": term_target,
        "terms_too_rare_to_certify": [
            name for name, term in zip(names, own, strict=True) if term is None
        ],
        "calibration": {
            **rates(prob, y, threshold),
            "unproven_tpr": caught / point["positives"],
            "terms": _term_rates(
                scores, names, threshold, [None if t is None else t[1] for t in own], fit
            ),
        },
    }


def planner_bounds(
    prob: np.ndarray,
    y: np.ndarray,
    terms: np.ndarray,
    names: Sequence[str],
    threshold: float,
    target: float,
    proven: np.ndarray | None = None,
) -> dict[str, Any]:
    """What a stored threshold, chosen on uniform rows, is certified for on rows of another
    distribution (points along planner edges): the Clopper–Pearson TPR bound on its positives
    not `proven` colliding, overall and per OR-term, each at `bound_confidence` so that all
    hold together at `CONFIDENCE`. No threshold is chosen on these rows, so each bound holds
    at the stored one as it stands; `reaches_target` says whether the overall bound reaches
    `target`, `terms_below_target` which terms' bounds miss their target."""
    confidence = bound_confidence(len(names))
    unproven = np.ones(len(y), bool) if proven is None else ~np.asarray(proven, dtype=bool)
    positives = prob[(y == 1) & unproven]
    caught = int(collides(positives, threshold).sum())
    bound = lower_bound(caught, len(positives), confidence)
    scores = term_scores(prob[unproven], terms[unproven])
    bounds = [lower_bound(int(collides(s, threshold).sum()), len(s), confidence) for s in scores]
    term_target = min(target, TERM_TPR_TARGET)
    return {
        "rows": len(y),
        "positives": len(positives),
        "proven_positives": int(((y == 1) & ~unproven).sum()),
        "confidence": CONFIDENCE,
        "bound_confidence": confidence,
        "tpr": caught / len(positives) if len(positives) else None,
        "tpr_lower_bound": bound,
        "tnr": rates(prob, y, threshold)["tnr"],
        "reaches_target": bound >= target,
        "terms_below_target": [
            name for name, b in zip(names, bounds, strict=True) if b < term_target
        ],
        "terms": _term_rates(scores, names, threshold, bounds),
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
    proven: tuple[np.ndarray, np.ndarray | None] | None = None,
    *,
    band: tuple[np.ndarray, np.ndarray] | None = None,
    band_test: np.ndarray | None = None,
    validation: tuple[np.ndarray, np.ndarray] | None = None,
    fit: FitPositives | None = None,
    planner: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None] | None = None,
    share: float = 1.0,
) -> dict[str, Any]:
    """Everything the manifest stores: the certified operating points and verify band, from
    (probabilities, labels, per-term labels) of the rows the points are certified on and the
    rare terms' top-up rows `extra`, as the safety levels answer, with test (and
    `validation`: probabilities, labels) figures. `proven`: the (calibration, test) rows the
    model proves colliding, left out of the operating points' certification (`extra` must not
    mark them). `band`: (probabilities, labels) of the model's default answers on the rows the
    verify band is certified on, and `band_test` on the test rows, where they differ from the
    safety levels' (term margins); the band is about every answer, so it keeps proven rows.
    `fit`: the positives the term margins were fitted on, on the rest of the split (`share`:
    the part of it the points are certified on). `planner`: (probabilities, labels,
    per-term labels, proven) of points along planner edges, each level's certificate there
    (`planner_bounds`)."""
    prob, y, terms = calibration
    proven_calibration, proven_test = (None, None) if proven is None else proven
    points = [
        operating_point(prob, y, terms, names, target, extra, proven_calibration, fit, share)
        for target in SAFETY_TARGETS
    ]
    band_prob, band_y = band if band is not None else (prob, y)
    limits = certified_band(band_prob, band_y)
    verify: dict[str, Any] | None = None
    if limits is not None:
        verify = {
            "lower": limits[0],
            "upper": limits[1],
            "threshold": DEFAULT_THRESHOLD,
            "target_agreement": VERIFY_TARGET_AGREEMENT,
            "confidence": CONFIDENCE,
            "rows": len(band_y),
            "calibration": band_performance(band_prob, band_y, *limits, DEFAULT_THRESHOLD),
        }
    for point in points:
        if point["threshold"] is None:
            continue
        if validation is not None and len(validation[1]):
            point["validation"] = rates(*validation, point["threshold"])
        if planner is not None and len(planner[1]):
            edge_prob, edge_y, edge_terms, edge_proven = planner
            point["planner_edges"] = planner_bounds(
                edge_prob,
                edge_y,
                edge_terms,
                names,
                point["threshold"],
                point["target_tpr"],
                edge_proven,
            )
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
        if verify is not None:
            verify["test"] = band_performance(
                test_prob if band_test is None else band_test,
                test_y,
                verify["lower"],
                verify["upper"],
                DEFAULT_THRESHOLD,
            )
    return {"operating_points": points, "verification_band": verify}
