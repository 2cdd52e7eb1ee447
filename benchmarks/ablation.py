"""Ablation (the paper's later version): 21 DoF, 30k/5k — vanilla, no output BatchNorm,
no skip connection, no positional encoding.

    python benchmarks/ablation.py --quick   # 3k/1k, seed 0, |L|=12 σ=1 β=1 only, 10 epochs
    python benchmarks/ablation.py --full    # the 27 settings per variant (no PE: β only)

Full mode: 3 seeds × (3 × 27 + 3) = 252 cells at 30k/5k, about 20 h on 2 cores.
"""

from __future__ import annotations

import sys
from typing import Any

import numpy as np
import studies
from matplotlib.figure import Figure
from studies import NamedSweep, Study

VARIANTS: dict[str, dict[str, list[Any]]] = {
    "deepcollide-vanilla": {},
    "deepcollide-no-output-bn": {"output_bn": [False]},
    "deepcollide-no-skip": {"skip": [False]},
    "deepcollide-no-pe": {"positional_encoding": [False]},
}


def build(quick: bool) -> Study:
    """Ablation of DeepCollide's parts at 21 DoF."""
    data = (
        {"seeds": [0], "train": [3_000], "test": 1_000}
        if quick
        else {"seeds": [0, 1, 2], "train": [30_000], "test": 5_000}
    )
    grid = (
        {name: [value] for name, value in studies.PAPER_DEEPCOLLIDE.items()}
        if quick
        else studies.DEEPCOLLIDE_GRID
    )
    sweeps = []
    for series, switch in VARIANTS.items():
        # Without the encoding |L| and σ mean nothing: the paper varies β alone.
        base = {"beta": grid["beta"]} if "positional_encoding" in switch else grid
        params = studies.deepcollide_params(quick, {**base, **switch})
        sweeps.append(NamedSweep(series, studies.sweep_of("deepcollide", params, **data)))
    return Study(
        name="ablation",
        title="Ablation, 21 DoF (3 arms, 25 obstacles)",
        sweeps=sweeps,
        group_by=("train",),
        plot=plot,
        notes=["No-PE cells keep the default |L| and σ in their parameters; they are unused."],
    )


def plot(study: Study, rows: list[dict[str, Any]]) -> list[Figure]:
    best, _ = studies.select(rows, study.group_by)
    fig, (bars,) = studies.figure(1, study.title + " — test set, chosen on validation")
    metrics = ("accuracy", "tpr", "tnr", "balanced_accuracy")
    width = 0.8 / len(best)
    for index, row in enumerate(best):
        offsets = np.arange(len(metrics)) + index * width
        bars.bar(offsets, [row[m] * 100 for m in metrics], width, label=row["series"])
    bars.axhline(best[0]["majority_accuracy"] * 100, color="black", linestyle=":",
                 label="majority rule")  # fmt: skip
    bars.set_xticks(np.arange(len(metrics)) + 0.4 - width / 2, ["accuracy", "TPR", "TNR",
                    "balanced acc."])  # fmt: skip
    bars.set_ylabel("%")
    bars.set_ylim(0, 100)
    bars.legend(fontsize=7, loc="lower right")
    return [fig]


if __name__ == "__main__":
    sys.exit(studies.main(build))
