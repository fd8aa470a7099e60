"""What a perturbation changed in what the policy saw: an episode's first observation against the first
observation of its paired unperturbed episode: the same task and init state without the perturbation (for an
official variant, its base task's episode, `base_variant`), reset with the episode's own env seed so that the
change is the perturbation's alone (see `paired_unperturbed`).

Per camera the policy reads, the mean absolute pixel difference (0-255, over every pixel and channel) and the
structural similarity (SSIM: luminance, 7x7 uniform window, the usual constants K1 = 0.01 and K2 = 0.03, as
scikit-image computes it by default; 1 = the same picture); for the robot the largest joint offset (rad) and the
end-effector's displacement (m); for the objects the largest displacement of any object both scenes hold (m)::

    meter = ChangeMeter(cameras=("agentview", "robot0_eye_in_hand"))
    variant, look = meter.reference(spec, env)       # resets `env` unperturbed (cached per paired episode)
    ...                                              # the perturbed reset
    record["change"] = meter.measure(look, obs, env, variant)

The record's `change` holds `pixels` {camera key: {"mae", "ssim"}}, `joints_rad`, `eef_m`, `objects_m` and
`reference`, the variant id of the paired unperturbed episode (so a reader can find its record). The frames
compared are those the policy reads, at the run's image size, before any flip a policy applies (a flip changes
neither measure).
"""

from __future__ import annotations

from collections.abc import Callable, Collection, Mapping
from dataclasses import dataclass, replace
from typing import Any, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

from tlcbench.bench.engine.episodes import NO_PERTURBATION, EpisodeSpec
from tlcbench.perturbations.scene import Scene, object_start_positions

__all__ = ["ChangeMeter", "FirstLook", "first_look", "image_change", "measured_change", "ssim"]

_LUMA = np.array([0.299, 0.587, 0.114])
_WINDOW = 7
_C1 = (0.01 * 255) ** 2
_C2 = (0.03 * 255) ** 2
# Unperturbed first looks of official base episodes a worker keeps (each serves every variant of its base task).
_CACHE_SIZE = 64


@runtime_checkable
class NamesPixelKeys(Protocol):
    """An env that says under which observation keys its cameras' images arrive (LIBERO's: image, image2)."""

    def pixel_keys(self, cameras: Collection[str]) -> list[str]: ...


def _luminance(image: npt.NDArray[Any]) -> npt.NDArray[np.float64]:
    pixels = np.asarray(image, dtype=np.float64)
    return pixels @ _LUMA if pixels.ndim == 3 else pixels


