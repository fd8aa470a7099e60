"""LeRobot checkpoints: find them (local folder or hub id), check them, load them strictly.

A checkpoint is a LeRobot `pretrained_model` folder: config.json, model.safetensors and the saved pre/post
processors. A hub id is first downloaded to such a folder, so both take the same path from there. LeRobot itself
loads weights with strict=False and only logs what is missing; here a missing or unexpected tensor, an unreadable
config or features that don't fit LIBERO raise `CheckpointError` naming what the checkpoint expects::

    folder = resolve_checkpoint("outputs/train/tlc_dit/checkpoints/last/pretrained_model")
    policy, preprocessor, postprocessor = load_checkpoint(folder, device="cpu")
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import re
from collections.abc import Collection, Iterator
from pathlib import Path
from typing import Any

from tlcbench.bench.core.errors import UsageError
from tlcbench.policies.libero_contract import FeatureMismatchError, check_libero_features

__all__ = [
    "CheckpointError",
    "check_encoders_reachable",
    "checkpoint_config",
    "checkpoint_digest",
    "default_device",
    "load_checkpoint",
    "quiet_loading",
    "register_policy_type",
    "resolve_checkpoint",
]

CHECKPOINT_FILES = ("config.json", "model.safetensors", "policy_preprocessor.json", "policy_postprocessor.json")
# Config fields through which LeRobot policies name pretrained models they load at construction.
ENCODER_FIELDS = ("vision_encoder_name", "text_encoder_name", "local_encoder_name", "vlm_model_name")
_HUB_ID = re.compile(r"^[A-Za-z0-9][\w.-]*/[\w.-]+$")


class CheckpointError(UsageError):
    """A checkpoint that can't be used: not found, incomplete, of another policy, or not fitting LIBERO."""


# -- Checkpoints --


def _folder_hint(folder: Path) -> str:
    for inner in (folder / "pretrained_model", folder / "checkpoints" / "last" / "pretrained_model"):
        if (inner / "config.json").is_file():
            return f"; did you mean {inner}?"
    return ""


def resolve_checkpoint(checkpoint: str) -> Path:
    """The local `pretrained_model` folder of a checkpoint: the folder itself, or a hub id's downloaded copy."""
    path = Path(checkpoint).expanduser()
    if not path.exists():
        if not _HUB_ID.match(checkpoint):
            raise CheckpointError(f"checkpoint '{checkpoint}' is neither a folder nor a hub id (owner/name)")
        from huggingface_hub import snapshot_download

        try:
            path = Path(snapshot_download(repo_id=checkpoint, allow_patterns=["*.json", "*.safetensors"]))
        except Exception as exc:  # offline, unknown id, gated: one line says which
            reason = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
            raise CheckpointError(
                f"no folder '{checkpoint}' here, and it cannot be fetched from the Hugging Face Hub ({reason}); "
                "pass a local pretrained_model folder instead"
            ) from exc
    if not path.is_dir():
        raise CheckpointError(f"checkpoint {path} is a file; expected a LeRobot pretrained_model folder")
    missing = [name for name in CHECKPOINT_FILES if not (path / name).is_file()]
    if missing:
        raise CheckpointError(
            f"{path} is not a LeRobot pretrained_model folder: it lacks {', '.join(missing)}{_folder_hint(path)}"
        )
    return path


def check_encoders_reachable(config: Any, skip: Collection[str] = ()) -> None:
    """CheckpointError, quickly, for an encoder the config names that is neither local, cached nor fetchable.

    Without it, transformers retries an unreachable hub for about a minute before it gives up.
    """
    from huggingface_hub import snapshot_download, try_to_load_from_cache

    for field in ENCODER_FIELDS:
        name = getattr(config, field, None)
        if not name or name in skip or Path(name).exists():
            continue
        if isinstance(try_to_load_from_cache(name, "config.json"), str):  # fetched before
            continue
        try:
            snapshot_download(repo_id=name, allow_patterns=["config.json"])
        except Exception as exc:
            reason = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
            raise CheckpointError(
                f"{field} '{name}' is neither a local folder nor reachable on the Hugging Face Hub ({reason})"
            ) from exc


