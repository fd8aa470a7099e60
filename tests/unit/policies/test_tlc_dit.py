"""TLC-DiT as a LeRobot policy: the local branch of the paper, its ablations, and what stays Multitask DiT's."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from tests.support.tiny_models import fake_observation
from tlcbench.bench.cli import app
from tlcbench.bench.engine.registry import POLICIES
from tlcbench.policies.base import TaskInfo
from tlcbench.policies.tiny import IMAGE_SIZE, TinyEncoders, tiny_settings
from tlcbench.policies.tlc_dit import ABLATIONS, TLCDiTConfig, TLCDiTPolicy
from tlcbench.policies.tlc_dit.modeling_tlc_dit import coord_maps

TASK = TaskInfo("libero_object", 0, "pick_up_the_soup", "pick up the alphabet soup and place it in the basket")
OTHER = "put the black bowl on the plate"


def untrained(name: str, encoders: TinyEncoders, stats: dict | None = None) -> Any:
    return POLICIES.get(name).untrained(stats, image_size=IMAGE_SIZE, **tiny_settings(name, encoders))


def local_maps(policy: Any, observation: dict, instruction: str) -> dict[str, torch.Tensor]:
    policy.reset(np.random.SeedSequence(0), TASK)
    policy.act(observation, instruction)
    return policy.policy.local_feature_maps


@pytest.mark.parametrize("name", list(ABLATIONS))
def test_the_switches_build_the_local_branch_each_ablation_documents(name: str, tiny_encoders: TinyEncoders) -> None:
    flags = ABLATIONS[name]
    policy = untrained(name, tiny_encoders).policy
    config, encoder = policy.config, policy.observation_encoder
    channels, grid = encoder.local_encoder.channels, encoder.local_encoder.grid
    assert (encoder.film is not None) == flags["use_film"]
    assert len(encoder.local_heads) == 2  # one head per camera: the features are view specific
    in_channels = channels + (2 if flags["use_coordconv"] else 0)
    for head in encoder.local_heads:
        assert (head.adapter is not None) == flags["use_cnn_adapter"]
        if head.adapter is not None:
            assert head.adapter.conv3.in_channels == in_channels and head.adapter.conv3.kernel_size == (3, 3)
            assert isinstance(head.adapter.norm, torch.nn.BatchNorm2d) and head.adapter.conv1.kernel_size == (1, 1)
            assert head.projection.in_features == config.adapter_out_dim * grid * grid
        else:  # the map is the (modulated) feature map itself, with the coordinate channels if kept
            assert head.projection.in_features == in_channels * grid * grid
    # z_loc is appended to Multitask DiT's conditioning: one per camera and observation step.
    base = untrained("multi_task_dit", tiny_encoders).policy.observation_encoder.conditioning_dim
    assert encoder.conditioning_dim == base + config.n_obs_steps * 2 * config.local_condition_dim
    assert policy.noise_predictor.cond_dim == encoder.conditioning_dim + config.timestep_embed_dim


def test_film_makes_the_local_map_follow_the_instruction(tiny_encoders: TinyEncoders) -> None:
    observation = fake_observation(np.random.default_rng(0))
    full, no_film = untrained("tlc_dit", tiny_encoders), untrained("tlc_dit_no_film", tiny_encoders)
    # FiLM starts as the identity (zero-initialised output layer): give it trained-looking weights.
    torch.nn.init.normal_(full.policy.observation_encoder.film.mlp[-1].weight, std=0.5)
    maps = [local_maps(full, observation, text) for text in (TASK.instruction, OTHER)]
    assert not torch.allclose(maps[0]["observation.images.image"], maps[1]["observation.images.image"])
    maps = [local_maps(no_film, observation, text) for text in (TASK.instruction, OTHER)]
    torch.testing.assert_close(maps[0]["observation.images.image"], maps[1]["observation.images.image"])


def test_the_local_maps_of_the_last_inference_are_kept_per_camera(tiny_encoders: TinyEncoders) -> None:
    policy = untrained("tlc_dit", tiny_encoders)
    assert policy.policy.local_feature_maps == {}
    maps = local_maps(policy, fake_observation(np.random.default_rng(1)), TASK.instruction)
    grid = IMAGE_SIZE // 8
    assert {key: tuple(m.shape) for key, m in maps.items()} == {
        "observation.images.image": (4, grid, grid),
        "observation.images.image2": (4, grid, grid),
    }


def test_coordinate_maps_span_minus_one_to_one_along_width_and_height() -> None:
    maps = coord_maps(2, 3, 5, torch.zeros(1))
    assert maps.shape == (2, 2, 3, 5)
    torch.testing.assert_close(maps[0, 0, 1], torch.linspace(-1, 1, 5))  # X along the width
    torch.testing.assert_close(maps[0, 1, :, 2], torch.linspace(-1, 1, 3))  # Y along the height


def test_dinov2_gets_unnormalised_pixels_and_normalises_them_itself(
    tiny_encoders: TinyEncoders, libero_stats: dict
) -> None:
    policy = untrained("tlc_dit", tiny_encoders, libero_stats)
    image = torch.rand(1, 3, IMAGE_SIZE, IMAGE_SIZE)
    batch = {"observation.images.image": image, "observation.images.image2": image, "task": [TASK.instruction]}
    batch["observation.state"] = torch.zeros(1, 8)
    out = policy.preprocessor(batch)
    torch.testing.assert_close(out["observation.local_images.image"], image)  # for DINOv2: still in [0, 1]
    torch.testing.assert_close(out["observation.images.image"], (image - 0.45) / 0.25)  # for CLIP: dataset stats
    encoder = policy.policy.observation_encoder.local_encoder
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1).expand(1, 3, IMAGE_SIZE, IMAGE_SIZE)
    expected = encoder.model(pixel_values=torch.zeros(1, 3, IMAGE_SIZE, IMAGE_SIZE)).last_hidden_state[:, 1:]
    torch.testing.assert_close(encoder(mean).flatten(2).transpose(1, 2), expected)


def test_dinov2_and_clip_text_are_frozen_and_clip_vision_keeps_its_lower_learning_rate(
    tiny_encoders: TinyEncoders,
) -> None:
    policy = untrained("tlc_dit", tiny_encoders).policy
    encoder = policy.observation_encoder
    assert not any(p.requires_grad for p in encoder.local_encoder.parameters())
    assert not any(p.requires_grad for p in encoder.text_encoder.text_encoder.parameters())
    main, vision = policy.get_optim_params()
    assert vision["lr"] == pytest.approx(policy.config.optimizer_lr * 0.1)
    assert {id(p) for p in vision["params"]} == {id(p) for p in encoder.vision_encoder.parameters()}
    local = [*encoder.film.parameters(), *encoder.local_heads.parameters()]
    assert {id(p) for p in local} <= {id(p) for p in main["params"]}
    policy.train()
    assert not encoder.local_encoder.model.training  # frozen: stays in eval mode while the rest trains


def test_lerobot_resolves_tlc_dit_like_its_own_policies() -> None:
    from lerobot.configs.parser import load_plugin
    from lerobot.policies.factory import get_policy_class, make_policy_config

    load_plugin("tlcbench.policies.tlc_dit")  # what --policy.discover_packages_path does
    assert get_policy_class("tlc_dit") is TLCDiTPolicy
    config = make_policy_config("tlc_dit")
    assert isinstance(config, TLCDiTConfig) and config.type == "tlc_dit"
    assert (config.hidden_dim, config.num_layers, config.num_heads, config.dropout) == (512, 6, 8, 0.1)
    assert (config.timestep_embed_dim, config.rope_base, config.use_rope) == (256, 1e4, True)
    assert (config.n_obs_steps, config.horizon, config.n_action_steps) == (2, 16, 8)
    assert config.image_crop_shape == (224, 224) and config.local_image_size == 224
    with pytest.raises(ValueError, match="local_image_size must be positive, got 0"):
        TLCDiTConfig(local_image_size=0)


@pytest.mark.parametrize(
    ("name", "low", "high"),
    [("multi_task_dit", 0.24e9, 0.26e9), ("tlc_dit", 0.28e9, 0.30e9), ("smolvla", 0.449e9, 0.451e9)],
)
def test_policies_info_counts_the_paper_sizes(name: str, low: float, high: float) -> None:
    """SmolVLA: 0.45B as published, its ~100M action expert trainable, the VLM (16 of SmolVLM2-500M's layers)
    frozen; the others as the paper's Table 1."""
    result = CliRunner().invoke(app, ["policies", "info", name])
    assert result.exit_code == 0, result.output
    lines = result.stdout.splitlines()
    total = int(lines[0].split(": ")[1].split(" ")[0].replace(",", ""))
    trainable, frozen = (int(line.split()[1].replace(",", "")) for line in lines[1:3])
    assert low < total < high and trainable + frozen == total
    clip_text, dinov2, smolvlm = 63_165_952, 22_056_576, 350_165_184
    assert frozen == {"multi_task_dit": clip_text, "tlc_dit": clip_text + dinov2, "smolvla": smolvlm}[name]
