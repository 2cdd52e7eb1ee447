"""Damaged and half-written models, under a running `python -m service`.

A publish that dies mid-write (the kernel stops a 50 MB weights file at 20 MB, as a full disk
would) or is SIGKILLed between writing and the rename that makes it visible leaves nothing
listed, nothing loadable, and a temp entry the next start-up removes. A stored model whose
bytes were flipped, truncated, reshaped, replaced by a pickle or whose manifest was mangled is
refused with a 409 naming the problem (never a 500, never code run), while the other model
keeps serving and `/readyz` stays ready.
"""

from __future__ import annotations

import hashlib
import json
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from deepcollide_core.registry import MANIFEST_FILE, WEIGHTS_FILE, Registry
from tests.fault.processes import ServiceProcess, registry_copy, service
from tests.helpers import REPO_ROOT, TinyModel, Unpickled, clone_model, stub_manifest

pytestmark = [pytest.mark.timeout(180), pytest.mark.slow]


@dataclass(frozen=True)
class Served:
    """The running service, the registry it serves (which the tests damage and write to), an
    HTTP client and a valid predict body for the tiny model (any clone of it takes the same)."""

    api: ServiceProcess
    root: Path
    http: httpx.Client
    body: dict[str, Any]

    def get(self, path: str) -> httpx.Response:
        return self.http.get(f"{self.api.url}{path}")

    def predict(self, model_id: str) -> httpx.Response:
        return self.http.post(f"{self.api.url}/predict", json=self.body | {"model_id": model_id})

    def listed(self) -> list[str]:
        return [m["model_id"] for m in self.get("/models").json()]


