"""Bad policy input on the command line: one line `error: ...`, exit code 2, nothing written."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from tlcbench.bench.cli import app
from tlcbench.policies.tiny import TinyEncoders, save_untrained

RUN = ["run", "--suite", "libero_object", "--tasks", "0", "--episodes", "1", "--max-steps", "2"]


def fails_with(args: list[str], message: str) -> None:
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], lines


@pytest.fixture
def act_checkpoint(tiny_encoders: TinyEncoders, tmp_path: Path) -> Path:
    return save_untrained("act", tmp_path / "act" / "pretrained_model", tiny_encoders)


def test_run_refuses_bad_checkpoints_in_one_line(act_checkpoint: Path, tmp_path: Path) -> None:
    out = ["--out", str(tmp_path / "out")]
    fails_with([*RUN, "--policy", "smolvla", *out], "needs --checkpoint")
    fails_with([*RUN, "--policy", "act", "--checkpoint", str(act_checkpoint.parent), *out], "lacks config.json")
    fails_with([*RUN, "--policy", "smolvla", "--checkpoint", str(act_checkpoint), *out], "is a 'act' policy")
    fails_with([*RUN, "--policy", "act", "--checkpoint", "tlcbench-tests/nothing-here", *out], "cannot be fetched")
    assert not (tmp_path / "out").exists()


def test_record_and_info_refuse_bad_input_in_one_line(tmp_path: Path) -> None:
    record = ["record", "--suite", "libero_object", "--episodes", "1"]
    fails_with([*record, "--policy", "scripted", "--out", str(tmp_path)], "already exists")
    fails_with([*record, "--policy", "scripted", "--tasks", "0", "--image-size", "8", "--out", str(tmp_path / "d")],
               "--image-size")  # fmt: skip
    fails_with([*record, "--policy", "scripted", "--tasks", "0", "--out", str(tmp_path / "d"), "--episodes", "0"],
               "--episodes")  # fmt: skip
    fails_with(["policies", "info", "zero"], "no parameters")
    fails_with(["policies", "info", "tlc_ditt"], "did you mean 'tlc_dit'")


def test_run_renders_at_image_size_and_says_when_the_checkpoint_was_trained_on_another(
    act_checkpoint: Path, tmp_path: Path
) -> None:
    import json

    features = json.loads((act_checkpoint / "config.json").read_text())["input_features"]
    trained = features["observation.images.image"]["shape"][1]
    out = tmp_path / "out"
    args = [*RUN, "--policy", "act", "--checkpoint", str(act_checkpoint), "--image-size", "48", "--out", str(out)]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    assert f"note: act was trained on {trained}x{trained} images; the cameras render 48x48 (--image-size)" in (
        result.stderr
    )
    assert json.loads((out / "manifest.json").read_text())["spec"]["image_size"] == 48
    result = CliRunner().invoke(app, [*args[:-4], "--image-size", str(trained), "--out", str(tmp_path / "same")])
    assert result.exit_code == 0 and "was trained on" not in result.stderr
