"""Bad input over the wire: a real `python -m service` answers every malformed request with a
clear 4xx (never a 5xx, never a hang), naming the field and the reason, without echoing input.

Requests are written byte by byte on a socket (`tests.fault.processes.raw_request`), so what
is tested is what uvicorn and the app do with exactly these bytes: chunked bodies without a
Content-Length, invalid UTF-8, 10,000 levels of nesting, `NaN` literals.
"""

from __future__ import annotations

import io
import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from numpy.lib import format as npy_format

from tests.fault.processes import (
    RawResponse,
    ServiceProcess,
    StartService,
    chunked,
    raw_request,
)
from tests.helpers import (
    API_KEY,
    REPO_ROOT,
    UNKNOWN_MODEL,
    TinyModel,
    Unpickled,
    npy,
    tiny_request,
)

pytestmark = pytest.mark.timeout(240)

MiB = 1024 * 1024
MAX_BATCH = 1024
JSON = b"Content-Type: application/json"
NPY = b"Content-Type: application/x-npy"


@pytest.fixture(scope="module")
def server(tiny_service: StartService) -> Iterator[ServiceProcess]:
    """The service as deployed: API key on, 1 MiB bodies, at most 1,024 configurations."""
    env = {
        "DEEPCOLLIDE_API_KEY": API_KEY,
        "DEEPCOLLIDE_MAX_BODY_BYTES": str(MiB),
        "DEEPCOLLIDE_MAX_BATCH_CONFIGURATIONS": str(MAX_BATCH),
    }
    with tiny_service("contract-inputs", env) as running:
        yield running


def post(
    server: ServiceProcess,
    path: str,
    body: bytes,
    *headers: bytes,
    chunk: bool = False,
    early_answer_s: float = 0.0,
) -> RawResponse:
    length = b"Transfer-Encoding: chunked" if chunk else b"Content-Length: %d" % len(body)
    head = b"\r\n".join([b"POST %s HTTP/1.1" % path.encode(), b"Host: test", length, *headers])
    parts = chunked(body) if chunk else [body[i : i + 65536] for i in range(0, len(body), 65536)]
    return raw_request(server.port, head, parts, early_answer_s=early_answer_s)


def get(server: ServiceProcess, path: str, *headers: bytes, method: bytes = b"GET") -> RawResponse:
    return raw_request(server.port, b"\r\n".join([method + b" " + path.encode() + b" HTTP/1.1",
                                                  b"Host: test", *headers]))  # fmt: skip


def errors_of(response: RawResponse, status: int = 422) -> list[dict[str, Any]]:
    """The `detail` list of a 422, after checking its shape: type, loc, msg and nothing else
    (no `input`: an echoed NaN cannot be encoded, and echoing is how inputs leak into logs)."""
    assert response.status == status, (response.status, response.body[:300])
    assert response.headers["content-type"] == "application/json"
    detail = json.loads(response.body)["detail"]
    assert isinstance(detail, list) and detail
    for item in detail:
        assert set(item) == {"type", "loc", "msg"}, item
        assert item["msg"]
    return detail


def sentence_of(response: RawResponse, status: int) -> str:
    assert response.status == status, (response.status, response.body[:300])
    detail = json.loads(response.body)["detail"]
    assert isinstance(detail, str) and detail
    return detail


def predict_body(model_id: str, rows: str, extra: str = "") -> bytes:
    return f'{{"model_id": "{model_id}", "configurations": {rows}{extra}}}'.encode()


ZERO = "0, 0, 0, 0, 0, 0, 0"


