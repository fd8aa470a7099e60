"""vla-eval's protocol (allenai's vla-evaluation-harness, 0.8.0): the envelope and array codec of each frame.

Every binary websocket frame is one msgpack map ``{type, payload, seq, timestamp}``: `type` one of `hello`,
`observation`, `action`, `episode_start`, `episode_end`, `error`; `payload` a map; `seq` the sender's counter (an
action or error echoes the seq of the message it answers); `timestamp` seconds since the epoch. Protocol version 1.
Arrays are maps with STR keys (openpi's have bytes keys): ``__ndarray__``, ``data``, ``dtype``, ``shape``; an
(H, W, 1|3|4) uint8 image may travel as ``__image__`` with ``format`` raw, png or jpeg (vla-eval's client sends
PNG by default), ``data`` and ``shape``. numpy scalars travel as plain numbers::

    frame = encode_message(MessageType.OBSERVATION, {"images": {"agentview": image}}, seq=3)
    message = decode_message(frame)      # Message(type=..., payload={...}, seq=3, timestamp=...)

Why our own codec rather than vla-eval's (its package fits our pins, and the tests run its real servers): its
client is asynchronous (anyio) and reconnects by itself inside a send, opening a new server session in the middle
of an episode, where our harness must see the fault and run the episode again; its decoder reads a frame of any
size (websockets' `max_size=None`), hands any bytes to PIL without checking the declared shape, and keeps the image
format in a module-level global. Here, as in `openpi_wire`: only bool, integer and float arrays travel, an array's
bytes must match its dtype and shape, an image must decode to exactly the shape it declares and is no larger than
`MAX_IMAGE_PIXELS`, msgpack extension types are refused, a frame over `max_bytes` is refused before it is parsed,
and nothing is ever unpickled. Every refusal is a `WireError` saying what was wrong.
"""

from __future__ import annotations

import enum
import io
import math
import time
import warnings
from dataclasses import dataclass
from typing import Any

import msgpack
import numpy as np

from tlcbench.policies.remote.openpi_wire import DEFAULT_MAX_BYTES, MAX_DIMS, NUMERIC_KINDS, WireError, numeric_dtype

__all__ = [
    "IMAGE_FORMATS",
    "MAX_IMAGE_PIXELS",
    "PROTOCOL_VERSION",
    "Message",
    "MessageType",
    "NotAnEnvelopeError",
    "decode_message",
    "encode_message",
]

PROTOCOL_VERSION = 1
IMAGE_FORMATS = ("raw", "png", "jpeg")
# 4096 x 4096: far beyond any camera a policy reads, and a bound on what a compressed image may expand to.
MAX_IMAGE_PIXELS = 4096 * 4096
ENVELOPE = ("type", "payload", "seq", "timestamp")

_ARRAY = "__ndarray__"
_IMAGE = "__image__"
_PIL_FORMATS = {"png": "PNG", "jpeg": "JPEG"}
_PIL_MODES = {1: "L", 3: "RGB", 4: "RGBA"}  # channels of an (H, W, C) uint8 image -> PIL's mode


class MessageType(enum.StrEnum):
    HELLO = "hello"
    OBSERVATION = "observation"
    ACTION = "action"
    EPISODE_START = "episode_start"
    EPISODE_END = "episode_end"
    ERROR = "error"


class NotAnEnvelopeError(WireError):
    """A msgpack map without vla-eval's envelope: e.g. the metadata an openpi server sends first."""


@dataclass(frozen=True)
class Message:
    """One frame of the protocol."""

    type: MessageType
    payload: dict[str, Any]
    seq: int
    timestamp: float


# -- Encoding --


def _is_image(array: np.ndarray) -> bool:
    return array.ndim == 3 and array.dtype == np.uint8 and array.shape[2] in _PIL_MODES


