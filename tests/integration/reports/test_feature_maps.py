"""The feature-map figure: its panel layout from synthetic arrays; `tlcbench maps` end to end on tiny checkpoints."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib.image
import numpy as np
import pytest
from typer.testing import CliRunner

from tlcbench.bench.cli import app
from tlcbench.policies.tiny import TinyEncoders, save_untrained
from tlcbench.reports.feature_maps import (
    PANELS,
    MapCell,
    MapRow,
    feature_maps_figure,
    map_intensity,
    normalise,
    overlay,
    upsample,
)

CAMERAS = ("agentview", "robot0_eye_in_hand")


def synthetic_rows(checkpoints: list[str], conditions: list[str]) -> list[MapRow]:
    rng = np.random.default_rng(0)

    def views() -> dict[str, tuple[np.ndarray, np.ndarray]]:
        return {
            camera: (rng.integers(0, 256, size=(32, 32, 3), dtype=np.uint8), rng.normal(size=(4, 4)))
            for camera in CAMERAS
        }

    return [MapRow(row, [MapCell(column, views()) for column in conditions]) for row in checkpoints]


# -- The figure from arrays --


def test_the_figure_has_rgb_overlay_and_map_per_camera_in_each_cell() -> None:
    rows = synthetic_rows(["tlc_dit", "tlc_dit_no_film"], ["unperturbed", "gaussian_blur L3", "lighting L3"])
    figure = feature_maps_figure(rows, title="libero_goal task 1: open the middle drawer")
    axes = figure.axes
    n_rows, n_columns = len(CAMERAS) * 2, len(PANELS) * 3
    assert len(axes) == n_rows * n_columns == 36
    grid = np.array(axes).reshape(n_rows, n_columns)
    # First camera row of each checkpoint: "<condition>\n<panel>" over each panel, in the conditions' order.
    for first in (0, len(CAMERAS)):
        titles = [ax.get_title() for ax in grid[first]]
        assert titles == [f"{c}\n{p}" for c in ("unperturbed", "gaussian_blur L3", "lighting L3") for p in PANELS]
    assert all(ax.get_title() == "" for ax in grid[1])  # the second camera's panels are untitled
    # The leftmost panel of every camera row names the checkpoint and the camera; other panels no label.
    labels = [ax.get_ylabel() for ax in grid[:, 0]]
    assert labels == [f"{row}\n{camera}" for row in ("tlc_dit", "tlc_dit_no_film") for camera in CAMERAS]
    assert all(ax.get_ylabel() == "" for ax in grid[:, 1:].flat)
    assert figure.get_suptitle() == "libero_goal task 1: open the middle drawer"
    # Panels: the RGB as given, the overlay at image size, the map at its own grid on a blue-to-red colormap.
    rgb, local = rows[1].cells[2].views["robot0_eye_in_hand"]
    panels = grid[3, 6:9]
    np.testing.assert_array_equal(panels[0].get_images()[0].get_array(), rgb)
    assert panels[1].get_images()[0].get_array().shape == (32, 32, 3)
    shown = panels[2].get_images()[0]
    np.testing.assert_allclose(shown.get_array(), normalise(local))
    assert shown.get_cmap().name == "jet" and shown.get_clim() == (0.0, 1.0)


def test_one_checkpoint_and_one_condition_make_one_cell() -> None:
    figure = feature_maps_figure(synthetic_rows(["tlc_dit"], ["unperturbed"]))
    assert len(figure.axes) == len(CAMERAS) * len(PANELS)
    assert [ax.get_title() for ax in figure.axes[:3]] == [f"unperturbed\n{p}" for p in PANELS]


def test_ragged_or_malformed_rows_are_refused() -> None:
    rows = synthetic_rows(["a", "b"], ["unperturbed", "fog L3"])
    with pytest.raises(ValueError, match="columns"):
        feature_maps_figure([rows[0], MapRow("b", rows[1].cells[:1])])
    with pytest.raises(ValueError, match="cameras"):
        feature_maps_figure([rows[0], MapRow("b", [rows[1].cells[0], MapCell("fog L3", {})])])
    bad = MapCell("unperturbed", {"agentview": (np.zeros((8, 8), np.uint8), np.zeros((2, 2)))})
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        feature_maps_figure([MapRow("a", [bad])])
    with pytest.raises(ValueError, match="at least one"):
        feature_maps_figure([])


def test_map_arrays_reduce_normalise_and_upsample() -> None:
    feature_map = np.zeros((3, 2, 2))
    feature_map[:, 0, 1] = [3.0, 4.0, 0.0]
    np.testing.assert_allclose(map_intensity(feature_map), [[0.0, 5.0], [0.0, 0.0]])
    with pytest.raises(ValueError, match=r"\(C, h, w\)"):
        map_intensity(np.zeros((2, 2)))
    np.testing.assert_allclose(normalise(np.array([[2.0, 4.0], [6.0, 10.0]])), [[0.0, 0.25], [0.5, 1.0]])
    assert not normalise(np.full((3, 3), 7.0)).any()  # a flat map: nothing stands out
    big = upsample(np.array([[0.0, 1.0], [2.0, 3.0]]), (8, 6))
    assert big.shape == (8, 6) and big[0, 0] == 0.0 and big[-1, -1] == 3.0
    assert np.all(np.diff(big, axis=0) >= 0) and np.all(np.diff(big, axis=1) >= 0)  # bilinear: monotone here
    np.testing.assert_allclose(upsample(np.eye(3), (3, 3)), np.eye(3))  # same size: unchanged
    blended = overlay(np.full((8, 8, 3), 255, np.uint8), np.zeros((2, 2)), alpha=0.5)
    # Half white, half the colormap's low end (jet: dark blue).
    np.testing.assert_allclose(blended, np.broadcast_to([0.5, 0.5, 0.75], (8, 8, 3)))


# -- tlcbench maps --


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory: pytest.TempPathFactory, tiny_encoders: TinyEncoders) -> dict[str, Path]:
    """Tiny random TLC-DiT checkpoints (full model and the no-FiLM ablation), built offline."""
    root = tmp_path_factory.mktemp("maps")
    return {
        name: save_untrained(name, root / name / "pretrained_model", tiny_encoders)
        for name in ("tlc_dit", "tlc_dit_no_film")
    }


def fails_with(args: list[str], message: str) -> None:
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], lines


def test_maps_draws_checkpoints_by_conditions(checkpoints: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "figures" / "maps.png"
    out.parent.mkdir()
    args: list[Any] = ["maps", "--policy", "tlc_dit", "--checkpoint", checkpoints["tlc_dit"]]
    args += ["--policy", "tlc_dit_no_film", "--checkpoint", checkpoints["tlc_dit_no_film"]]
    args += ["--suite", "libero_goal", "--task", "1", "--perturb", "gaussian_blur", "--levels", "5", "--out", out]
    result = CliRunner().invoke(app, [str(a) for a in args])
    assert result.exit_code == 0, result.output
    assert "2 checkpoint(s) x 2 condition(s)" in result.stdout
    image = matplotlib.image.imread(out)
    # Two rows of two cameras under six panels: wider than tall, and a real picture.
    assert image.shape[1] > image.shape[0] and image.std() > 0.05


def test_maps_bad_input_is_one_line_and_writes_nothing(checkpoints: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "maps.png"
    task = ["--suite", "libero_goal", "--task", "1", "--out", str(out)]
    full = ["--checkpoint", str(checkpoints["tlc_dit"])]
    fails_with(["maps", "--policy", "act", *full, *task], "keeps no local feature maps")
    fails_with(["maps", "--policy", "tlc_dit", "--checkpoint", str(tmp_path / "nothing"), *task], "nothing")
    # A no-FiLM checkpoint under --policy tlc_dit: the adapter names the entry that fits.
    no_film = ["--checkpoint", str(checkpoints["tlc_dit_no_film"])]
    fails_with(["maps", "--policy", "tlc_dit", *full, *no_film, *task], "use --policy tlc_dit_no_film")
    fails_with(["maps", "--policy", "tlc_dit", *full, *task, "--perturb", "gaussian_blur", "--levels", "6"], "1..5")
    fails_with(["maps", "--policy", "tlc_dit", *full, *task, "--perturb", "blurr"], "blurr")
    fails_with(["maps", "--policy", "tlc_dit", *full, *task[:3], "10", *task[4:]], "valid 0..9")
    fails_with(["maps", "--policy", "tlc_dit", *full, *task[:-1], str(tmp_path / "maps.svg")], ".png")
    assert not out.exists() and list(tmp_path.iterdir()) == []