@pytest.mark.parametrize(
    ("rows", "extra", "error_type", "loc", "says"),
    [
        ("[[0, 0, 0, 0, 0, 0]]", "", "invalid_input", ["body", "configurations"], "(n, 7)"),
        ("[[0, 0, 0, 0, 0, 0, 0, 0]]", "", "invalid_input", ["body", "configurations"], "(n, 7)"),
        ("[]", "", "too_short", ["body", "configurations"], "at least 1"),
        (f"[[{ZERO}]]", "", None, None, None),
        ("[[0, 0, 0, NaN, 0, 0, 0]]", "", "finite_number", ["body", "configurations", 0, 3], ""),
        (
            "[[0, 0, 0, Infinity, 0, 0, 0]]",
            "",
            "finite_number",
            ["body", "configurations", 0, 3],
            "",
        ),
        (
            "[[0, 0, 0, -Infinity, 0, 0, 0]]",
            "",
            "finite_number",
            ["body", "configurations", 0, 3],
            "",
        ),
        ("[[0, 0, 0, 1e309, 0, 0, 0]]", "", "finite_number", ["body", "configurations", 0, 3], ""),
        ('[[0, 0, "1.0", 0, 0, 0, 0]]', "", "float_type", ["body", "configurations", 0, 2], ""),
        ("[[0, 0, true, 0, 0, 0, 0]]", "", "float_type", ["body", "configurations", 0, 2], ""),
        ("[[0, 0, null, 0, 0, 0, 0]]", "", "float_type", ["body", "configurations", 0, 2], ""),
        ("[[0, 0, 0, 0, 0, 0, 4.0]]", "", "invalid_input", ["body", "configurations"], "[0][6]"),
        ("[[0, 0, 0, 0, 0, 0, 1e7]]", "", "invalid_input", ["body", "configurations"], "limits"),
        (f"[[{ZERO}]]", ', "batch": 3', "extra_forbidden", ["body", "batch"], ""),
        (f"[[{ZERO}]]", ', "threshold": NaN', "finite_number", ["body", "threshold"], ""),
    ],
    ids=lambda value: str(value)[:24],
)
def test_bad_json_configurations_are_422_naming_the_item(
    server: ServiceProcess,
    tiny_model: TinyModel,
    rows: str,
    extra: str,
    error_type: str | None,
    loc: list[Any] | None,
    says: str | None,
) -> None:
    response = post(server, "/predict", predict_body(tiny_model.model_id, rows, extra), JSON)
    if error_type is None:  # the control row: the same request shape, valid, answers 200
        assert response.status == 200, response.body
        return
    first = errors_of(response)[0]
    assert (first["type"], first["loc"]) == (error_type, loc), first
    assert says is not None and says in first["msg"]


def test_batch_caps_are_422_both_ways(server: ServiceProcess, tiny_model: TinyModel) -> None:
    at_cap = predict_body(tiny_model.model_id, json.dumps([[0.0] * 7] * MAX_BATCH))
    assert post(server, "/predict", at_cap, JSON).status == 200
    over = predict_body(tiny_model.model_id, json.dumps([[0.0] * 7] * (MAX_BATCH + 1)))
    assert errors_of(post(server, "/predict", over, JSON))[0]["type"] == "too_long"
    array = npy(np.zeros((MAX_BATCH + 1, 7)))
    query = f"/predict?model_id={tiny_model.model_id}"
    assert errors_of(post(server, query, array, NPY))[0]["type"] == "too_long"


def npy_header_only(shape: tuple[int, ...], dtype: str = "<f8") -> bytes:
    """A valid .npy header announcing `shape`, followed by 64 bytes of data."""
    buffer = io.BytesIO()
    header = {"descr": dtype, "fortran_order": False, "shape": shape}
    npy_format.write_array_header_1_0(buffer, header)
    return buffer.getvalue() + b"\0" * 64


@pytest.mark.parametrize(
    ("payload", "says"),
    [
        (b"definitely not npy", "not a .npy array"),
        (npy(np.zeros((3, 7)))[:-20], "not a .npy array"),  # truncated data
        (npy(np.zeros((2, 3, 7))), "shape (n, dof)"),
        (npy(np.zeros((0, 7))), "shape (n, dof)"),
        (npy(np.zeros((2, 5))), "(n, 7)"),
        (npy(np.zeros((2, 7), dtype=np.int64)), "float32 or float64"),
        (npy(np.zeros((2, 7), dtype=np.float16)), "float32 or float64"),
        (npy(np.zeros((2, 7), dtype=np.complex128)), "float32 or float64"),
        (npy(np.full((2, 7), np.inf)), "not a finite number"),
        pytest.param(npy_header_only((10**13, 7)), "announces shape", id="header-claims-509-TiB"),
    ],
    ids=lambda value: value[:24].hex() if isinstance(value, bytes) else str(value)[:24],
)
def test_garbage_and_wrong_shape_npy_are_422(
    server: ServiceProcess, tiny_model: TinyModel, payload: bytes, says: str
) -> None:
    response = post(server, f"/predict?model_id={tiny_model.model_id}", payload, NPY)
    assert says in errors_of(response)[0]["msg"]


