"""vla-eval's protocol: our frames are vla-eval 0.8.0's own byte for byte, its decoder reads ours and ours reads
its, and a frame from another machine can carry nothing but numbers and images of the shape they declare (no
pickle, no oversized or inconsistent frames). Also the state and observation settings of vla-eval's LIBERO
benchmark, which the `vlaeval_libero` profile follows."""

from __future__ import annotations

import io

import msgpack
import numpy as np
import pytest
from PIL import Image
from vla_eval.protocol import numpy_codec
from vla_eval.protocol.messages import Message as TheirMessage
from vla_eval.protocol.messages import MessageType as TheirType
from vla_eval.protocol.messages import pack_message, unpack_message
from vla_eval.rotation import quat_to_axisangle

from tlcbench.policies.remote.openpi_wire import WireError
from tlcbench.policies.remote.profiles import axis_angle, resolve_profile
from tlcbench.policies.remote.vlaeval_link import apply_observation_params
from tlcbench.policies.remote.vlaeval_wire import (
    MAX_IMAGE_PIXELS,
    MessageType,
    NotAnEnvelopeError,
    decode_message,
    encode_message,
)

RNG = np.random.default_rng(0)
IMAGE = RNG.integers(0, 256, (256, 256, 3), dtype=np.uint8)
PAYLOAD = {
    "images": {"agentview": IMAGE, "wrist": IMAGE[::-1].copy()},
    "states": RNG.normal(size=8),
    "task_description": "put the bowl on the plate",
    "step": np.int64(3),
}


@pytest.fixture
def their_image_format():  # vla-eval keeps its image format in a module global: restore it after each test
    yield numpy_codec.set_image_format
    numpy_codec.set_image_format("png")


@pytest.mark.parametrize("image_format", ["png", "raw", "jpeg"])
def test_our_frames_are_vlaevals_byte_for_byte(image_format: str, their_image_format) -> None:
    their_image_format(image_format)
    theirs = pack_message(TheirMessage(TheirType.OBSERVATION, PAYLOAD, seq=7, timestamp=1234.5))
    ours = encode_message(MessageType.OBSERVATION, PAYLOAD, 7, timestamp=1234.5, image_format=image_format)
    assert ours == theirs


@pytest.mark.parametrize("image_format", ["png", "raw", "jpeg"])
def test_each_side_reads_the_other(image_format: str, their_image_format) -> None:
    their_image_format(image_format)
    back = unpack_message(encode_message(MessageType.OBSERVATION, PAYLOAD, 2, image_format=image_format))
    assert (back.type, back.seq) == (TheirType.OBSERVATION, 2)
    ours = decode_message(pack_message(TheirMessage(TheirType.ACTION, PAYLOAD, seq=2)))
    assert (ours.type, ours.seq) == (MessageType.ACTION, 2)
    for side in (back.payload, ours.payload):
        if image_format == "jpeg":  # lossy, but the shape and type are kept
            assert side["images"]["agentview"].shape == IMAGE.shape and side["images"]["agentview"].dtype == np.uint8
        else:
            np.testing.assert_array_equal(side["images"]["agentview"], IMAGE)
            np.testing.assert_array_equal(side["images"]["wrist"], IMAGE[::-1])
        assert side["states"].tobytes() == PAYLOAD["states"].tobytes() and side["step"] == 3


def _frame(payload: object, **envelope: object) -> bytes:
    return msgpack.packb({"type": "action", "payload": payload, "seq": 1, "timestamp": 0.0, **envelope})


