"""A directory-backed registry of scenes, models and labelled dataset chunks.

Layout under `root`::

    scenes/<scene_id>.json                  the explicit scene, JSON
    models/<model_id>/weights.safetensors   tensors (safetensors: no code runs on load)
    models/<model_id>/manifest.json         its `Manifest`, including the sha256 of the weights
    chunks/<key>/<index>.npz                labelled chunks of a fanned-out job
    datasets/<dataset_id>/labels.npz        an uploaded dataset: q, collision (no pickles)
    datasets/<dataset_id>/dataset.json      its robots, rows, dof and collision rate
    tmp/                                    in-flight writes (same filesystem: renames are atomic)
    geometry/<key>.json                     sphere coverings per URDF content (spheres.load_or_fit)

A model appears only through one `os.rename` of a complete temp directory, so readers see
either nothing or both files; a crashed publish leaves only a temp directory, which is never
listed and is removed by a later `Registry(...)`. Loading checks the sha256 before parsing.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import io
import json
import os
import re
import shutil
import tempfile
import time
import uuid
import zipfile
from collections.abc import Callable, Iterator
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
import torch
from pydantic import ValidationError
from safetensors import SafetensorError
from safetensors.torch import load as load_safetensors
from safetensors.torch import save_file

from deepcollide_core.dataset import Dataset
from deepcollide_core.errors import ArtifactCorrupt, IncompatibleModel, InvalidInput, NotFound
from deepcollide_core.manifest import Manifest
from deepcollide_core.meshfiles import MESH_ID_PATTERN, MeshUpload
from deepcollide_core.scene import Scene
from deepcollide_core.spec import DATASET_ID_PATTERN
from deepcollide_core.uploads import Upload

__all__ = [
    "CHUNK_KEY",
    "DATASET_ID",
    "DATASET_INFO",
    "DATASET_LABELS",
    "MANIFEST_FILE",
    "MESH_ID",
    "MODEL_ID",
    "SCENE_ID",
    "STALE_TMP_SECONDS",
    "SWEEP_ID",
    "WEIGHTS_FILE",
    "Registry",
]

WEIGHTS_FILE = "weights.safetensors"
MANIFEST_FILE = "manifest.json"
STALE_TMP_SECONDS = 3600.0
"""Temp entries older than this (seconds) belong to a crashed writer: no publish takes an hour."""

SCENE_ID = re.compile(r"^s-[0-9a-f]{16}$")
MODEL_ID = re.compile(r"^m-[0-9a-f]{16}$")
CHUNK_KEY = re.compile(r"^[a-z0-9-]{1,80}$")
SWEEP_ID = re.compile(r"^w-[0-9a-f]{16}$")
DATASET_ID = re.compile(DATASET_ID_PATTERN)
MESH_ID = re.compile(MESH_ID_PATTERN)
DATASET_LABELS = "labels.npz"
DATASET_INFO = "dataset.json"


def _check(pattern: re.Pattern[str], value: object, what: str) -> str:
    """Ids become path components, so anything but the strict pattern (e.g. `../x`) is refused."""
    if not isinstance(value, str) or not pattern.fullmatch(value):
        raise InvalidInput(f"{what} {value!r} does not match {pattern.pattern}")
    return value


def _fsync_path(path: Path) -> None:
    """fsync a file or a directory (a directory's fsync makes a rename inside it durable)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_durable(path: Path, data: bytes) -> None:
    with open(path, "wb") as handle:
        handle.write(data)
        handle.flush()
        os.fsync(handle.fileno())


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        path.unlink(missing_ok=True)


def _read_info(locate: Callable[[], Path], what: str) -> dict[str, Any]:
    """The JSON info file of an upload (`what`: "dataset <id>", "mesh <id>"): missing is
    `NotFound`, unreadable or not JSON `ArtifactCorrupt`. `locate` runs inside that guard, so
    whatever it raises as a ValueError (`mesh_info`'s id check) reads as unreadable too."""
    try:
        info: dict[str, Any] = json.loads(locate().read_bytes())
    except FileNotFoundError:
        raise NotFound(f"{what} not found") from None
    except (OSError, ValueError) as exc:
        raise ArtifactCorrupt(f"{what}: info unreadable: {exc}") from exc
    return info


class Registry:
    """Scenes, models and chunks on one directory, safe for concurrent processes.

    `clean_tmp=True` removes every temp entry (use only when no other process writes to this
    root); otherwise only entries older than `STALE_TMP_SECONDS` are removed.
    """

    def __init__(self, root: Path | str, *, clean_tmp: bool = False) -> None:
        self.root = Path(root)
        self.scenes_dir = self.root / "scenes"
        self.models_dir = self.root / "models"
        self.chunks_dir = self.root / "chunks"
        self.tmp_dir = self.root / "tmp"
        self.datasets_dir = self.root / "datasets"
        self.meshes_dir = self.root / "meshes"
        """Uploaded meshes, `<id>.<format>` beside `<id>.json` (its info, written last)."""
        self.geometry_dir = self.root / "geometry"
        """Per-URDF geometry fits (sphere coverings), shared by every model of that robot."""
        for directory in (self.scenes_dir, self.models_dir, self.chunks_dir, self.tmp_dir):
            directory.mkdir(parents=True, exist_ok=True)
        self._clean_tmp(max_age_s=0.0 if clean_tmp else STALE_TMP_SECONDS)

    def _clean_tmp(self, max_age_s: float) -> None:
        cutoff = time.time() - max_age_s
        for entry in self.tmp_dir.iterdir():
            with contextlib.suppress(FileNotFoundError):
                if entry.lstat().st_mtime <= cutoff:
                    _remove(entry)

    def _tmp_name(self, stem: str, suffix: str = "") -> Path:
        return self.tmp_dir / f"{stem}.{uuid.uuid4().hex}{suffix}"

    def _atomic_write(self, target: Path, data: bytes) -> None:
        """Temp file in tmp/ → fsync → os.replace → fsync the parent: all or nothing."""
        temp = self._tmp_name(target.name)
        try:
            _write_durable(temp, data)
            os.replace(temp, target)
        finally:
            temp.unlink(missing_ok=True)
        _fsync_path(target.parent)

    def _retire(self, path: Path) -> None:
        """Atomically take `path` out of view (rename into tmp/), then remove it at leisure."""
        grave = self._tmp_name(path.name, ".deleted")
        os.rename(path, grave)
        _fsync_path(path.parent)
        _remove(grave)

    # Scenes --------------------------------------------------------------------------------

    def put_scene(self, scene: Scene) -> str:
        """Store a scene under its content hash; storing it again writes nothing."""
        scene_id = scene.scene_id
        path = self.scenes_dir / f"{scene_id}.json"
        if not path.is_file():
            self._atomic_write(path, scene.model_dump_json().encode())
        return scene_id

    def get_scene(self, scene_id: str) -> Scene:
        path = self.scenes_dir / f"{_check(SCENE_ID, scene_id, 'scene id')}.json"
        try:
            text = path.read_text()
        except FileNotFoundError:
            raise NotFound(f"scene {scene_id} not found") from None
        try:
            return Scene.model_validate_json(text)
        except ValidationError as exc:
            raise ArtifactCorrupt(f"scene {scene_id}: stored JSON does not parse: {exc}") from exc

    def list_scenes(self) -> list[str]:
        """Ids of stored scenes, sorted."""
        return sorted(
            path.stem for path in self.scenes_dir.glob("*.json") if SCENE_ID.fullmatch(path.stem)
        )

    # Models --------------------------------------------------------------------------------

    def _model_dir(self, model_id: str) -> Path:
        return self.models_dir / _check(MODEL_ID, model_id, "model id")

    def has_model(self, model_id: str) -> bool:
        directory = self._model_dir(model_id)
        return (directory / MANIFEST_FILE).is_file() and (directory / WEIGHTS_FILE).is_file()

    def publish_model(
        self, model_id: str, tensors: dict[str, torch.Tensor], manifest: Manifest
    ) -> Manifest:
        """Publish weights + manifest atomically; returns the stored manifest.

        Sets `sha256` (of the weights file) and `created_at` (ISO 8601 UTC). If the model
        exists already — also when another process wins a concurrent publish — the existing
        manifest is returned and nothing is written: a model id is a content hash, so the same
        id means the same model.
        """
        final = self._model_dir(model_id)
        if manifest.model_id != model_id:
            raise InvalidInput(f"manifest model_id {manifest.model_id!r} != {model_id!r}")
        if self.has_model(model_id):
            return self.get_manifest(model_id)
        temp = Path(tempfile.mkdtemp(prefix=f"{model_id}.", dir=self.tmp_dir))
        try:
            weights = temp / WEIGHTS_FILE
            save_file({name: t.detach().cpu().contiguous() for name, t in tensors.items()}, weights)
            _fsync_path(weights)
            with open(weights, "rb") as handle:
                sha256 = hashlib.file_digest(handle, "sha256").hexdigest()
            stored = manifest.model_copy(
                update={"sha256": sha256, "created_at": datetime.now(timezone.utc).isoformat()}
            )
            try:
                text = json.dumps(stored.to_json(), indent=2, sort_keys=True, allow_nan=False)
            except ValueError as exc:  # NaN/inf would make the manifest invalid JSON for clients
                raise InvalidInput(f"manifest of {model_id} is not strict JSON: {exc}") from exc
            _write_durable(temp / MANIFEST_FILE, text.encode())
            _fsync_path(temp)
            try:
                os.rename(temp, final)
            except OSError:  # the target exists: a concurrent publish of the same id won
                if not self.has_model(model_id):
                    raise
                return self.get_manifest(model_id)
            _fsync_path(self.models_dir)
            return stored
        finally:
            _remove(temp)

    def get_manifest(self, model_id: str) -> Manifest:
        """The manifest alone (no weights read, no checksum): cheap, for listings.

        ArtifactCorrupt when the bytes are not a manifest of this model; IncompatibleModel
        when they are one this library cannot read (another schema version, a missing field).
        """
        return Manifest.parse(self._manifest_json(model_id), model_id)

    def _manifest_json(self, model_id: str) -> dict[str, Any]:
        """The stored manifest as JSON, checked only for what the registry itself relies on."""
        path = self._model_dir(model_id) / MANIFEST_FILE
        try:
            data = path.read_bytes()
        except FileNotFoundError:
            raise NotFound(f"model {model_id} not found") from None
        except OSError as exc:  # a directory or unreadable file where the manifest belongs
            raise ArtifactCorrupt(f"model {model_id}: manifest unreadable: {exc}") from exc
        try:
            manifest = json.loads(data)
        except (ValueError, RecursionError) as exc:  # bad JSON, bad UTF-8, absurd nesting
            raise ArtifactCorrupt(f"model {model_id}: manifest is not JSON: {exc}") from exc
        if not isinstance(manifest, dict) or not isinstance(manifest.get("sha256"), str):
            raise ArtifactCorrupt(f"model {model_id}: manifest lacks a sha256")
        if manifest.get("model_id") != model_id:  # copied or edited under another id
            raise ArtifactCorrupt(
                f"model {model_id}: manifest names model {manifest.get('model_id')!r}"
            )
        return manifest

    def load_model(self, model_id: str) -> tuple[dict[str, torch.Tensor], Manifest]:
        """Weights and manifest, after checking the weights' sha256 against the manifest."""
        stored = self._manifest_json(model_id)
        tensors = self._checked_weights(model_id, stored["sha256"])
        return tensors, Manifest.parse(stored, model_id)

    def _checked_weights(self, model_id: str, sha256: str) -> dict[str, torch.Tensor]:
        """The weights, read once, hashed, then parsed by safetensors (never pickle), so what
        was checked is what is parsed."""
        try:
            data = (self._model_dir(model_id) / WEIGHTS_FILE).read_bytes()
        except FileNotFoundError:
            raise ArtifactCorrupt(f"model {model_id}: weights file missing") from None
        digest = hashlib.sha256(data).hexdigest()
        if digest != sha256:
            raise ArtifactCorrupt(f"model {model_id}: weights sha256 {digest} != manifest {sha256}")
        try:
            return load_safetensors(data)
        except (SafetensorError, ValueError) as exc:
            raise ArtifactCorrupt(
                f"model {model_id}: weights are not valid safetensors: {exc}"
            ) from exc

    def _model_ids(self) -> Iterator[str]:
        for directory in self.models_dir.iterdir():
            if MODEL_ID.fullmatch(directory.name) and directory.is_dir():
                yield directory.name

    def list_models(self) -> list[Manifest]:
        """Manifests of complete models, oldest first; unreadable ones are left out (asking
        for one by id says why)."""
        manifests = []
        for model_id in self._model_ids():
            with contextlib.suppress(NotFound, ArtifactCorrupt, IncompatibleModel):
                if self.has_model(model_id):
                    manifests.append(self.get_manifest(model_id))
        return sorted(manifests, key=lambda m: (m.created_at or "", m.model_id))

    def delete_model(self, model_id: str) -> None:
        """Remove a model atomically: it disappears from view in one rename."""
        directory = self._model_dir(model_id)
        try:
            self._retire(directory)
        except FileNotFoundError:
            raise NotFound(f"model {model_id} not found") from None

    def verify(self) -> dict[str, str]:
        """Check every stored model's bytes: id → "ok", or why its manifest or weights are
        damaged. Whether this library can build the model is `get_manifest`'s question."""
        report = {}
        for model_id in sorted(self._model_ids()):
            try:
                self._checked_weights(model_id, self._manifest_json(model_id)["sha256"])
            except (NotFound, ArtifactCorrupt) as exc:
                report[model_id] = str(exc)
            else:
                report[model_id] = "ok"
        return report

    # Dataset chunks ------------------------------------------------------------------------

    def _chunk_path(self, key: str, index: int) -> Path:
        _check(CHUNK_KEY, key, "chunk key")
        if type(index) is not int or index < 0:
            raise InvalidInput(f"chunk index {index!r} must be a non-negative int")
        return self.chunks_dir / key / f"{index}.npz"

    def put_chunk(self, key: str, index: int, dataset: Dataset) -> None:
        """Store one labelled chunk (temp file + os.replace, so readers never see half)."""
        path = self._chunk_path(key, index)
        path.parent.mkdir(exist_ok=True)
        temp = self._tmp_name(f"{key}-{index}", ".npz")
        try:
            dataset.save_npz(temp)
            _fsync_path(temp)
            os.replace(temp, path)
        finally:
            temp.unlink(missing_ok=True)
        _fsync_path(path.parent)

    def has_chunk(self, key: str, index: int) -> bool:
        return self._chunk_path(key, index).is_file()

    def get_chunk(self, key: str, index: int) -> Dataset:
        path = self._chunk_path(key, index)
        if not path.is_file():
            raise NotFound(f"chunk {key}/{index} not found")
        try:
            return Dataset.load_npz(path)
        except (OSError, ValueError, KeyError, zipfile.BadZipFile) as exc:
            raise ArtifactCorrupt(f"chunk {key}/{index} does not load: {exc}") from exc

    def delete_chunks(self, key: str) -> None:
        """Remove every chunk under `key`; no-op when there are none (safe to repeat)."""
        directory = self.chunks_dir / _check(CHUNK_KEY, key, "chunk key")
        with contextlib.suppress(FileNotFoundError):
            self._retire(directory)

    # Uploaded datasets ---------------------------------------------------------------------

    def _dataset_dir(self, dataset_id: str) -> Path:
        return self.datasets_dir / _check(DATASET_ID, dataset_id, "dataset id")

    def has_dataset(self, dataset_id: str) -> bool:
        return (self._dataset_dir(dataset_id) / DATASET_INFO).is_file()

    def put_dataset(self, upload: Upload) -> dict[str, Any]:
        """Store checked user labels under their content hash, all or nothing (one rename of a
        complete temp directory); storing them again writes nothing. Returns their info."""
        dataset_id = upload.dataset_id
        final = self._dataset_dir(dataset_id)
        info = upload.info()
        if self.has_dataset(dataset_id):
            return info
        self.datasets_dir.mkdir(exist_ok=True)
        temp = Path(tempfile.mkdtemp(prefix=f"{dataset_id}.", dir=self.tmp_dir))
        try:
            labels = temp / DATASET_LABELS
            np.savez(labels, q=upload.q, collision=upload.collision)
            _fsync_path(labels)
            _write_durable(temp / DATASET_INFO, json.dumps(info, indent=2).encode())
            _fsync_path(temp)
            try:
                os.rename(temp, final)
            except OSError:  # a concurrent upload of the same rows won
                if not self.has_dataset(dataset_id):
                    raise
            _fsync_path(self.datasets_dir)
            return info
        finally:
            _remove(temp)

    def dataset_info(self, dataset_id: str) -> dict[str, Any]:
        """The stored info of an upload (no rows read)."""
        path = self._dataset_dir(dataset_id) / DATASET_INFO  # a malformed id: InvalidInput
        return _read_info(lambda: path, f"dataset {dataset_id}")

    def get_dataset(self, dataset_id: str) -> Upload:
        """The stored upload, checked against its id (a changed byte is `ArtifactCorrupt`)."""
        info = self.dataset_info(dataset_id)
        path = self._dataset_dir(dataset_id) / DATASET_LABELS
        try:
            with open(path, "rb") as handle, np.load(handle, allow_pickle=False) as data:
                q, collision = data["q"], data["collision"]
            upload = Upload(Scene.model_validate({"robots": info["robots"]}), q, collision)
        except (OSError, ValueError, KeyError, zipfile.BadZipFile, ValidationError) as exc:
            raise ArtifactCorrupt(f"dataset {dataset_id} does not load: {exc}") from exc
        if upload.dataset_id != dataset_id:
            raise ArtifactCorrupt(f"dataset {dataset_id}: stored rows hash to {upload.dataset_id}")
        return upload

    # Uploaded meshes ---------------------------------------------------------------------

    def _mesh_info_path(self, mesh_id: str) -> Path:
        return self.meshes_dir / f"{_check(MESH_ID, mesh_id, 'mesh id')}.json"

    def put_mesh(self, upload: MeshUpload) -> dict[str, Any]:
        """Store a checked mesh under its content hash: the file first, then its info, each by
        an atomic rename, so an info file always has its mesh. Storing it again writes nothing."""
        info = upload.info()
        target = self._mesh_info_path(upload.mesh_id)
        if target.is_file():
            return info
        self.meshes_dir.mkdir(exist_ok=True)
        self._atomic_write(self.meshes_dir / f"{upload.mesh_id}.{upload.format}", upload.data)
        self._atomic_write(target, json.dumps(info, indent=2).encode())
        return info

    def mesh_info(self, mesh_id: str) -> dict[str, Any]:
        """The stored info of an uploaded mesh."""
        return _read_info(lambda: self._mesh_info_path(mesh_id), f"mesh {mesh_id}")

    # Sweeps --------------------------------------------------------------------------------

    def _sweep_dir(self, sweep_id: str) -> Path:
        directory = self.root / "sweeps" / _check(SWEEP_ID, sweep_id, "sweep id")
        directory.mkdir(parents=True, exist_ok=True)
        return directory

    def put_sweep(self, sweep_id: str, data: dict[str, Any]) -> None:
        """Store a sweep's definition (its request, the submission's job ids), replacing any.

        Results live in their own files (`put_sweep_results`), so a collect job finishing
        while a submission records its job ids cannot overwrite one with the other.
        """
        text = json.dumps(data, indent=2, sort_keys=True, allow_nan=False)
        self._atomic_write(self._sweep_dir(sweep_id) / "sweep.json", text.encode())

    def put_sweep_results(self, sweep_id: str, results: dict[str, Any]) -> None:
        """Store a collected sweep as JSON, and its `table` rows also as CSV."""
        directory = self._sweep_dir(sweep_id)
        rows: list[dict[str, Any]] = results.get("table") or []
        columns = list(dict.fromkeys(key for row in rows for key in row))
        buffer = io.StringIO()
        writer = csv.DictWriter(buffer, fieldnames=columns, lineterminator="\n")
        writer.writeheader()
        writer.writerows(rows)
        self._atomic_write(directory / "results.csv", buffer.getvalue().encode())
        text = json.dumps(results, indent=2, allow_nan=False)
        self._atomic_write(directory / "results.json", text.encode())

    def get_sweep(self, sweep_id: str) -> dict[str, Any]:
        """The stored definition, with `results` (the last collected table) or None."""
        directory = self.root / "sweeps" / _check(SWEEP_ID, sweep_id, "sweep id")
        try:
            data: dict[str, Any] = json.loads((directory / "sweep.json").read_text())
        except FileNotFoundError:
            raise NotFound(f"sweep {sweep_id} not found") from None
        except json.JSONDecodeError as exc:
            raise ArtifactCorrupt(f"sweep {sweep_id}: definition is not JSON: {exc}") from exc
        try:
            data["results"] = json.loads((directory / "results.json").read_text())
        except FileNotFoundError:
            data["results"] = None
        except json.JSONDecodeError as exc:
            raise ArtifactCorrupt(f"sweep {sweep_id}: results are not JSON: {exc}") from exc
        return data
