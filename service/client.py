"""A typed, synchronous Python client for the DeepCollide HTTP API (httpx).

    with DeepCollideClient("http://127.0.0.1:8000", api_key=...) as dc:
        created = dc.create_scene(request)
        dc.wait(created["job_id"], timeout=600)
        collide = dc.predict(created["model_id"], q)          # (n,) bool
        edges = dc.check_segments(created["model_id"], segments)  # (m, 2, dof) → .free (m,)

`predict` and `check_segments` send `.npy` bytes by default (no JSON float parsing on either
side); the server answers JSON on both paths. Every non-2xx answer raises `ApiError` with the
server's detail.
"""

from __future__ import annotations

import io
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Literal

import httpx
import numpy as np

from deepcollide_core.spec import TrainingRequest
from deepcollide_core.types import Closing

JobInfo = dict[str, Any]
"""`{"job_id", "status", "stage", "progress", "model_id", "error"}`."""
ProgressHandler = Callable[[JobInfo], None]
NPY_MEDIA_TYPE = "application/x-npy"


class ApiError(Exception):
    """The server answered 4xx/5xx; `detail` is its `{"detail": ...}` payload."""

    def __init__(self, status_code: int, detail: Any, retry_after_s: float | None = None) -> None:
        super().__init__(f"HTTP {status_code}: {detail}")
        self.status_code = status_code
        self.detail = detail
        self.retry_after_s = retry_after_s


@dataclass(frozen=True)
class SegmentCheck:
    """`POST /predict/segments`' answer: per segment whether it is free and where (fraction
    0..1 along it) its first colliding point lies; how many points were checked, how many of
    them PyBullet re-checked, the decision threshold applied, and at a safety level the
    OR-terms answered without a certificate of their own (None without one)."""

    free: np.ndarray  # (m,) bool
    first_collision: list[float | None]
    configurations: int
    verified: int
    threshold: float
    uncertified_terms: list[str] | None = None


class JobFailed(Exception):
    """A training job ended in `failed`; `info` is its last status."""

    def __init__(self, info: JobInfo) -> None:
        super().__init__(f"job {info.get('job_id')} failed: {info.get('error')}")
        self.info = info


