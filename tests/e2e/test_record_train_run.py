"""The real path end to end: scripted rollouts -> LeRobotDataset -> lerobot-train tlc_dit -> `tlcbench run`."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
from typer.testing import CliRunner

from tlcbench.bench.cli import app
from tlcbench.policies.tiny import TinyEncoders

MAX_STEPS = 12  # the expert needs ~100 steps to succeed; a dataset does not need successes
LEROBOT_TRAIN = str(Path(sys.executable).parent / "lerobot-train")


def tiny_tlc_dit_flags(encoders: TinyEncoders) -> list[str]:
    """lerobot-train flags for a toy TLC-DiT; images are resized to the tiny CLIP's 64x64 inside the model."""
    flags = {
        "vision_encoder_name": encoders.clip,
        "text_encoder_name": encoders.clip,
        "local_encoder_name": encoders.dinov2,
        "local_image_size": 64,
        "image_resize_shape": "[64,64]",
        "image_crop_shape": "null",
        "hidden_dim": 32,
        "num_layers": 1,
        "num_heads": 2,
        "timestep_embed_dim": 16,
        "num_inference_steps": 2,
        "film_hidden_dim": 16,
        "adapter_hidden_dim": 8,
        "adapter_out_dim": 4,
        "local_condition_dim": 8,
        "device": "cpu",
        "push_to_hub": "false",
    }
    return [f"--policy.{name}={value}" for name, value in flags.items()]


def test_scripted_dataset_trains_tlc_dit_and_the_checkpoint_runs(tiny_encoders: TinyEncoders, tmp_path: Path) -> None:
    from lerobot.datasets import LeRobotDataset

    dataset_dir = tmp_path / "scripted-object"
    recorded = CliRunner().invoke(app, ["record", "--policy", "scripted", "--suite", "libero_object", "--tasks", "0",
                                        "--episodes", "2", "--max-steps", str(MAX_STEPS), "--image-size", "64",
                                        "--out", str(dataset_dir)])  # fmt: skip
    assert recorded.exit_code == 0, recorded.output
    dataset = LeRobotDataset("local/scripted-object", root=dataset_dir)
    assert (dataset.num_episodes, dataset.num_frames) == (2, 2 * MAX_STEPS)
    frame = dataset[3]
    assert frame["observation.images.image"].shape == frame["observation.images.image2"].shape == (3, 64, 64)
    assert frame["observation.state"].shape == (8,) and frame["action"].shape == (7,)
    assert frame["task"] == "pick up the alphabet soup and place it in the basket"

    output = tmp_path / "train"
    # The plain command: the installed lerobot_policy_tlc_dit plugin registers the type (no discover flag).
    command = [LEROBOT_TRAIN, "--policy.type=tlc_dit",
               "--dataset.repo_id=local/scripted-object", f"--dataset.root={dataset_dir}", f"--output_dir={output}",
               "--steps=2", "--batch_size=2", "--num_workers=0", "--wandb.enable=false",
               *tiny_tlc_dit_flags(tiny_encoders)]  # fmt: skip
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": "egl"}
    trained = subprocess.run(command, capture_output=True, text=True, env=env, timeout=600)
    assert trained.returncode == 0, trained.stderr[-3000:]
    checkpoint = output / "checkpoints" / "000002" / "pretrained_model"
    assert json.loads((checkpoint / "config.json").read_text())["type"] == "tlc_dit"

    run_dir = tmp_path / "run"
    ran = CliRunner().invoke(app, ["run", "--policy", "tlc_dit", "--checkpoint", str(checkpoint), "--suite",
                                   "libero_object", "--tasks", "0", "--episodes", "1", "--max-steps", "4",
                                   "--out", str(run_dir)])  # fmt: skip
    assert ran.exit_code == 0, ran.output
    (record,) = [json.loads(line) for line in (run_dir / "episodes.jsonl").read_text().splitlines()]
    assert record["status"] == "ok", record["error"]
    assert record["steps"] == 4 and record["policy"]["name"] == "tlc_dit"
    assert record["policy"]["checkpoint"] == str(checkpoint) and len(record["policy"]["config_digest"]) == 16
    assert np.isfinite(record["policy_s"]) and record["policy_s"] > 0
