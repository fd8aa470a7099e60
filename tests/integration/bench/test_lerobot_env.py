"""tlcbench's suites from LeRobot: `lerobot-eval --env.type=tlcbench` (the plugin `lerobot_env_tlcbench`) plays the
episodes `tlcbench run` plays, and LeRobot finds both plugins (that one and `lerobot_policy_tlc_dit`) by name.

The end-to-end test runs the real `lerobot-eval` console script in subprocesses, with a tiny TLC-DiT, on a
LIBERO-plus official camera variant and on a LIBERO-PRO suite, next to `tlcbench run` in this process with the same
checkpoint, and compares each episode: the MuJoCo state and agentview pose it starts from, the instruction the
policy is given, the perturbation parameters, the steps and the success. The policy's sampling noise differs
(lerobot-eval seeds torch's global generator once, tlcbench per episode), so actions are not compared here:
tests/e2e/test_lerobot_parity.py shows them bit-identical once the noise is the same.
"""

from __future__ import annotations

import importlib.metadata
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from tlcbench.bench.cli import app
from tlcbench.bench.engine.episode_run import EpisodeRun
from tlcbench.bench.engine.plan import RunRequest, plan_run
from tlcbench.bench.integrations.lerobot_env import TlcbenchEnvConfig, scene_start
from tlcbench.policies.tiny import TinyEncoders, save_untrained

LEROBOT_EVAL = str(Path(sys.executable).parent / "lerobot-eval")
ENV = {**os.environ, "HF_HUB_OFFLINE": "1", "MUJOCO_GL": "egl"}
MAX_STEPS = 10
# The first two camera variants of libero_plus_spatial in the official order (one scene: the second one soft-resets
# the first one's, in lerobot-eval as in a tlcbench run worker); and a LIBERO-PRO suite whose instruction is its own
# (the BDDL's paraphrase), two episodes (init states 0 and 1).
CASES = {
    "camera_variants": ({"suite": "libero_plus_spatial", "category": "camera", "tasks": "608,609"}, 1),
    "libero_pro": ({"suite": "libero_spatial_lan", "tasks": "0"}, 2),
}
GOAL_INDICES = ",".join(map(str, [*range(41), 900]))  # what --env.tasks=0-40,900 selects
COMPARED = ("suite", "task_id", "variant", "init_state", "seed", "instruction", "policy_instruction", "perturbation",
            "success", "steps", "status")  # fmt: skip


# -- The plugins, as LeRobot's discovery sees them --


@pytest.mark.parametrize(("distribution", "prefix"), [("lerobot_env_tlcbench", "lerobot_env_"),
                                                      ("lerobot_policy_tlc_dit", "lerobot_policy_")])  # fmt: skip
def test_plugin_distribution_names_keep_the_underscores_lerobot_matches(distribution: str, prefix: str) -> None:
    # register_third_party_plugins imports the metadata Name itself as a module: it must be the module's name.
    name = importlib.metadata.distribution(distribution).metadata["Name"]
    assert name == distribution and name.startswith(prefix)


DISCOVERY = """
import sys
from lerobot.utils.import_utils import register_third_party_plugins
from lerobot.configs import PreTrainedConfig
from lerobot.envs.configs import EnvConfig
register_third_party_plugins()
assert 'tlc_dit' in PreTrainedConfig.get_known_choices()
assert 'tlcbench' in EnvConfig.get_known_choices()
heavy = [m for m in ('mujoco', 'robosuite', 'libero') if m in sys.modules]
assert not heavy, f'importing the plugins loaded {heavy}'
"""


# -- The episodes an env config plans are tlcbench run's --


@pytest.mark.parametrize(
    ("options", "request_options"),
    [
        ({"suite": "libero_plus_object", "category": "robot", "sample": 4, "robot_init": "held", "prompt": "leaky"},
         {"category": "robot", "sample": 4, "robot_init": "held", "prompt": "leaky"}),
        ({"suite": "libero_plus_goal", "tasks": "0-40,900", "seed": 3}, {"tasks": GOAL_INDICES, "seed": 3}),
        ({"suite": "libero_object_swap", "tasks": "2", "prompt": "filename"}, {"tasks": "2", "prompt": "filename"}),
        ({"suite": "libero_goal", "tasks": "1", "perturb": "camera,noise", "levels": "2,4"},
         {"tasks": "1", "perturb": "camera,noise", "levels": "2,4"}),
    ],
    ids=["libero_plus_sample", "libero_plus_indices", "libero_pro", "graded"],
)  # fmt: skip
def test_the_env_config_plans_the_episodes_tlcbench_run_plans(
    options: dict[str, Any], request_options: dict[str, Any], tmp_path: Path
) -> None:
    from tlcbench.bench.suites.protocol import BenchmarkOptions

    planned = TlcbenchEnvConfig(**options).plan()
    names = ("category", "sample", "robot_init", "prompt")
    official = {k: request_options.pop(k) for k in names if k in request_options}
    plus = options["suite"].startswith("libero_plus")
    episodes = 1 if plus else 50
    request = RunRequest(policy="zero", suite=options["suite"], episodes=episodes,
                         benchmark=BenchmarkOptions(**official), **request_options)  # fmt: skip
    ours = plan_run(request, tmp_path / "run").episodes
    theirs = [episode for tasks in planned.values() for episodes in tasks.values() for episode in episodes]
    # The same episodes (variants), and per task in tlcbench run's order; tasks as lerobot-eval iterates them.
    assert sorted(e.variant for e in theirs) == sorted(e.variant for e in ours)
    for part, tasks in planned.items():
        for task_id, episodes in tasks.items():
            assert [e.variant for e in episodes] == [e.variant for e in ours if (e.suite, e.task_id) == (part, task_id)]


