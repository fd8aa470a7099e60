"""Camera-image corruptions (group `noise`): ImageNet-C style, applied to every rendered frame.

Each is an `ObservationEdit`: `draw(rng, level)` fixes the strength (and a seed for whatever is random), and
`transform(image, camera_key)` corrupts one HxWx3 uint8 frame. `params["cameras"]` lists the observation keys that
are corrupted; the default is `["image"]`, the agentview camera only, as in LIBERO-plus. Pixel sizes in the params
(blur lengths, sigmas, displacements) are for a 224-pixel-wide frame and scale with the frame's width, so a level
looks the same at any resolution. Strengths follow ImageNet-C's five severities (LIBERO-plus's gaussian blur: sigma
1..10); everything is cv2/numpy-vectorised to stay under 5 ms per 224x224 frame (`frame_cost_ms`)::

    params = Fog.draw(np.random.default_rng(7), level=3)  # {"intensity": ..., "decay": ..., "seed": ..., ...}
    env = Fog(LiberoTaskEnv("libero_spatial", 0), params)
"""

from __future__ import annotations

import time
import zlib
from typing import Any, ClassVar

import cv2
import gymnasium as gym
import numpy as np

from tlcbench.perturbations.base import ObservationEdit, check_level, level_range

__all__ = [
    "OBSERVATION_PERTURBATIONS",
    "Fog",
    "GaussianBlur",
    "GaussianNoise",
    "GlassBlur",
    "ImageCorruption",
    "JpegCompression",
    "MotionBlur",
    "ShotNoise",
    "ZoomBlur",
    "fractal_noise",
    "frame_cost_ms",
]

REFERENCE_WIDTH = 224  # the frame width the pixel-sized parameters are stated for


def _uniform(rng: np.random.Generator, level: int, low: float, high: float) -> float:
    """A plain float drawn inside the fifth of [low, high] (or [high, low]) that `level` covers."""
    a, b = level_range(level, low, high)
    return float(rng.uniform(min(a, b), max(a, b)))


def _seed(rng: np.random.Generator) -> int:
    return int(rng.integers(2**31))


def _to_uint8(pixels: np.ndarray) -> np.ndarray:
    return np.clip(pixels + 0.5, 0, 255).astype(np.uint8)


