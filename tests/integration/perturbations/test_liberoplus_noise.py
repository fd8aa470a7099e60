"""LIBERO-plus's noise variants: the m -> corruption mapping, their parameter tables, seeding, and fidelity to
reference implementations (scipy for gaussian and zoom blur, ImageMagick's motion-blur formula, their fog formula,
their sequential glass-blur shuffle)."""

from __future__ import annotations

import doctest
import itertools
import json
import math

import cv2
import numpy as np
import pytest
from scipy import ndimage

from tlcbench.perturbations import liberoplus_noise
from tlcbench.perturbations.liberoplus_noise import (
    NOISE_KINDS,
    corrupt,
    motion_blur,
    noise_kind,
    noise_params,
    plasma_fractal,
)

RANDOM_KINDS = ("motion_blur", "fog", "glass_blur")

# LIBERO_PLUS.md, "Noise (`_noise_m`)", severity 1..10.
MOTION = [(5, 2), (8, 3), (10, 4), (12, 5), (15, 6), (18, 8), (20, 10), (25, 12), (30, 15), (35, 20)]
ZOOM = [(1.11, 0.01), (1.16, 0.01), (1.21, 0.02), (1.26, 0.02), (1.31, 0.03)]
ZOOM += [(1.36, 0.01), (1.41, 0.01), (1.46, 0.02), (1.51, 0.02), (1.56, 0.03)]
FOG = [(0.5, 3), (1, 2.8), (1.5, 2.5), (2, 2.2), (2.5, 2), (3, 1.8), (3.5, 1.6), (4, 1.5), (4.5, 1.4), (5, 1.3)]
GLASS = [(0.5, 1, 3), (0.7, 1, 3), (0.9, 2, 3), (1, 2, 2), (1.1, 3, 2), (1.3, 3, 2), (1.5, 4, 2), (1.8, 4, 2)]
GLASS += [(2.2, 5, 1), (2.5, 5, 1)]


