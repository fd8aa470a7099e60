"""Policy commands of the `tlcbench` CLI: `policies info` (parameter counts) and `record` (rollouts to a dataset).

    tlcbench policies info tlc_dit
    tlcbench record --policy scripted --suite libero_object --tasks 0,1 --episodes 5 --out data/scripted-object

`record` writes a LeRobotDataset (both cameras, the 8-dim state, the actions, the task) through LeRobot's LIBERO
contract, so `lerobot-train --dataset.root=DIR --dataset.repo_id=local/NAME` trains on it directly. Frames are
PNG images by default (no FFmpeg needed to read them back); `--videos` stores MP4 instead.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, NoReturn

import typer

if TYPE_CHECKING:
    import numpy as np

    from tlcbench.bench.episodes import EpisodeSpec

__all__ = ["register"]

USAGE_ERROR = 2
FPS = 20  # LIBERO's control frequency
RELEASE_GRACE_STEPS = 5  # frames kept once the hand has been commanded open after a success
MAX_STEPS_AFTER_SUCCESS = 40  # LIBERO reports "in basket" while the object is still held: record the release too


def _fail(message: str) -> NoReturn:
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(USAGE_ERROR)


def _build(policy_name: str, checkpoint: str | None) -> Any:
    from tlcbench.bench.executors import build_policy
    from tlcbench.bench.registry import PluginLoadError, UnknownNameError

    try:
        return build_policy(policy_name, checkpoint)
    except (UnknownNameError, PluginLoadError, ValueError) as exc:
        _fail(str(exc))
    except Exception as exc:  # a policy that cannot be built must say so in one line, not a traceback
        _fail(f"cannot build policy '{policy_name}': {type(exc).__name__}: {exc}")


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

    from tlcbench.bench.registry import POLICIES, PluginLoadError, UnknownNameError
    from tlcbench.policies.lerobot_adapter import LeRobotPolicy
    from tlcbench.policies.lerobot_checkpoint import check_encoders_reachable
    from tlcbench.policies.param_counts import ENCODER_ARCHITECTURES, count_parameters, random_weight_encoders

    try:
        cls = POLICIES.get(name)
    except (UnknownNameError, PluginLoadError) as exc:
        _fail(str(exc))
    if not (isinstance(cls, type) and issubclass(cls, LeRobotPolicy)):
        _fail(f"policy '{name}' loads no weights: it has no parameters to count")
    if checkpoint is not None:
        model = _build(name, checkpoint).policy
        source = checkpoint
    elif cls.policy_type is None:
        _fail(f"policy '{name}' takes its type from a checkpoint: pass --checkpoint")
    else:
        from lerobot.policies.factory import get_policy_class

        try:
            config = cls.untrained_config()
            check_encoders_reachable(config, skip=ENCODER_ARCHITECTURES)  # the known ones are built randomly
            # Meta tensors: real shapes, no memory and no initialisation cost.
            with random_weight_encoders(), torch.device("meta"):
                model = get_policy_class(config.type)(config)
        except Exception as exc:  # e.g. SmolVLA's VLM config is only on the hub
            reason = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
            _fail(f"cannot build '{name}' offline ({reason}); pass --checkpoint")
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


def dataset_features(image_size: int, use_videos: bool) -> dict[str, dict[str, Any]]:
    """LeRobotDataset features of a LIBERO recording, named as LeRobot's LIBERO datasets name them."""
    from tlcbench.policies.libero_contract import (
        ACTION_NAMES,
        LIBERO_ACTION_DIM,
        LIBERO_CAMERAS,
        LIBERO_STATE_DIM,
        STATE_NAMES,
    )

    image = {
        "dtype": "video" if use_videos else "image",
        "shape": (image_size, image_size, 3),
        "names": ["height", "width", "channels"],
    }
    features: dict[str, dict[str, Any]] = {key: dict(image) for key in LIBERO_CAMERAS}
    features["observation.state"] = {"dtype": "float32", "shape": (LIBERO_STATE_DIM,), "names": STATE_NAMES}
    features["action"] = {"dtype": "float32", "shape": (LIBERO_ACTION_DIM,), "names": ACTION_NAMES}
    return features


def _frame(observation: dict[str, Any], action: np.ndarray, instruction: str, env_pre: Any) -> dict[str, Any]:
    """One dataset frame: the observation as a LeRobot policy sees it (flipped images, 8-dim state)."""
    import numpy as np
    import torch

    from tlcbench.policies.libero_contract import LIBERO_CAMERAS, libero_to_lerobot

    batch = libero_to_lerobot(observation, instruction, env_pre)
    frame: dict[str, Any] = {
        key: (batch[key][0].permute(1, 2, 0) * 255).round().to(torch.uint8).numpy() for key in LIBERO_CAMERAS
    }
    frame["observation.state"] = batch["observation.state"][0].numpy().astype(np.float32)
    frame["action"] = np.asarray(action, dtype=np.float32)
    frame["task"] = instruction
    return frame


def _record_episode(
    env: Any, policy: Any, spec: EpisodeSpec, task: Any, dataset: Any, env_pre: Any
) -> tuple[bool, int]:
    """Roll out one episode with every frame rendered, add its frames to `dataset`; (success, frames)."""
    _, _, policy_seed = spec.seeds()
    policy.reset(policy_seed, task)
    obs, _ = env.reset(seed=spec.env_seed(), options={"init_state": spec.init_state, "render": True})
    success, frames, after_success, open_for = False, 0, 0, 0
    for _ in range(spec.max_steps):
        action = policy.act(obs, spec.instruction)
        dataset.add_frame(_frame(obs, action, spec.instruction, env_pre))
        frames += 1
        env.request_frame(True)
        obs, _, terminated, truncated, _ = env.step(action)
        success = success or bool(terminated)
        if success:
            after_success += 1
            open_for = open_for + 1 if action[-1] <= 0 else 0
            if open_for >= RELEASE_GRACE_STEPS or after_success >= MAX_STEPS_AFTER_SUCCESS:
                break
        elif truncated:
            break
    dataset.save_episode()
    return success, frames