def _doubling_mean(image: np.ndarray, warps: list[np.ndarray]) -> np.ndarray:
    """The mean of 2^k warped copies of `image` in k warps, for warps that compose (shifts; zooms about one centre).

    Averaging the running mean with itself warped by the i-th step (the basic step to the power 2^i) doubles the
    number of equally spaced copies each time.
    """
    h, w = image.shape[:2]
    mean = image.astype(np.float32)
    for warp in warps:
        moved = cv2.warpAffine(mean, warp, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        mean = cv2.addWeighted(mean, 0.5, moved, 0.5, 0.0)
    return mean


def fractal_noise(rng: np.random.Generator, shape: tuple[int, int], exponent: float) -> np.ndarray:
    """Periodic 1/f^exponent noise in [0, 1] (spectral synthesis; tiles seamlessly, any size).

    Frequencies are counted per image, so the same generator state gives the same picture at any resolution.
    """
    h, w = shape
    fy = np.fft.fftfreq(h)[:, None] * h
    fx = np.fft.rfftfreq(w)[None, :] * w
    radius = np.hypot(fy, fx)
    radius[0, 0] = 1.0
    amplitude = radius**-exponent
    amplitude[0, 0] = 0.0  # no mean offset
    spectrum = amplitude * (rng.standard_normal(radius.shape) + 1j * rng.standard_normal(radius.shape))
    field = np.fft.irfft2(spectrum, s=(h, w))
    field -= field.min()
    return (field / max(float(field.max()), 1e-12)).astype(np.float32)


class ImageCorruption(ObservationEdit):
    """Base of the image corruptions: `cameras` recorded in the params, per-episode caches reset at each episode.

    >>> params = GaussianBlur.draw(np.random.default_rng(0), level=2)
    >>> sorted(params)
    ['cameras', 'sigma']
    """

    group: ClassVar[str] = "noise"
    default_cameras: ClassVar[tuple[str, ...]] = ("image",)  # agentview only, as in LIBERO-plus

    def __init__(self, env: gym.Env, params: dict[str, Any]) -> None:
        super().__init__(env, params)
        self._cache: dict[Any, Any] = {}
        self.start_episode()

    @classmethod
    def draw(cls, rng: np.random.Generator, level: int) -> dict[str, Any]:
        check_level(level)
        return {**cls.draw_strength(rng, level), "cameras": list(cls.default_cameras)}

    @classmethod
    def draw_strength(cls, rng: np.random.Generator, level: int) -> dict[str, Any]:
        raise NotImplementedError

    def start_episode(self) -> None:
        self._cache.clear()
        # Per-frame randomness restarts from the stored seed, so replaying the params replays the noise.
        self._rng = np.random.default_rng(int(self.params.get("seed", 0)))

    def _scale(self, image: np.ndarray) -> float:
        return image.shape[1] / REFERENCE_WIDTH

    def _per_camera_rng(self, camera: str) -> np.random.Generator:
        # Each camera its own fixed stream from the stored seed: the same maps however often frames are requested.
        return np.random.default_rng([int(self.params["seed"]), zlib.crc32(camera.encode())])


class MotionBlur(ImageCorruption):
    """Straight-line motion blur: the mean of copies shifted along a centred line `length` pixels long at `angle` deg.

    >>> from tlcbench.bench.suites.libero import LiberoTaskEnv
    >>> env = MotionBlur(LiberoTaskEnv("libero_spatial", 0), {"length": 12.0, "angle": 30.0, "cameras": ["image"]})
    >>> env.transform(np.full((224, 224, 3), 128, np.uint8), "image").shape
    (224, 224, 3)
    """

    name: ClassVar[str] = "motion_blur"
    description: ClassVar[str] = "camera motion blur along a random direction, 3..31 px long"

    @classmethod
    def draw_strength(cls, rng: np.random.Generator, level: int) -> dict[str, Any]:
        return {"length": _uniform(rng, level, 3.0, 31.0), "angle": float(rng.uniform(0.0, 180.0))}

    def transform(self, image: np.ndarray, camera: str) -> np.ndarray:
        length = max(1.0, self.params["length"] * self._scale(image))
        doublings = max(1, int(np.ceil(np.log2(length))))
        angle = np.deg2rad(self.params["angle"])
        dx, dy = length / 2**doublings * np.array([np.cos(angle), np.sin(angle)])
        shifts = [np.array([[1, 0, dx * 2**i], [0, 1, dy * 2**i]], np.float32) for i in range(doublings)]
        mean = _doubling_mean(image, shifts)
        # The copies span 0 .. 2^k - 1 steps: shift back by half of that to centre the line.
        back = (2**doublings - 1) / 2
        centre = np.array([[1, 0, -dx * back], [0, 1, -dy * back]], np.float32)
        h, w = image.shape[:2]
        return _to_uint8(cv2.warpAffine(mean, centre, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE))


class GaussianBlur(ImageCorruption):
    """Out-of-focus blur with a gaussian of `sigma` pixels (LIBERO-plus: sigma 1..10).

    >>> from tlcbench.bench.suites.libero import LiberoTaskEnv
    >>> env = GaussianBlur(LiberoTaskEnv("libero_spatial", 0), {"sigma": 4.0, "cameras": ["image"]})
    >>> env.transform(np.full((224, 224, 3), 128, np.uint8), "image").shape
    (224, 224, 3)
    """

    name: ClassVar[str] = "gaussian_blur"
    description: ClassVar[str] = "gaussian defocus blur, sigma 1..10 px"

    @classmethod
    def draw_strength(cls, rng: np.random.Generator, level: int) -> dict[str, Any]:
        return {"sigma": _uniform(rng, level, 1.0, 10.0)}

    def transform(self, image: np.ndarray, camera: str) -> np.ndarray:
        sigma = self.params["sigma"] * self._scale(image)
        image = np.ascontiguousarray(image)
        factor = int(sigma // 3)
        if factor < 2:
            return cv2.GaussianBlur(image, (0, 0), sigma, borderType=cv2.BORDER_REFLECT_101)
        # A wide blur loses nothing at lower resolution: blur a downscaled copy (4x fewer taps per factor 2).
        h, w = image.shape[:2]
        small = cv2.resize(image, (max(1, w // factor), max(1, h // factor)), interpolation=cv2.INTER_AREA)
        small = cv2.GaussianBlur(small, (0, 0), sigma / factor, borderType=cv2.BORDER_REFLECT_101)
        return cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)


class ZoomBlur(ImageCorruption):
    """Zoom blur: the mean of the frame magnified about its centre from 1x to `max_zoom` (log-spaced zooms).

    >>> from tlcbench.bench.suites.libero import LiberoTaskEnv
    >>> env = ZoomBlur(LiberoTaskEnv("libero_spatial", 0), {"max_zoom": 1.2, "cameras": ["image"]})
    >>> env.transform(np.full((224, 224, 3), 128, np.uint8), "image").shape
    (224, 224, 3)
    """

    name: ClassVar[str] = "zoom_blur"
    description: ClassVar[str] = "radial zoom blur, up to 1.04..1.36x magnification"

    @classmethod
    def draw_strength(cls, rng: np.random.Generator, level: int) -> dict[str, Any]:
        return {"max_zoom": _uniform(rng, level, 1.04, 1.36)}

    def transform(self, image: np.ndarray, camera: str) -> np.ndarray:
        h, w = image.shape[:2]
        max_zoom = float(self.params["max_zoom"])
        spread = np.hypot(h, w) / 2 * (max_zoom - 1)  # pixels the corners travel
        doublings = max(1, int(np.ceil(np.log2(max(spread, 1.0) + 1))))
        zooms = [max_zoom ** (2**i / (2**doublings - 1)) for i in range(doublings)]
        cx, cy = (w - 1) / 2, (h - 1) / 2
        warps = [np.array([[z, 0, (1 - z) * cx], [0, z, (1 - z) * cy]], np.float32) for z in zooms]
        return _to_uint8(_doubling_mean(image, warps))


class Fog(ImageCorruption):
    """Fog: a fractal haze added and the contrast lowered (ImageNet-C's formula, any image size).

    The haze map is made once per episode and camera at the frame's own size from `seed`; smaller `decay` gives a
    patchier haze (ImageNet-C's wibble decay).

    >>> from tlcbench.bench.suites.libero import LiberoTaskEnv
    >>> env = Fog(LiberoTaskEnv("libero_spatial", 0), {"intensity": 2.0, "decay": 1.8, "seed": 3, "cameras": ["image"]})
    >>> env.transform(np.full((224, 224, 3), 128, np.uint8), "image").shape
    (224, 224, 3)
    """

    name: ClassVar[str] = "fog"
    description: ClassVar[str] = "fractal fog haze with lowered contrast"

    @classmethod
    def draw_strength(cls, rng: np.random.Generator, level: int) -> dict[str, Any]:
        return {
            "intensity": _uniform(rng, level, 0.5, 3.0),
            "decay": _uniform(rng, level, 2.1, 1.3),
            "seed": _seed(rng),
        }

    def transform(self, image: np.ndarray, camera: str) -> np.ndarray:
        key = ("haze", camera, image.shape[:2])
        if key not in self._cache:
            # Per-octave amplitude falls by `decay` as in diamond-square: spectral exponent 1 + log2(decay) in 2-D.
            exponent = 1 + np.log2(self.params["decay"])
            haze = fractal_noise(self._per_camera_rng(camera), image.shape[:2], exponent)
            self._cache[key] = (float(self.params["intensity"]) * 255) * haze[..., None]
        intensity = float(self.params["intensity"])
        peak = float(image.max())
        return _to_uint8((image.astype(np.float32) + self._cache[key]) * (peak / (peak + intensity * 255)))


class GlassBlur(ImageCorruption):
    """Frosted glass: blur, scatter every pixel by a fixed random displacement field, blur again.

    The field (a random walk of `iterations` steps of up to `max_delta` pixels) is made once per episode and camera
    from `seed`, so a frame costs two small blurs and one `cv2.remap` (LIBERO-plus's per-pixel loop: 0.4-1.2 s).

    >>> params = {"sigma": 1.0, "max_delta": 2.0, "iterations": 2, "seed": 0, "cameras": ["image"]}
    >>> from tlcbench.bench.suites.libero import LiberoTaskEnv
    >>> env = GlassBlur(LiberoTaskEnv("libero_spatial", 0), params)
    >>> env.transform(np.full((224, 224, 3), 128, np.uint8), "image").shape
    (224, 224, 3)
    """

    name: ClassVar[str] = "glass_blur"
    description: ClassVar[str] = "frosted-glass blur: local pixel scatter between two blurs"

    @classmethod
    def draw_strength(cls, rng: np.random.Generator, level: int) -> dict[str, Any]:
        return {
            "sigma": _uniform(rng, level, 0.6, 1.6),
            "max_delta": _uniform(rng, level, 1.0, 5.0),
            "iterations": 2,  # ImageNet-C uses 1..3; fixed, so that the level alone orders the severity
            "seed": _seed(rng),
        }

    def _field(self, camera: str, h: int, w: int, scale: float) -> tuple[np.ndarray, np.ndarray]:
        rng = self._per_camera_rng(camera)
        delta = max(1, round(self.params["max_delta"] * scale))
        steps = rng.integers(-delta, delta + 1, size=(int(self.params["iterations"]), 2, h, w)).sum(axis=0)
        ys, xs = np.mgrid[0:h, 0:w]
        return (xs + steps[0]).astype(np.float32), (ys + steps[1]).astype(np.float32)

    def transform(self, image: np.ndarray, camera: str) -> np.ndarray:
        h, w = image.shape[:2]
        key = ("field", camera, h, w)
        if key not in self._cache:
            self._cache[key] = self._field(camera, h, w, self._scale(image))
        map_x, map_y = self._cache[key]
        sigma = self.params["sigma"] * self._scale(image)
        blurred = cv2.GaussianBlur(np.ascontiguousarray(image), (0, 0), sigma)
        scattered = cv2.remap(blurred, map_x, map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_REFLECT_101)
        return cv2.GaussianBlur(scattered, (0, 0), sigma)


class GaussianNoise(ImageCorruption):
    """Additive sensor noise, `std` as a fraction of full scale, fresh every frame from a stream seeded by `seed`.

    >>> from tlcbench.bench.suites.libero import LiberoTaskEnv
    >>> env = GaussianNoise(LiberoTaskEnv("libero_spatial", 0), {"std": 0.1, "seed": 5, "cameras": ["image"]})
    >>> env.transform(np.full((224, 224, 3), 128, np.uint8), "image").shape
    (224, 224, 3)
    """

    name: ClassVar[str] = "gaussian_noise"
    description: ClassVar[str] = "additive gaussian sensor noise, std 2..40% of full scale"
    # 2: std from 2% (was 4%), so that level 1 changes a frame less than the median LIBERO-plus noise variant does
    # (measured change, docs/reproduce.md "Severity that means harm").
    version: ClassVar[int] = 2

    @classmethod
    def draw_strength(cls, rng: np.random.Generator, level: int) -> dict[str, Any]:
        return {"std": _uniform(rng, level, 0.02, 0.40), "seed": _seed(rng)}

    def transform(self, image: np.ndarray, camera: str) -> np.ndarray:
        noise = self._rng.standard_normal(image.shape, dtype=np.float32)
        return _to_uint8(cv2.scaleAdd(noise, float(self.params["std"]) * 255, image.astype(np.float32)))


class ShotNoise(ImageCorruption):
    """Photon (shot) noise for `photons` per unit brightness: variance proportional to brightness.

    Drawn as its gaussian approximation (Poisson sampling costs ~4x more) from a stream seeded by `seed`.

    >>> from tlcbench.bench.suites.libero import LiberoTaskEnv
    >>> env = ShotNoise(LiberoTaskEnv("libero_spatial", 0), {"photons": 20.0, "seed": 5, "cameras": ["image"]})
    >>> env.transform(np.full((224, 224, 3), 128, np.uint8), "image").shape
    (224, 224, 3)
    """

    name: ClassVar[str] = "shot_noise"
    description: ClassVar[str] = "photon shot noise, 80..2.5 photons per unit brightness"

    @classmethod
    def draw_strength(cls, rng: np.random.Generator, level: int) -> dict[str, Any]:
        return {"photons": float(np.exp(_uniform(rng, level, np.log(80.0), np.log(2.5)))), "seed": _seed(rng)}

    def transform(self, image: np.ndarray, camera: str) -> np.ndarray:
        pixels = image.astype(np.float32)
        # sd in 0..255 units of poisson(lam * x/255) / lam * 255 is sqrt(255 * x / lam).
        sd = cv2.sqrt(pixels * (255.0 / float(self.params["photons"])))
        return _to_uint8(pixels + sd * self._rng.standard_normal(image.shape, dtype=np.float32))


class JpegCompression(ImageCorruption):
    """JPEG artifacts: encode at `quality` (1..100) and decode.

    >>> from tlcbench.bench.suites.libero import LiberoTaskEnv
    >>> env = JpegCompression(LiberoTaskEnv("libero_spatial", 0), {"quality": 12, "cameras": ["image"]})
    >>> env.transform(np.full((224, 224, 3), 128, np.uint8), "image").shape
    (224, 224, 3)
    """

    name: ClassVar[str] = "jpeg"
    description: ClassVar[str] = "JPEG compression artifacts, quality 30..5"

    @classmethod
    def draw_strength(cls, rng: np.random.Generator, level: int) -> dict[str, Any]:
        return {"quality": round(_uniform(rng, level, 30.0, 5.0))}

    def transform(self, image: np.ndarray, camera: str) -> np.ndarray:
        bgr = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2BGR)  # chroma subsampling expects BGR order
        ok, encoded = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(self.params["quality"])])
        if not ok:
            raise RuntimeError("JPEG encoding failed")
        return cv2.cvtColor(cv2.imdecode(encoded, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


OBSERVATION_PERTURBATIONS: tuple[type[ImageCorruption], ...] = (
    MotionBlur,
    GaussianBlur,
    ZoomBlur,
    Fog,
    GlassBlur,
    GaussianNoise,
    ShotNoise,
    JpegCompression,
)


class _StillCamera(gym.Env):
    """A stand-in env for timing transforms without a simulator."""

    observation_space = gym.spaces.Dict({})
    action_space = gym.spaces.Discrete(1)


def frame_cost_ms(
    cls: type[ImageCorruption], image: np.ndarray, level: int = 5, repeats: int = 50, seed: int = 0
) -> float:
    """Median wall time in ms of one `transform` of `image` at `level` (after one warm-up call for the caches)."""
    corruption = cls(_StillCamera(), cls.draw(np.random.default_rng(seed), level))
    corruption.transform(image, "image")
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        corruption.transform(image, "image")
        times.append(time.perf_counter() - start)
    return float(np.median(times) * 1000)
