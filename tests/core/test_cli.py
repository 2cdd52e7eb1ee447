"""The `deepcollide` CLI on tiny inputs: typer's runner for the commands, the console script's
`main` for how mistakes are reported."""

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

from deepcollide_core.cli import app, main
from deepcollide_core.dataset import Dataset
from deepcollide_core.geometry.fitting import FitOptions
from deepcollide_core.registry import Registry
from deepcollide_core.simulation import CollisionWorld
from deepcollide_core.spheres import FIT_PRESETS, SphereModel, load_or_fit
from deepcollide_core.uploads import joint_limits
from tests.helpers import one_arm_scene, tiny_request

runner = CliRunner()


def test_scene_generate_show_and_render(tmp_path: Path) -> None:
    scene = tmp_path / "scene.json"
    result = runner.invoke(app, ["scene", "generate", "--out", str(scene), "--seed", "0"])
    assert result.exit_code == 0, result.output
    assert len(json.loads(scene.read_text())["robots"]) == 3
    shown = runner.invoke(app, ["scene", "show", str(scene)])
    assert shown.exit_code == 0 and "0.146" in shown.output
    png = tmp_path / "scene.png"
    rendered = runner.invoke(
        app, ["render", str(scene), "--out", str(png), "--width", "64", "--height", "48"]
    )
    assert rendered.exit_code == 0, rendered.output
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_label_writes_a_dataset(tmp_path: Path) -> None:
    spec = tmp_path / "gen.json"
    spec.write_text(json.dumps({"generate": {"robots": 1, "obstacles": 10, "seed": 1}}))
    out = tmp_path / "data.npz"
    result = runner.invoke(app, ["label", str(spec), "--out", str(out), "--n", "150"])
    assert result.exit_code == 0, result.output
    data = Dataset.load_npz(out)
    assert data.q.shape == (150, 7) and "µs per configuration" in result.output


@pytest.mark.slow
def test_train_evaluate_and_list(tmp_path: Path) -> None:
    request = tmp_path / "request.json"
    request.write_text(tiny_request().model_dump_json())
    registry = tmp_path / "registry"
    result = runner.invoke(app, ["train", str(request), "--registry", str(registry)])
    assert result.exit_code == 0, result.output
    model_id = tiny_request().model_id
    assert model_id in result.output and "accuracy" in result.output
    evaluated = runner.invoke(
        app, ["evaluate", model_id, "--registry", str(registry), "--n", "100"]
    )
    assert evaluated.exit_code == 0, evaluated.output
    assert "PyBullet" in evaluated.output
    listed = runner.invoke(app, ["models", "--registry", str(registry)])
    assert listed.exit_code == 0 and model_id in listed.output


def test_bad_request_file_fails_cleanly(tmp_path: Path) -> None:
    request = tmp_path / "request.json"
    request.write_text(json.dumps({"scene": {"generate": {"robots": 9}}}))
    result = runner.invoke(app, ["train", str(request), "--registry", str(tmp_path)])
    assert result.exit_code != 0


def run_main(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str]:
    """`deepcollide ARGS` through the console script's entry point: (exit code, stderr)."""
    code = main(list(args))
    return code, capsys.readouterr().err


@pytest.mark.parametrize(
    ("make_args", "says"),
    [
        (lambda tmp: ["scene", "show", str(tmp / "missing.json")], "missing.json"),
        (lambda tmp: ["train", str(tmp / "bad.json")], "is not JSON"),
        (lambda tmp: ["train", str(tmp / "unknown-kind.json")], "model"),
        (
            lambda tmp: ["evaluate", "m-0000000000000000", "--registry", str(tmp / "typo")],
            "does not exist",
        ),
        (lambda tmp: ["models", "--registry", str(tmp / "typo")], "does not exist"),
        (lambda tmp: ["train"], "give a REQUEST file"),
    ],
)
def test_mistakes_are_one_line_with_exit_code_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], make_args: Any, says: str
) -> None:
    (tmp_path / "bad.json").write_text('{"scene": ')
    request = tiny_request().model_dump(mode="json") | {"model": {"kind": "nope"}}
    (tmp_path / "unknown-kind.json").write_text(json.dumps(request))
    code, err = run_main(capsys, *make_args(tmp_path))
    assert code == 2
    assert err.startswith("deepcollide: error: ") and err.count("\n") == 1, err
    assert says in err
    assert "Traceback" not in err
    assert not (tmp_path / "typo").exists()  # a read command creates no registry


def test_debug_prints_the_traceback_and_bad_counts_are_usage_errors(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code, err = run_main(capsys, "--debug", "scene", "show", str(tmp_path / "missing.json"))
    assert code == 2 and "Traceback" in err and "missing.json" in err.splitlines()[-1]
    spec = tmp_path / "gen.json"
    spec.write_text(json.dumps({"generate": {"robots": 1, "obstacles": 1}}))
    for n in ("0", "-5"):
        code, err = run_main(capsys, "label", str(spec), "--out", str(tmp_path / "d.npz"), "--n", n)
        assert code == 2 and "--n" in err and "greater than or equal to 1" in err
        assert "concatenate" not in err


def test_train_from_your_own_labels(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    scene = one_arm_scene()
    lower, upper = joint_limits(scene)
    q = np.random.default_rng(9).uniform(lower, upper, (400, 7))
    with CollisionWorld(scene) as world:
        collision = world.label(q).collision
    np.savez(tmp_path / "data.npz", q=q, collision=collision)
    robots = tmp_path / "robots.json"
    robots.write_text(json.dumps([r.model_dump(mode="json") for r in scene.robots]))
    request = tmp_path / "request.json"
    request.write_text(json.dumps({"model": {"kind": "deepcollide", "params": {"epochs": 1}}}))
    registry = tmp_path / "registry"
    args = ["train", str(request), "--dataset", str(tmp_path / "data.npz"), "--robots", str(robots)]
    code, err = run_main(capsys, *args, "--registry", str(registry))
    assert code == 0, err
    (manifest,) = Registry(registry).list_models()
    assert manifest.request.dataset.source is not None
    assert manifest.sizes.test == 60  # 15 % of the 400 rows held out
    code, err = run_main(capsys, "evaluate", manifest.model_id, "--registry", str(registry))
    assert code == 2 and "uploaded labels" in err


def test_coverings_fits_into_a_directory_that_load_or_fit_then_reads(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    result = runner.invoke(
        app, ["coverings", "kuka_iiwa/model.urdf", "--out", str(tmp_path), "--preset", "quick"]
    )
    assert result.exit_code == 0, result.output
    (written,) = tmp_path.glob("spheres-*.json")

    def no_fit(urdf: str, options: FitOptions | None = None) -> SphereModel:
        raise AssertionError("refitted what the command wrote")

    monkeypatch.setattr("deepcollide_core.spheres.fit_sphere_model", no_fit)
    model = load_or_fit("kuka_iiwa/model.urdf", tmp_path, FIT_PRESETS["quick"])
    assert written.name == f"{model.key}.json" and len(model.links) == 8
    refused = runner.invoke(app, ["coverings", "--out", str(tmp_path), "--preset", "fine"])
    assert refused.exit_code != 0 and "not one of" in str(refused.exception)
