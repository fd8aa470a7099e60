"""`tlcbench perf`: the comparisons it prints, their arithmetic, bad input (timings themselves are never asserted)."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest
from typer.testing import CliRunner

from tests.support.cli import run_tlcbench
from tlcbench.bench.cli import app
from tlcbench.bench.tools.perf import Comparison, steady_rate
from tlcbench.policies.tiny import TinyEncoders, save_untrained


def _run(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return run_tlcbench("perf", *args, cwd=cwd, timeout=900)


def test_perf_times_every_observation_perturbation(tmp_path: Path) -> None:
    done = _run("--only", "observation", "--frames", "2", "--size", "64", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    for name in ("motion_blur", "gaussian_blur", "zoom_blur", "fog", "glass_blur", "gaussian_noise", "jpeg"):
        assert name in done.stdout
    assert "slowest:" in done.stdout


def test_perf_compares_the_harness_and_lazy_rendering_on_real_episodes(tmp_path: Path) -> None:
    done = _run("--only", "harness,lazy", "--max-steps", "8", "--repeats", "1", "--size", "64", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    out = done.stdout
    assert "harness vs bare loop" in out and "bare ControlEnv loop" in out
    # Both chunkings: the paper's and SmolVLA's, each lazy against eager.
    assert "lazy vs eager rendering (Multitask DiT, tiny, n_obs 2 / n_action 8)" in out
    assert "lazy vs eager rendering (SmolVLA, tiny, n_obs 1 / n_action 50)" in out
    assert out.count("ratio ") == 3 and "policy_ms_per_step=" in out
    assert "harness overhead over a bare loop:" in out.split("summary")[1]
    assert not list(tmp_path.iterdir())  # the offline policies live in a temporary folder, gone afterwards


def test_perf_times_a_policy_behind_each_wire_against_in_process(tmp_path: Path) -> None:
    done = _run("--only", "remote", "--max-steps", "8", "--repeats", "1", "--size", "64", "--episodes", "1",
                cwd=tmp_path)  # fmt: skip
    assert done.returncode == 0, done.stderr
    out = done.stdout
    # openpi's wire behind `tlcbench serve`, and vla-eval's own LeRobot bridge serving a tiny ACT (the bridge
    # refuses the paper's 2-observation Multitask DiT), each side by side with the policy in process.
    assert "ratio tlcbench serve / in process:" in out and "ratio vla-eval bridge / in process:" in out
    assert "one openpi request of two 64x64 images" in out
    summary = out.split("summary")[1]
    assert "policy behind a loopback server vs in process, Multitask DiT, tiny" in summary
    assert "policy behind vla-eval's LeRobot bridge vs in process, ACT, tiny" in summary
    assert "(no target: every step rendered)" in summary
    assert not list(tmp_path.iterdir())


def test_perf_measures_batched_inference_for_every_k_and_counts_differing_outcomes(tmp_path: Path) -> None:
    done = _run("--only", "batch", "--max-steps", "8", "--repeats", "1", "--size", "64", "--envs", "4,2",
                cwd=tmp_path)  # fmt: skip
    assert done.returncode == 0, done.stderr
    out = done.stdout
    for k in (2, 4):
        assert f"{k} episodes in lockstep vs 1" in out
    assert "8 episodes in lockstep" not in out
    # The tiny policies batch without changing an outcome (4 episodes each); their actions move by float noise.
    assert out.count("outcomes_differing=0") == 4 and "episodes=4" in out
    differences = [float(v.split()[0]) for v in re.findall(r"largest_action_difference=(\S+)", out)]
    assert len(differences) == 4 and max(differences) < 1e-4, differences
    assert out.count("actions_compared=32 ") == 4  # every step of the 4 episodes of 8 steps
    assert out.count("policy_s_per_episode=") == 4 and "(1 env: " in out
    assert "batched inference, Multitask DiT, tiny" in out.split("summary")[1]


def test_perf_times_batched_plans_alone_without_a_simulator(tmp_path: Path) -> None:
    done = _run("--only", "plan", "--repeats", "1", "--size", "64", "--envs", "3", cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    out = done.stdout
    for policy in ("Multitask DiT, tiny, n_obs 2 / n_action 8", "SmolVLA, tiny, n_obs 1 / n_action 50"):
        assert f"device=cpu  policy={policy}" in out
        assert f"batched planning alone, {policy}: best 3 episodes x" in out.split("summary")[1]
    assert out.count("one plan of 3 episodes in one call vs 1") == 2 and "s per episode" in out
    assert "in lockstep" not in out


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--only", "lazy,speed"], "valid: all or observation, harness, lazy, lerobot, workers, batch, plan"),
        (["--size", "70"], "multiple of 16"),
        (["--repeats", "0"], "--repeats must be at least 1"),
        (["--envs", "1,two"], "--envs must be a comma-separated list of integers >= 1"),
        (["--envs", "0,2"], "--envs must be a comma-separated list of integers >= 1"),
        (["--checkpoint", "somewhere"], "--checkpoint goes with --policy"),
        (["--policy", "multi_task_dt", "--checkpoint", "x"], "multi_task_dit"),
        (["--suite", "libero_spacial"], "libero_spatial"),
        (["--task", "12"], "valid 0..9"),
    ],
)
def test_perf_refuses_bad_input_in_one_line(args: list[str], message: str) -> None:
    result = CliRunner().invoke(app, ["perf", *args])
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], lines


@pytest.mark.parametrize("section", ["batch", "plan"])
def test_perf_refuses_to_batch_a_policy_that_plans_one_episode_at_a_time(
    section: str, tmp_path: Path, tiny_encoders: TinyEncoders
) -> None:
    act = save_untrained("act", tmp_path / "act", tiny_encoders)
    args = ["perf", "--policy", "act", "--checkpoint", str(act), "--only", section, "--envs", "1,2", "--size", "64"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert lines == [f"error: --only {section}: policy 'act' plans one episode at a time (it cannot batch)"]


def test_ratios_are_medians_of_per_repeat_ratios_in_the_faster_direction() -> None:
    times = Comparison("t", "slow", "fast", (4.0, 9.0, 6.0), (2.0, 3.0, 1.0))
    assert times.ratio == 3.0 and times.baseline_median == 6.0  # ratios 2, 3, 6
    rates = Comparison("r", "1 worker", "2 workers", (10.0, 10.0, 12.0), (19.0, 18.0, 24.0), higher_is_better=True)
    assert rates.ratio == 1.9


def test_steady_rate_leaves_out_each_workers_first_episode() -> None:
    # Two workers: the first two arrivals carry process start and build; four episodes in 20 s after them.
    assert steady_rate([30.0, 31.0, 36.0, 41.0, 46.0, 51.0], workers=2) == pytest.approx(4 / 20 * 3600)
    with pytest.raises(ValueError, match="more than 2 episodes"):
        steady_rate([1.0, 2.0], workers=2)
