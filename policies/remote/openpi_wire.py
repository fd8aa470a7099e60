"""openpi's array codec over msgpack: what travels in each binary websocket frame of openpi's policy server.

openpi's servers (pi0, pi0-FAST, pi0.5 and the evaluators built on them) exchange msgpack maps whose numpy arrays
are maps with bytes keys: ``__ndarray__`` (true), ``data`` (the raw bytes, C order), ``dtype`` (numpy's
``dtype.str``, e.g. ``<f4``) and ``shape``; a numpy scalar is ``__npgeneric__`` (true), ``data`` (the plain value)
and ``dtype``. One codec serves our client and any server of ours, so both sides agree by construction::

    payload = encode({"observation/state": np.zeros(8, np.float32), "prompt": "pick up the bowl"})
    decode(payload)["observation/state"].dtype  # float32

Why it is stricter than openpi's own: a reply is input from another machine. Only numeric arrays (bool, signed and
unsigned integers, floats) are encoded or decoded: object arrays would need pickle (the reason openpi does not use
lebedov's msgpack-numpy), and void, complex, string or datetime arrays are nothing a policy exchanges. A decoded
array's bytes must match its dtype and shape exactly, msgpack extension types are refused, and a frame larger than
`max_bytes` is refused before it is parsed. Every refusal is a `WireError` that says what was wrong.
"""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np

__all__ = ["DEFAULT_MAX_BYTES", "MAX_DIMS", "NUMERIC_KINDS", "WireError", "decode", "encode", "numeric_dtype"]

# numpy dtype kinds that may travel: bool, signed int, unsigned int, float.
NUMERIC_KINDS = frozenset("biuf")
# Replies are action chunks (a 50 x 7 float chunk is 1.4 KB) and metadata: 16 MiB leaves room for any of them.
DEFAULT_MAX_BYTES = 16 * 2**20
# A dimension count beyond this is no observation or action: refuse it before allocating anything.
MAX_DIMS = 32

_ARRAY = b"__ndarray__"
_SCALAR = b"__npgeneric__"


class WireError(ValueError):
    """A message that does not follow the wire (or that our side refuses to send or read)."""


def numeric_dtype(value: Any, where: str) -> np.dtype[Any]:
    """The dtype named by `value` (a numpy `dtype.str`), if it is numeric."""
    if isinstance(value, bytes):
        value = value.decode("ascii", errors="replace")
    if not isinstance(value, str):
        raise WireError(f"{where}: dtype must be a string such as '<f4', got {type(value).__name__}")
    try:
        dtype = np.dtype(value)
    except (TypeError, ValueError) as exc:
        raise WireError(f"{where}: unknown dtype {value!r}") from exc
    if dtype.kind not in NUMERIC_KINDS or dtype.fields is not None or dtype.subdtype is not None:
        raise WireError(f"{where}: dtype {value!r} refused (only bool, integer and float arrays travel)")
    return dtype


# -- Encoding --


def _encode_numpy(obj: Any) -> Any:
    """msgpack's `default`: numpy arrays and scalars as openpi's maps; anything else msgpack can't pack is refused."""
    if isinstance(obj, np.ndarray | np.generic):
        if obj.dtype.kind not in NUMERIC_KINDS:
            raise WireError(f"cannot send a {obj.dtype} array: only bool, integer and float arrays travel")
        if isinstance(obj, np.ndarray):
            return {_ARRAY: True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": list(obj.shape)}
        return {_SCALAR: True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise WireError(f"cannot send a {type(obj).__name__}: not a msgpack type or a numeric numpy array")


def encode(message: Any) -> bytes:
    """One frame: `message` (dicts, lists, str, bytes, numbers, numeric numpy arrays and scalars) as msgpack."""
    try:
        packed: bytes = msgpack.packb(message, default=_encode_numpy, use_bin_type=True)
    except WireError:
        raise
    except (TypeError, ValueError, OverflowError) as exc:
        raise WireError(f"cannot encode the message: {exc}") from exc
    return packed


# -- Decoding --


def _decode_array(obj: dict[Any, Any]) -> np.ndarray:
    dtype = numeric_dtype(obj.get(b"dtype"), "array")
    shape, data = obj.get(b"shape"), obj.get(b"data")
    if not isinstance(data, bytes):
        raise WireError(f"array: data must be bytes, got {type(data).__name__}")
    if not isinstance(shape, list | tuple) or len(shape) > MAX_DIMS:
        raise WireError(f"array: shape must be a list of at most {MAX_DIMS} sizes, got {shape!r}")
    if not all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape):
        raise WireError(f"array: shape must hold non-negative integers, got {list(shape)!r}")
    expected = math.prod(shape) * dtype.itemsize
    if expected != len(data):
        raise WireError(f"array: {len(data)} bytes of data for shape {tuple(shape)} of {dtype.str} ({expected})")
    # A copy: the frame's buffer is read-only and would stay alive as long as the array does.
    return np.frombuffer(data, dtype=dtype).reshape(shape).copy()


def _decode_scalar(obj: dict[Any, Any]) -> np.generic:
    dtype = numeric_dtype(obj.get(b"dtype"), "scalar")
    value = obj.get(b"data")
    if not isinstance(value, bool | int | float):
        raise WireError(f"scalar: data must be a number, got {type(value).__name__}")
    try:
        scalar: np.generic = dtype.type(value)
    except (OverflowError, ValueError) as exc:
        raise WireError(f"scalar: {value!r} does not fit {dtype.str}") from exc
    return scalar


def _decode_map(obj: dict[Any, Any]) -> Any:
    """msgpack's `object_hook`: openpi's array and scalar maps become numpy; other maps stay as they are."""
    if _ARRAY in obj:
        return _decode_array(obj)
    if _SCALAR in obj:
        return _decode_scalar(obj)
    return obj


def _refuse_extension(code: int, data: bytes) -> Any:
    raise WireError(f"msgpack extension type {code} refused (the wire has none)")


def decode(payload: bytes, max_bytes: int = DEFAULT_MAX_BYTES) -> Any:
    """The message of one binary frame; WireError for an oversized, malformed or refused one."""
    if not isinstance(payload, bytes | bytearray | memoryview):
        raise WireError(f"expected a binary frame, got {type(payload).__name__}")
    if len(payload) > max_bytes:
        raise WireError(f"message of {len(payload):,} bytes is over the limit of {max_bytes:,}")
    try:
        return msgpack.unpackb(
            payload, object_hook=_decode_map, ext_hook=_refuse_extension, raw=False, strict_map_key=True
        )
    except WireError:
        raise
    except (msgpack.UnpackException, ValueError, TypeError) as exc:  # truncated, extra bytes, bad UTF-8, ...
        raise WireError(f"not a msgpack message: {type(exc).__name__}: {exc}") from exc
