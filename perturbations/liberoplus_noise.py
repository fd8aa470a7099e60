"""LIBERO-plus's official camera-noise variants (`_noise_m`, m = 1..50), seeded and at any frame size.

LIBERO-plus corrupts the raw agentview uint8 frame (before LeRobot's 180-degree flip) after reset and after every
step: m 1-10 motion blur, 11-20 gaussian blur, 21-30 zoom blur, 31-40 fog, 41-50 glass blur, severity
((m - 1) mod 10) + 1, with the parameter tables of its `envs/env_wrapper.py` (`noise_params`). Here everything is
numpy/cv2, costs at most a few ms per 224x224 frame (`frame_cost_table`), draws its randomness (motion-blur angle, fog
map, glass-blur shuffle) from the caller's generator only, and works at the frame's own resolution with the
pixel-sized parameters unchanged. Results are truncated to uint8 as LIBERO-plus's `astype(np.uint8)` does, except
motion blur, which ImageMagick rounds.

Deviations from LIBERO-plus's code (which is unseeded, needs Wand/ImageMagick and scikit-image, and only runs at
224x224 or, for fog, 256x256):

- motion blur: ImageMagick's MotionBlurImage reimplemented as a sum of shifted copies (same kernel and offsets);
- zoom blur: their clipped zooms (scipy order-1 zoom of the centre crop, trimmed) become cv2.resize calls on crops
  with the same geometry (samples within 0.15 px), per axis for non-square frames; past 25 zooms (severities 6, 7)
  neighbouring zooms share a resize in pairs (`_zoom_plan`; samples within 0.4 px);
- fog: a fresh diamond-square map (float32) on the next power of two >= max(H, W), cropped (theirs: 256 only);
- glass blur: the shuffle covers the frame's own size (theirs: a hard-coded 224-pixel region) and is a simultaneous
  gather instead of their sequential swaps, see `glass_blur`.

Example::

    >>> import numpy as np
    >>> noise_kind(23)
    ('zoom_blur', 3)
    >>> noise_params("glass_blur", 9)
    {'sigma': 2.2, 'delta': 5, 'iterations': 1}
    >>> frame = np.full((96, 128, 3), 120, np.uint8)
    >>> frame[40:60, 50:80] = 250
    >>> out = corrupt(frame, "fog", noise_params("fog", 4), np.random.default_rng(0))
    >>> out.shape, out.dtype
    ((96, 128, 3), dtype('uint8'))

One concern in one module: LIBERO-plus's seven corruptions, as its code computes them (a faithful port).
"""

from __future__ import annotations

import math
import time
from functools import lru_cache
from typing import Any, NamedTuple

import cv2
import numpy as np

from tlcbench.bench.core.vocab import TRAINED_IMAGE_SIZE

__all__ = [
    "NOISE_KINDS",
    "corrupt",
    "fog",
    "frame_cost_table",
    "gaussian_blur",
    "glass_blur",
    "motion_blur",
    "noise_kind",
    "noise_params",
    "plasma_fractal",
    "zoom_blur",
]

NOISE_KINDS = ("motion_blur", "gaussian_blur", "zoom_blur", "fog", "glass_blur")
SEVERITIES = 10

# LIBERO-plus's tables (envs/env_wrapper.py), severity 1..10.
_MOTION_BLUR = ((5, 2), (8, 3), (10, 4), (12, 5), (15, 6), (18, 8), (20, 10), (25, 12), (30, 15), (35, 20))
_ZOOM_BLUR = (
    (1.11, 0.01),
    (1.16, 0.01),
    (1.21, 0.02),
    (1.26, 0.02),
    (1.31, 0.03),
    (1.36, 0.01),
    (1.41, 0.01),
    (1.46, 0.02),
    (1.51, 0.02),
    (1.56, 0.03),
)
_FOG = (
    (0.5, 3),
    (1.0, 2.8),
    (1.5, 2.5),
    (2.0, 2.2),
    (2.5, 2.0),
    (3.0, 1.8),
    (3.5, 1.6),
    (4.0, 1.5),
    (4.5, 1.4),
    (5.0, 1.3),
)
_GLASS_BLUR = (
    (0.5, 1, 3),
    (0.7, 1, 3),
    (0.9, 2, 3),
    (1.0, 2, 2),
    (1.1, 3, 2),
    (1.3, 3, 2),
    (1.5, 4, 2),
    (1.8, 4, 2),
    (2.2, 5, 1),
    (2.5, 5, 1),
)
MOTION_BLUR_ANGLE = 45.0  # the blur direction is uniform in [-45, 45) degrees, fresh every frame
_DIRECT_ZOOMS = 25  # up to this many zooms each is one resize of the frame; beyond, they are shared in pairs


