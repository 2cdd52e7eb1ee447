"""Sampling strategy (arXiv 2305.15376, later version): train on rejection (near-surface),
uniform or combo (half each) configurations; always test on uniform ones. 3 far arms, 25
obstacles.

    python benchmarks/sampling_strategy.py --quick   # 2k train / 1k test, seed 0
    python benchmarks/sampling_strategy.py --paper   # 25k / 5k, seeds 0-2, fixed configs
    python benchmarks/sampling_strategy.py --full    # 25k train / 5k test, seeds 0-2, 27 + 16

Rejection redraws configurations that penetrate an obstacle deeper than 7.5 % of its size
(`DatasetSpec.max_penetration`). The paper's "test on surface samples" half of the grid is not
reproduced: the pipeline tests on uniform configurations, the distribution a planner queries.
Paper mode: DeepCollide |L|=12 σ=1 β=1, Fastron γ=1 β=1 (25k/25k caps) and our default model
on each training set: 3 seeds × 3 samplings × 3 = 27 cells. Full mode: 387 cells.
"""

from __future__ import annotations

import sys
from typing import Any

import numpy as np
import studies
from matplotlib.figure import Figure
from studies import Mode, Study

SAMPLINGS = ["uniform", "rejection", "combo"]


def build(mode: Mode) -> Study:
    """Sampling-strategy study, 3 far arms."""
    data: dict[str, Any] = {"arrangement": ["far"], "sampling": SAMPLINGS}
    caps = {"max_updates": [25_000], "max_support": [25_000]}
    if mode == "quick":
        data |= {"seeds": [0], "train": [2_000], "test": 1_000}
        deepcollide = {"frequencies": [4, 12], "sigma": [1.0], "beta": [1.0]}
        fastron = {"gamma": [1.0, 10.0], "beta": [1.0], "max_updates": [2_000],
                   "max_support": [2_000]}  # fmt: skip
    elif mode == "paper":
        data |= {"seeds": studies.PAPER_SEEDS, "train": [25_000], "test": 5_000}
        deepcollide = studies.fixed(studies.PAPER_DEEPCOLLIDE)
        fastron = {**studies.fixed(studies.PAPER_FASTRON), **caps}
    else:
        data |= {"seeds": studies.PAPER_SEEDS, "train": [25_000], "test": 5_000}
        deepcollide = studies.DEEPCOLLIDE_GRID
        fastron = {"gamma": [1.0, 5.0, 10.0], "beta": [1.0, 500.0, 1000.0], **caps}
    sweeps = studies.cell_sweeps(mode, deepcollide, fastron, default=mode == "paper", **data)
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


def plot(study: Study, rows: list[dict[str, Any]]) -> list[tuple[str, Figure]]:
    best, _ = studies.select(rows, study.group_by)
    fig, axes = studies.claim_figure(
        "Training-set sampling (3 far arms, 25 obstacles), uniform test set", 3, width=13.0
    )
    series = list(dict.fromkeys(r["series"] for r in best))
    width = 0.8 / max(len(series), 1)
    for ax, metric in zip(axes, ("accuracy", "tpr", "tnr"), strict=True):
        for index, name in enumerate(series):
            values = {r["sampling"]: r[metric] * 100 for r in best if r["series"] == name}
            offsets = np.arange(len(SAMPLINGS)) + index * width
            color, _ = studies.style(name)
            ax.bar(offsets, [values.get(s, 0.0) for s in SAMPLINGS], width, color=color,
                   label=name)  # fmt: skip
        ax.set_xticks(np.arange(len(SAMPLINGS)) + 0.4 - width / 2, SAMPLINGS)
        ax.set_xlabel("training set")
        ax.set_ylabel(f"test {'accuracy' if metric == 'accuracy' else metric.upper()} %")
        ax.set_ylim(0, 100)
    if best:
        majority = np.mean([r["majority_accuracy"] for r in best if r["series"] == series[0]])
        axes[0].axhline(majority * 100, color="black", linestyle=":", label="majority rule")
    studies.outside_legend(axes[-1])
    handles, labels = axes[0].get_legend_handles_labels()
    axes[-1].legend(handles, labels, loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8,
                    frameon=False)  # fmt: skip
    return [("", fig)]


if __name__ == "__main__":
    sys.exit(studies.main(build))