def test_pickled_npy_is_refused_without_running_it(
    server: ServiceProcess, tiny_model: TinyModel, tmp_path: Path
) -> None:
    marker = tmp_path / "pickle-ran"
    payload = npy(np.array([Unpickled(marker)], dtype=object))
    response = post(server, f"/predict?model_id={tiny_model.model_id}", payload, NPY)
    assert "pickle" in errors_of(response)[0]["msg"]
    assert not marker.exists()


@pytest.mark.parametrize("path", ["/predict", "/scenes"])
@pytest.mark.parametrize(
    ("payload", "says"),
    [
        (b'{"model_id": ', "eof while parsing"),
        (b'{"scene": "\xff\xfe"}', "invalid unicode"),
        (b"[" * 10_000 + b"]" * 10_000, "recursion"),
        (b'{"a": ' * 10_000 + b"1" + b"}" * 10_000, "recursion"),
        (b'{"dataset": {"train": ' + b"9" * 5000 + b"}}", "number out of range"),
    ],
    ids=["truncated", "invalid-utf8", "deep-array", "deep-object", "5000-digit-int"],
)
def test_unparseable_json_is_422_json_invalid(
    server: ServiceProcess, path: str, payload: bytes, says: str
) -> None:
    auth = b"X-API-Key: " + API_KEY.encode()
    first = errors_of(post(server, path, payload, JSON, auth))[0]
    assert first["loc"][0] == "body"
    if first["type"] != "json_invalid":  # valid JSON that is not an object, e.g. a 5000-digit
        assert path == "/predict"  # int pydantic parses: still a clear 422 on the body
    elif path == "/scenes":
        assert says.lower() in first["msg"].lower(), first


@pytest.mark.parametrize("path", ["/predict", "/scenes"])
@pytest.mark.parametrize(
    "content_type",
    [b"text/plain", b"application/x-www-form-urlencoded", b"multipart/form-data; boundary=x", b""],
)
def test_wrong_content_type_is_415_naming_the_accepted_types(
    server: ServiceProcess, tiny_model: TinyModel, path: str, content_type: bytes
) -> None:
    body = tiny_request().model_dump_json().encode() if path == "/scenes" else b"{}"
    headers = [b"X-API-Key: " + API_KEY.encode()]
    if content_type:
        headers.append(b"Content-Type: " + content_type)
    detail = sentence_of(post(server, path, body, *headers), 415)
    assert "application/json" in detail


@pytest.mark.parametrize("chunk", [False, True], ids=["content-length", "chunked"])
@pytest.mark.parametrize("path", ["/predict", "/scenes"])
def test_bodies_over_one_mib_are_413_before_any_parsing(
    server: ServiceProcess, path: str, chunk: bool
) -> None:
    """Garbage that would be a 422 if parsed: a 413 proves the limit comes first, counted on
    received bytes when no Content-Length is declared."""
    auth = b"X-API-Key: " + API_KEY.encode()
    over = post(server, path, b"x" * (MiB + 1), JSON, auth, chunk=chunk, early_answer_s=1.0)
    assert "exceeds 1048576 bytes" in sentence_of(over, 413)
    at_limit = post(server, path, b"x" * MiB, JSON, auth, chunk=chunk)
    assert errors_of(at_limit)[0]["type"] == "json_invalid"


def scene_body(scene: dict[str, Any], **changes: Any) -> bytes:
    body = tiny_request().model_dump(mode="json") | changes
    body["scene"] = scene
    return json.dumps(body).encode()


