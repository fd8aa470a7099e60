"""The LeRobot adapter: every weight policy of the registry trains, acts, round-trips a checkpoint, loads strictly."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from tests.support.tiny_models import fake_observation
from tlcbench.bench.engine.registry import POLICIES, build_policy
from tlcbench.policies.base import TaskInfo
from tlcbench.policies.lerobot_adapter import CheckpointError, LeRobotPolicy
from tlcbench.policies.libero_contract import frame_needed, libero_to_lerobot
from tlcbench.policies.tiny import IMAGE_SIZE, TinyEncoders, tiny_settings

WEIGHT_POLICIES = [
    "smolvla",
    "multi_task_dit",
    "act",
    "tlc_dit",
    "tlc_dit_no_coordconv",
    "tlc_dit_no_adapter",
    "tlc_dit_no_film_no_cnn",
    "tlc_dit_no_film",
    "tlc_dit_no_film_no_coord",
]
TASK = TaskInfo("libero_object", 0, "pick_up_the_soup", "pick up the alphabet soup and place it in the basket")


def untrained(name: str, encoders: TinyEncoders, stats: dict, **overrides: Any) -> LeRobotPolicy:
    cls = POLICIES.get(name)
    return cls.untrained(stats, image_size=IMAGE_SIZE, **{**tiny_settings(name, encoders), **overrides})


def training_batch(config: Any, batch_size: int = 2) -> dict[str, Any]:
    """A random batch shaped as lerobot-train's dataloader shapes it for this config."""
    obs_steps = config.observation_delta_indices
    lead = (batch_size,) if obs_steps is None else (batch_size, len(obs_steps))
    horizon = len(config.action_delta_indices)
    batch: dict[str, Any] = {key: torch.rand(*lead, 3, IMAGE_SIZE, IMAGE_SIZE) for key in config.image_features}
    batch["observation.state"] = torch.randn(*lead, 8)
    batch["action"] = torch.rand(batch_size, horizon, 7) * 2 - 1
    batch["action_is_pad"] = torch.zeros(batch_size, horizon, dtype=torch.bool)
    batch["task"] = [TASK.instruction] * batch_size
    return batch


def rollout(policy: LeRobotPolicy, steps: int, seed: int = 0) -> np.ndarray:
    """Actions over `steps` steps, with camera images only where the policy asks for them."""
    rng = np.random.default_rng(123)
    policy.reset(np.random.SeedSequence(seed), TASK)
    actions = []
    for step in range(steps):
        observation = fake_observation(rng, pixels=policy.needs_frame(step))
        actions.append(policy.act(observation, TASK.instruction))
    return np.stack(actions)


def save(policy: LeRobotPolicy, folder: Path) -> Path:
    return policy.save_pretrained(folder)


@pytest.mark.parametrize("name", WEIGHT_POLICIES)
def test_every_entry_trains_and_acts(name: str, tiny_encoders: TinyEncoders, libero_stats: dict) -> None:
    policy = untrained(name, tiny_encoders, libero_stats)
    assert set(policy.cameras) == {"agentview", "robot0_eye_in_hand"}
    model = policy.policy
    model.train()
    loss, _ = model.forward(policy.preprocessor(training_batch(model.config)))
    loss.backward()
    assert torch.isfinite(loss) and loss.item() > 0
    assert any(p.grad is not None for p in model.parameters() if p.requires_grad)
    actions = rollout(policy, steps=2 * policy.n_action_steps + 1)
    assert actions.shape == (2 * policy.n_action_steps + 1, 7)
    assert np.isfinite(actions).all()


@pytest.mark.parametrize("name", WEIGHT_POLICIES)
def test_saved_checkpoint_loads_through_the_registry_with_identical_actions(
    name: str, tiny_encoders: TinyEncoders, libero_stats: dict, tmp_path: Path
) -> None:
    live = untrained(name, tiny_encoders, libero_stats)
    folder = save(live, tmp_path / "pretrained_model")
    loaded = build_policy(name, str(folder))
    assert loaded.identity.checkpoint == str(folder) and len(loaded.identity.config_digest) == 16
    steps = 2 * live.n_action_steps
    np.testing.assert_array_equal(rollout(live, steps, seed=7), rollout(loaded, steps, seed=7))
    assert not np.array_equal(rollout(loaded, steps, seed=7), rollout(loaded, steps, seed=8)) or name == "act"


def test_frames_are_rendered_only_for_the_observations_a_plan_uses() -> None:
    # 2 observation steps, 8 executed actions: plans at 0, 8, 16 from frames (7, 8), (15, 16).
    assert [t for t in range(20) if frame_needed(t, 2, 8)] == [0, 7, 8, 15, 16]
    assert [t for t in range(120) if frame_needed(t, 1, 50)] == [0, 50, 100]
    assert all(frame_needed(t, 1, 1) for t in range(5))


