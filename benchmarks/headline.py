"""The paper's headline setting (Figure 3): 21 DoF, 30k train / 5k test, seeds 0–2.

3 Kuka arms, 25 obstacles, default arrangement, uniform sampling. Each seed's data are labelled
once by PyBullet and shared by every model. Prints accuracy / TPR / TNR / train s / µs per
configuration (batch 5 000, FK included, CPU, torch's thread count stated) as mean ± std over
seeds, next to the paper's numbers (arXiv 2305.15376; per seed as the authors' `pareto_charts/*.csv`
hold them) and PyBullet's µs per configuration on the same test configurations.

    python benchmarks/headline.py                 # the full setting (~1 h on 2 cores)
    python benchmarks/headline.py --quick         # 3k/1k, 1 seed: a smoke run in minutes
"""

from __future__ import annotations

import sys
from typing import Any

from paper_setting import deepcollide_model, evaluate_models, mean_std, parse_args, report

MODELS: dict[str, dict[str, Any]] = {
    "deepcollide-paper": deepcollide_model("paper"),
    "deepcollide-default": deepcollide_model("default"),
    "fastron-30k": {
        "kind": "fastron",
        "params": {"gamma": 1.0, "beta": 1.0, "max_updates": 30000, "max_support": 30000},
    },
    "fastron-5k": {
        "kind": "fastron",
        "params": {"gamma": 5.0, "beta": 500.0, "max_updates": 5000, "max_support": 3000},
    },
}

PAPER = {
    "deepcollide-paper": "87.61 ± 1.33 / 89.9 / 81.9 / 14.1 (GPU) / 45.1",
    "deepcollide-default": "(paper recipe: 87.61 ± 1.33)",
    "fastron-30k": "80.45 ± 2.3 / 84.8 / 69.4 / 42.1 / 401",
    "fastron-5k": "62.78 (γ=5, β=500, 5k/3k)",
}


def table(results: dict[str, list[dict[str, Any]]], names: list[str]) -> str:
    columns = [
        "model", "accuracy %", "TPR %", "TNR %", "train s", "µs/config fp32 eager",
        "µs/config served", "PyBullet µs/config", "speed-up (served) vs PyBullet",
        "paper: acc / TPR / TNR / train s / µs",
    ]  # fmt: skip
    header = "| " + " | ".join(columns) + " |\n|" + "---|" * len(columns) + "\n"
    rows = []
    for name in names:
        runs = results[name]
        cpu = [r["inference_seconds_per_config"]["cpu"] for r in runs]
        eager = [r["inference_timing"]["cpu_eager_float32"]["seconds_per_config"] for r in runs]
        bullet = [r["pybullet_seconds_per_config"] for r in runs]
        ratio = [b / c for b, c in zip(bullet, cpu, strict=True)]
        rows.append(
            f"| {name} | {mean_std([r['accuracy'] for r in runs], 100)} | "
            f"{mean_std([r['tpr'] for r in runs], 100, 1)} | "
            f"{mean_std([r['tnr'] for r in runs], 100, 1)} | "
            f"{mean_std([r['train_seconds'] for r in runs], 1, 0)} | "
            f"{mean_std(eager, 1e6, 1)} | {mean_std(cpu, 1e6, 1)} | {mean_std(bullet, 1e6, 0)} | "
            f"{mean_std(ratio, 1, 1)}× | {PAPER[name]} |"
        )
    majority = [run["majority_accuracy"] for run in results[names[0]]]
    rows.append(f"| majority rule | {mean_std(majority, 100)} | | | | | | | | ≈ 62 |")
    return header + "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(__doc__.split("\n")[0], list(MODELS), argv)
    results = evaluate_models(args, MODELS)
    report("headline", args, table(results, args.models), results)
    return 0


if __name__ == "__main__":
    sys.exit(main())