def checkpoint_config(folder: Path) -> dict[str, Any]:
    """A checkpoint's config.json, which must name its policy type."""
    try:
        config = json.loads((folder / "config.json").read_text())
    except (OSError, ValueError) as exc:
        raise CheckpointError(f"{folder / 'config.json'} is not a readable policy config: {exc}") from exc
    if not isinstance(config, dict) or not isinstance(config.get("type"), str):
        raise CheckpointError(f"{folder / 'config.json'} names no policy type")
    return config


def checkpoint_digest(folder: Path) -> str:
    """16 hex digits of the files that decide the policy's actions (weights, config, processors)."""
    digest = hashlib.sha256()
    names = set(CHECKPOINT_FILES) | {p.name for p in folder.glob("policy_*processor*.safetensors")}
    for name in sorted(names):
        digest.update(name.encode())
        with (folder / name).open("rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                digest.update(block)
    return digest.hexdigest()[:16]


def register_policy_type(policy_type: str) -> None:
    if policy_type == "tlc_dit":  # a plugin type: its config registers with LeRobot on import
        import tlcbench.policies.tlc_dit  # noqa: F401


@contextlib.contextmanager
def quiet_loading() -> Iterator[None]:
    """Keep transformers' per-encoder load reports and progress bars, and LeRobot's prints while loading ("Loading
    weights from local directory"), out of the harness's output. Errors still raise."""
    from transformers.utils import logging as hf_logging

    verbosity, bars = hf_logging.get_verbosity(), hf_logging.is_progress_bar_enabled()
    hf_logging.set_verbosity_error()
    hf_logging.disable_progress_bar()
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            yield
    finally:
        hf_logging.set_verbosity(verbosity)
        if bars:
            hf_logging.enable_progress_bar()


def _key_mismatch(exc: RuntimeError) -> str | None:
    """'N missing (a, b, ...); M unexpected (...)' or the size mismatches of a strict load error, else None."""
    text = str(exc)
    if "Error(s) in loading state_dict" not in text:
        return None
    parts = []
    for label, pattern in (
        ("missing", r"Missing key\(s\) in state_dict: (.*)"),
        ("unexpected", r"Unexpected .*: (.*)"),
    ):
        found = re.search(pattern, text)
        if found:
            keys = [k.strip().strip('"') for k in found.group(1).split(",")]
            shown = ", ".join(keys[:4]) + (f", ... ({len(keys) - 4} more)" if len(keys) > 4 else "")
            parts.append(f"{len(keys)} tensor(s) {label} ({shown})")
    sizes = [line.strip() for line in text.splitlines() if line.strip().startswith("size mismatch")]
    if sizes:
        parts.append(f"{len(sizes)} tensor(s) of another shape ({sizes[0]}{', ...' if len(sizes) > 1 else ''})")
    return "; ".join(parts) or text.splitlines()[-1].strip()


def load_checkpoint(folder: Path, device: str) -> tuple[Any, Any, Any]:
    """(policy, preprocessor, postprocessor) of a checkpoint folder, loaded strictly onto `device`."""
    from lerobot.configs import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    register_policy_type(checkpoint_config(folder)["type"])
    with quiet_loading():
        try:
            config = PreTrainedConfig.from_pretrained(folder)
        except ValueError as exc:
            raise CheckpointError(f"{folder / 'config.json'}: {(str(exc).splitlines() or [''])[0]}") from exc
        config.device = device
        try:
            check_libero_features(config)  # before the weights: a mismatch there is the clearer message
        except FeatureMismatchError as exc:
            raise CheckpointError(f"checkpoint {folder} does not fit LIBERO: {exc}") from exc
        check_encoders_reachable(config)
        policy_cls = get_policy_class(config.type)
        try:
            policy = policy_cls.from_pretrained(folder, config=config, strict=True)
        except RuntimeError as exc:
            mismatch = _key_mismatch(exc)
            if mismatch is None:
                raise
            raise CheckpointError(
                f"{folder / 'model.safetensors'} does not match the {config.type} policy of its config.json: {mismatch}"
            ) from exc
        overrides = {"device_processor": {"device": device}}
        pre, post = make_pre_post_processors(config, pretrained_path=str(folder), preprocessor_overrides=overrides)
    return policy, pre, post


def default_device() -> str:
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"