def test_a_plan_from_an_unrendered_frame_is_refused(tiny_encoders: TinyEncoders, libero_stats: dict) -> None:
    policy = untrained("tlc_dit", tiny_encoders, libero_stats)
    rng = np.random.default_rng(0)
    policy.reset(np.random.SeedSequence(0), TASK)
    for step in range(policy.n_action_steps):  # step 7 should have carried a frame for the plan at step 8
        policy.act(fake_observation(rng, pixels=step == 0), TASK.instruction)
    with pytest.raises(RuntimeError, match="not rendered"):
        policy.act(fake_observation(rng), TASK.instruction)


def test_libero_contract_flips_images_and_builds_the_8_dim_state() -> None:
    observation = fake_observation(np.random.default_rng(1))
    batch = libero_to_lerobot(observation, TASK.instruction)
    image = observation["pixels"]["image"]
    expected = torch.from_numpy(image[::-1, ::-1].copy()).permute(2, 0, 1).float() / 255
    torch.testing.assert_close(batch["observation.images.image"][0], expected)
    state = batch["observation.state"][0]
    assert state.shape == (8,)
    np.testing.assert_allclose(state[:3], observation["robot_state"]["eef"]["pos"], rtol=1e-6)
    np.testing.assert_allclose(state[6:], observation["robot_state"]["gripper"]["qpos"], rtol=1e-6)
    assert batch["task"] == [TASK.instruction]


# -- Refused checkpoints --


def test_a_checkpoint_with_a_missing_tensor_is_refused(
    tiny_encoders: TinyEncoders, libero_stats: dict, tmp_path: Path
) -> None:
    from safetensors.torch import load_file, save_file

    folder = save(untrained("tlc_dit", tiny_encoders, libero_stats), tmp_path / "pretrained_model")
    tensors = load_file(folder / "model.safetensors")
    dropped = next(k for k in tensors if "local_heads.0.projection" in k)
    save_file({k: v for k, v in tensors.items() if k != dropped}, folder / "model.safetensors")
    with pytest.raises(CheckpointError, match=rf"1 tensor\(s\) missing \({dropped}\)"):
        build_policy("tlc_dit", str(folder))


def test_a_checkpoint_of_another_policy_is_refused_naming_the_right_entry(
    tiny_encoders: TinyEncoders, libero_stats: dict, tmp_path: Path
) -> None:
    act = save(untrained("act", tiny_encoders, libero_stats), tmp_path / "act")
    with pytest.raises(CheckpointError, match="is a 'act' policy, not 'smolvla'"):
        build_policy("smolvla", str(act))
    full = save(untrained("tlc_dit", tiny_encoders, libero_stats), tmp_path / "tlc")
    with pytest.raises(CheckpointError, match=r"use --policy tlc_dit$"):
        build_policy("tlc_dit_no_film", str(full))
    assert build_policy("lerobot", str(act)).identity.name == "lerobot"  # the generic entry takes any type


def test_features_that_do_not_fit_libero_name_what_the_checkpoint_expects(
    tiny_encoders: TinyEncoders, libero_stats: dict, tmp_path: Path
) -> None:
    folder = save(untrained("act", tiny_encoders, libero_stats), tmp_path / "pretrained_model")
    config = json.loads((folder / "config.json").read_text())
    config["input_features"]["observation.state"]["shape"] = [14]
    config["input_features"]["observation.images.top"] = config["input_features"].pop("observation.images.image2")
    (folder / "config.json").write_text(json.dumps(config))
    with pytest.raises(CheckpointError, match=r"camera\(s\) observation.images.top \(3, 64, 64\)"):
        build_policy("act", str(folder))


def test_bad_checkpoint_arguments_say_what_is_wrong(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="needs --checkpoint"):
        build_policy("smolvla")
    (tmp_path / "run" / "checkpoints" / "last" / "pretrained_model").mkdir(parents=True)
    (tmp_path / "run" / "checkpoints" / "last" / "pretrained_model" / "config.json").write_text("{}")
    with pytest.raises(CheckpointError, match=r"lacks config.json.*did you mean .*checkpoints/last/pretrained_model"):
        build_policy("tlc_dit", str(tmp_path / "run"))
    with pytest.raises(
        CheckpointError,
        match="no folder 'tlcbench-tests/no-such-policy' here, and it cannot be fetched from the Hugging Face Hub",
    ):
        build_policy("tlc_dit", "tlcbench-tests/no-such-policy")
