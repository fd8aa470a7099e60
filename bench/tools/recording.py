"""Rollouts of a policy recorded as a LeRobotDataset (`tlcbench record`): a tool beside the run engine.

Every frame is rendered; each becomes a dataset frame through LeRobot's LIBERO contract (both cameras flipped as
LeRobot's LIBERO datasets hold them, the 8-dim state, the 7-dim action, the task), so `lerobot-train
--dataset.root=DIR --dataset.repo_id=local/NAME` trains on it directly. After a success a few more frames are kept
until the hand is commanded open: LIBERO reports success while the object is still held, and a policy trained on
cut episodes never learns to let go::

    plan = plan_run(RunRequest(policy="scripted", suite="libero_object", tasks="0"), out, new_folder=True)
    write_dataset(plan.policy, plan.suite, plan.episodes, 224, out, videos=False)
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import numpy as np

    from tlcbench.bench.engine.episodes import EpisodeSpec

__all__ = ["FPS", "RecordingSummary", "dataset_features", "write_dataset"]

FPS = 20  # LIBERO's control frequency
RELEASE_GRACE_STEPS = 5  # frames kept once the hand has been commanded open after a success
MAX_STEPS_AFTER_SUCCESS = 40  # LIBERO reports "in basket" while the object is still held: record the release too


@dataclass
class RecordingSummary:
    """What a recording wrote."""

    repo_id: str
    episodes: int = 0
    frames: int = 0
    successes: int = 0

    def add(self, success: bool, frames: int) -> None:
        self.episodes += 1
        self.frames += frames
        self.successes += success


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


def write_dataset(
    policy: Any, suite: Any, episodes: list[EpisodeSpec], image_size: int, out: Path, videos: bool
) -> RecordingSummary:
    """Roll out `episodes` (as planned for `tlcbench run`) and write them to `out` as a LeRobotDataset.

    Closes `policy`. One line per episode goes to stderr; the dataset is finalised also after an error.
    """
    import datasets
    from lerobot.datasets import LeRobotDataset

    from tlcbench.policies.libero_contract import LIBERO_CAMERAS, libero_env_preprocessor

    repo_id = f"local/{out.name}"
    dataset = LeRobotDataset.create(
        repo_id=repo_id,
        fps=FPS,
        features=dataset_features(image_size, videos),
        root=out,
        robot_type="panda",
        use_videos=videos,
    )
    datasets.disable_progress_bars()  # the per-episode line below says enough
    env_pre = libero_env_preprocessor()
    env, env_key, summary = None, None, RecordingSummary(repo_id)
    try:
        for i, episode in enumerate(episodes, 1):
            if env_key != (episode.suite, episode.task_id):
                if env is not None:
                    env.close()
                env = suite.make_env(
                    episode.suite,
                    episode.task_id,
                    cameras=tuple(LIBERO_CAMERAS.values()),
                    image_size=image_size,
                    privileged=True,
                    max_steps=episode.max_steps,
                )
                env_key = (episode.suite, episode.task_id)
            task = suite.tasks(episode.suite)[episode.task_id]
            success, n = _record_episode(env, policy, episode, task, dataset, env_pre)
            summary.add(success, n)
            outcome = "success" if success else "no success"
            print(
                f"episode {i}/{len(episodes)} {episode.suite} task {episode.task_id} "
                f"init {episode.init_state}: {outcome}, {n} frames",
                file=sys.stderr,
            )
    finally:
        dataset.finalize()  # a dataset without its footers is unreadable: also after an error
        if env is not None:
            env.close()
        policy.close()
    return summary
