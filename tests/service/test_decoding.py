"""`.npy` bodies: the fast header reader and numpy's own reader see the same array, and
anything the fast one does not recognise still goes through numpy's checks."""

from __future__ import annotations

import io

import numpy as np
import pytest
from fastapi.exceptions import RequestValidationError

from service.decoding import _npy_array, _plain_header, load_npy


def saved(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, array, allow_pickle=False)
    return buffer.getvalue()


@pytest.mark.parametrize(
    "array",
    [
        np.random.default_rng(0).uniform(-1, 1, (1, 21)),
        np.arange(3, dtype=np.float32),
        np.arange(24, dtype=np.int64).reshape(2, 3, 4),
        np.float64(2.5).reshape(()),
        np.asfortranarray(np.arange(12.0).reshape(3, 4)),
        np.zeros((0, 21)),
        np.arange(210, dtype=">f8").reshape(5, 2, 21),
    ],
    ids=["batch-1", "1-d", "int", "scalar", "fortran", "empty", "big-endian"],
)
def test_the_fast_header_reads_what_numpy_writes(array: np.ndarray) -> None:
    body = saved(array)
    plain = _plain_header(body)
    assert plain is not None
    shape, fortran, dtype, offset = plain
    stream = io.BytesIO(body)
    np.lib.format.read_magic(stream)
    assert (shape, fortran, dtype) == np.lib.format.read_array_header_1_0(stream)
    assert offset == stream.tell()
    decoded = _npy_array(body)
    assert decoded.dtype == array.dtype
    np.testing.assert_array_equal(decoded, array)


def test_other_headers_go_to_numpy_and_keep_its_refusals() -> None:
    strings = saved(np.array(["ab", "cd"]))
    assert _plain_header(strings) is None
    assert _npy_array(strings).tolist() == ["ab", "cd"]
    with pytest.raises(RequestValidationError, match="float32 or float64"):
        load_npy(strings, 1, "(n,)")
    lying = saved(np.zeros((2, 21))).replace(b"(2, 21)", b"(9, 21)")
    assert _plain_header(lying) is not None
    with pytest.raises(RequestValidationError, match=r"announces shape \(9, 21\)"):
        _npy_array(lying)
    assert _plain_header(b"\x93NUMPY\x01") is None
    with pytest.raises(RequestValidationError, match="not a .npy array"):
        _npy_array(b"\x93NUMPY\x01\x00\xff")