def explicit_scene(**robot: Any) -> dict[str, Any]:
    return {"robots": [{"urdf": "kuka_iiwa/model.urdf", **robot}], "obstacles": []}


@pytest.mark.parametrize(
    "urdf",
    [
        "../../../../etc/passwd",
        "/etc/passwd",
        "kuka_iiwa/../../../../../etc/hosts.urdf",
        "/usr/share/x.urdf",
        "kuka_iiwa/model.sdf",
        "no/such/robot.urdf",
        "kuka_iiwa/model.urdf\x00.txt",
    ],
)
@pytest.mark.parametrize("where", ["explicit", "generate"])
def test_urdfs_only_from_pybullet_data(server: ServiceProcess, urdf: str, where: str) -> None:
    scene = explicit_scene(urdf=urdf) if where == "explicit" else {"generate": {"urdf": urdf}}
    body = scene_body(scene)
    detail = errors_of(post(server, "/scenes", body, JSON, b"X-API-Key: " + API_KEY.encode()))
    about_urdf = [item for item in detail if item["loc"][-1] == "urdf"]
    assert about_urdf, detail
    assert "pybullet_data" in about_urdf[0]["msg"]
    assert "root:" not in json.dumps(detail)  # nothing was read from the file


@pytest.mark.parametrize(
    ("scene", "changes", "error_type", "loc_end"),
    [
        (explicit_scene(base_position=[float("nan"), 0, 0]), {}, "finite_number", 0),
        (explicit_scene(base_position=[1e309, 0, 0]), {}, "finite_number", 0),
        (explicit_scene(base_position=["1.0", 0, 0]), {}, "float_type", 0),
        (explicit_scene(base_position=[0, 0]), {}, "missing", 2),
        (explicit_scene(colour="red"), {}, "extra_forbidden", "colour"),
        ({"generate": {"robots": 3, "seed": -1}}, {}, "greater_than_equal", "seed"),
        ({"generate": {"robots": 0}}, {}, "greater_than_equal", "robots"),
        ({"generate": {"robots": 1}}, {"extra": 1}, "extra_forbidden", "extra"),
        (
            {"generate": {"robots": 1}},
            {"dataset": {"train": 1_000_000, "test": 100_000}},
            "too_large",
            "dataset",
        ),
    ],
    ids=[
        "nan",
        "1e309",
        "string",
        "short-vector",
        "extra-robot-field",
        "negative-seed",
        "no-robots",
        "extra-top-field",
        "too-many-samples",
    ],  # fmt: skip
)
def test_bad_training_requests_are_422_naming_the_field(
    server: ServiceProcess,
    scene: dict[str, Any],
    changes: dict[str, Any],
    error_type: str,
    loc_end: str | int,
) -> None:
    text = scene_body(scene, **changes).replace(b"Infinity", b"1e309")  # json.dumps(1e309)
    detail = errors_of(post(server, "/scenes", text, JSON, b"X-API-Key: " + API_KEY.encode()))
    assert any(item["type"] == error_type and item["loc"][-1] == loc_end for item in detail), detail


IMPOSSIBLE_SCENE = """
import time
from deepcollide_core.errors import InvalidInput
from deepcollide_core.scene import GenerateSpec, generate_scene
started = time.perf_counter()
try:
    generate_scene(GenerateSpec(robots=6, obstacles=0, arrangement="far"))
except InvalidInput:
    print(time.perf_counter() - started)
"""


def test_an_impossible_generated_scene_is_refused_fast() -> None:
    """`POST /scenes` generates the scene in the request: it must fail fast (well under a
    second on an idle machine), not pin a thread for the 40 s it once took. Run in a
    subprocess, so a regression costs 30 s at most."""
    done = subprocess.run(
        [sys.executable, "-c", IMPOSSIBLE_SCENE],
        cwd=REPO_ROOT, capture_output=True, text=True, timeout=30, check=True,
    )  # fmt: skip
    assert float(done.stdout) < 5.0


