"""Bring your own mesh: `POST /meshes`, then a scene that names it by id.

The "user's mesh" is pybullet_data's tray, uploaded as bytes: a model trained on a scene that
names the upload sees the same obstacle as one naming the tray's path, and every bad file is a
422 with the reason that leaves the registry without a mesh.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import pybullet_data
import pytest

from deepcollide_core import meshfiles
from deepcollide_core.meshfiles import MESH_DIR_ENV
from deepcollide_core.registry import Registry
from tests.helpers import detail_of, serve, settings_for

TRAY = "tray/tray_textured4.obj"
ROBOT = {"urdf": "kuka_iiwa/model.urdf"}


def _tray_bytes() -> bytes:
    return (Path(pybullet_data.getDataPath()) / TRAY).read_bytes()


def _scene(mesh: str) -> dict[str, Any]:
    return {
        "robots": [ROBOT],
        "obstacles": [{"shape": "mesh", "mesh": mesh, "scale": 0.6, "position": [0.55, 0, 0.3]}],
    }


@pytest.fixture(autouse=True)
def restored_mesh_dir(monkeypatch: pytest.MonkeyPatch) -> None:
    """The app points `DEEPCOLLIDE_MESH_DIR` at its registry; put it back afterwards."""
    monkeypatch.setenv(MESH_DIR_ENV, "unset by the test")


def test_an_uploaded_mesh_is_stored_once_and_trains_a_scene_like_its_source(
    tmp_path: Path,
) -> None:
    request = {
        "dataset": {"train": 200, "test": 100, "seed": 0},
        "model": {"kind": "deepcollide", "params": {"epochs": 1, "hidden": 32, "frequencies": 2}},
    }
    with serve(settings_for(tmp_path)) as client:
        created = client.post("/meshes", content=_tray_bytes())
        assert created.status_code == 201, created.text
        info = created.json()
        assert info["mesh"].startswith("mesh-") and info["format"] == "obj"
        assert info["pieces"] > 1 and info["triangles"] > 50 and info["bytes"] > 1000  # 6 groups
        again = client.post("/meshes?format=obj", content=_tray_bytes())
        assert again.json() == info  # same bytes, same id, nothing new
        assert client.get(f"/meshes/{info['mesh']}").json() == info
        assert client.get("/meshes/mesh-0123456789abcdef").status_code == 404

        answers = {}
        for name in (info["mesh"], TRAY):
            queued = client.post("/scenes", json={**request, "scene": _scene(name)})
            assert queued.status_code == 202, queued.text
            answers[name] = queued.json()
        for answer in answers.values():
            deadline = time.monotonic() + 180
            while (job := client.get(f"/jobs/{answer['job_id']}").json())["status"] != "finished":
                assert job["status"] in ("queued", "started"), job
                assert time.monotonic() < deadline
                time.sleep(0.2)
        rates = [
            client.get(f"/models/{a['model_id']}").json()["evaluation"]["test_collision_rate"]
            for a in answers.values()
        ]
        assert rates[0] == rates[1] > 0  # the upload collides exactly as its source file

        unknown = client.post("/scenes", json={**request, "scene": _scene("mesh-0123456789abcdef")})
        messages = [item["msg"] for item in detail_of(unknown)]
        assert any("has not been uploaded" in message for message in messages), messages


def test_bad_meshes_are_refused_with_the_reason_and_nothing_is_stored(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(meshfiles, "MAX_MESH_TRIANGLES", 50)
    with serve(settings_for(tmp_path)) as client:
        cases = [
            (b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", "obj", "fewer than 4 finite vertices"),
            (b"v 0 0 0\nf 1 2 x\n", "obj", "not a Wavefront OBJ"),
            (b"v 0 0 0\nv 1 0 0\nf 1 2 9\n", "obj", "not a Wavefront OBJ"),
            (b"solid nothing\nendsolid\n", "stl", "fewer than 4 finite vertices"),
            (b"v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nf 1 2 4 3\n", "obj", "piece 0 of the mesh"),
            (_tray_bytes(), "obj", "at most 50 triangles"),
        ]
        for body, format, reason in cases:
            refused = client.post(f"/meshes?format={format}", content=body)
            detail = detail_of(refused)
            assert detail[0]["loc"] == ["body"] and reason in detail[0]["msg"], detail
        wrong = client.post("/meshes?format=ply", content=_tray_bytes())
        assert detail_of(wrong)[0]["loc"] == ["query", "format"]
        assert not list(Registry(tmp_path).meshes_dir.glob("*"))