def test_options_of_another_benchmark_are_refused_by_their_env_flag() -> None:
    with pytest.raises(ValueError, match=r"--env\.category only apply to the benchmark suites"):
        TlcbenchEnvConfig(suite="libero_spatial", category="camera").plan()
    with pytest.raises(ValueError, match=r"--env\.sample, --env\.robot_init only apply"):
        TlcbenchEnvConfig(suite="libero_goal_swap", sample=3, robot_init="held").plan()
    with pytest.raises(ValueError, match="unknown camera"):
        TlcbenchEnvConfig(cameras="agentview,frontview")


# -- lerobot-eval and tlcbench run play the same episodes --


def _lerobot_eval(checkpoint: Path, options: dict[str, Any], n_episodes: int, out: Path) -> subprocess.Popen[str]:
    env_flags = {**options, "max_steps": MAX_STEPS, "image_size": 64, "episode_log": out / "episodes.jsonl"}
    command = [LEROBOT_EVAL, f"--policy.path={checkpoint}", "--policy.device=cpu", "--env.type=tlcbench",
               *(f"--env.{k}={v}" for k, v in env_flags.items()),
               f"--eval.n_episodes={n_episodes}", "--eval.batch_size=1", f"--output_dir={out / 'eval'}"]  # fmt: skip
    out.mkdir()
    return subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=ENV)


def _tlcbench_run(checkpoint: Path, options: dict[str, Any], n_episodes: int, out: Path, monkeypatch: Any) -> Any:
    """`tlcbench run` in this process; returns its records and how each episode started (measured after its reset:
    the worker's unperturbed references for the measured change are resets too, but no episode's)."""
    starts: list[dict[str, Any]] = []
    reset = EpisodeRun.reset

    def measured_reset(run: EpisodeRun, render: bool) -> None:
        reset(run, render)
        starts.append(scene_start(run.base))

    monkeypatch.setattr(EpisodeRun, "reset", measured_reset)
    flags = [f"--{k.replace('_', '-')}={v}" for k, v in options.items()]
    ran = CliRunner().invoke(app, ["run", "--policy", "tlc_dit", "--checkpoint", str(checkpoint), *flags,
                                   "--episodes", str(n_episodes), "--max-steps", str(MAX_STEPS), "--image-size", "64",
                                   "--out", str(out)])  # fmt: skip
    monkeypatch.setattr(EpisodeRun, "reset", reset)
    assert ran.exit_code == 0, ran.output
    records = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    return records, starts


def test_lerobot_eval_plays_the_episodes_tlcbench_run_plays(
    tiny_encoders: TinyEncoders, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # TLC-DiT: lerobot-eval finds its type through the policy plugin too, with no discover flag.
    checkpoint = save_untrained("tlc_dit", tmp_path / "ckpt", tiny_encoders, draw_adaln=True)
    # LeRobot's plugin discovery alone (both types registered, no simulator imported) and both lerobot-evals run
    # beside tlcbench's runs here (most of their time is importing).
    command = [sys.executable, "-c", DISCOVERY]
    discovery = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=ENV)
    evals = {name: _lerobot_eval(checkpoint, options, n, tmp_path / name) for name, (options, n) in CASES.items()}
    ours = {name: _tlcbench_run(checkpoint, options, n, tmp_path / f"run-{name}", monkeypatch)
            for name, (options, n) in CASES.items()}  # fmt: skip
    for process in [discovery, *evals.values()]:
        output, _ = process.communicate(timeout=600)
        assert process.returncode == 0, output[-3000:]

    for name, (_, n_episodes) in CASES.items():
        records, starts = ours[name]
        logged = [json.loads(line) for line in (tmp_path / name / "episodes.jsonl").read_text().splitlines()]
        tasks = list(dict.fromkeys((r["suite"], r["task_id"]) for r in records))
        assert len(records) == len(logged) == len(starts) == n_episodes * len(tasks)
        for k, (record, theirs, start) in enumerate(zip(records, logged, starts, strict=True)):
            assert {f: theirs[f] for f in COMPARED} == {f: record[f] for f in COMPARED}, f"{name} episode {k}"
            assert theirs["start"] == start, f"{name} episode {k}: another initial state or agentview pose"
            assert theirs["lerobot"]["episode"] == theirs["init_state"] == k % n_episodes
        # LeRobot's own results: one entry per task, its episodes' successes as the episodes ended.
        info = json.loads((tmp_path / name / "eval" / "eval_info.json").read_text())
        assert [(t["task_group"], t["task_id"]) for t in info["per_task"]] == tasks
        for task, entry in zip(tasks, info["per_task"], strict=True):
            assert entry["metrics"]["successes"] == [
                r["success"] for r in records if (r["suite"], r["task_id"]) == task
            ]
        assert info["overall"]["n_episodes"] == len(records)
        assert info["overall"]["pc_success"] == 100 * sum(r["success"] for r in records) / len(records)

    cameras = ours["camera_variants"]
    assert [r["perturbation"]["name"] for r in cameras[0]] == ["liberoplus_camera"] * 2
    base_quat = pytest.approx([0.6380177, 0.3048497, 0.3048499, 0.6380177])
    assert all(start["agentview_quat"] != base_quat for start in cameras[1])
    assert cameras[1][0]["agentview_quat"] != cameras[1][1]["agentview_quat"]
    assert ours["libero_pro"][0][0]["perturbation"]["group"] == "language"