@pytest.mark.parametrize(
    ("path", "statuses"),
    [
        (f"/models/{UNKNOWN_MODEL}", {404}),
        (f"/models/{UNKNOWN_MODEL}/metrics", {404}),
        ("/scenes/s-0000000000000000", {404}),
        ("/jobs/00000000-0000-0000-0000-000000000000", {404}),
        ("/models/not-an-id", {422}),
        ("/models/..%2F..%2F..%2Fetc%2Fpasswd", {404, 422}),
        ("/models/%2e%2e", {404, 422}),
        ("/scenes/..%2Fscenes%2Fs-0000000000000000", {404, 422}),
        ("/scenes/s-0000000000000000%00", {422}),
        ("/jobs/..%2F..%2Fetc", {404, 422}),
        ("/jobs/abc:dependents", {422}),
        ("/jobs/" + "a" * 129, {422}),
        ("/scenes/s-0000000000000000/image?width=99999", {422}),
        ("/scenes/s-0000000000000000/image?width=nan", {422}),
    ],
)
def test_ids_are_checked_before_use(server: ServiceProcess, path: str, statuses: set[int]) -> None:
    response = get(server, path)
    assert response.status in statuses, (response.status, response.body)
    assert "detail" in json.loads(response.body)


def test_unknown_and_unsafe_model_ids_in_predict(server: ServiceProcess) -> None:
    unknown = post(server, "/predict", predict_body(UNKNOWN_MODEL, f"[[{ZERO}]]"), JSON)
    assert UNKNOWN_MODEL in sentence_of(unknown, 404)
    unsafe = post(server, "/predict", predict_body("../../etc/passwd", f"[[{ZERO}]]"), JSON)
    assert unsafe.status == 422
    binary = post(server, "/predict?model_id=..%2F..%2Fx", npy(np.zeros((1, 7))), NPY)
    assert binary.status == 422


# Authentication -----------------------------------------------------------------------


@pytest.mark.parametrize(
    "key_header",
    [b"", b"X-API-Key: wrong", b"X-API-Key: " + API_KEY.encode() + b"x", b"X-API-Key: "],
    ids=["missing", "wrong", "longer", "empty"],
)
def test_mutating_endpoints_answer_401_without_the_key(
    server: ServiceProcess, tiny_model: TinyModel, key_header: bytes
) -> None:
    headers = [key_header] if key_header else []
    created = post(server, "/scenes", tiny_request(seed=5).model_dump_json().encode(), JSON,
                   *headers)  # fmt: skip
    assert "X-API-Key" in sentence_of(created, 401)
    assert created.headers["www-authenticate"] == "APIKey"
    deleted = get(server, f"/models/{tiny_model.model_id}", *headers, method=b"DELETE")
    assert deleted.status == 401
    assert get(server, f"/models/{tiny_model.model_id}").status == 200  # still there


def test_the_right_key_passes_and_reads_stay_open(
    server: ServiceProcess, tiny_model: TinyModel
) -> None:
    key = b"x-api-key: " + API_KEY.encode()  # header names are case-insensitive
    invalid = post(server, "/scenes", b'{"scene": {}}', JSON, key)
    assert invalid.status == 422  # got past the key check, stopped by validation
    assert get(server, f"/models/{UNKNOWN_MODEL}", key, method=b"DELETE").status == 404
    for path in ("/models", f"/models/{tiny_model.model_id}", "/healthz", "/readyz", "/metrics"):
        assert get(server, path).status == 200, path


def test_no_answer_or_log_line_contains_the_key(server: ServiceProcess) -> None:
    """After every request above (right, wrong and near-miss keys), the server's own output —
    uvicorn's access log and our loggers at INFO — holds no trace of the key."""
    body = b'{"scene": {}}'
    for key in (API_KEY, API_KEY[:-1], API_KEY + "0"):
        answer = post(server, "/scenes", body, JSON, b"X-API-Key: " + key.encode())
        assert answer.status in (401, 422)
        assert key.encode() not in answer.body
    log = server.log()
    assert "POST /scenes" in log  # the log is being written
    assert API_KEY not in log