def scene(h: int = 224, w: int | None = None, seed: int = 0) -> np.ndarray:
    """A LIBERO-like frame: wall and table with a light gradient, solid objects with hard edges, sensor noise."""
    w = h if w is None else w
    rng = np.random.default_rng(seed)
    rows = np.arange(h, dtype=np.float32)[:, None, None]
    frame = np.empty((h, w, 3), np.float32)
    frame[:] = (150, 120, 90)
    frame[: h // 3] = (200, 200, 210)
    frame += rows / h * 30
    for _ in range(8):
        colour = tuple(int(c) for c in rng.integers(0, 255, 3))
        x, y = int(rng.integers(w // 10, w - w // 10)), int(rng.integers(h // 10, h - h // 10))
        r = int(rng.integers(max(2, h // 40), max(3, h // 9)))
        if rng.random() < 0.5:
            cv2.circle(frame, (x, y), r, colour, -1)
        else:
            cv2.rectangle(frame, (x - r, y - r), (x + r, y + r // 2), colour, -1)
    frame += rng.normal(0, 3, frame.shape).astype(np.float32)
    return np.clip(frame, 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def frame() -> np.ndarray:
    return scene(224, seed=3)


def _mad(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a.astype(np.int16) - b.astype(np.int16)).mean())


def _max_diff(a: np.ndarray, b: np.ndarray) -> int:
    return int(np.abs(a.astype(np.int16) - b.astype(np.int16)).max())


# --- mapping and tables ----------------------------------------------------------------------------------------------


def test_noise_kind_maps_all_fifty_variants() -> None:
    for m in range(1, 51):
        assert noise_kind(m) == (NOISE_KINDS[(m - 1) // 10], (m - 1) % 10 + 1)
    boundaries = {1: ("motion_blur", 1), 10: ("motion_blur", 10), 11: ("gaussian_blur", 1), 20: ("gaussian_blur", 10)}
    boundaries |= {21: ("zoom_blur", 1), 30: ("zoom_blur", 10), 31: ("fog", 1), 40: ("fog", 10)}
    boundaries |= {41: ("glass_blur", 1), 50: ("glass_blur", 10)}
    for m, expected in boundaries.items():
        assert noise_kind(m) == expected
    assert noise_kind(np.int64(23)) == ("zoom_blur", 3)


@pytest.mark.parametrize("m", [0, 51, -1, 1.0, 2.5, "3", True, None])
def test_noise_kind_rejects_outside_one_to_fifty(m) -> None:
    with pytest.raises(ValueError, match=r"1\.\.50"):
        noise_kind(m)


def test_params_are_liberoplus_tables() -> None:
    for s in range(1, 11):
        radius, sigma = MOTION[s - 1]
        assert noise_params("motion_blur", s) == {"radius": radius, "sigma": sigma}
        assert noise_params("gaussian_blur", s) == {"sigma": s}
        stop, step = ZOOM[s - 1]
        assert noise_params("zoom_blur", s) == {"zooms": np.arange(1, stop, step).tolist()}
        intensity, decay = FOG[s - 1]
        assert noise_params("fog", s) == {"intensity": intensity, "decay": decay}
        sigma, delta, iterations = GLASS[s - 1]
        assert noise_params("glass_blur", s) == {"sigma": sigma, "delta": delta, "iterations": iterations}
    # numpy's arange, their float steps included: it starts at 1.0 and may end on `stop` itself (1.11 at severity 1)
    zooms = [noise_params("zoom_blur", s)["zooms"] for s in range(1, 11)]
    assert [len(z) for z in zooms] == [12, 16, 11, 13, 11, 37, 41, 23, 26, 19]
    assert all(z[0] == 1.0 for z in zooms)
    assert math.isclose(zooms[0][-1], 1.11)


def test_params_are_plain_json_and_checked() -> None:
    for kind in NOISE_KINDS:
        for s in range(1, 11):
            params = noise_params(kind, s)
            assert json.loads(json.dumps(params)) == params
    with pytest.raises(ValueError, match="severity"):
        noise_params("fog", 0)
    with pytest.raises(ValueError, match="severity"):
        noise_params("fog", 11)
    with pytest.raises(ValueError, match="kind"):
        noise_params("snow", 1)


def test_module_example_runs() -> None:
    result = doctest.testmod(liberoplus_noise, optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0 and result.failed == 0


# --- frames in, frames out -------------------------------------------------------------------------------------------


@pytest.mark.parametrize("shape", [(224, 224), (96, 128), (128, 96), (17, 31), (3, 2)])
def test_every_kind_keeps_the_frame_size_and_dtype(shape) -> None:
    image = scene(*shape, seed=1)
    for kind in NOISE_KINDS:
        for s in (1, 10):
            out = corrupt(image, kind, noise_params(kind, s), np.random.default_rng(0))
            assert out.shape == image.shape and out.dtype == np.uint8
    assert not np.shares_memory(out, image)


def test_corrupt_rejects_bad_input(frame) -> None:
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="uint8"):
        corrupt(frame.astype(np.float32), "fog", noise_params("fog", 1), rng)
    with pytest.raises(ValueError, match="HxWx3"):
        corrupt(frame[..., 0], "fog", noise_params("fog", 1), rng)
    with pytest.raises(ValueError, match="kind"):
        corrupt(frame, "snow", {}, rng)


@pytest.mark.parametrize("kind", NOISE_KINDS)
def test_same_seed_same_frame_and_only_the_random_kinds_use_the_rng(frame, kind) -> None:
    params = noise_params(kind, 5)
    first = corrupt(frame, kind, params, np.random.default_rng(42))
    np.testing.assert_array_equal(corrupt(frame, kind, params, np.random.default_rng(42)), first)
    other = corrupt(frame, kind, params, np.random.default_rng(43))
    rng = np.random.default_rng(42)
    corrupt(frame, kind, params, rng)
    untouched = rng.bit_generator.state == np.random.default_rng(42).bit_generator.state
    if kind in RANDOM_KINDS:
        assert not np.array_equal(other, first) and not untouched
    else:
        np.testing.assert_array_equal(other, first)
        assert untouched


@pytest.mark.parametrize("kind", ["motion_blur", "gaussian_blur", "zoom_blur", "fog"])
def test_difference_from_the_clean_frame_grows_with_severity(frame, kind) -> None:
    mads = [_mad(corrupt(frame, kind, noise_params(kind, s), np.random.default_rng(7)), frame) for s in range(1, 11)]
    assert mads[0] > 1.0
    assert all(b > a for a, b in itertools.pairwise(mads)), mads


def test_fog_lowers_the_structure_with_severity(frame) -> None:
    # Past severity 5 fog mostly replaces the frame by haze, so its correlation with the clean frame is the measure
    # that falls strictly (the difference can level off on a busy frame).
    def correlation(s: int) -> float:
        out = corrupt(frame, "fog", noise_params("fog", s), np.random.default_rng(7))
        return float(np.corrcoef(out.ravel().astype(float), frame.ravel().astype(float))[0, 1])

    values = [correlation(s) for s in range(1, 11)]
    assert values[0] > 0.9 and all(b < a for a, b in itertools.pairwise(values)), values


def test_glass_blur_strength_follows_their_table(frame) -> None:
    """Their glass-blur table is not monotone: s2 only widens the blur that smooths s1's shuffle, and s4 drops from
    three shuffles to two (their sequential version shows the same). Elsewhere, on this frame, the difference from the
    clean frame grows."""
    mads = [
        _mad(corrupt(frame, "glass_blur", noise_params("glass_blur", s), np.random.default_rng(7)), frame)
        for s in range(1, 11)
    ]
    for s in (2, 4, 5, 6, 7, 8, 9):
        assert mads[s] > mads[s - 1], (s + 1, mads)
    assert abs(mads[1] - mads[0]) < 0.1 * mads[0] and mads[3] < mads[2]
    assert mads[9] > 1.3 * mads[0]


# --- fidelity --------------------------------------------------------------------------------------------------------


def test_gaussian_blur_matches_scikit_image_within_one_level(frame) -> None:
    for s in range(1, 11):
        out = corrupt(frame, "gaussian_blur", noise_params("gaussian_blur", s), np.random.default_rng(0))
        # skimage.filters.gaussian(x / 255, s, channel_axis=-1): mode 'nearest', truncate 4; then clip, *255, astype
        reference = ndimage.gaussian_filter(frame / 255.0, sigma=(s, s, 0), mode="nearest", truncate=4.0)
        reference = (np.clip(reference, 0, 1) * 255).astype(np.uint8)
        assert _max_diff(out, reference) <= 1
        assert np.mean(out == reference) > 0.9


def _clipped_zoom(image: np.ndarray, zoom: float) -> np.ndarray:
    """LIBERO-plus's clipped_zoom, per axis (theirs uses the height for both axes: square frames only)."""
    h, w = image.shape[:2]
    ch, cw = math.ceil(h / zoom), math.ceil(w / zoom)
    top, left = (h - ch) // 2, (w - cw) // 2
    zoomed = ndimage.zoom(image[top : top + ch, left : left + cw], (zoom, zoom, 1), order=1)
    trim_top, trim_left = (zoomed.shape[0] - h) // 2, (zoomed.shape[1] - w) // 2
    return zoomed[trim_top : trim_top + h, trim_left : trim_left + w]


def _zoom_blur_reference(image: np.ndarray, zooms: list[float]) -> np.ndarray:
    x = (image / 255.0).astype(np.float32)
    total = np.zeros_like(x)
    for zoom in zooms:
        total += _clipped_zoom(x, zoom)
    return (np.clip((x + total) / (len(zooms) + 1), 0, 1) * 255).astype(np.uint8)


@pytest.mark.parametrize("severity", range(1, 11))
def test_zoom_blur_matches_scipy_clipped_zooms(frame, severity) -> None:
    zooms = noise_params("zoom_blur", severity)["zooms"]
    out = corrupt(frame, "zoom_blur", {"zooms": zooms}, np.random.default_rng(0))
    reference = _zoom_blur_reference(frame, zooms)
    assert _mad(out, reference) < 0.25
    assert _max_diff(out, reference) <= 8  # a few pixels on hard edges; 2-5 measured
    assert _mad(out, frame) > 10 * _mad(out, reference)


def test_zoom_blur_non_square_frame_zooms_each_axis() -> None:
    image = scene(96, 128, seed=2)
    for severity in (1, 7):
        zooms = noise_params("zoom_blur", severity)["zooms"]
        reference = _zoom_blur_reference(image, zooms)
        assert _mad(corrupt(image, "zoom_blur", {"zooms": zooms}, np.random.default_rng(0)), reference) < 0.25


def _motion_blur_reference(image: np.ndarray, radius: int, sigma: float, angle: float) -> np.ndarray:
    """ImageMagick's MotionBlurImage: out(x, y) = sum_i k_i in(x + ceil(i cos - 0.5), y + ceil(i sin - 0.5))."""
    h, w = image.shape[:2]
    i = np.arange(2 * radius + 1)
    kernel = np.exp(-(i**2) / (2 * sigma**2))
    kernel /= kernel.sum()
    ys, xs = np.mgrid[0:h, 0:w]
    total = np.zeros(image.shape, np.float64)
    for step, weight in zip(i, kernel, strict=True):
        dx = math.ceil(step * math.cos(math.radians(angle)) - 0.5)
        dy = math.ceil(step * math.sin(math.radians(angle)) - 0.5)
        total += weight * image[np.clip(ys + dy, 0, h - 1), np.clip(xs + dx, 0, w - 1)]
    return np.clip(total + 0.5, 0, 255).astype(np.uint8)


@pytest.mark.parametrize("severity", [1, 4, 7, 10])
def test_motion_blur_matches_imagemagick_formula(frame, severity) -> None:
    params = noise_params("motion_blur", severity)
    for angle in (-45.0, -12.3, 0.0, 30.7, 44.9):
        out = motion_blur(frame, params["radius"], params["sigma"], angle)
        assert _max_diff(out, _motion_blur_reference(frame, params["radius"], params["sigma"], angle)) <= 1


def test_motion_blur_angle_is_drawn_in_plus_minus_45_degrees(frame) -> None:
    params = noise_params("motion_blur", 3)
    out = corrupt(frame, "motion_blur", params, np.random.default_rng(9))
    angle = np.random.default_rng(9).uniform(-45, 45)
    np.testing.assert_array_equal(out, motion_blur(frame, params["radius"], params["sigma"], angle))


def test_motion_blur_trails_a_dot_along_minus_angle() -> None:
    dot = np.zeros((41, 41, 3), np.uint8)
    dot[20, 30] = 255
    out = motion_blur(dot, 5, 2, 0.0)[..., 0]
    weights = np.exp(-(np.arange(11) ** 2) / 8.0)
    expected = np.floor(255 * weights / weights.sum() + 0.5).astype(np.uint8)
    np.testing.assert_array_equal(out[20, 30 - np.arange(11)], expected)  # one-sided: the trail runs to -x
    assert out.sum() == expected.sum()


def test_fog_is_their_formula_on_the_regenerated_map(frame) -> None:
    for severity in (1, 5, 10):
        params = noise_params("fog", severity)
        out = corrupt(frame, "fog", params, np.random.default_rng(severity))
        haze = plasma_fractal(np.random.default_rng(severity), 256, params["decay"]).astype(np.float64)
        x = frame / 255.0
        peak, c0 = x.max(), params["intensity"]
        reference = (np.clip((x + c0 * haze[:224, :224, None]) * peak / (peak + c0), 0, 1) * 255).astype(np.uint8)
        assert _max_diff(out, reference) <= 1 and np.mean(out == reference) > 0.999


def test_fog_map_is_on_the_next_power_of_two() -> None:
    image = scene(96, 130, seed=4)  # max side 130 -> a 256 map
    params = noise_params("fog", 3)
    out = corrupt(image, "fog", params, np.random.default_rng(1))
    haze = plasma_fractal(np.random.default_rng(1), 256, params["decay"])
    np.testing.assert_array_equal(out, liberoplus_noise.fog(image, params["intensity"], haze))


def test_plasma_fractal_has_diamond_square_statistics() -> None:
    smooth = plasma_fractal(np.random.default_rng(0), 256, 3.0)
    rough = plasma_fractal(np.random.default_rng(0), 256, 1.3)
    for height in (smooth, rough):
        assert height.shape == (256, 256) and np.isfinite(height).all()
        assert height.min() == 0.0 and height.max() == 1.0
        assert 0.05 < height.std() < 0.4
    # a smaller decay keeps more fine-scale noise: larger steps between neighbours
    assert np.abs(np.diff(rough, axis=1)).mean() > 3 * np.abs(np.diff(smooth, axis=1)).mean()
    # the map wraps around: across the seam it is as smooth as inside
    seam = np.abs(smooth[:, 0] - smooth[:, -1]).mean()
    assert seam < 3 * np.abs(np.diff(smooth, axis=1)).mean()
    np.testing.assert_array_equal(
        plasma_fractal(np.random.default_rng(5), 64, 2.0), plasma_fractal(np.random.default_rng(5), 64, 2.0)
    )
    for size in (0, 1, 100, 224):
        with pytest.raises(ValueError, match="power of two"):
            plasma_fractal(np.random.default_rng(0), size, 2.0)


def test_glass_shuffle_displacements_are_their_randint() -> None:
    h, w, delta = 40, 50, 3
    sources = liberoplus_noise._shuffle_sources(h, w, delta, 1, np.random.default_rng(0))
    ys, xs = np.divmod(sources, w)
    dy, dx = ys - np.arange(h)[:, None], xs - np.arange(w)[None, :]
    inside = np.zeros((h, w), bool)
    inside[delta + 1 : h - delta + 1, delta + 1 : w - delta + 1] = True  # their range(n - delta, delta, -1)
    assert (dy[~inside] == 0).all() and (dx[~inside] == 0).all()
    for d in (dy[inside], dx[inside]):
        values, counts = np.unique(d, return_counts=True)
        assert values.tolist() == list(range(-delta, delta))  # randint(-delta, delta) excludes +delta
        assert counts.min() > 0.8 * counts.mean()


def _glass_blur_sequential(image: np.ndarray, sigma: float, delta: int, iterations: int, rng) -> np.ndarray:
    """Their glass blur: scikit-image blurs and the sequential in-place swap loop, generalised to any frame size."""
    x = (ndimage.gaussian_filter(image / 255.0, (sigma, sigma, 0), mode="nearest") * 255).astype(np.uint8)
    h, w = x.shape[:2]
    for _ in range(iterations):
        for row in range(h - delta, delta, -1):
            for col in range(w - delta, delta, -1):
                dx, dy = rng.integers(-delta, delta, size=2)
                pixel = x[row, col].copy()
                x[row, col] = x[row + dy, col + dx]
                x[row + dy, col + dx] = pixel
    blurred = ndimage.gaussian_filter(x / 255.0, (sigma, sigma, 0), mode="nearest")
    return (np.clip(blurred, 0, 1) * 255).astype(np.uint8)


def test_glass_blur_is_as_strong_as_their_sequential_swaps() -> None:
    image = scene(64, seed=0)
    for severity in range(1, 11):
        params = noise_params("glass_blur", severity)
        ours = _mad(corrupt(image, "glass_blur", params, np.random.default_rng(severity)), image)
        theirs = _mad(_glass_blur_sequential(image, *params.values(), np.random.default_rng(severity)), image)
        assert 0.75 < ours / theirs < 1.25, (severity, ours, theirs)


def test_frame_cost_table_covers_every_kind_and_severity() -> None:
    table = liberoplus_noise.frame_cost_table(size=32, repeats=1)
    assert list(table) == list(NOISE_KINDS)
    assert all(list(row) == list(range(1, 11)) and all(v > 0 for v in row.values()) for row in table.values())