def noise_kind(m: int) -> tuple[str, int]:
    """The corruption and severity (1..10) of LIBERO-plus's `_noise_m` variant, m in 1..50.

    >>> noise_kind(1), noise_kind(10), noise_kind(11), noise_kind(50)
    (('motion_blur', 1), ('motion_blur', 10), ('gaussian_blur', 1), ('glass_blur', 10))
    """
    if isinstance(m, bool) or not isinstance(m, int | np.integer) or not 1 <= m <= len(NOISE_KINDS) * SEVERITIES:
        raise ValueError(f"noise index m must be an integer in 1..{len(NOISE_KINDS) * SEVERITIES}, got {m!r}")
    return NOISE_KINDS[(int(m) - 1) // SEVERITIES], (int(m) - 1) % SEVERITIES + 1


def noise_params(kind: str, severity: int) -> dict[str, Any]:
    """LIBERO-plus's parameters of `kind` at `severity` 1..10, as plain JSON-able numbers.

    motion_blur: ImageMagick `radius`, `sigma` (px); gaussian_blur: `sigma` (px); zoom_blur: `zooms`, the zoom
    factors exactly as their `np.arange(1, stop, step)` gives them (1.0 included); fog: `intensity` (c0) and `decay`
    (the diamond-square wibble decay, c1); glass_blur: `sigma` (px), `delta` (max displacement, px), `iterations`.

    >>> noise_params("motion_blur", 10)
    {'radius': 35, 'sigma': 20}
    >>> len(noise_params("zoom_blur", 7)["zooms"])
    41
    """
    if kind not in NOISE_KINDS:
        raise ValueError(f"unknown noise kind {kind!r}; expected one of {', '.join(NOISE_KINDS)}")
    if isinstance(severity, bool) or not isinstance(severity, int | np.integer) or not 1 <= severity <= SEVERITIES:
        raise ValueError(f"severity must be an integer in 1..{SEVERITIES}, got {severity!r}")
    i = int(severity) - 1
    if kind == "motion_blur":
        radius, sigma = _MOTION_BLUR[i]
        return {"radius": radius, "sigma": sigma}
    if kind == "gaussian_blur":
        return {"sigma": i + 1}
    if kind == "zoom_blur":
        stop, step = _ZOOM_BLUR[i]
        return {"zooms": [float(z) for z in np.arange(1, stop, step)]}
    if kind == "fog":
        intensity, decay = _FOG[i]
        return {"intensity": intensity, "decay": decay}
    sigma, delta, iterations = _GLASS_BLUR[i]
    return {"sigma": sigma, "delta": delta, "iterations": iterations}


def corrupt(image: np.ndarray, kind: str, params: dict[str, Any], rng: np.random.Generator) -> np.ndarray:
    """One HxWx3 uint8 frame corrupted by `kind` with `params` (see `noise_params`) -> a new HxWx3 uint8 frame.

    The random parts are drawn from `rng` only, in this order: motion blur one `rng.uniform(-45, 45)` angle; fog one
    `plasma_fractal(rng, size, decay)` map (size the next power of two >= max(H, W)); glass blur the shuffle.
    """
    if not (isinstance(image, np.ndarray) and image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3):
        raise ValueError(f"expected an HxWx3 uint8 frame, got {getattr(image, 'dtype', type(image))} {np.shape(image)}")
    if kind == "motion_blur":
        angle = float(rng.uniform(-MOTION_BLUR_ANGLE, MOTION_BLUR_ANGLE))
        return motion_blur(image, params["radius"], params["sigma"], angle)
    if kind == "gaussian_blur":
        return gaussian_blur(image, params["sigma"])
    if kind == "zoom_blur":
        return zoom_blur(image, params["zooms"])
    if kind == "fog":
        size = 1 << max(1, (max(image.shape[:2]) - 1).bit_length())
        haze = plasma_fractal(rng, size, params["decay"])
        return fog(image, params["intensity"], haze)
    if kind == "glass_blur":
        return glass_blur(image, params["sigma"], params["delta"], params["iterations"], rng)
    raise ValueError(f"unknown noise kind {kind!r}; expected one of {', '.join(NOISE_KINDS)}")


# --- motion blur ---------------------------------------------------------------------------------------------------


@lru_cache(maxsize=256)
def _motion_taps(radius: float, sigma: float, angle: float) -> tuple[tuple[int, int, float], ...]:
    """ImageMagick's motion-blur taps: (dx, dy, weight), a one-sided gaussian over 2*ceil(radius)+1 pixels."""
    width = 2 * math.ceil(radius) + 1
    i = np.arange(width, dtype=np.float64)
    weights = np.exp(-(i**2) / (2.0 * sigma**2))
    weights /= weights.sum()
    theta = math.radians(angle)
    dxs = np.ceil(i * math.cos(theta) - 0.5).astype(int)
    dys = np.ceil(i * math.sin(theta) - 0.5).astype(int)
    merged: dict[tuple[int, int], float] = {}
    for dx, dy, weight in zip(dxs.tolist(), dys.tolist(), weights.tolist(), strict=True):
        merged[dx, dy] = merged.get((dx, dy), 0.0) + weight  # two taps on one pixel sample it twice
    return tuple((dx, dy, weight) for (dx, dy), weight in merged.items())


def motion_blur(image: np.ndarray, radius: float, sigma: float, angle: float) -> np.ndarray:
    """ImageMagick's MotionBlurImage(radius, sigma, angle): out(x, y) = sum_i k_i * in(x + dx_i, y + dy_i).

    k_i = gauss(i; 0, sigma) normalised, i = 0 .. 2*radius, dx_i = ceil(i cos(angle) - 0.5), dy_i = ceil(i sin(angle)
    - 0.5) (y down), edge pixels repeated, rounded to uint8. One weighted add per distinct tap on views of a padded
    copy: a single cv2.filter2D goes through a DFT for these kernels and costs 2-6 ms.
    """
    taps = _motion_taps(float(radius), float(sigma), float(angle))
    h, w = image.shape[:2]
    pad = max(max(abs(dx), abs(dy)) for dx, dy, _ in taps)
    padded = cv2.copyMakeBorder(image.astype(np.float32), pad, pad, pad, pad, cv2.BORDER_REPLICATE)
    total = np.zeros((h, w, image.shape[2]), np.float32)
    for dx, dy, weight in taps:
        cv2.scaleAdd(padded[pad + dy : pad + dy + h, pad + dx : pad + dx + w], weight, total, dst=total)
    return _round(total)


# --- gaussian blur -------------------------------------------------------------------------------------------------


@lru_cache(maxsize=64)
def _gaussian_kernel(sigma: float) -> np.ndarray:
    """scipy.ndimage's gaussian taps: radius int(4 sigma + 0.5), exp(-x^2 / 2 sigma^2) normalised."""
    radius = int(4.0 * sigma + 0.5)
    x = np.arange(-radius, radius + 1, dtype=np.float64)
    kernel = np.exp(-0.5 * (x / sigma) ** 2)
    return (kernel / kernel.sum()).astype(np.float32)


def _gaussian(image: np.ndarray, sigma: float) -> np.ndarray:
    """skimage.filters.gaussian(image, sigma, channel_axis=-1) in the image's own units, as float32."""
    kernel = _gaussian_kernel(float(sigma))
    return cv2.sepFilter2D(image.astype(np.float32), cv2.CV_32F, kernel, kernel, borderType=cv2.BORDER_REPLICATE)


def gaussian_blur(image: np.ndarray, sigma: float) -> np.ndarray:
    """skimage.filters.gaussian(x / 255, sigma, channel_axis=-1) (mode 'nearest', truncate 4), clipped, *255,
    truncated to uint8, as LIBERO-plus does it."""
    return _truncate(_gaussian(image, sigma))


# --- zoom blur -----------------------------------------------------------------------------------------------------


def _zoom_axis(n: int, zoom: float) -> tuple[float, float]:
    """Their clipped zoom along one axis of n pixels as src = a * dst + b.

    The centre crop ceil(n / zoom) long, scipy.ndimage.zoom order 1 (output round(crop * zoom) long, output pixel o
    sampling crop pixel o (crop - 1) / (output - 1)), trimmed by (output - n) // 2 in front.
    """
    crop = math.ceil(n / zoom)
    top = (n - crop) // 2
    out = round(crop * zoom)
    if out == 1:  # only for n = 1: the one pixel stays
        return 1.0, 0.0
    a = (crop - 1) / (out - 1)
    return a, top + ((out - n) // 2) * a


class _Resample(NamedTuple):
    """An axis-aligned map src = a * dst + b per axis, done as cv2.resize of a crop (2x cheaper than warpAffine).

    cv2.resize with scale factor f samples crop pixel (d + 0.5) / f - 0.5 for output pixel d; the crop start and a
    trim of the output are chosen so that this lands within `error` px of the map.
    """

    crop: tuple[slice, slice]  # rows, columns of the source
    scale: tuple[float, float]  # cv2.resize fx, fy
    trim: tuple[int, int]  # first output column, row kept
    matrix: np.ndarray  # the same map for cv2.warpAffine (WARP_INVERSE_MAP), used where no crop fits
    error: float


def _resize_axis(n: int, a: float, b: float, max_trim: int = 16) -> tuple[slice, int, float] | None:
    """Crop and output trim along one axis for src = a * dst + b (dst, src in 0 .. n-1) by a resize of scale 1/a."""
    if a <= 0:
        return None
    best = None
    for trim in range(max_trim + 1):
        start = round(b + 0.5 * (1 - a) - trim * a)
        error = start + (trim + 0.5) * a - 0.5 - b
        if start >= 0 and (best is None or abs(error) < abs(best[2])):
            best = (start, trim, error)
    if best is None:
        return None
    start, trim, error = best
    last = (n - 1 + trim + 0.5) * a - 0.5  # the last crop coordinate sampled
    stop = min(n, start + math.floor(last) + 2)
    if round((stop - start) / a) < trim + n:  # cv2.resize's output would fall short
        return None
    return slice(start, stop), trim, error


def _resample_plan(h: int, w: int, x: tuple[float, float], y: tuple[float, float]) -> _Resample:
    matrix = np.array([[x[0], 0.0, x[1]], [0.0, y[0], y[1]]])
    fit_x, fit_y = _resize_axis(w, *x), _resize_axis(h, *y)
    if fit_x is None or fit_y is None:
        return _Resample((slice(None), slice(None)), (0.0, 0.0), (0, 0), matrix, 0.0)
    return _Resample(
        (fit_y[0], fit_x[0]), (1 / x[0], 1 / y[0]), (fit_x[1], fit_y[1]), matrix, max(abs(fit_x[2]), abs(fit_y[2]))
    )


def _resample(image: np.ndarray, plan: _Resample) -> np.ndarray:
    """`image` mapped by `plan`, bilinear, edges repeated: an h x w array (maybe a view)."""
    h, w = image.shape[:2]
    if plan.scale == (0.0, 0.0):
        flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
        return cv2.warpAffine(image, plan.matrix, (w, h), flags=flags, borderMode=cv2.BORDER_REPLICATE)
    fx, fy = plan.scale
    out = cv2.resize(image[plan.crop], (0, 0), fx=fx, fy=fy, interpolation=cv2.INTER_LINEAR)
    tx, ty = plan.trim
    return out[ty : ty + h, tx : tx + w]


class _ZoomPlan(NamedTuple):
    frame_weight: float  # the frame itself, plus every zoom of 1 (their arange starts at 1.0)
    direct: list[_Resample]  # zooms of the frame
    inner: list[_Resample]  # zooms of the frame, summed once ...
    outer: list[_Resample]  # ... and zooms of that sum
    max_shift: float  # the farthest any sample lands from where their clipped zoom puts it, px


@lru_cache(maxsize=64)
def _zoom_plan(h: int, w: int, zooms: tuple[float, ...]) -> _ZoomPlan:
    """The resamplings whose mean is the zoom blur of an h x w frame.

    Up to `_DIRECT_ZOOMS` zooms each is one resize of the frame. Beyond, neighbouring zooms are taken in pairs: the
    frame plus its zoom about the centre by the pairs' typical ratio is summed once, and each pair is one resize of
    that sum, least-squares fitted to the pair's two exact maps; a zoom without a like neighbour stays direct.
    """
    sizes = (w, h)
    identity = ((1.0, 0.0), (1.0, 0.0))
    exact = [tuple(_zoom_axis(n, z) for n in sizes) for z in zooms]
    others = [m for m in exact if m != identity]
    frame_weight = 1.0 + len(exact) - len(others)
    if len(others) <= _DIRECT_ZOOMS:
        direct = [_resample_plan(h, w, *m) for m in others]
        return _ZoomPlan(frame_weight, direct, [], [], max((r.error for r in direct), default=0.0))
    centres = [(n - 1) / 2 for n in sizes]

    # Their integer crops put some zooms' centres ~0.5 px off the frame's: pair only neighbours off alike.
    def off_centre(m: tuple[tuple[float, float], ...]) -> tuple[int, ...]:
        return tuple(round(2 * (a * c + b - c)) for (a, b), c in zip(m, centres, strict=True))

    pairs, singles, i = [], [], 0
    while i < len(others):
        if i + 1 < len(others) and off_centre(others[i]) == off_centre(others[i + 1]):
            pairs.append(others[i : i + 2])
            i += 2
        else:
            singles.append(others[i])
            i += 1
    direct = [_resample_plan(h, w, *m) for m in singles]
    if not pairs:
        return _ZoomPlan(frame_weight, direct, [], [], max((r.error for r in direct), default=0.0))
    # inner zoom: the pairs' mean log ratio, per axis; about the centre: src = alpha (dst - c) + c
    alpha = [math.exp(float(np.mean([math.log(q[1][axis][0] / q[0][axis][0]) for q in pairs]))) for axis in (0, 1)]
    inner_maps = ((1.0, 0.0), (1.0, 0.0)), tuple((s, c * (1 - s)) for s, c in zip(alpha, centres, strict=True))
    inner = [_resample_plan(h, w, *inner_maps[1])]
    outer, max_shift = [], max((r.error for r in direct + inner), default=0.0)
    for pair in pairs:
        maps = []
        for axis, n in enumerate(sizes):
            # member j: src = s_j (a p + b) + o_j, (s_j, o_j) its inner map; (a, b) least squares to A_j p + B_j
            p = np.arange(n, dtype=np.float64)
            members = [(inner_maps[j][axis], pair[j][axis]) for j in (0, 1)]
            design = np.concatenate([np.stack([s_j * p, np.full(n, s_j)], axis=1) for (s_j, _), _ in members])
            target = np.concatenate([big_a * p + big_b - o_j for (_, o_j), (big_a, big_b) in members])
            fit, *_ = np.linalg.lstsq(design, target, rcond=None)
            max_shift = max(max_shift, float(np.max(np.abs(design @ fit - target))))
            maps.append((float(fit[0]), float(fit[1])))
        plan = _resample_plan(h, w, *maps)
        outer.append(plan)
        max_shift = max(max_shift, plan.error)
    return _ZoomPlan(frame_weight, direct, inner, outer, max_shift)


def zoom_blur(image: np.ndarray, zooms: list[float] | tuple[float, ...]) -> np.ndarray:
    """The mean of the frame and its clipped zooms by each of `zooms` (their `clipped_zoom`), truncated to uint8."""
    h, w = image.shape[:2]
    plan = _zoom_plan(h, w, tuple(float(z) for z in zooms))
    total = image.astype(np.float32) * np.float32(plan.frame_weight)
    for resample in plan.direct:
        cv2.accumulate(_resample(image, resample), total)
    if plan.inner:
        shared = image.astype(np.float32)
        for resample in plan.inner:
            cv2.accumulate(_resample(image, resample), shared)
        for resample in plan.outer:
            cv2.accumulate(_resample(shared, resample), total)
    return _truncate(total * np.float32(1.0 / (len(zooms) + 1)))


# --- fog -----------------------------------------------------------------------------------------------------------


def plasma_fractal(rng: np.random.Generator, size: int = 256, decay: float = 3.0) -> np.ndarray:
    """A size x size diamond-square height map, float32 in [0, 1] with min 0 and max 1, as LIBERO-plus's plasma.

    `size` must be a power of two. The map wraps around. Each level fills the cell centres (mean of the four
    corners) and then the edge midpoints (mean of the two corners and two centres beside them), each plus noise
    uniform in (-w^2, w^2) (their w * uniform(-w, w)), w = 100 at the first level and divided by `decay` at each finer
    one. Draws come from `rng` only: per level, one block of 3 x (size / step)^2 uniforms.
    """
    if size < 2 or size & (size - 1):
        raise ValueError(f"plasma size must be a power of two >= 2, got {size}")
    height = np.zeros((size, size), np.float32)
    step, wibble = size, 100.0
    while step >= 2:
        half, amplitude = step // 2, wibble * wibble
        corners = height[0::step, 0::step]
        noise = rng.random((3, *corners.shape), dtype=np.float32)
        noise *= 2 * amplitude
        noise -= amplitude
        # square step: cell centres
        ring = corners + np.roll(corners, -1, axis=0)
        centres = ring + np.roll(ring, -1, axis=1)
        centres *= 0.25
        centres += noise[0]
        height[half::step, half::step] = centres
        # diamond step: midpoints of the top edges, then of the left edges
        for axis, target, noise_block in (
            (0, (slice(0, None, step), slice(half, None, step)), noise[1]),
            (1, (slice(half, None, step), slice(0, None, step)), noise[2]),
        ):
            ring = centres + np.roll(centres, 1, axis=axis)
            ring += corners
            ring += np.roll(corners, -1, axis=1 - axis)
            ring *= 0.25
            ring += noise_block
            height[target] = ring
        step, wibble = half, wibble / decay
    height -= height.min()
    height /= height.max()
    return height


def fog(image: np.ndarray, intensity: float, haze: np.ndarray) -> np.ndarray:
    """Their fog with a given haze map (at least HxW, cropped from the top left): x = frame / 255, peak = max(x),
    out = (x + intensity * haze) * peak / (peak + intensity), clipped, *255, truncated to uint8 (in float32)."""
    h, w = image.shape[:2]
    peak = float(image.max()) / 255.0
    scale = peak / (peak + intensity)
    # in 0..255 units: out = x * scale + 255 * intensity * scale * haze
    haze = np.ascontiguousarray(haze[:h, :w], dtype=np.float32) * np.float32(255.0 * intensity * scale)
    out = image.astype(np.float32)
    out *= np.float32(scale)
    out += haze[..., None]
    return _truncate(out)


# --- glass blur ----------------------------------------------------------------------------------------------------


def _shuffle_sources(h: int, w: int, delta: int, iterations: int, rng: np.random.Generator) -> np.ndarray:
    """For each pixel of an h x w frame, the flat index of the pixel it shows after the glass-blur shuffles.

    Each shuffle moves rows and columns delta+1 .. n-delta: the pixel at p takes what was at p + (dy, dx), dy and
    dx independent and uniform in [-delta, delta) (their randint(-delta, delta)); the border is kept.
    """
    source = np.arange(h * w, dtype=np.int32).reshape(h, w)
    rows, cols = h - 2 * delta, w - 2 * delta
    if rows <= 0 or cols <= 0 or delta <= 0:
        return source
    inside = (slice(delta + 1, h - delta + 1), slice(delta + 1, w - delta + 1))
    positions = source[inside].copy()
    region = source[inside]  # a view: writing it updates `source`
    for _ in range(iterations):
        offsets = rng.integers(-delta, delta, size=(2, rows, cols), dtype=np.int16)
        moved = positions + offsets[0].astype(np.int32) * w + offsets[1]
        region[...] = source.ravel()[moved]  # composed with the earlier shuffles
    return source


def glass_blur(image: np.ndarray, sigma: float, delta: int, iterations: int, rng: np.random.Generator) -> np.ndarray:
    """Frosted glass: gaussian blur (truncated to uint8), `iterations` local pixel shuffles, gaussian blur again.

    The shuffles (`_shuffle_sources`) cover the frame's own size; theirs a fixed 224x224 region. Deviation: their
    sequential in-place swaps become simultaneous gathers (out[p] = in[p + d_p], d_p as their randint), so no pixel
    rides along a chain of swaps: the frame drifts ~0.5 px down-right per iteration where theirs has zero-mean net
    displacement, some pixels repeat, and the difference from the clean frame is 0.85-1.05x theirs.
    """
    h, w = image.shape[:2]
    blurred = np.minimum(_gaussian(image, sigma), 255).astype(np.uint8)  # their np.uint8(... * 255): truncation
    sources = _shuffle_sources(h, w, int(delta), int(iterations), rng)
    shuffled = np.take(blurred.reshape(h * w, -1), sources.ravel(), axis=0).reshape(blurred.shape)
    return _truncate(_gaussian(shuffled, sigma))


# --- shared --------------------------------------------------------------------------------------------------------


def _truncate(pixels: np.ndarray) -> np.ndarray:
    """clip(x, 0, 1) * 255 then astype(uint8), in 0..255 units: clip and truncate."""
    return np.clip(pixels, 0, 255).astype(np.uint8)


def _round(pixels: np.ndarray) -> np.ndarray:
    return np.clip(pixels + 0.5, 0, 255).astype(np.uint8)


def _textured_frame(size: int = TRAINED_IMAGE_SIZE, seed: int = 0) -> np.ndarray:
    """A deterministic textured test frame: multi-scale colour noise with a few flat shapes and hard edges."""
    rng = np.random.default_rng(seed)
    total = np.zeros((size, size, 3), np.float32)
    for scale in (2, 4, 8, 16, 32):
        cells = rng.random((size // scale + 2, size // scale + 2, 3)).astype(np.float32)
        total += cv2.resize(cells, (size, size), interpolation=cv2.INTER_CUBIC) * scale
    total = (total - total.min()) / (total.max() - total.min()) * 200 + 20
    cv2.rectangle(total, (size // 5, size // 5), (size // 2, size // 2), (250, 30, 30), -1)
    cv2.circle(total, (size * 2 // 3, size * 2 // 3), size // 6, (20, 220, 60), -1)
    return np.clip(total, 0, 255).astype(np.uint8)


def frame_cost_table(
    size: int = TRAINED_IMAGE_SIZE, repeats: int = 50, seed: int = 0, image: np.ndarray | None = None
) -> dict[str, dict[int, float]]:
    """Median wall time in ms of one `corrupt` call per kind and severity (random draws and fog map included).

    One warm-up call per entry fills the per-parameter caches first. `image` defaults to a textured size x size frame.
    """
    frame = _textured_frame(size, seed) if image is None else image
    table: dict[str, dict[int, float]] = {}
    for kind in NOISE_KINDS:
        table[kind] = {}
        for severity in range(1, SEVERITIES + 1):
            params = noise_params(kind, severity)
            rng = np.random.default_rng(seed)
            corrupt(frame, kind, params, rng)
            times = []
            for _ in range(repeats):
                start = time.perf_counter()
                corrupt(frame, kind, params, rng)
                times.append(time.perf_counter() - start)
            table[kind][severity] = float(np.median(times) * 1000)
    return table