def _encode_image(image: np.ndarray, image_format: str) -> dict[str, Any]:
    from PIL import Image

    buffer = io.BytesIO()
    pixels = image[:, :, 0] if image.shape[2] == 1 else image  # PIL's mode L is 2-D
    options = {"quality": 95} if image_format == "jpeg" else {}  # vla-eval's JPEG quality; PNG at PIL's defaults
    Image.fromarray(np.ascontiguousarray(pixels)).save(buffer, format=_PIL_FORMATS[image_format], **options)
    return {_IMAGE: True, "format": image_format, "data": buffer.getvalue(), "shape": list(image.shape)}


def _encoder(image_format: str) -> Any:
    """msgpack's `default`: numeric arrays (images compressed as `image_format`) and numpy scalars."""

    def encode(obj: Any) -> Any:
        if isinstance(obj, np.ndarray):
            if obj.dtype.kind not in NUMERIC_KINDS:
                raise WireError(f"cannot send a {obj.dtype} array: only bool, integer and float arrays travel")
            if image_format != "raw" and _is_image(obj):
                return _encode_image(obj, image_format)
            return {_ARRAY: True, "data": obj.tobytes(), "dtype": obj.dtype.str, "shape": list(obj.shape)}
        if isinstance(obj, np.generic) and obj.dtype.kind in NUMERIC_KINDS:
            return obj.item()  # as vla-eval: a plain number
        raise WireError(f"cannot send a {type(obj).__name__}: not a msgpack type or a numeric numpy array")

    return encode


def encode_message(
    msg_type: MessageType,
    payload: dict[str, Any],
    seq: int,
    *,
    timestamp: float | None = None,
    image_format: str = "png",
) -> bytes:
    """One frame: the envelope around `payload` (maps, lists, str, bytes, numbers, numeric numpy arrays)."""
    if image_format not in IMAGE_FORMATS:
        raise ValueError(f"image format must be one of {', '.join(IMAGE_FORMATS)}, got {image_format!r}")
    envelope = {
        "type": MessageType(msg_type).value,
        "payload": payload,
        "seq": seq,
        "timestamp": time.time() if timestamp is None else timestamp,
    }
    try:
        packed: bytes = msgpack.packb(envelope, default=_encoder(image_format), use_bin_type=True)
    except WireError:
        raise
    except (TypeError, ValueError, OverflowError) as exc:
        raise WireError(f"cannot encode the message: {exc}") from exc
    return packed


# -- Decoding --


def _shape(value: Any, where: str) -> tuple[int, ...]:
    if not isinstance(value, list | tuple) or len(value) > MAX_DIMS:
        raise WireError(f"{where}: shape must be a list of at most {MAX_DIMS} sizes, got {value!r}")
    if not all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in value):
        raise WireError(f"{where}: shape must hold non-negative integers, got {list(value)!r}")
    return tuple(value)


def _bytes(value: Any, where: str) -> bytes:
    if not isinstance(value, bytes):
        raise WireError(f"{where}: data must be bytes, got {type(value).__name__}")
    return value


def _decode_array(obj: dict[str, Any]) -> np.ndarray:
    dtype = numeric_dtype(obj.get("dtype"), "array")
    shape, data = _shape(obj.get("shape"), "array"), _bytes(obj.get("data"), "array")
    expected = math.prod(shape) * dtype.itemsize
    if expected != len(data):
        raise WireError(f"array: {len(data)} bytes of data for shape {shape} of {dtype.str} ({expected})")
    # A copy: the frame's buffer is read-only and would stay alive as long as the array does.
    return np.frombuffer(data, dtype=dtype).reshape(shape).copy()


