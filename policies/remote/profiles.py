"""Observation profiles: how a LIBERO observation becomes a server's request, and its reply becomes actions.

A model behind a server was trained on one convention of inputs, and the server expects exactly that one: which
cameras under which keys, images rotated or not and resized to what, the state layout, the prompt key, how many
actions of a returned chunk to execute before asking again. The wire (`openpi_wire`) knows none of this; a profile
knows nothing of the wire. `openpi_libero` is openpi's own LIBERO example (pi0, pi0-FAST, pi0.5); `vlaeval_libero`
is vla-eval's LIBERO benchmark (one action per observation: its server keeps the chunk)::

    profile = resolve_profile("openpi_libero")            # or "openpi_libero,replan_steps=10,image_size=256"
    request = build_request(observation, "put the bowl on the plate", profile)
    request["observation/image"].shape                   # (224, 224, 3), uint8, rotated 180 degrees
    chunk = parse_actions(reply, profile)                # (H, 7) float64, checked

Every field but the cameras can be overridden after the name; the resolved profile is part of the policy's
identity, so an override changes the episode keys. The 10 settle steps of openpi's example are the suite's own
(every LIBERO episode settles so before the policy's first observation).
"""

from __future__ import annotations

import dataclasses
import difflib
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from tlcbench.policies.libero_contract import LIBERO_ACTION_DIM, LIBERO_CAMERAS, LIBERO_STATE_DIM

__all__ = [
    "DEFAULT_PROFILE",
    "NATIVE_PROFILE",
    "PROFILES",
    "MissingFrameError",
    "ObservationProfile",
    "ReplyError",
    "axis_angle",
    "build_request",
    "libero_state",
    "parse_actions",
    "prepare_image",
    "resize_with_pad",
    "resolve_profile",
]

# robosuite camera -> the tlcbench observation's key under "pixels" (the suite's LeRobot-style names).
PIXEL_KEYS = {camera: key.removeprefix("observation.images.") for key, camera in LIBERO_CAMERAS.items()}


class ReplyError(ValueError):
    """A server's reply that cannot be executed (missing, malformed, wrong shape, not finite)."""


class MissingFrameError(RuntimeError):
    """A request was to be built from an observation without the images it carries (needs_frame ignored)."""


@dataclass(frozen=True)
class ObservationProfile:
    """One server convention of requests and replies (see the module docstring)."""

    name: str
    # (request key, robosuite camera) of every image the request carries.
    cameras: tuple[tuple[str, str], ...]
    state_key: str | None = "observation/state"  # the 8-dim LIBERO state; None: not sent
    prompt_key: str = "prompt"  # the instruction
    rotate_180: bool = True  # robosuite renders upside down; models trained on LeRobot/openpi data see it upright
    image_size: int | None = 224  # resize with padding to a square of this side (PIL bilinear); None: as rendered
    replan_steps: int = 5  # actions of a chunk executed before the next request (fewer if the chunk is shorter)
    action_key: str = "actions"  # the reply's (H, 7) chunk
    binarize_gripper: bool = False  # gripper command to -1 (open) or +1 (close) by its sign
    # -- Fields added later: `to_dict` leaves them out at their defaults, so existing identities (keys) stay --
    wire: str = "openpi"  # the wire the profile is written for; a policy of another wire refuses it
    state_antipodal: bool = False  # axis-angle of the quaternion taken with w >= 0 (vla-eval's LIBERO default)
    # The side the simulator must render at, as the profile's reference client renders (openpi's LIBERO example:
    # 256, then resized to 224); None: any. A requirement on the env, never in `to_dict`: the episode's image size
    # is in its identity already.
    render_size: int | None = None

    def __post_init__(self) -> None:
        if self.replan_steps < 1:
            raise ValueError(f"profile {self.name}: replan_steps must be at least 1, got {self.replan_steps}")
        if self.image_size is not None and self.image_size < 1:
            raise ValueError(f"profile {self.name}: image_size must be at least 1 or none, got {self.image_size}")
        if self.render_size is not None and self.render_size < 16:
            raise ValueError(f"profile {self.name}: render_size must be at least 16 or none, got {self.render_size}")
        unknown = [camera for _, camera in self.cameras if camera not in PIXEL_KEYS]
        if unknown:
            raise ValueError(f"profile {self.name}: unknown camera(s) {', '.join(unknown)}; LIBERO has {PIXEL_KEYS}")

    def to_dict(self) -> dict[str, Any]:
        """The resolved settings, JSON-able: what the policy identity digests and the manifest stores."""
        settings = dataclasses.asdict(self)
        settings["cameras"] = [list(pair) for pair in self.cameras]
        for name, default in LATER_FIELDS.items():
            if settings[name] == default:
                del settings[name]
        del settings["render_size"]
        return settings

    def label(self) -> str:
        """The name, with the fields that differ from the named profile (what `resolve_profile` reads back)."""
        base = PROFILES.get(self.name)
        if base is None:
            return self.name
        changed = [
            f"{f.name}={_format(getattr(self, f.name))}"
            for f in dataclasses.fields(self)
            if f.name in OVERRIDABLE and getattr(self, f.name) != getattr(base, f.name)
        ]
        return ",".join([self.name, *changed])