def _png(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(array).save(buffer, format="PNG")
    return buffer.getvalue()


def _image(fmt: str, data: bytes, shape: list[int], **extra: object) -> dict:
    return {"__image__": True, "format": fmt, "data": data, "shape": shape, **extra}


@pytest.mark.parametrize(
    ("frame", "message"),
    [
        (msgpack.packb({"model": "pi05"}), r"a map with keys 'model', not vla-eval's envelope"),
        (msgpack.packb([1, 2]), "list, not vla-eval's envelope"),
        (_frame({}, type="actions"), "unknown message type 'actions'"),
        (_frame([1.0] * 7), "the payload of a action message is a list, not a map"),
        (_frame({}, seq="1"), "seq must be an integer"),
        (_frame({"a": {"__ndarray__": True, "data": b"x" * 8, "dtype": "|O", "shape": [1]}}), "dtype '|O' refused"),
        (_frame({"a": {"__ndarray__": True, "data": b"x" * 7, "dtype": "<f8", "shape": [1]}}), "7 bytes of data"),
        (_frame({"a": _image("gif", b"", [2, 2, 3])}), "format must be one of raw, png, jpeg, got 'gif'"),
        (_frame({"a": _image("png", _png(IMAGE[:4, :5]), [5, 4, 3])}), r"holds 5x4 RGB, its shape says \(5, 4, 3\)"),
        (_frame({"a": _image("png", _png(IMAGE[:4, :4]), [4, 4, 4])}), "holds 4x4 RGB"),
        (_frame({"a": _image("png", b"not a png", [4, 4, 3])}), "not a readable png"),
        (_frame({"a": _image("jpeg", _png(IMAGE[:4, :4]), [4, 4, 3])}), "not a readable jpeg"),  # a PNG posing
        (_frame({"a": _image("png", b"", [5000, 5000, 3])}), f"over the limit of {MAX_IMAGE_PIXELS:,}"),
        (_frame({"a": _image("raw", b"\0" * 12, [2, 2, 3], dtype="<f4")}), "a raw image must be uint8"),
        (_frame({"a": msgpack.ExtType(1, b"x")}), "extension type 1 refused"),
        (b"\x93\x01", "not a msgpack message"),
    ],
)
def test_frames_that_do_not_follow_the_protocol_are_refused(frame: bytes, message: str) -> None:
    with pytest.raises(WireError, match=message):
        decode_message(frame)


def test_openpi_metadata_is_told_apart_and_oversized_frames_are_refused_unread() -> None:
    with pytest.raises(NotAnEnvelopeError):
        decode_message(msgpack.packb({}))
    with pytest.raises(WireError, match="over the limit of 100"):
        decode_message(encode_message(MessageType.ACTION, {"x": np.zeros(100)}, 1), max_bytes=100)
    with pytest.raises(WireError, match="cannot send a <U1 array"):
        encode_message(MessageType.OBSERVATION, {"x": np.array(["a"])}, 1)


def test_the_state_is_vlaevals_antipodal_axis_angle_in_float32() -> None:
    quats = RNG.normal(size=(200, 4))
    quats /= np.linalg.norm(quats, axis=1, keepdims=True)
    quats[:3] = [[0, 0, 0, 1], [0, 0, 0, -1], [1, 0, 0, 0]]  # the edge cases: no rotation, either sign; w = 0
    for quat in quats:
        ours = axis_angle(quat, antipodal=True).astype(np.float32)
        assert ours.tobytes() == quat_to_axisangle(quat).tobytes(), quat


def test_the_servers_observation_params_decide_what_is_sent() -> None:
    profile = resolve_profile("vlaeval_libero")
    assert [key for key, _ in profile.cameras] == ["agentview", "wrist"] and profile.state_key == "states"
    silent = apply_observation_params(profile, None)  # vla-eval's benchmark defaults: agentview only, no state
    assert [key for key, _ in silent.cameras] == ["agentview"] and silent.state_key is None
    asked = apply_observation_params(profile, {"send_wrist_image": True, "send_state": True, "env_seed": 0})
    assert asked == profile
    robosuite = apply_observation_params(profile, {"send_state": True, "quat_no_antipodal": True})
    assert robosuite.state_key == "states" and not robosuite.state_antipodal
    with pytest.raises(ValueError, match="asks for absolute_action=true, which tlcbench cannot provide"):
        apply_observation_params(profile, {"absolute_action": True})