class DeepCollideClient(Closing):
    """One connection pool to one server; use as a context manager or call `close()`.

    `http_client` injects a ready `httpx.Client` (for example Starlette's `TestClient`);
    `base_url` and the key header are applied per request, its own timeout stays in force.
    """

    def __init__(
        self,
        base_url: str,
        api_key: str | None = None,
        timeout: float = 30.0,
        *,
        http_client: httpx.Client | None = None,
    ) -> None:
        self._base_url = base_url.rstrip("/")
        self._headers = {"X-API-Key": api_key} if api_key is not None else {}
        self._http = http_client if http_client is not None else httpx.Client(timeout=timeout)
        self._owns_http = http_client is None

    def close(self) -> None:
        if self._owns_http:
            self._http.close()

    def _request(self, method: str, path: str, **kwargs: Any) -> httpx.Response:
        response = self._http.request(
            method,
            self._base_url + path,
            headers={**self._headers, **kwargs.pop("headers", {})},
            **kwargs,
        )
        if response.is_error:
            try:
                detail = response.json().get("detail", response.text)
            except ValueError:
                detail = response.text
            retry_after = response.headers.get("retry-after")
            raise ApiError(
                response.status_code, detail, float(retry_after) if retry_after else None
            )
        return response

    def _json(self, method: str, path: str, **kwargs: Any) -> Any:
        return self._request(method, path, **kwargs).json()

    # Training -------------------------------------------------------------------------

    def create_scene(self, request: Mapping[str, Any] | TrainingRequest) -> dict[str, Any]:
        """Queue training of a scene: `{"scene_id", "job_id", "model_id"}`."""
        body = request.model_dump(mode="json") if isinstance(request, TrainingRequest) else request
        result: dict[str, Any] = self._json("POST", "/scenes", json=body)
        return result

    def upload_mesh(self, data: bytes, format: str = "obj") -> dict[str, Any]:
        """Store a mesh file (`.obj` or `.stl` bytes): `{"mesh": "mesh-…", "triangles", ...}`,
        the id a scene's `{"shape": "mesh", "mesh": ...}` names."""
        result: dict[str, Any] = self._json(
            "POST", "/meshes", params={"format": format}, content=data
        )
        return result

    def job(self, job_id: str) -> JobInfo:
        result: JobInfo = self._json("GET", f"/jobs/{job_id}")
        return result

    def wait(
        self,
        job_id: str,
        timeout: float = 600.0,
        poll: float = 1.0,
        on_progress: ProgressHandler | None = None,
    ) -> JobInfo:
        """Poll until the job finishes; `JobFailed` if it fails, `TimeoutError` past `timeout`."""
        deadline = time.monotonic() + timeout
        while True:
            info = self.job(job_id)
            if on_progress is not None:
                on_progress(info)
            if info["status"] == "finished":
                return info
            if info["status"] == "failed":
                raise JobFailed(info)
            if time.monotonic() >= deadline:
                raise TimeoutError(f"job {job_id} still {info['status']} after {timeout} s")
            time.sleep(poll)

    # Scenes and models ----------------------------------------------------------------

    def scene(self, scene_id: str) -> dict[str, Any]:
        """`{"scene_id", "scene", "dof", "joint_limits": {"lower", "upper"}}`."""
        result: dict[str, Any] = self._json("GET", f"/scenes/{scene_id}")
        return result

    def scene_image(self, scene_id: str, width: int = 640, height: int = 480) -> bytes:
        """PNG bytes of the scene."""
        params = {"width": width, "height": height}
        return self._request("GET", f"/scenes/{scene_id}/image", params=params).content

    def models(self) -> list[dict[str, Any]]:
        result: list[dict[str, Any]] = self._json("GET", "/models")
        return result

    def model(self, model_id: str) -> dict[str, Any]:
        result: dict[str, Any] = self._json("GET", f"/models/{model_id}")
        return result

    def metrics(self, model_id: str) -> dict[str, Any]:
        """`{"model_id", "evaluation", "serving"}`."""
        result: dict[str, Any] = self._json("GET", f"/models/{model_id}/metrics")
        return result

    def delete_model(self, model_id: str) -> dict[str, Any]:
        result: dict[str, Any] = self._json("DELETE", f"/models/{model_id}")
        return result

    def ready(self, training: bool = False) -> bool:
        """True when the server can answer predictions (`/readyz` is 200), or with `training`
        also accept training jobs (`/readyz/training`)."""
        try:
            self._request("GET", "/readyz/training" if training else "/readyz")
        except ApiError:
            return False
        return True

    # Prediction -----------------------------------------------------------------------

    def predict(
        self,
        model_id: str,
        q: np.ndarray,
        device: Literal["cpu", "cuda", "auto"] = "cpu",
        threshold: float | None = None,
        probabilities: bool = False,
        binary: bool = True,
        safety: float | None = None,
        verify: bool = False,
    ) -> np.ndarray:
        """(n,) bool collision flags, or (n,) float32 P(collision) when `probabilities`.

        `q` is (n, dof) radians; `binary` sends it as `.npy` (float32 or float64 as given).
        `safety` picks a stored operating point (a target TPR such as 0.995) instead of a raw
        `threshold`; `verify` has PyBullet re-check the model's uncertain band.
        """
        answer = self.predict_raw(
            model_id, q, device, threshold, probabilities, binary, safety=safety, verify=verify
        )
        if probabilities:
            return np.asarray(answer["probability"], dtype=np.float32)
        return np.asarray(answer["collision"], dtype=bool)

    def check_segments(
        self,
        model_id: str,
        segments: np.ndarray,
        resolution: float = 0.05,
        *,
        safety: float | None = None,
        threshold: float | None = None,
        verify: bool = False,
        earliest: bool = True,
        binary: bool = True,
    ) -> SegmentCheck:
        """Edge checks for a planner: `segments` is (m, 2, dof) radians, [q_start, q_end] per
        edge; the server checks points at most `resolution` rad apart per joint (endpoints
        included). `safety`/`threshold`/`verify` as for `predict`; `earliest=False` lets a
        segment's `first_collision` be any colliding point (found sooner)."""
        options = self._decision_options(model_id, "cpu", threshold, safety, verify)
        options["resolution"] = resolution
        options["earliest"] = earliest
        answer = self._post_array(
            "/predict/segments", options, np.asarray(segments), binary, "segments"
        )
        return SegmentCheck(
            free=np.asarray(answer["free"], dtype=bool),
            first_collision=answer["first_collision"],
            configurations=answer["configurations"],
            verified=answer["verified"],
            threshold=answer["threshold"],
            uncertified_terms=answer.get("uncertified_terms"),
        )

    def _decision_options(
        self,
        model_id: str,
        device: str,
        threshold: float | None,
        safety: float | None,
        verify: bool,
    ) -> dict[str, Any]:
        options: dict[str, Any] = {"model_id": model_id, "device": device, "verify": verify}
        if threshold is not None:
            options["threshold"] = threshold
        if safety is not None:
            options["safety"] = safety
        return options

    def _post_array(
        self, path: str, options: dict[str, Any], array: np.ndarray, binary: bool, field: str
    ) -> dict[str, Any]:
        """POST `array` with `options`: `.npy` bytes and query parameters, or one JSON body."""
        if binary:
            if array.dtype not in (np.float32, np.float64):
                array = array.astype(np.float64)
            buffer = io.BytesIO()
            np.save(buffer, array, allow_pickle=False)
            result: dict[str, Any] = self._json(
                "POST",
                path,
                params=options,
                content=buffer.getvalue(),
                headers={"Content-Type": NPY_MEDIA_TYPE},
            )
            return result
        result = self._json("POST", path, json={**options, field: array.tolist()})
        return result

    def predict_raw(
        self,
        model_id: str,
        q: np.ndarray,
        device: Literal["cpu", "cuda", "auto"] = "cpu",
        threshold: float | None = None,
        probabilities: bool = False,
        binary: bool = True,
        *,
        safety: float | None = None,
        verify: bool = False,
        gradient: bool = False,
    ) -> dict[str, Any]:
        """The whole JSON answer: `{"model_id", "device", "collision", "probability",
        "threshold", "verified", "latency_ms", "gradient"}`. `gradient` asks for
        d(collision logit)/dq per row ((n, dof) lists), which the server computes for JSON
        bodies only: the request goes as JSON whatever `binary` says."""
        options = self._decision_options(model_id, device, threshold, safety, verify)
        options["return_probabilities"] = probabilities
        if gradient:
            options["return_gradient"] = True
        array = np.asarray(q)
        return self._post_array(
            "/predict", options, array, binary and not gradient, "configurations"
        )
