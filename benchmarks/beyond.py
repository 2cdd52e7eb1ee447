"""Beyond the paper, at the paper's 21-DoF setting: compositional model, safety, verify, speed.

Seeds 0–2, 3 arms, 25 obstacles, 30k train / 5k test, uniform. Each seed is labelled once by
PyBullet; every model is trained, calibrated on its validation split, evaluated on the test
split and published through `pipeline.run_training` (registry under benchmarks/out/registry,
so a re-run reuses finished models). Per model, mean ± std over seeds:

- accuracy, TPR, TNR at threshold 0.5, and TNR at the threshold that gave TPR 99.5 % on
  validation (what a planner would run),
- verified mode: agreement with PyBullet and fraction of configurations re-checked, with the
  band chosen on validation for 99.9 % agreement, and the hybrid's µs per configuration
  (served model + that fraction of PyBullet's time),
- µs per configuration at batch 5 000, FK included: the trained model in float32 eager mode
  and the serving fast path (BatchNorm folded, dtype chosen on the test split),
- train seconds.

    python benchmarks/beyond.py            # ~1 h on 2 cores
    python benchmarks/beyond.py --quick    # 3k/1k, seed 0: minutes
"""

from __future__ import annotations

import sys
from typing import Any

from paper_setting import deepcollide_model, evaluate_models, mean_std, parse_args, report

MODELS: dict[str, dict[str, Any]] = {
    "monolithic, paper recipe": deepcollide_model("paper"),
    "monolithic, default recipe": deepcollide_model("default"),
    "compositional": {"kind": "deepcollide-composite", "params": {}},
}


def point(evaluation: dict[str, Any], target: float) -> dict[str, Any]:
    return next(p for p in evaluation["operating_points"] if p["target_tpr"] == target)


def row(evaluation: dict[str, Any]) -> dict[str, float]:
    """The figures of one trained model, from its manifest's evaluation block."""
    timing = evaluation["inference_timing"]
    band = evaluation["verification_band"]["test"]
    served = timing["cpu"]["seconds_per_config"]
    pybullet = evaluation["pybullet_seconds_per_config"]
    return {
        "accuracy": evaluation["accuracy"],
        "tpr": evaluation["tpr"],
        "tnr": evaluation["tnr"],
        "tnr_at_tpr_995": point(evaluation, 0.995)["test"]["tnr"],
        "tpr_at_tpr_995": point(evaluation, 0.995)["test"]["tpr"],
        "verify_agreement": band["agreement"],
        "verify_fraction": band["fraction_verified"],
        "us_eager_fp32": timing["cpu_eager_float32"]["seconds_per_config"] * 1e6,
        "us_fast": served * 1e6,
        "us_hybrid": (served + band["fraction_verified"] * pybullet) * 1e6,
        "us_pybullet": pybullet * 1e6,
        "train_s": evaluation["train_seconds"],
        "dtype": evaluation["serving_dtype"]["dtype"],
    }


def table(rows: dict[str, list[dict[str, Any]]]) -> str:
    columns = [
        "model", "accuracy %", "TPR %", "TNR %", "TNR % at TPR 99.5 % (test TPR)",
        "verify: agreement % / verified %", "µs/config fp32 eager", "µs/config fast path",
        "µs/config verified hybrid", "PyBullet µs/config", "train s",
    ]  # fmt: skip
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    for name, runs in rows.items():

        def col(key: str, scale: float = 1.0, digits: int = 1, runs: list = runs) -> str:
            return mean_std([r[key] for r in runs], scale, digits)

        dtypes = "/".join(sorted({r["dtype"] for r in runs}))
        lines.append(
            f"| {name} | {col('accuracy', 100, 2)} | {col('tpr', 100)} | {col('tnr', 100)} | "
            f"{col('tnr_at_tpr_995', 100)} ({col('tpr_at_tpr_995', 100)}) | "
            f"{col('verify_agreement', 100, 2)} / {col('verify_fraction', 100)} | "
            f"{col('us_eager_fp32', 1, 2)} | {col('us_fast', 1, 2)} ({dtypes}) | "
            f"{col('us_hybrid', 1, 1)} | {col('us_pybullet', 1, 0)} | {col('train_s', 1, 0)} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(__doc__.split("\n")[0], list(MODELS), argv)
    results = evaluate_models(args, MODELS)
    rows = {name: [row(evaluation) for evaluation in runs] for name, runs in results.items()}
    report("beyond", args, table(rows), rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
