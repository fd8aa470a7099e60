"""Observation profiles: a request carries what openpi's LIBERO example sends (images rotated 180 degrees and
padded-resized to 224, the 8-dim state, the prompt), a reply is executed only if it is a finite (H, 7) chunk, and
a profile named on the command line resolves to exactly one set of settings."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tlcbench.policies.libero_contract import synthetic_observation
from tlcbench.policies.remote.profiles import (
    OPENPI_LIBERO,
    MissingFrameError,
    ReplyError,
    axis_angle,
    build_request,
    parse_actions,
    prepare_image,
    resize_with_pad,
    resolve_profile,
)


def test_openpi_libero_is_openpis_libero_example() -> None:
    profile = resolve_profile("openpi_libero")
    assert profile.cameras == (("observation/image", "agentview"), ("observation/wrist_image", "robot0_eye_in_hand"))
    assert (profile.state_key, profile.prompt_key, profile.action_key) == ("observation/state", "prompt", "actions")
    assert (profile.rotate_180, profile.image_size, profile.replan_steps) == (True, 224, 5)
    assert not profile.binarize_gripper


def test_overrides_resolve_and_read_back_from_their_label() -> None:
    profile = resolve_profile("openpi_libero, replan_steps=10,image_size=none,binarize_gripper=true,prompt_key=task")
    assert (profile.replan_steps, profile.image_size, profile.binarize_gripper) == (10, None, True)
    assert profile.prompt_key == "task"
    assert resolve_profile(profile.label()) == profile
    assert OPENPI_LIBERO.label() == "openpi_libero"
    assert profile.to_dict() != OPENPI_LIBERO.to_dict()  # the policy identity digests it: the keys change


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("openpi_libro", "unknown profile 'openpi_libro'; did you mean 'openpi_libero'? valid: openpi_libero"),
        ("openpi_libero,replan=3", "not FIELD=VALUE with FIELD one of: state_key, prompt_key"),
        ("openpi_libero,cameras=x", "not FIELD=VALUE"),
        ("openpi_libero,replan_steps", "not FIELD=VALUE"),
        ("openpi_libero,replan_steps=five", "replan_steps takes an integer, got 'five'"),
        ("openpi_libero,rotate_180=yes", "rotate_180 takes true or false"),
        ("openpi_libero,replan_steps=0", "replan_steps must be at least 1"),
    ],
)
def test_bad_profiles_say_what_is_valid(text: str, message: str) -> None:
    with pytest.raises(ValueError, match=message.replace("?", r"\?")):
        resolve_profile(text)


def _observation(size: int = 256) -> dict:
    return synthetic_observation(np.random.default_rng(0), size)


def test_a_request_carries_both_cameras_rotated_the_state_and_the_prompt() -> None:
    observation = _observation(224)
    request = build_request(observation, "put the bowl on the plate", OPENPI_LIBERO)
    assert sorted(request) == ["observation/image", "observation/state", "observation/wrist_image", "prompt"]
    np.testing.assert_array_equal(request["observation/image"], observation["pixels"]["image"][::-1, ::-1])
    np.testing.assert_array_equal(request["observation/wrist_image"], observation["pixels"]["image2"][::-1, ::-1])
    assert request["observation/image"].flags.c_contiguous and request["observation/image"].dtype == np.uint8
    robot = observation["robot_state"]
    expected = np.concatenate([robot["eef"]["pos"], axis_angle(robot["eef"]["quat"]), robot["gripper"]["qpos"]])
    assert request["observation/state"].dtype == np.float64
    np.testing.assert_array_equal(request["observation/state"], expected)
    assert request["prompt"] == "put the bowl on the plate"


def test_rendered_frames_are_resized_to_the_profiles_size() -> None:
    request = build_request(_observation(256), "x", OPENPI_LIBERO)
    assert request["observation/image"].shape == (224, 224, 3)
    unrotated = resolve_profile("openpi_libero,rotate_180=false,image_size=none")
    frame = _observation(64)["pixels"]["image"]
    np.testing.assert_array_equal(prepare_image(frame, unrotated), frame)


def test_resize_with_pad_keeps_the_aspect_and_centres_on_black() -> None:
    wide = np.full((100, 200, 3), 200, dtype=np.uint8)
    out = resize_with_pad(wide, 224)
    assert out.shape == (224, 224, 3)
    assert (out[:56] == 0).all() and (out[168:] == 0).all()  # 224 x 112 scaled, 56 rows of padding each side
    assert (out[56:168] == 200).all()
    square = np.zeros((224, 224, 3), dtype=np.uint8)
    assert resize_with_pad(square, 224) is square  # the right size already: untouched


def test_a_request_without_its_frames_is_refused() -> None:
    observation = _observation(64)
    del observation["pixels"]
    with pytest.raises(MissingFrameError, match="needs the agentview image"):
        build_request(observation, "x", OPENPI_LIBERO)


def test_axis_angle_of_known_rotations() -> None:
    np.testing.assert_array_equal(axis_angle(np.array([0.0, 0.0, 0.0, 1.0])), np.zeros(3))
    half = math.sqrt(0.5)
    np.testing.assert_allclose(axis_angle(np.array([0.0, 0.0, half, half])), [0, 0, math.pi / 2])
    np.testing.assert_allclose(axis_angle(np.array([1.0, 0.0, 0.0, 0.0])), [math.pi, 0, 0])


def test_axis_angle_is_robosuites_to_the_bit() -> None:
    """openpi's LIBERO example and LeRobot's LiberoProcessorStep build the state with robosuite's formula."""
    transform_utils = pytest.importorskip("robosuite.utils.transform_utils")
    rng = np.random.default_rng(1)
    for _ in range(200):
        quat = rng.normal(size=4)
        quat /= np.linalg.norm(quat)
        assert axis_angle(quat).tobytes() == transform_utils.quat2axisangle(quat.copy()).tobytes()


def test_a_chunk_is_executed_as_float64() -> None:
    chunk = parse_actions({"actions": np.ones((10, 7), np.float32), "server_timing": {}}, OPENPI_LIBERO)
    assert chunk.shape == (10, 7) and chunk.dtype == np.float64
    assert parse_actions({"actions": np.zeros(7)}, OPENPI_LIBERO).shape == (1, 7)  # one action: a chunk of one


@pytest.mark.parametrize(
    ("reply", "message"),
    [
        ([1, 2], "the reply is a list, not a map"),
        ({"action": np.zeros((10, 7))}, "no 'actions' \\(its keys: 'action'\\)"),
        ({"actions": [[0.0] * 7]}, "'actions' is a list, not an array"),
        ({"actions": np.zeros((10, 7), bool)}, "dtype bool, not a number type"),
        ({"actions": np.zeros((10, 6))}, r"shape \(10, 6\); expected \(H, 7\)"),
        ({"actions": np.zeros((0, 7))}, r"shape \(0, 7\)"),
        ({"actions": np.zeros((2, 10, 7))}, r"shape \(2, 10, 7\)"),
        ({"actions": np.array([[0.0] * 6 + [np.inf]] * 2)}, r"NaN or inf \(row\(s\) 0, 1\)"),
    ],
)
def test_unusable_replies_say_what_is_wrong(reply: object, message: str) -> None:
    with pytest.raises(ReplyError, match=message):
        parse_actions(reply, OPENPI_LIBERO)