OPENPI_LIBERO = ObservationProfile(
    name="openpi_libero",
    cameras=(("observation/image", "agentview"), ("observation/wrist_image", "robot0_eye_in_hand")),
    render_size=256,  # examples/libero/main.py's LIBERO_ENV_RESOLUTION
)
# vla-eval's LIBERO benchmark (its `LIBEROBenchmark.make_obs`): cameras under "images", flipped and padded-resized
# to 256, the state as "states" with its antipodal axis-angle, one action per observation (the server keeps the
# chunk), the gripper binarised. Which camera and state are sent is the server's to say (its HELLO).
VLAEVAL_LIBERO = ObservationProfile(
    name="vlaeval_libero",
    cameras=(("agentview", "agentview"), ("wrist", "robot0_eye_in_hand")),
    state_key="states",
    prompt_key="task_description",
    image_size=256,
    replan_steps=1,
    binarize_gripper=True,
    wire="vla_eval",
    state_antipodal=True,
)
# tlcbench's own server (extension tlcbench.episode/1): the suite's observation as it is, one action per request;
# the server's policy applies its own contract, so nothing here is rotated, resized or binarised.
NATIVE_PROFILE = "tlcbench"
TLCBENCH_NATIVE = ObservationProfile(
    name=NATIVE_PROFILE, cameras=(), state_key=None, rotate_180=False, image_size=None, replan_steps=1
)
PROFILES: Mapping[str, ObservationProfile] = {p.name: p for p in (OPENPI_LIBERO, VLAEVAL_LIBERO, TLCBENCH_NATIVE)}
DEFAULT_PROFILE = "openpi_libero"
# Fields an override may set; the cameras and the wire are the profile's identity (a new list is a new profile).
OVERRIDABLE = tuple(f.name for f in dataclasses.fields(ObservationProfile) if f.name not in ("name", "cameras", "wire"))
# Added after openpi_libero's identities were first written: left out of `to_dict` at these values.
LATER_FIELDS: Mapping[str, Any] = {"wire": "openpi", "state_antipodal": False}


def _format(value: Any) -> str:
    return "none" if value is None else str(value).lower() if isinstance(value, bool) else str(value)


def _parse_value(field: str, text: str, current: Any) -> Any:
    """`text` as the type of `field` (taken from the named profile's value, or str for optional keys)."""
    if text.lower() == "none" and field in ("state_key", "image_size", "render_size"):
        return None
    if isinstance(current, bool):
        if text.lower() not in ("true", "false"):
            raise ValueError(f"profile field {field} takes true or false, got '{text}'")
        return text.lower() == "true"
    if isinstance(current, int) or field in ("image_size", "render_size"):
        try:
            return int(text)
        except ValueError:
            raise ValueError(f"profile field {field} takes an integer, got '{text}'") from None
    return text


def resolve_profile(text: str) -> ObservationProfile:
    """`NAME[,FIELD=VALUE...]`: a named profile with overrides; ValueError naming the valid names or fields."""
    name, *overrides = [part.strip() for part in text.split(",")]
    base = PROFILES.get(name)
    if base is None:
        close = difflib.get_close_matches(name, list(PROFILES), n=1)
        hint = f"; did you mean '{close[0]}'?" if close else ""
        raise ValueError(f"unknown profile '{name}'{hint} valid: {', '.join(sorted(PROFILES))}")
    changes: dict[str, Any] = {}
    for override in overrides:
        field, sep, value = override.partition("=")
        if not sep or field not in OVERRIDABLE:
            valid = ", ".join(OVERRIDABLE)
            raise ValueError(f"profile override '{override}' is not FIELD=VALUE with FIELD one of: {valid}")
        changes[field] = _parse_value(field, value, getattr(base, field))
    return dataclasses.replace(base, **changes)


# -- Requests --


def axis_angle(quat_xyzw: np.ndarray, antipodal: bool = False) -> np.ndarray:
    """A unit quaternion (x, y, z, w: robosuite's order) as an axis-angle vector, angle in [0, 2 pi].

    The arithmetic and its order are robosuite's `quat2axisangle`, which openpi's and LeRobot's LIBERO code both
    use, so the state we send is theirs to the last bit. `antipodal`: the quaternion is first negated if w < 0
    (angle in [0, pi]), as vla-eval's LIBERO benchmark does by default.
    """
    quat = np.asarray(quat_xyzw, dtype=np.float64)
    if antipodal:  # vla-eval's `quat_to_axisangle`, in its order of operations (and numpy's arccos)
        quat = -quat if quat[3] < 0 else quat
        w = float(np.clip(quat[3], -1.0, 1.0))
        sin_half = math.sqrt(1.0 - w * w)
        if sin_half < 1e-8:
            return np.zeros(3)
        antipodal_result: np.ndarray = quat[:3] / sin_half * (2.0 * np.arccos(w))
        return antipodal_result
    w = min(max(float(quat[3]), -1.0), 1.0)
    den = math.sqrt(1.0 - w * w)
    if math.isclose(den, 0.0):
        return np.zeros(3)
    result: np.ndarray = (quat[:3] * 2.0 * math.acos(w)) / den
    return result