def record(
    policy: Annotated[str, typer.Option(help="Policy name (see `tlcbench list policies`).", show_default=False)],
    suite: Annotated[str, typer.Option(help="Suite name (see `tlcbench list suites`).", show_default=False)],
    out: Annotated[Path, typer.Option(help="New folder for the LeRobotDataset.", show_default=False)],
    checkpoint: Annotated[str | None, typer.Option(help="Checkpoint folder or hub id.")] = None,
    tasks: Annotated[str | None, typer.Option(help="Comma-separated task ids (default: all).")] = None,
    episodes: Annotated[int, typer.Option(help="Episodes per task (init states 0..N-1), 1..50.")] = 5,
    seed: Annotated[int, typer.Option(help="Run seed (the same episodes as `tlcbench run`).")] = 0,
    max_steps: Annotated[int | None, typer.Option(help="Step limit per episode (default: the suite's).")] = None,
    image_size: Annotated[int, typer.Option(help="Rendered image side in pixels.")] = 224,
    videos: Annotated[bool, typer.Option(help="Store MP4 videos instead of PNG frames.")] = False,
) -> None:
    """Record rollouts of a policy as a LeRobotDataset (both cameras, 8-dim state, actions, task)."""
    from tlcbench.bench.cli import check_ranges, parse_task_ids
    from tlcbench.bench.episodes import RunSpec
    from tlcbench.bench.registry import POLICIES, SUITES, PluginLoadError, UnknownNameError
    from tlcbench.policies.base import UnsupportedTaskError

    check_ranges(episodes, max_steps, 1, seed)
    if image_size < 16:
        _fail(f"--image-size must be at least 16, got {image_size}")
    task_ids = parse_task_ids(tasks) if tasks is not None else None
    if out.exists():
        _fail(f"--out {out} already exists; a dataset is written to a new folder")
    try:
        SUITES.check(suite)
        POLICIES.check(policy)
        suite_obj = SUITES.get(suite)
        spec = RunSpec(
            policy=policy,
            checkpoint=checkpoint,
            suite=suite,
            episodes=episodes,
            seed=seed,
            tasks=None if task_ids is None else {part: task_ids for part in suite_obj.parts},
            max_steps=max_steps,
            image_size=image_size,
        )
        selected = spec.selected_tasks(suite_obj)
    except (UnknownNameError, PluginLoadError, ValueError) as exc:
        _fail(str(exc))
    agent = _build(policy, checkpoint)
    try:
        for task in selected:
            agent.check_task(task)
    except UnsupportedTaskError as exc:
        agent.close()
        _fail(f"policy '{policy}' cannot run {task.suite} task {task.task_id} ({task.name}): {exc}")
    _write_dataset(agent, suite_obj, spec, out, videos)


def _write_dataset(agent: Any, suite: Any, spec: Any, out: Path, videos: bool) -> None:
    import datasets
    from lerobot.datasets import LeRobotDataset

    from tlcbench.policies.libero_contract import LIBERO_CAMERAS, libero_env_preprocessor

    repo_id = f"local/{out.name}"
    features = dataset_features(spec.image_size, videos)
    dataset = LeRobotDataset.create(
        repo_id=repo_id, fps=FPS, features=features, root=out, robot_type="panda", use_videos=videos
    )
    datasets.disable_progress_bars()  # the per-episode line below says enough
    env_pre = libero_env_preprocessor()
    episodes = spec.expand(suite, agent.identity)
    env, env_key, successes, frames = None, None, 0, 0
    try:
        for i, episode in enumerate(episodes, 1):
            if env_key != (episode.suite, episode.task_id):
                if env is not None:
                    env.close()
                env = suite.make_env(
                    episode.suite,
                    episode.task_id,
                    cameras=tuple(LIBERO_CAMERAS.values()),
                    image_size=spec.image_size,
                    privileged=True,
                    max_steps=episode.max_steps,
                )
                env_key = (episode.suite, episode.task_id)
            task = suite.tasks(episode.suite)[episode.task_id]
            success, n = _record_episode(env, agent, episode, task, dataset, env_pre)
            successes, frames = successes + success, frames + n
            outcome = "success" if success else "no success"
            typer.echo(
                f"episode {i}/{len(episodes)} {episode.suite} task {episode.task_id} "
                f"init {episode.init_state}: {outcome}, {n} frames",
                err=True,
            )
    finally:
        dataset.finalize()  # a dataset without its footers is unreadable: also after an error
        if env is not None:
            env.close()
        agent.close()
    typer.echo(f"wrote {len(episodes)} episodes ({frames} frames, {successes} successes) to {out} as {repo_id}")
    typer.echo(f"train on it: lerobot-train --dataset.repo_id={repo_id} --dataset.root={out} ...")


# -- Registration --


def register(app: typer.Typer) -> None:
    """Add `policies info` and `record` to the `tlcbench` app."""
    policies = typer.Typer(help="Inspect the registered policies.", no_args_is_help=True)
    policies.command(no_args_is_help=True)(info)
    app.add_typer(policies, name="policies")
    app.command(no_args_is_help=True)(record)
