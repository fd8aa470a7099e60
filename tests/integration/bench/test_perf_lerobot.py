"""The lerobot_eval baseline of `tlcbench perf`: LeRobot's own eval loop on a real LIBERO task, counted and timed."""

from __future__ import annotations

from pathlib import Path

import pytest

from tlcbench.bench.tools.perf_lerobot import LerobotEvalResult, lerobot_eval_episodes
from tlcbench.policies.tiny import TinyEncoders, save_untrained


def test_untrained_policy_runs_lerobot_eval_and_restores_lerobot(tiny_encoders: TinyEncoders, tmp_path: Path) -> None:
    import lerobot.envs.libero as lerobot_libero

    original = lerobot_libero.get_task_init_states
    folder = save_untrained("multi_task_dit", tmp_path / "ckpt", tiny_encoders, n_obs_steps=2, n_action_steps=8)

    result = lerobot_eval_episodes(
        folder, "libero_object", 0, 2, episode_length=6, image_size=tiny_encoders.image_size, seed=0
    )

    assert isinstance(result, LerobotEvalResult)
    assert result.episodes == 2
    assert result.successes == 0  # random weights do not pick up the soup in 6 steps
    assert result.steps == 2 * 6  # every episode runs to the step limit; settle steps are not counted
    assert result.wall_s > 0
    assert lerobot_libero.get_task_init_states is original  # the init-state shim is gone again


def test_missing_checkpoint_raises_before_any_env_is_built(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import lerobot.envs

    def no_env(*args: object, **kwargs: object) -> None:
        raise AssertionError("an env was built for a checkpoint that does not exist")

    monkeypatch.setattr(lerobot.envs, "make_env", no_env)
    missing = tmp_path / "no-such-checkpoint"
    with pytest.raises(FileNotFoundError, match="no-such-checkpoint"):
        lerobot_eval_episodes(missing, "libero_object", 0, 1, episode_length=6, image_size=64)

    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ValueError, match=r"empty.*lacks config\.json"):
        lerobot_eval_episodes(empty, "libero_object", 0, 1, episode_length=6, image_size=64)