def libero_state(observation: Mapping[str, Any], antipodal: bool = False) -> np.ndarray:
    """The 8-dim LIBERO state: eef position (3), axis-angle of the eef quaternion (3), gripper qpos (2)."""
    robot = observation["robot_state"]
    rotation = axis_angle(robot["eef"]["quat"], antipodal)
    parts = [np.asarray(robot["eef"]["pos"]), rotation, np.asarray(robot["gripper"]["qpos"])]
    state = np.concatenate(parts).astype(np.float64)
    if state.shape != (LIBERO_STATE_DIM,):
        raise ValueError(f"LIBERO state has shape {state.shape}, expected ({LIBERO_STATE_DIM},)")
    return state


def resize_with_pad(image: np.ndarray, size: int) -> np.ndarray:
    """`image` (H, W, 3 uint8) scaled to fit a `size` square, aspect kept, centred on black (PIL bilinear).

    The arithmetic of openpi's `image_tools.resize_with_pad` (itself a PIL version of `tf.image.resize_with_pad`):
    the same scale, the same truncation of the scaled sides and of the padding offsets.
    """
    height, width = image.shape[:2]
    if (height, width) == (size, size):
        return image
    from PIL import Image

    ratio = max(width / size, height / size)
    scaled = Image.fromarray(image).resize(
        (int(width / ratio), int(height / ratio)), resample=Image.Resampling.BILINEAR
    )
    canvas = Image.new(scaled.mode, (size, size), 0)
    canvas.paste(scaled, (max(0, int((size - scaled.width) / 2)), max(0, int((size - scaled.height) / 2))))
    return np.asarray(canvas)


def prepare_image(frame: np.ndarray, profile: ObservationProfile) -> np.ndarray:
    """A rendered camera frame as the profile sends it: uint8 (H, W, 3), rotated and resized as it says."""
    image = np.asarray(frame)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"expected a uint8 (H, W, 3) camera frame, got {image.dtype} {image.shape}")
    if profile.rotate_180:
        image = image[::-1, ::-1]
    image = np.ascontiguousarray(image)
    return image if profile.image_size is None else resize_with_pad(image, profile.image_size)


def build_request(observation: Mapping[str, Any], instruction: str, profile: ObservationProfile) -> dict[str, Any]:
    """The request of one observation: the profile's images, the state and the prompt."""
    pixels = observation.get("pixels") or {}
    request: dict[str, Any] = {}
    for key, camera in profile.cameras:
        frame = pixels.get(PIXEL_KEYS[camera])
        if frame is None:
            raise MissingFrameError(f"a request needs the {camera} image, but the observation carries none")
        request[key] = prepare_image(frame, profile)
    if profile.state_key is not None:
        request[profile.state_key] = libero_state(observation, profile.state_antipodal)
    request[profile.prompt_key] = instruction
    return request


# -- Replies --


def parse_actions(reply: Any, profile: ObservationProfile) -> np.ndarray:
    """The reply's action chunk as float64 (H, 7); ReplyError saying what is wrong with it otherwise."""
    if not isinstance(reply, Mapping):
        raise ReplyError(f"the reply is a {type(reply).__name__}, not a map")
    if profile.action_key not in reply:
        keys = ", ".join(map(repr, sorted(map(str, reply)))) or "none"
        raise ReplyError(f"the reply has no '{profile.action_key}' (its keys: {keys})")
    chunk = reply[profile.action_key]
    if not isinstance(chunk, np.ndarray):
        raise ReplyError(f"'{profile.action_key}' is a {type(chunk).__name__}, not an array")
    if chunk.dtype.kind not in "iuf":
        raise ReplyError(f"'{profile.action_key}' has dtype {chunk.dtype}, not a number type")
    if chunk.ndim == 1 and chunk.shape == (LIBERO_ACTION_DIM,):
        chunk = chunk[None]  # one action rather than a chunk of one
    if chunk.ndim != 2 or chunk.shape[0] < 1 or chunk.shape[1] != LIBERO_ACTION_DIM:
        raise ReplyError(
            f"'{profile.action_key}' has shape {chunk.shape}; expected (H, {LIBERO_ACTION_DIM}) with H >= 1"
        )
    chunk = chunk.astype(np.float64)
    finite = np.isfinite(chunk)
    if not finite.all():
        rows = sorted({int(r) for r in np.nonzero(~finite)[0]})
        raise ReplyError(f"'{profile.action_key}' holds NaN or inf (row(s) {', '.join(map(str, rows[:5]))})")
    return chunk
