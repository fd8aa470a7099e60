"""Policy commands of the `tlcbench` CLI: `policies info` (parameter counts) and `record` (rollouts to a dataset).

    tlcbench policies info tlc_dit
    tlcbench record --policy scripted --suite libero_object --tasks 0,1 --episodes 5 --out data/scripted-object

`record` writes a LeRobotDataset (both cameras, the 8-dim state, the actions, the task) through LeRobot's LIBERO
contract, so `lerobot-train --dataset.root=DIR --dataset.repo_id=local/NAME` trains on it directly. Frames are
PNG images by default (no FFmpeg needed to read them back); `--videos` stores MP4 instead.
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Annotated, Any

import typer

from tlcbench.bench.cli.options import (
    CheckpointOption,
    EpisodesOption,
    ImageSizeOption,
    MaxStepsOption,
    PolicyOption,
    ProfileOption,
    SeedOption,
    SuiteOption,
    TasksOption,
    UrlOption,
)
from tlcbench.bench.core.errors import UsageError
from tlcbench.bench.core.vocab import DEFAULT_EPISODES, TRAINED_IMAGE_SIZE

__all__ = ["register"]


# -- policies info --


def _counts_table(model: Any) -> list[tuple[str, int, int]]:
    """(module, trainable, frozen) for the policy's parts: its children, and the observation encoder's."""
    from tlcbench.policies.param_counts import count_parameters

    rows = []
    for name, child in model.named_children():
        parts = list(child.named_children()) if name == "observation_encoder" else []
        for sub_name, sub in parts or [("", child)]:
            counts = count_parameters(sub)
            if counts.total:
                rows.append((f"{name}.{sub_name}" if sub_name else name, counts.trainable, counts.frozen))
    return rows


def info(
    name: Annotated[str, typer.Argument(help="Policy name (see `tlcbench list policies`).", show_default=False)],
    checkpoint: Annotated[
        str | None, typer.Option(help="Count a checkpoint's policy instead of the paper-size default.")
    ] = None,
) -> None:
    """Print a policy's parameter counts, trainable and frozen (real encoder shapes, random weights, offline)."""
    import torch

    from tlcbench.bench.engine.registry import POLICIES, PluginLoadError, UnknownNameError
    from tlcbench.policies.lerobot_adapter import LeRobotPolicy
    from tlcbench.policies.lerobot_checkpoint import check_encoders_reachable, quiet_loading
    from tlcbench.policies.param_counts import ENCODER_ARCHITECTURES, count_parameters, random_weight_encoders
    from tlcbench.policies.tiny import SMOLVLM_HUB_ID, build_real_size_smolvlm

    try:
        cls = POLICIES.get(name)
    except (UnknownNameError, PluginLoadError) as exc:
        raise UsageError(str(exc)) from exc
    if not (isinstance(cls, type) and issubclass(cls, LeRobotPolicy)):
        raise UsageError(f"policy '{name}' loads no weights: it has no parameters to count")
    if checkpoint is not None:
        from tlcbench.bench.engine.plan import build_checked_policy

        model = build_checked_policy(name, checkpoint).policy
        source = checkpoint
    elif cls.policy_type is None:
        raise UsageError(f"policy '{name}' takes its type from a checkpoint: pass --checkpoint")
    else:
        from lerobot.policies.factory import get_policy_class

        try:
            config = cls.untrained_config()
            check_encoders_reachable(config, skip=ENCODER_ARCHITECTURES)  # the known ones are built randomly
            with tempfile.TemporaryDirectory(prefix="tlcbench-info-") as tmp:
                if getattr(config, "vlm_model_name", None) == SMOLVLM_HUB_ID:  # SmolVLA builds its VLM from a config
                    config.vlm_model_name = str(build_real_size_smolvlm(Path(tmp) / "smolvlm"))
                # Meta tensors: real shapes, no memory and no initialisation cost.
                with quiet_loading(), random_weight_encoders(), torch.device("meta"):
                    model = get_policy_class(config.type)(config)
        except Exception as exc:  # e.g. a VLM whose config is only on the hub
            reason = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
            raise UsageError(f"cannot build '{name}' offline ({reason}); pass --checkpoint") from exc
        source = "LIBERO features (2 cameras 224x224, state 8, action 7), paper defaults, random weights"
    counts = count_parameters(model)
    typer.echo(f"{name} ({model.config.type}): {counts.total:,} parameters ({counts.total / 1e9:.2f}B) [{source}]")
    typer.echo(f"  trainable {counts.trainable:>13,}")
    typer.echo(f"  frozen    {counts.frozen:>13,}")
    rows = _counts_table(model)
    width = max((len(row[0]) for row in rows), default=0)
    typer.echo(f"  {'module':<{width}}  {'trainable':>13}  {'frozen':>13}")
    for module, trainable, frozen in rows:
        typer.echo(f"  {module:<{width}}  {trainable:>13,}  {frozen:>13,}")


# -- record --


def record(
    policy: PolicyOption,
    suite: SuiteOption,
    out: Annotated[Path, typer.Option(help="New folder for the LeRobotDataset.", show_default=False)],
    checkpoint: CheckpointOption = None,
    url: UrlOption = None,
    profile: ProfileOption = None,
    tasks: TasksOption = None,
    episodes: EpisodesOption = DEFAULT_EPISODES,
    seed: SeedOption = 0,
    max_steps: MaxStepsOption = None,
    image_size: ImageSizeOption = TRAINED_IMAGE_SIZE,
    videos: Annotated[bool, typer.Option(help="Store MP4 videos instead of PNG frames.")] = False,
) -> None:
    """Record rollouts of a policy as a LeRobotDataset (both cameras, 8-dim state, actions, task).

    The episodes are those `tlcbench run` plans for the same options (same init states and seeds).
    """
    from tlcbench.bench.engine.plan import RunRequest, plan_run
    from tlcbench.bench.tools.recording import write_dataset

    request = RunRequest(
        policy=policy, suite=suite, checkpoint=checkpoint, tasks=tasks, episodes=episodes, seed=seed,
        max_steps=max_steps, image_size=image_size, url=url, profile=profile,
    )  # fmt: skip
    plan = plan_run(request, out, new_folder=True)
    wrote = write_dataset(plan.policy, plan.suite, plan.episodes, plan.spec.image_size, out, videos)
    typer.echo(
        f"wrote {wrote.episodes} episodes ({wrote.frames} frames, {wrote.successes} successes) to {out} "
        f"as {wrote.repo_id}"
    )
    typer.echo(f"train on it: lerobot-train --dataset.repo_id={wrote.repo_id} --dataset.root={out} ...")


# -- Registration --


def register(app: typer.Typer) -> None:
    """Add `policies info` and `record` to the `tlcbench` app."""
    policies = typer.Typer(help="Inspect the registered policies.", no_args_is_help=True)
    policies.command(no_args_is_help=True)(info)
    app.add_typer(policies, name="policies")
    app.command(no_args_is_help=True)(record)
