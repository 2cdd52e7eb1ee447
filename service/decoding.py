"""Request decoding every route shares: the media type, `.npy` bytes (never unpickled, sized
before numpy allocates them) and pydantic errors located in the request part they came from."""

from __future__ import annotations

import io
import re
from collections.abc import Sequence
from typing import Any

import numpy as np
from fastapi import Request
from fastapi.exceptions import RequestValidationError
from pydantic import ValidationError

from service.errors import input_error

NPY_MEDIA_TYPE = "application/x-npy"
JSON_MEDIA_TYPE = "application/json"


def media_type(request: Request) -> str:
    """The request's Content-Type without parameters, lower case."""
    return request.headers.get("content-type", "").split(";")[0].strip().lower()


def located(exc: ValidationError, where: str) -> Exception:
    """pydantic's errors with the request part (`body`/`query`) prefixed to each `loc`."""
    return RequestValidationError(
        [{**error, "loc": (where, *error["loc"])} for error in exc.errors(include_input=False)]
    )


_PLAIN_HEADER = re.compile(
    rb"\{'descr': '([<>|=][fiu][1248])', 'fortran_order': (False|True), "
    rb"'shape': \((|\d+,|\d+(?:, \d+)+)\), \} *\n"
)
"""The header numpy writes for a plain numeric array, byte for byte: what clients send."""


def _plain_header(body: bytes) -> tuple[tuple[int, ...], bool, np.dtype[Any], int] | None:
    """(shape, fortran order, dtype, data offset) of a version 1.0 `.npy` header in numpy's
    own layout for a plain numeric dtype, read without `ast.literal_eval` (a third of a
    batch-1 request's decoding); None for anything else, which numpy's reader then reads."""
    if body[:8] != b"\x93NUMPY\x01\x00" or len(body) < 10:
        return None
    offset = 10 + int.from_bytes(body[8:10], "little")
    match = _PLAIN_HEADER.fullmatch(body, 10, offset)
    if match is None:
        return None
    descr, fortran, dims = match.groups()
    shape = tuple(int(d) for d in dims.replace(b" ", b"").split(b",") if d)
    return shape, fortran == b"True", np.dtype(descr.decode()), offset


def _npy_array(body: bytes) -> np.ndarray:
    """The array that `.npy` bytes hold, a read-only view of them: the header is read once and
    checked against the data that follows before anything is allocated (a 60-byte header can
    claim terabytes: a MemoryError, i.e. a 500), and object arrays are refused, never
    unpickled."""
    plain = _plain_header(body)
    if plain is not None:
        shape, fortran_order, dtype, offset = plain
    else:
        stream = io.BytesIO(body)
        try:
            version = np.lib.format.read_magic(stream)
            read_header = (
                np.lib.format.read_array_header_1_0
                if version == (1, 0)
                else np.lib.format.read_array_header_2_0
            )
            shape, fortran_order, dtype = read_header(stream)
        except (ValueError, OSError, EOFError, SyntaxError) as exc:
            raise input_error(["body"], f"body is not a .npy array: {exc}") from None
        offset = stream.tell()
    if dtype.hasobject:
        raise input_error(["body"], "body is a pickled object array; pickles are never loaded")
    count = int(np.prod(shape, dtype=np.float64))
    announced = count * dtype.itemsize
    if announced != len(body) - offset:
        raise input_error(
            ["body"],
            f"body is not a .npy array: its header announces shape {shape} ({announced} bytes) "
            f"but {len(body) - offset} bytes of data follow",
        )
    data = np.frombuffer(body, dtype=dtype, count=count, offset=offset)
    return data.reshape(shape[::-1]).T if fortran_order else data.reshape(shape)


def load_npy(
    body: bytes,
    ndim: int,
    shape: str,
    loc: Sequence[str | int] = ("body",),
    kinds: str = "f",
) -> np.ndarray:
    """An array of `ndim` dimensions (the first non-empty) from `.npy` bytes, of a numpy
    dtype kind in `kinds` (`"f"`: float32/float64 only); a 422 at `loc` naming the expected
    `shape` otherwise. Never unpickles; read-only (a view of `body`, not a copy)."""
    where = list(loc)
    try:
        array = _npy_array(body)
    except RequestValidationError as exc:
        raise RequestValidationError([{**e, "loc": tuple(where)} for e in exc.errors()]) from None
    floats = array.dtype.kind == "f" and array.itemsize in (4, 8)
    if array.dtype.kind not in kinds or (kinds == "f" and not floats):
        wanted = "float32 or float64" if kinds == "f" else "numbers"
        raise input_error(where, f"array dtype must be {wanted}, got {array.dtype}")
    if array.ndim != ndim or len(array) == 0:
        raise input_error(where, f"array must have shape {shape}, non-empty, got {array.shape}")
    return array
