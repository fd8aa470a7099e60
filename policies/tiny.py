"""Offline stand-ins for the pretrained encoders: tiny random CLIP, DINOv2 and SmolVLM folders.

LeRobot policies load their encoders by name at construction (`from_pretrained`), so a local folder with a saved
random model and a tokenizer is all they need; every registry entry is then built at toy size (`tiny_settings`).
The tests use them in place of hub weights, and `tlcbench perf` times the harness with them (a policy whose
inference is a small part of a step, so the ratios measure the harness, not the network)::

    encoders = build_tiny_encoders(Path("/tmp/enc"))
    folder = save_untrained("multi_task_dit", Path("/tmp/ckpt"), encoders, n_obs_steps=2, n_action_steps=8)
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tlcbench.bench.core.vocab import TRAINED_IMAGE_SIZE

SMOLVLM_HUB_ID = "HuggingFaceTB/SmolVLM2-500M-Video-Instruct"  # SmolVLA's default backbone
IMAGE_SIZE = 64  # the tests' image size; TLC-DiT's DINOv2 always gets an 8x8 patch grid
# The tokenizers' vocabulary: words of LIBERO instructions (others map to <unk>).
INSTRUCTIONS = (
    "pick up the alphabet soup and place it in the basket",
    "put the black bowl on the plate",
    "open the top drawer of the cabinet and put the bowl inside",
    "turn on the stove and put the cream cheese between the ketchup and the tomato sauce",
)
SMOLVLM_SPECIALS = [
    "<pad>",
    "<unk>",
    "<|im_start|>",
    "<end_of_utterance>",
    "<fake_token_around_image>",
    "<image>",
    "<global-img>",
] + [f"<row_{r}_col_{c}>" for r in range(1, 4) for c in range(1, 4)]


@dataclass(frozen=True)
class TinyEncoders:
    """Local folders standing in for the hub encoders."""

    clip: Path  # the name contains "clip": Multitask DiT insists on it
    dinov2: Path
    smolvlm: Path
    image_size: int = IMAGE_SIZE  # the square images the encoders (and the policies built on them) take


def _word_tokenizer(specials: list[str], bos: str, eos: str) -> Any:
    from tokenizers import Tokenizer, models, normalizers, pre_tokenizers, processors, trainers

    tokenizer = Tokenizer(models.WordLevel(unk_token="<unk>"))
    tokenizer.normalizer = normalizers.Lowercase()
    tokenizer.pre_tokenizer = pre_tokenizers.Whitespace()
    tokenizer.train_from_iterator(INSTRUCTIONS, trainers.WordLevelTrainer(special_tokens=specials))
    # CLIP pools its text at the end token: without one, every instruction would embed as its first word.
    tokenizer.post_processor = processors.TemplateProcessing(
        single=f"{bos} $A {eos}", special_tokens=[(bos, tokenizer.token_to_id(bos)), (eos, tokenizer.token_to_id(eos))]
    )
    return tokenizer


def _fast_tokenizer(specials: list[str], bos: str, eos: str, **extra: Any) -> Any:
    """A transformers tokenizer over the word-level vocabulary, with `specials` first."""
    from transformers import PreTrainedTokenizerFast

    return PreTrainedTokenizerFast(
        tokenizer_object=_word_tokenizer(specials, bos, eos),
        unk_token="<unk>",
        pad_token="<pad>",
        bos_token=bos,
        eos_token=eos,
        **extra,
    )


def _clip_tokenizer() -> Any:
    specials = ["<pad>", "<unk>", "<|startoftext|>", "<|endoftext|>"]
    return _fast_tokenizer(specials, "<|startoftext|>", "<|endoftext|>", model_max_length=77)


def _build_clip(folder: Path, image_size: int) -> None:
    from transformers import CLIPConfig, CLIPModel

    tokenizer = _clip_tokenizer()
    text = {"vocab_size": 64, "hidden_size": 32, "intermediate_size": 64, "num_hidden_layers": 1}
    text |= {"num_attention_heads": 2, "max_position_embeddings": 77, "pad_token_id": 0, "bos_token_id": 2}
    text |= {"eos_token_id": 3}
    vision = {"hidden_size": 32, "intermediate_size": 64, "num_hidden_layers": 1, "num_attention_heads": 2}
    vision |= {"image_size": image_size, "patch_size": 16}
    CLIPModel(CLIPConfig(text_config=text, vision_config=vision, projection_dim=32)).save_pretrained(folder)
    tokenizer.save_pretrained(folder)


def _build_dinov2(folder: Path, image_size: int) -> None:
    from transformers import Dinov2Config, Dinov2Model

    config = Dinov2Config(
        hidden_size=32, num_hidden_layers=1, num_attention_heads=2, image_size=image_size, patch_size=image_size // 8
    )
    Dinov2Model(config).save_pretrained(folder)


def _build_smolvlm(folder: Path, text: dict[str, Any], vision: dict[str, Any], scale_factor: int) -> None:
    """A SmolVLM folder (config, processor, word-level tokenizer; no weights: SmolVLA builds the VLM from its
    config when `load_vlm_weights` is off, as untrained and tiny policies have it)."""
    from transformers import (
        SmolVLMConfig,
        SmolVLMImageProcessor,
        SmolVLMProcessor,
        SmolVLMVideoProcessor,
    )

    tokenizer = _fast_tokenizer(
        SMOLVLM_SPECIALS,
        "<|im_start|>",
        "<end_of_utterance>",
        # SmolVLA reads the image tokens off the tokenizer.
        extra_special_tokens={
            "fake_image_token": "<fake_token_around_image>",
            "image_token": "<image>",
            "global_image_token": "<global-img>",
            "end_of_utterance_token": "<end_of_utterance>",
        },
    )
    image_token = tokenizer.convert_tokens_to_ids("<image>")
    config = SmolVLMConfig(
        text_config=text, vision_config=vision, scale_factor=scale_factor, image_token_id=image_token
    )
    config.save_pretrained(folder)
    image_size = vision["image_size"]
    size = {"longest_edge": image_size}
    images = SmolVLMImageProcessor(do_resize=False, do_image_splitting=False, max_image_size=size, size=size)
    tokens_per_image = (image_size // vision["patch_size"] // scale_factor) ** 2  # after the pixel shuffle
    SmolVLMProcessor(images, tokenizer, SmolVLMVideoProcessor(), image_seq_len=tokens_per_image).save_pretrained(folder)


def _build_tiny_smolvlm(folder: Path, image_size: int) -> None:
    text = {"model_type": "llama", "vocab_size": 128, "hidden_size": 64, "intermediate_size": 128}
    text |= {"num_hidden_layers": 2, "num_attention_heads": 4, "num_key_value_heads": 2, "head_dim": 16}
    text |= {"pad_token_id": 0}
    vision = {"hidden_size": 32, "intermediate_size": 64, "num_hidden_layers": 1, "num_attention_heads": 2}
    vision |= {"image_size": image_size, "patch_size": 16}
    _build_smolvlm(folder, text, vision, scale_factor=2)


def build_tiny_encoders(root: Path, image_size: int = IMAGE_SIZE) -> TinyEncoders:
    """Save the three tiny encoders under `root`, for square images of `image_size` pixels (a multiple of 16)."""
    if image_size % 16:
        raise ValueError(f"image_size must be a multiple of 16 (the patch size), got {image_size}")
    encoders = TinyEncoders(root / "tiny-clip", root / "tiny-dinov2", root / "tiny-smolvlm", image_size)
    _build_clip(encoders.clip, image_size)
    _build_dinov2(encoders.dinov2, image_size)
    _build_tiny_smolvlm(encoders.smolvlm, image_size)
    return encoders


def tiny_settings(name: str, encoders: TinyEncoders) -> dict[str, Any]:
    """Config overrides that build registry entry `name` at toy size on the CPU."""
    settings: dict[str, Any] = {"device": "cpu"}
    if name == "smolvla":
        return settings | {
            "vlm_model_name": str(encoders.smolvlm),
            "resize_imgs_with_padding": (encoders.image_size, encoders.image_size),
            "num_vlm_layers": 2,
            "num_steps": 2,
            "chunk_size": 10,
            "n_action_steps": 5,
        }
    if name == "act":
        return settings | {
            "dim_model": 32,
            "n_heads": 2,
            "dim_feedforward": 64,
            "n_encoder_layers": 1,
            "n_decoder_layers": 1,
            "n_vae_encoder_layers": 1,
            "latent_dim": 8,
            "chunk_size": 10,
            "n_action_steps": 5,
        }
    settings |= {
        "vision_encoder_name": str(encoders.clip),
        "text_encoder_name": str(encoders.clip),
        "hidden_dim": 32,
        "num_layers": 1,
        "num_heads": 2,
        "timestep_embed_dim": 16,
        "image_crop_shape": None,
        "num_inference_steps": 2,
    }
    if name.startswith("tlc_dit"):
        settings |= {
            "local_encoder_name": str(encoders.dinov2),
            "local_image_size": encoders.image_size,
            "film_hidden_dim": 16,
            "adapter_hidden_dim": 8,
            "adapter_out_dim": 4,
            "local_condition_dim": 8,
        }
    return settings


def save_untrained(
    name: str, folder: Path, encoders: TinyEncoders, *, draw_adaln: bool = False, **overrides: Any
) -> Path:
    """Registry entry `name` built at toy size with random weights, saved as a LeRobot `pretrained_model` folder;
    with `draw_adaln`, a Multitask DiT's or TLC-DiT's AdaLN projections are drawn too (`without_adaln_zero`)."""
    from importlib.metadata import entry_points

    # The entry point itself, not the harness's registry: policies import nothing of tlcbench.bench.
    (entry,) = entry_points(group="tlcbench.policies", name=name)
    settings = tiny_settings(name, encoders) | overrides
    policy = entry.load().untrained(image_size=encoders.image_size, **settings)
    return (without_adaln_zero(policy) if draw_adaln else policy).save_pretrained(folder)


def without_adaln_zero(policy: Any, seed: int = 0) -> Any:
    """`policy` with the AdaLN projections of its DiT blocks drawn as any other Linear of theirs is (PyTorch's
    default, from `seed`); returns it. A policy without a DiT (SmolVLA, ACT) is returned as it is.

    LeRobot starts them at zero for training (AdaLN-Zero), so untrained, every block's gates are zero and the
    blocks pass their input through: the actions ignore the observation, and the blocks' arithmetic never reaches
    them. Timings and batch comparisons of random-weight policies need these weights as a trained policy has them,
    non-zero.
    """
    import torch

    dit = getattr(policy.policy, "noise_predictor", None)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        for block in getattr(dit, "transformer_blocks", ()):
            block.adaLN_modulation[-1].reset_parameters()
    return policy


def build_real_size_clip(folder: Path, image_size: int = TRAINED_IMAGE_SIZE) -> Path:
    """A randomly initialised CLIP with ViT-B/16's shapes (Multitask DiT's default encoder), built offline.

    For timing policies at their real size: the weights are random, the shapes and the compute are CLIP-B/16's.
    """
    from transformers import CLIPConfig, CLIPModel

    folder = folder if "clip" in folder.name else folder.with_name(f"{folder.name}-clip")  # Multitask DiT checks
    tokenizer = _clip_tokenizer()
    text = {"pad_token_id": 0, "bos_token_id": 2, "eos_token_id": 3}  # CLIP's text tower otherwise
    vision = {"image_size": image_size, "patch_size": 16}  # ViT-B/16: 768 wide, 12 layers (CLIPConfig's defaults)
    CLIPModel(CLIPConfig(text_config=text, vision_config=vision, projection_dim=512)).save_pretrained(folder)
    tokenizer.save_pretrained(folder)
    return folder


def build_real_size_smolvlm(folder: Path) -> Path:
    """A SmolVLM folder with SmolVLM2-500M's shapes (SmolVLA's default backbone), built offline: SmolVLA built on it
    has its real shapes and compute (512x512 images, 64 tokens each, the first 16 of 32 layers) with random weights.

    The tokenizer is word-level over LIBERO's words, not SmolVLM's BPE: an instruction's token count may differ.
    """
    from tlcbench.policies.param_counts import ENCODER_ARCHITECTURES

    shapes = ENCODER_ARCHITECTURES[SMOLVLM_HUB_ID]["smolvlm"]
    _build_smolvlm(folder, shapes["text"] | {"pad_token_id": 0}, shapes["vision"], shapes["scale_factor"])
    return folder