@pytest.fixture(scope="module")
def running(
    tiny_model: TinyModel, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[tuple[ServiceProcess, Path]]:
    """One service for the module, on a private copy of the tiny model's registry."""
    workdir = tmp_path_factory.mktemp("fault-artifacts")
    root = registry_copy(tiny_model.root, workdir / "registry")
    with service(root, workdir) as api:
        yield api, root


@pytest.fixture
def served(running: tuple[ServiceProcess, Path], tiny_model: TinyModel) -> Iterator[Served]:
    """What each test talks to: the module's service, with a fresh client."""
    api, root = running
    limits = Registry(tiny_model.root).get_manifest(tiny_model.model_id).joint_limits
    q = np.random.default_rng(1).uniform(limits.lower, limits.upper, (4, 7))
    body = {"model_id": tiny_model.model_id, "configurations": q.tolist()}
    with httpx.Client(timeout=30.0) as http:
        yield Served(api, root, http, body)


def reseal(directory: Path) -> None:
    """Make the manifest's sha256 match whatever the weights are now (an attacker who can
    write the registry can do this too): only the parser and the model checks stand."""
    manifest = json.loads((directory / MANIFEST_FILE).read_text())
    manifest["sha256"] = hashlib.sha256((directory / WEIGHTS_FILE).read_bytes()).hexdigest()
    (directory / MANIFEST_FILE).write_text(json.dumps(manifest))


def flip_a_byte(directory: Path, marker: Path) -> None:
    weights = directory / WEIGHTS_FILE
    data = bytearray(weights.read_bytes())
    data[len(data) // 2] ^= 0xFF
    weights.write_bytes(bytes(data))


def truncate(directory: Path, marker: Path) -> None:
    weights = directory / WEIGHTS_FILE
    weights.write_bytes(weights.read_bytes()[: weights.stat().st_size // 2])
    reseal(directory)


def reshape_a_tensor(directory: Path, marker: Path) -> None:
    tensors = load_file(directory / WEIGHTS_FILE)
    name = sorted(tensors)[0]
    tensors[name] = torch.zeros((3, 5), dtype=torch.float16)
    save_file(tensors, directory / WEIGHTS_FILE)
    reseal(directory)


def pickle_instead_of_weights(directory: Path, marker: Path) -> None:
    torch.save({"weights": Unpickled(marker)}, directory / WEIGHTS_FILE)
    reseal(directory)


def drop_the_weights(directory: Path, marker: Path) -> None:
    (directory / WEIGHTS_FILE).unlink()


def manifest_not_json(directory: Path, marker: Path) -> None:
    (directory / MANIFEST_FILE).write_bytes(b'{"sha256": "\xff\xfe')


def manifest_without_config(directory: Path, marker: Path) -> None:
    manifest = json.loads((directory / MANIFEST_FILE).read_text())
    del manifest["model_config"]
    (directory / MANIFEST_FILE).write_text(json.dumps(manifest))


def manifest_of_another_model(directory: Path, marker: Path) -> None:
    manifest = json.loads((directory / MANIFEST_FILE).read_text())
    manifest["model_id"] = "m-ffffffffffffffff"
    (directory / MANIFEST_FILE).write_text(json.dumps(manifest))


Damage = Callable[[Path, Path], None]


@pytest.mark.parametrize(
    ("index", "damage", "says", "intact"),
    [
        (1, flip_a_byte, "sha256", False),
        (2, truncate, "not valid safetensors", False),
        (3, reshape_a_tensor, "expected", True),
        (4, pickle_instead_of_weights, "not valid safetensors", False),
        (5, drop_the_weights, "weights file missing", False),
        (6, manifest_not_json, "manifest is not JSON", False),
        (7, manifest_without_config, "model_config", True),
        (8, manifest_of_another_model, "manifest names model", False),
    ],
    ids=lambda value: getattr(value, "__name__", str(value)),
)
def test_a_damaged_model_is_refused_and_the_other_keeps_serving(
    served: Served,
    tiny_model: TinyModel,
    tmp_path: Path,
    index: int,
    damage: Damage,
    says: str,
    intact: bool,
) -> None:
    """`intact`: the bytes verify (checksum, safetensors) but the model cannot be built."""
    damaged = f"m-00000000000000c{index}"
    marker = tmp_path / "payload-ran"
    damage(clone_model(served.root, tiny_model.model_id, damaged), marker)

    refused = served.predict(damaged)
    assert refused.status_code == 409, refused.text
    assert says in refused.json()["detail"]
    assert not marker.exists()  # a pickle in the registry is never unpickled
    assert served.get(f"/models/{damaged}").status_code in (200, 409)
    assert tiny_model.model_id in served.listed()
    assert served.predict(tiny_model.model_id).status_code == 200
    assert served.get("/readyz").status_code == 200
    assert (Registry(served.root).verify()[damaged] == "ok") is intact


PUBLISH = """
import os, sys, time
import torch
from deepcollide_core.registry import Registry
from tests.helpers import clone_model, stub_manifest

root, model_id, mode, marker = sys.argv[1:5]
registry = Registry(root)
if mode in ("mid-write", "disk-full"):  # writes past 20 MB fail, as on a full disk
    import resource, signal
    resource.setrlimit(resource.RLIMIT_FSIZE, (20_000_000, 20_000_000))
    if mode == "mid-write":  # ... and the kernel kills the writer there (Python ignores it)
        signal.signal(signal.SIGXFSZ, signal.SIG_DFL)
if mode == "before-rename":  # stop, visibly, after both files are written and synced
    rename = os.rename
    def held(src, dst):
        if str(dst).endswith(model_id):
            open(marker, "w").close()
            time.sleep(600)
        return rename(src, dst)
    os.rename = held
weights = {"w": torch.ones(12_500_000)}  # 50 MB of float32
registry.publish_model(model_id, weights, stub_manifest(model_id))
"""


def start_publisher(root: Path, model_id: str, mode: str, marker: Path) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [sys.executable, "-c", PUBLISH, str(root), model_id, mode, str(marker)], cwd=REPO_ROOT
    )


def wait_until(condition: Callable[[], bool], process: subprocess.Popen[bytes]) -> None:
    deadline = time.monotonic() + 60
    while not condition():
        assert process.poll() is None, "the publisher finished before it could be killed"
        assert time.monotonic() < deadline
        time.sleep(0.001)


def leftovers(root: Path, model_id: str) -> list[Path]:
    """Files of an unfinished publish of `model_id`: its temp directory's contents."""
    return [path for path in (root / "tmp").glob(f"{model_id}.*/*") if path.is_file()]


@pytest.mark.parametrize("mode", ["mid-write", "disk-full", "before-rename"])
def test_a_publish_killed_midway_is_never_listed_or_served(
    served: Served, tiny_model: TinyModel, tmp_path: Path, mode: str
) -> None:
    root = served.root
    model_id = {"mid-write": "m-00000000000000b1", "disk-full": "m-00000000000000b2",
                "before-rename": "m-00000000000000b3"}[mode]  # fmt: skip
    marker = tmp_path / "held"
    publisher = start_publisher(root, model_id, mode, marker)
    if mode == "mid-write":  # the process dies part-way through the weights file
        assert publisher.wait(120) == -signal.SIGXFSZ
    elif mode == "disk-full":  # the write fails, the publish raises and cleans up after itself
        assert publisher.wait(120) == 1
    else:
        wait_until(marker.exists, publisher)
        publisher.send_signal(signal.SIGKILL)
        assert publisher.wait(30) == -signal.SIGKILL
    written = sum(p.stat().st_size for p in leftovers(root, model_id))
    names = sorted(path.name for path in leftovers(root, model_id))
    print(f"publish died {mode}: {written / 1e6:.1f} MB left in tmp/ as {names}")

    assert served.get(f"/models/{model_id}").status_code == 404
    assert model_id not in served.listed()
    assert served.predict(model_id).status_code == 404
    assert served.predict(tiny_model.model_id).status_code == 200
    assert model_id not in Registry(root).verify()
    assert bool(leftovers(root, model_id)) is (mode != "disk-full")  # invisible leftover ...
    Registry(root, clean_tmp=True)  # ... until the next start-up of a sole writer
    assert not leftovers(root, model_id)

    # The retry (here in this process) publishes it whole.
    Registry(root).publish_model(model_id, {"w": torch.ones(1000)}, stub_manifest(model_id))
    assert served.get(f"/models/{model_id}").status_code == 200
    assert Registry(root).verify()[model_id] == "ok"
