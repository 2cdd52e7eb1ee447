"""Sampling strategy (the paper's later version): train on rejection (near-surface), uniform
or combo (half each) configurations; always test on uniform ones. 3 far arms, 25 obstacles.

    python benchmarks/sampling_strategy.py --quick   # 2k train / 1k test, seed 0
    python benchmarks/sampling_strategy.py --full    # 25k train / 5k test, seeds 0-2, 27 + 16

Rejection redraws configurations that penetrate an obstacle deeper than 7.5 % of its size
(`DatasetSpec.max_penetration`). The paper's "test on surface samples" half of the grid is not
reproduced: the pipeline tests on uniform configurations, the distribution a planner queries.
Full mode: 3 × 3 × 43 = 387 cells, about a day on 2 cores.
"""

from __future__ import annotations

import sys
from typing import Any

import numpy as np
import studies
from matplotlib.figure import Figure
from studies import NamedSweep, Study

SAMPLINGS = ["uniform", "rejection", "combo"]


def build(quick: bool) -> Study:
    """Sampling-strategy study, 3 far arms."""
    data: dict[str, Any] = {"arrangement": ["far"], "sampling": SAMPLINGS}
    if quick:
        data |= {"seeds": [0], "train": [2_000], "test": 1_000}
        deepcollide = {"frequencies": [4, 12], "sigma": [1.0], "beta": [1.0]}
        fastron = {"gamma": [1.0, 10.0], "beta": [1.0], "max_updates": [2_000],
                   "max_support": [2_000]}  # fmt: skip
    else:
        data |= {"seeds": [0, 1, 2], "train": [25_000], "test": 5_000}
        deepcollide = studies.DEEPCOLLIDE_GRID
        fastron = {"gamma": [1.0, 5.0, 10.0], "beta": [1.0, 500.0, 1000.0],
                   "max_updates": [25_000], "max_support": [25_000]}  # fmt: skip
    sweeps = [
        NamedSweep(
            "deepcollide",
            studies.sweep_of("deepcollide", studies.deepcollide_params(quick, deepcollide), **data),
        ),
        NamedSweep("fastron", studies.sweep_of("fastron", fastron, **data)),
    ]
    return Study(
        name="sampling_strategy",
        title="Training-set sampling, 3 far arms, 25 obstacles, uniform test set",
        sweeps=sweeps,
        group_by=("sampling",),
        plot=plot,
        notes=[
            "Validation rows come from the training distribution, so a rejection-trained "
            "model is selected on near-surface configurations but tested on uniform ones."
        ],
    )


def plot(study: Study, rows: list[dict[str, Any]]) -> list[Figure]:
    best, _ = studies.select(rows, study.group_by)
    fig, axes = studies.figure(3, study.title + " — chosen on validation")
    series = list(dict.fromkeys(r["series"] for r in best))
    width = 0.8 / len(series)
    for ax, metric in zip(axes, ("accuracy", "tpr", "tnr"), strict=True):
        for index, name in enumerate(series):
            values = {r["sampling"]: r[metric] * 100 for r in best if r["series"] == name}
            offsets = np.arange(len(SAMPLINGS)) + index * width
            color, _ = studies.style(name)
            ax.bar(offsets, [values.get(s, 0.0) for s in SAMPLINGS], width, color=color,
                   label=name)  # fmt: skip
        ax.set_xticks(np.arange(len(SAMPLINGS)) + 0.4 - width / 2, SAMPLINGS)
        ax.set_ylabel(f"test {metric} %")
        ax.set_ylim(0, 100)
    axes[0].axhline(best[0]["majority_accuracy"] * 100, color="black", linestyle=":",
                    label="majority rule")  # fmt: skip
    axes[0].legend(fontsize=7, loc="lower right")
    return [fig]


if __name__ == "__main__":
    sys.exit(studies.main(build))
