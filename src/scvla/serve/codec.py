"""Wire format: one msgpack document per websocket frame, numpy arrays as openpi's `msgpack_numpy` writes them.

An array travels as the map {b"__ndarray__": True, b"data": raw bytes, b"dtype": dtype.str, b"shape": shape},
a numpy scalar as {b"__npgeneric__": True, b"data": item, b"dtype": dtype.str}, so the unmodified
`openpi-client` reads our frames and we read its. Only numeric and boolean dtypes cross the wire: object,
void, complex and string dtypes are refused both ways (an object array is how pickle sneaks in), and
msgpack extension types are refused on decode. Nothing here imports or calls pickle.
"""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np

WIRE_DTYPE_KINDS = "biuf"  # bool, signed / unsigned int, float


class WireError(ValueError):
    """A frame that cannot be decoded (or a value that cannot be encoded); the message names the problem."""


def _wire_dtype(dtype: np.dtype) -> np.dtype:
    if dtype.kind not in WIRE_DTYPE_KINDS or dtype.fields is not None or dtype.subdtype is not None:
        raise WireError(f"dtype {dtype.str!r} is not allowed on the wire: use a bool, int or float dtype")
    return dtype


def _encode(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        dt = _wire_dtype(obj.dtype)
        return {b"__ndarray__": True, b"data": np.ascontiguousarray(obj).tobytes(), b"dtype": dt.str,
                b"shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        dt = _wire_dtype(obj.dtype)
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": dt.str}
    raise WireError(f"cannot encode a {type(obj).__name__}: send numpy arrays, numbers, strings, lists and dicts")


def _decode_map(obj: dict) -> Any:
    if b"__ndarray__" in obj:
        try:
            dtype, data, shape = np.dtype(obj[b"dtype"]), obj[b"data"], tuple(int(s) for s in obj[b"shape"])
        except (KeyError, TypeError, ValueError) as e:
            raise WireError(f"malformed ndarray ({type(e).__name__}: {e})") from None
        _wire_dtype(dtype)
        if not isinstance(data, bytes) or any(s < 0 for s in shape):
            raise WireError("malformed ndarray: data must be bytes and the shape non-negative")
        if int(np.prod(shape, dtype=np.int64)) * dtype.itemsize != len(data):
            raise WireError(f"malformed ndarray: {len(data)} bytes do not hold shape {list(shape)} of {dtype.str}")
        return np.frombuffer(data, dtype=dtype).reshape(shape)  # read-only view of the frame's bytes
    if b"__npgeneric__" in obj:
        try:
            dtype = _wire_dtype(np.dtype(obj[b"dtype"]))
            return dtype.type(obj[b"data"])
        except (KeyError, TypeError, ValueError) as e:
            raise WireError(f"malformed numpy scalar ({type(e).__name__}: {e})") from None
    return obj


def _refuse_ext(code: int, data: bytes) -> Any:
    raise WireError(f"msgpack extension type {code} is not accepted")


def packb(obj: Any) -> bytes:
    """Encode a message (dicts, lists, numbers, strings, numpy arrays and scalars) as one msgpack frame."""
    try:
        return msgpack.packb(obj, default=_encode)
    except WireError:
        raise
    except (TypeError, ValueError, OverflowError) as e:
        raise WireError(f"cannot encode the message: {e}") from None


def unpackb(frame: bytes) -> Any:
    """Decode one frame; any problem is a `WireError` naming it (never a crash, never code execution)."""
    if not isinstance(frame, (bytes, bytearray, memoryview)):
        raise WireError("expected a binary msgpack frame, got a text frame")
    try:
        return msgpack.unpackb(frame, object_hook=_decode_map, ext_hook=_refuse_ext, raw=False)
    except WireError:
        raise
    except Exception as e:  # msgpack raises several unrelated types (ExtraData, FormatError, StackError, ...)
        raise WireError(f"malformed msgpack frame ({type(e).__name__}: {e})") from None