def ssim(a: npt.NDArray[Any], b: npt.NDArray[Any]) -> float:
    """Mean structural similarity of two uint8 images (RGB: on their luminance), borders of the window cropped."""
    from scipy.ndimage import uniform_filter

    x, y = _luminance(a), _luminance(b)
    if x.shape != y.shape:
        raise ValueError(f"images differ in shape: {x.shape} and {y.shape}")

    def mean(v: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        return np.asarray(uniform_filter(v, size=_WINDOW, mode="reflect"), dtype=np.float64)

    # Sample (co)variances over the window, as scikit-image does by default.
    n = _WINDOW * _WINDOW
    unbiased = n / (n - 1)
    mx, my = mean(x), mean(y)
    vx = unbiased * (mean(x * x) - mx * mx)
    vy = unbiased * (mean(y * y) - my * my)
    cov = unbiased * (mean(x * y) - mx * my)
    s = ((2 * mx * my + _C1) * (2 * cov + _C2)) / ((mx * mx + my * my + _C1) * (vx + vy + _C2))
    pad = (_WINDOW - 1) // 2
    return float(s[pad:-pad, pad:-pad].mean())


def image_change(perturbed: npt.NDArray[Any], reference: npt.NDArray[Any]) -> dict[str, float]:
    """{"mae": mean absolute difference in 0-255, "ssim": structural similarity} of two frames of one camera."""
    a, b = np.asarray(perturbed, dtype=np.float64), np.asarray(reference, dtype=np.float64)
    if a.shape != b.shape:
        raise ValueError(f"frames differ in shape: {a.shape} and {b.shape}")
    return {"mae": round(float(np.abs(a - b).mean()), 4), "ssim": round(ssim(a, b), 4)}


@dataclass(frozen=True)
class FirstLook:
    """What an episode starts from, as far as its measured change needs: frames, robot, objects."""

    pixels: Mapping[str, npt.NDArray[Any]]  # camera key -> frame (empty when the policy reads no camera)
    joints: npt.NDArray[Any]
    eef: npt.NDArray[Any]
    objects: Mapping[str, list[float]]


def first_look(obs: Mapping[str, Any], scene: Any, keys: Collection[str] | None = None) -> FirstLook:
    """The first look of an observation (a suite's, before the policy's own processing) and its scene; `keys`:
    the camera keys kept (None: all the observation has)."""
    robot = obs.get("robot_state", {})
    joints = np.asarray(robot.get("joints", {}).get("pos", ()), dtype=np.float64)
    eef = np.asarray(robot.get("eef", {}).get("pos", ()), dtype=np.float64)
    frames = (obs.get("pixels") or {}).items()
    pixels = {k: np.array(v, copy=True) for k, v in frames if keys is None or k in keys}
    objects = object_start_positions(scene) if isinstance(scene, Scene) else {}
    return FirstLook(pixels, joints, eef, objects)


def _largest_offset(a: npt.NDArray[Any], b: npt.NDArray[Any]) -> float | None:
    return round(float(np.abs(a - b).max()), 5) if a.shape == b.shape and a.size else None


def measured_change(reference: FirstLook, perturbed: FirstLook, reference_variant: str) -> dict[str, Any]:
    """The record's `change`: `perturbed` against the unperturbed `reference` (see the module's docstring)."""
    pixels = {
        key: image_change(frame, reference.pixels[key])
        for key, frame in sorted(perturbed.pixels.items())
        if key in reference.pixels
    }
    eef = (
        round(float(np.linalg.norm(perturbed.eef - reference.eef)), 5)
        if perturbed.eef.shape == reference.eef.shape and perturbed.eef.size
        else None
    )
    shared = sorted(set(perturbed.objects) & set(reference.objects))
    moved = [float(np.linalg.norm(np.subtract(perturbed.objects[o], reference.objects[o]))) for o in shared]
    return {
        "pixels": pixels,
        "joints_rad": _largest_offset(perturbed.joints, reference.joints),
        "eef_m": eef,
        "objects_m": round(max(moved), 5) if moved else None,
        "reference": reference_variant,
    }


def paired_unperturbed(spec: EpisodeSpec) -> tuple[str, int] | None:
    """(variant id of the unperturbed episode `spec` pairs with, env seed of its reference); None without one.

    A graded episode pairs with the same spec without its perturbation; an official variant with its base task's
    episode (`official.base_variant`). The reference is reset with the episode's own env seed: an official
    variant's is its base episode's (EpisodeSpec.seeds), and a graded one keeps its own fixture placement (LIBERO
    places fixtures from the seed, so the paired episode's first frame can differ by a few pixel values in
    libero_spatial and libero_goal): the change is the perturbation's alone.
    """
    if spec.official is None:
        return replace(spec, perturbation=NO_PERTURBATION).variant, spec.env_seed()
    variant = spec.official.get("base_variant")
    if not variant or "base_suite" not in spec.official or "base_task_id" not in spec.official:
        return None
    return str(variant), spec.env_seed()


class ChangeMeter:
    """A worker's unperturbed first looks, made on demand and kept for the episodes that pair with them.

    A graded episode's reference is made on the episode's own env (its scene is the unperturbed one); an
    official variant's on an env of its base task that `base_env(suite, task_id, image_size)` builds (a variant
    may have a scene of its own: a layout or background variant), only when no look of it is kept. `cameras`
    (names) are those the policy reads: an env that renders more (a filmed run) is measured on those alone.
    """

    def __init__(
        self, base_env: Callable[[str, int, int], Any] | None = None, cameras: tuple[str, ...] | None = None
    ) -> None:
        self._base_env = base_env
        self.cameras = cameras
        self._looks: dict[tuple[Any, ...], FirstLook] = {}

    def _keys(self, env: Any) -> Collection[str] | None:
        if self.cameras is None or not isinstance(env, NamesPixelKeys):
            return None
        return set(env.pixel_keys(self.cameras))

    def reference(self, spec: EpisodeSpec, env: Any) -> tuple[str, FirstLook] | None:
        """(variant id, first look) of `spec`'s paired unperturbed episode; None when it has none."""
        paired = paired_unperturbed(spec)
        if paired is None or (spec.official is not None and self._base_env is None):
            return None
        variant, seed = paired
        # The variant digest covers suite, task, init state, run seed, step limit and image size.
        key = (variant, seed, self.cameras)
        look = self._looks.get(key)
        if look is None:
            if spec.official is not None and self._base_env is not None:
                official = spec.official
                env = self._base_env(str(official["base_suite"]), int(official["base_task_id"]), spec.image_size)
            options: dict[str, Any] = {"init_state": spec.init_state, "render": True}
            if (stream := spec.fixture_stream()) is not None:  # the fixtures the episode itself gets
                options["fixture_stream"] = stream
            obs, _ = env.reset(seed=seed, options=options)
            look = first_look(obs, env, self._keys(env))
            # A graded episode's look (its own seed) serves it alone; an official one every variant of its base.
            if spec.official is not None:
                if len(self._looks) >= _CACHE_SIZE:
                    self._looks.pop(next(iter(self._looks)))
                self._looks[key] = look
        return variant, look

    def measure(self, reference: FirstLook, obs: Mapping[str, Any], env: Any, variant: str) -> dict[str, Any]:
        """The record's `change` of the perturbed first observation `obs` (on `env`) against `reference`."""
        return measured_change(reference, first_look(obs, env, self._keys(env)), variant)
