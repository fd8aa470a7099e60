"""Parameter counts of policies at their real sizes, without downloading any weights.

The encoders LeRobot policies load by hub id (CLIP ViT-B/16, DINOv2 ViT-S/14) are built from their published
architecture with random weights instead, on PyTorch's meta device (shapes only, no memory)::

    with random_weight_encoders(), torch.device("meta"):
        policy = MultiTaskDiTPolicy(config)
    count_parameters(policy)  # ParameterCounts(trainable=..., frozen=...)
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from unittest import mock

from torch import nn

__all__ = ["ENCODER_ARCHITECTURES", "ParameterCounts", "count_parameters", "random_weight_encoders"]

# Published architectures of the hub encoders the registry's policies name by default.
ENCODER_ARCHITECTURES: dict[str, dict[str, Any]] = {
    "openai/clip-vit-base-patch16": {
        "vision": {
            "hidden_size": 768,
            "intermediate_size": 3072,
            "num_hidden_layers": 12,
            "num_attention_heads": 12,
            "image_size": 224,
            "patch_size": 16,
        },
        "text": {
            "vocab_size": 49408,
            "hidden_size": 512,
            "intermediate_size": 2048,
            "num_hidden_layers": 12,
            "num_attention_heads": 8,
            "max_position_embeddings": 77,
        },
    },
    # SmolVLA's backbone: SmolLM2-360M's decoder (SmolVLA keeps its first 16 layers) and SigLIP-B/16 at 512x512,
    # whose 1,024 patches a pixel shuffle of 4 folds into 64 tokens.
    "HuggingFaceTB/SmolVLM2-500M-Video-Instruct": {
        "smolvlm": {
            "text": {
                "model_type": "llama",
                "vocab_size": 49280,
                "hidden_size": 960,
                "intermediate_size": 2560,
                "num_hidden_layers": 32,
                "num_attention_heads": 15,
                "num_key_value_heads": 5,
                "head_dim": 64,
                "max_position_embeddings": 8192,
                "rope_theta": 100000.0,
            },
            "vision": {
                "hidden_size": 768,
                "intermediate_size": 3072,
                "num_hidden_layers": 12,
                "num_attention_heads": 12,
                "image_size": 512,
                "patch_size": 16,
            },
            "scale_factor": 4,
        }
    },
    "facebook/dinov2-small": {
        "dinov2": {
            "hidden_size": 384,
            "num_hidden_layers": 12,
            "num_attention_heads": 6,
            "mlp_ratio": 4,
            "image_size": 518,
            "patch_size": 14,
        }
    },
}


@dataclass(frozen=True)
class ParameterCounts:
    """Parameters of a model, split by whether the optimiser updates them."""

    trainable: int
    frozen: int

    @property
    def total(self) -> int:
        return self.trainable + self.frozen


def count_parameters(model: nn.Module) -> ParameterCounts:
    """Trainable and frozen parameter counts (shared tensors counted once)."""
    trainable = frozen = 0
    for param in model.parameters():  # parameters() already yields a shared tensor once
        if param.requires_grad:
            trainable += param.numel()
        else:
            frozen += param.numel()
    return ParameterCounts(trainable, frozen)


def _random_builder(kind: str, original: Callable[..., Any]) -> Callable[..., Any]:
    from transformers import CLIPTextConfig, CLIPTextModel, CLIPVisionConfig, CLIPVisionModel, Dinov2Config, Dinov2Model

    models = {"vision": (CLIPVisionModel, CLIPVisionConfig), "text": (CLIPTextModel, CLIPTextConfig)}
    models["dinov2"] = (Dinov2Model, Dinov2Config)
    model_cls, config_cls = models[kind]

    def build(name_or_path: str, *args: Any, **kwargs: Any) -> Any:
        architecture = ENCODER_ARCHITECTURES.get(str(name_or_path), {}).get(kind)
        if architecture is None or Path(str(name_or_path)).exists():
            return original(name_or_path, *args, **kwargs)  # a local folder or an unknown id: load it as usual
        return model_cls(config_cls(**architecture))

    return build


@contextlib.contextmanager
def random_weight_encoders() -> Iterator[None]:
    """While active, `from_pretrained` of a known hub encoder builds its architecture with random weights."""
    from transformers import CLIPTextModel, CLIPVisionModel, Dinov2Model

    with contextlib.ExitStack() as stack:
        for model_cls, kind in ((CLIPVisionModel, "vision"), (CLIPTextModel, "text"), (Dinov2Model, "dinov2")):
            builder = _random_builder(kind, model_cls.from_pretrained)
            stack.enter_context(mock.patch.object(model_cls, "from_pretrained", builder))
        yield