def _decode_image(obj: dict[str, Any]) -> np.ndarray:
    image_format, shape = obj.get("format"), _shape(obj.get("shape"), "image")
    if image_format not in IMAGE_FORMATS:
        raise WireError(f"image: format must be one of {', '.join(IMAGE_FORMATS)}, got {image_format!r}")
    if len(shape) != 3 or shape[2] not in _PIL_MODES:
        raise WireError(f"image: shape must be (H, W, 1|3|4), got {shape}")
    if shape[0] * shape[1] > MAX_IMAGE_PIXELS:
        raise WireError(f"image: {shape[0]}x{shape[1]} pixels is over the limit of {MAX_IMAGE_PIXELS:,}")
    if image_format == "raw":
        if numeric_dtype(obj.get("dtype"), "image") != np.uint8:
            raise WireError(f"image: a raw image must be uint8, got {obj.get('dtype')!r}")
        return _decode_array({**obj, "dtype": "|u1"})
    from PIL import Image, UnidentifiedImageError

    data = _bytes(obj.get("data"), "image")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            picture = Image.open(io.BytesIO(data), formats=[_PIL_FORMATS[image_format]])
            # The header's size and mode, checked before a single pixel is decoded.
            if picture.size != (shape[1], shape[0]) or picture.mode != _PIL_MODES[shape[2]]:
                raise WireError(
                    f"image: the {image_format} holds {picture.size[0]}x{picture.size[1]} {picture.mode}, "
                    f"its shape says {shape}"
                )
            pixels = np.asarray(picture)
    except WireError:
        raise
    except (UnidentifiedImageError, OSError, ValueError, Image.DecompressionBombWarning) as exc:
        raise WireError(f"image: not a readable {image_format}: {type(exc).__name__}: {exc}") from exc
    return pixels.reshape(shape).copy()


def _decode_map(obj: dict[Any, Any]) -> Any:
    """msgpack's `object_hook`: array and image maps become numpy; other maps stay as they are."""
    if _IMAGE in obj:
        return _decode_image(obj)
    if _ARRAY in obj:
        return _decode_array(obj)
    return obj


def _refuse_extension(code: int, data: bytes) -> Any:
    raise WireError(f"msgpack extension type {code} refused (the protocol has none)")


def decode_message(frame: bytes, max_bytes: int = DEFAULT_MAX_BYTES) -> Message:
    """The message of one binary frame; WireError for an oversized, malformed or refused one (NotAnEnvelopeError
    for a msgpack map that lacks the envelope)."""
    if not isinstance(frame, bytes | bytearray | memoryview):
        raise WireError(f"expected a binary frame, got {type(frame).__name__}")
    if len(frame) > max_bytes:
        raise WireError(f"message of {len(frame):,} bytes is over the limit of {max_bytes:,}")
    try:
        raw = msgpack.unpackb(frame, object_hook=_decode_map, ext_hook=_refuse_extension, raw=False)
    except WireError:
        raise
    except (msgpack.UnpackException, ValueError, TypeError) as exc:  # truncated, extra bytes, bad UTF-8, ...
        raise WireError(f"not a msgpack message: {type(exc).__name__}: {exc}") from exc
    if not isinstance(raw, dict) or any(key not in raw for key in ENVELOPE):
        keys = sorted(map(repr, raw)) if isinstance(raw, dict) else []
        shown = f"a map with keys {', '.join(keys) or 'none'}" if isinstance(raw, dict) else type(raw).__name__
        raise NotAnEnvelopeError(f"{shown}, not vla-eval's envelope ({', '.join(ENVELOPE)})")
    try:
        msg_type = MessageType(raw["type"])
    except ValueError:
        raise WireError(f"unknown message type {raw['type']!r}") from None
    payload, seq, timestamp = raw["payload"], raw["seq"], raw["timestamp"]
    if not isinstance(payload, dict):
        raise WireError(f"the payload of a {msg_type.value} message is a {type(payload).__name__}, not a map")
    if not isinstance(seq, int) or isinstance(seq, bool):
        raise WireError(f"seq must be an integer, got {seq!r}")
    if not isinstance(timestamp, int | float) or isinstance(timestamp, bool):
        raise WireError(f"timestamp must be a number, got {timestamp!r}")
    return Message(msg_type, payload, seq, float(timestamp))
