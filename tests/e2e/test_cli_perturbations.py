"""`tlcbench gallery`: what a person uses to check the perturbations by eye (their cost: test_perf.py)."""

from __future__ import annotations

from pathlib import Path

import matplotlib.image

from tests.support.cli import run_tlcbench


def test_gallery_has_a_row_per_perturbation_and_a_column_per_level(tmp_path: Path) -> None:
    out = tmp_path / "gallery.png"
    done = run_tlcbench(
        "gallery", "--suite", "libero_goal", "--task", "1", "--perturb", "camera,gaussian_blur", "--levels", "1,5",
        "--size", "64", "--out", str(out), cwd=tmp_path,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "2 perturbations x 2 levels" in done.stdout
    image = matplotlib.image.imread(out)
    assert image.shape[1] > image.shape[0] * 0.5 and image.std() > 0.05  # a real picture, three rows of two


def test_gallery_bad_input_writes_nothing(tmp_path: Path) -> None:
    out = tmp_path / "g.png"
    bad_level = run_tlcbench(
        "gallery", "--suite", "libero_goal", "--task", "1", "--levels", "6", "--out", str(out), cwd=tmp_path
    )
    assert bad_level.returncode == 2 and "1..5" in bad_level.stderr.splitlines()[-1]
    bad_task = run_tlcbench("gallery", "--suite", "libero_goal", "--task", "10", "--out", str(out), cwd=tmp_path)
    assert bad_task.returncode == 2 and "valid 0..9" in bad_task.stderr.splitlines()[-1]
    assert not out.exists()
