"""openpi's array codec: what goes out comes back bit for bit, in openpi's own layout, and a reply from another
machine can carry nothing but numbers (no pickle, no object arrays, no oversized or inconsistent frames)."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from tlcbench.policies.remote.openpi_wire import WireError, decode, encode

NUMERIC = ["?", "i1", "i2", "i4", "i8", "u1", "u2", "u4", "u8", "f2", "f4", "f8", ">f4", ">i8"]


@pytest.mark.parametrize("dtype", NUMERIC)
def test_numeric_arrays_round_trip_exactly(dtype: str) -> None:
    rng = np.random.default_rng(0)
    array = (rng.normal(size=(3, 4, 2)) * 100).astype(dtype)
    back = decode(encode({"x": array}))["x"]
    assert back.dtype == array.dtype and back.shape == array.shape
    assert back.tobytes() == array.tobytes()


def test_views_empty_and_zero_dim_arrays_keep_their_values() -> None:
    image = np.arange(4 * 5 * 3, dtype=np.uint8).reshape(4, 5, 3)
    message = {"rotated": image[::-1, ::-1], "empty": np.zeros((0, 7), np.float32), "scalar": np.array(2.5)}
    back = decode(encode(message))
    np.testing.assert_array_equal(back["rotated"], image[::-1, ::-1])
    assert back["empty"].shape == (0, 7) and back["scalar"].shape == () and back["scalar"] == 2.5


def test_decoded_arrays_are_writable_copies() -> None:
    back = decode(encode({"a": np.zeros(3)}))["a"]
    back[0] = 1.0  # a read-only view of the frame would raise here
    assert back.flags.owndata or back.base is not None


def test_numpy_scalars_and_plain_values_round_trip() -> None:
    message = {"f": np.float32(1.5), "i": np.int64(-7), "b": np.bool_(True), "nested": [{"s": "text", "n": None}]}
    message |= {"raw": b"\x00\x01", "plain": 3, "float": 0.25}
    back = decode(encode(message))
    assert type(back["f"]) is np.float32 and back["f"] == np.float32(1.5)
    assert type(back["i"]) is np.int64 and back["i"] == -7
    assert type(back["b"]) is np.bool_ and bool(back["b"])
    assert back["nested"] == [{"s": "text", "n": None}] and back["raw"] == b"\x00\x01"
    assert back["plain"] == 3 and back["float"] == 0.25


def test_the_layout_is_openpis_bytes_keys() -> None:
    """openpi's decoder looks for bytes keys: str keys would arrive as a plain map, not an array."""
    message = {"a": np.arange(3, dtype=np.int16), "s": np.float32(2.0), "f": np.float64(2.0)}
    raw = msgpack.unpackb(encode(message), raw=True)
    assert raw[b"a"] == {b"__ndarray__": True, b"data": np.arange(3, dtype=np.int16).tobytes(), b"dtype": b"<i2",
                         b"shape": [3]}  # fmt: skip
    assert raw[b"s"] == {b"__npgeneric__": True, b"data": 2.0, b"dtype": b"<f4"}
    assert raw[b"f"] == 2.0  # numpy's float64 is a Python float: msgpack packs it as one, as openpi's packer does


@pytest.mark.parametrize(
    "value",
    [
        np.array([object()], dtype=object),
        np.zeros(2, dtype=np.complex64),
        np.zeros(2, dtype=[("a", "<f4")]),
        np.zeros(2, dtype="V4"),
        np.array(["a"]),
        np.array(["2026-01-01"], dtype="datetime64[D]"),
        np.complex128(1j),
    ],
    ids=["object", "complex", "structured", "void", "str", "datetime", "complex-scalar"],
)
def test_non_numeric_arrays_are_refused_on_encode(value: object) -> None:
    with pytest.raises(WireError, match="only bool, integer and float"):
        encode({"x": value})


def test_unpackable_objects_are_refused_on_encode() -> None:
    with pytest.raises(WireError, match="cannot send a set"):
        encode({"x": {1, 2}})


def _frame(array_map: dict) -> bytes:
    return msgpack.packb({"x": array_map}, use_bin_type=True)


def _array(dtype: object = "<f4", shape: object = (2,), data: object = b"\x00" * 8) -> dict:
    return {b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": shape}


@pytest.mark.parametrize(
    ("array_map", "message"),
    [
        (_array(dtype="|O8", data=b"\x00" * 16), "refused"),
        (_array(dtype="<c8", data=b"\x00" * 16), "refused"),
        (_array(dtype="|V4"), "refused"),
        (_array(dtype="<U1"), "refused"),
        (_array(dtype="<M8[D]", data=b"\x00" * 16), "refused"),
        (_array(dtype="not-a-dtype"), "unknown dtype"),
        (_array(dtype=5), "dtype must be a string"),
        (_array(shape=(3,)), "8 bytes of data for shape"),
        (_array(shape=(-2,)), "non-negative integers"),
        (_array(shape=(True, True)), "non-negative integers"),
        (_array(shape="2"), "shape must be a list"),
        (_array(shape=[1] * 40, data=b"\x00" * 4), "at most 32"),
        (_array(data="text"), "data must be bytes"),
        ({b"__npgeneric__": True, b"data": 1.0, b"dtype": "|O8"}, "refused"),
        ({b"__npgeneric__": True, b"data": b"xx", b"dtype": "<f4"}, "data must be a number"),
        ({b"__npgeneric__": True, b"data": 300, b"dtype": "|u1"}, "does not fit"),
    ],
)
def test_malformed_or_refused_arrays_are_wire_errors(array_map: dict, message: str) -> None:
    with pytest.raises(WireError, match=message):
        decode(_frame(array_map))


def test_an_object_dtype_never_reaches_pickle() -> None:
    """numpy would unpickle an object array's bytes only on request; the dtype check comes first regardless."""
    with pytest.raises(WireError, match="refused"):
        decode(_frame(_array(dtype="|O", data=b"\x80\x04N.", shape=())))


@pytest.mark.parametrize(
    ("payload", "message"),
    [
        (msgpack.packb(msgpack.ExtType(5, b"abc")), "extension type 5 refused"),
        (msgpack.packb({"a": [1, 2, 3]})[:-1], "not a msgpack message"),
        (msgpack.packb(1) + msgpack.packb(2), "not a msgpack message"),
        (msgpack.packb({1: "int key"}), "not a msgpack message"),
    ],
    ids=["ext", "truncated", "extra-bytes", "int-key"],
)
def test_malformed_frames_are_wire_errors(payload: bytes, message: str) -> None:
    with pytest.raises(WireError, match=message):
        decode(payload)


def test_frames_over_the_limit_are_refused_before_parsing() -> None:
    payload = encode({"a": np.zeros(1000, np.float64)})
    assert decode(payload, max_bytes=len(payload))["a"].shape == (1000,)
    with pytest.raises(WireError, match="over the limit"):
        decode(payload, max_bytes=len(payload) - 1)


def test_a_text_frame_is_not_a_message() -> None:
    with pytest.raises(WireError, match="expected a binary frame, got str"):
        decode("Traceback (most recent call last): ...")  # type: ignore[arg-type]
