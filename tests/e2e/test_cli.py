"""The `tlcbench` command as a user runs it: bad input is one line and exit 2, runs resume, tables print."""

from __future__ import annotations

import json
import signal
import subprocess
import time
from pathlib import Path

import pytest

from tests.support.cli import ENV, TLCBENCH, run_tlcbench
from tlcbench.bench.core.record import RECORD_FIELDS

ZERO_RUN = [
    "run",
    "--policy",
    "zero",
    "--suite",
    "libero_object",
    "--tasks",
    "0",
    "--episodes",
    "2",
    "--max-steps",
    "5",
]
RANDOM_RUN = ["run", "--policy", "random", "--suite", "libero_object", "--tasks", "0", "--episodes", "4"]
RANDOM_RUN += ["--max-steps", "20"]


def tlcbench(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return run_tlcbench(*args, cwd=cwd, timeout=300)


def error_line(done: subprocess.CompletedProcess[str]) -> str:
    """The single `error:` line (libraries may log other lines to stderr on import)."""
    errors = [line for line in done.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1, done.stderr
    assert done.stderr.rstrip().splitlines()[-1] == errors[0]  # and it is the last word
    return errors[0]


def records(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]


def outcomes(out: Path) -> dict[str, dict]:
    timing = {"run_id", "wall_s", "sim_s", "policy_s"}
    return {r["key"]: {k: v for k, v in r.items() if k not in timing} for r in records(out)}


# -- Bad input: one line, exit 2, nothing created --


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--policy", "zero", "--suite", "libero_objct"], "unknown suite 'libero_objct'"),
        (["--policy", "randm", "--suite", "libero_object"], "unknown policy 'randm'"),
        (["--policy", "zero", "--suite", "libero_object", "--tasks", "0,10"], "task id 10 out of range"),
        (["--policy", "zero", "--suite", "libero_object", "--episodes", "0"], "--episodes must be in 1..50"),
        (["--policy", "zero", "--suite", "libero_object", "--max-steps", "0"], "--max-steps must be at least 1"),
        (["--policy", "zero", "--suite", "libero_object", "--workers", "0"], "--workers must be at least 1"),
        (["--policy", "zero", "--suite", "libero_object", "--checkpoint", "x"], "policy 'zero' takes no --checkpoint"),
        (
            ["--policy", "zero", "--suite", "libero_object", "--perturb", "blank_agentview", "--levels", "1-5"],
            "perturbation 'blank_agentview' has no level 1,2,3,4; its levels: 5 (--levels 5)",
        ),
    ],
)
def test_bad_input_is_one_error_line_and_creates_nothing(tmp_path: Path, args: list[str], message: str) -> None:
    done = tlcbench("run", *args, cwd=tmp_path)  # default --out: runs/... under the working folder
    assert done.returncode == 2
    assert error_line(done).startswith(f"error: {message}")
    assert list(tmp_path.iterdir()) == []


def test_unknown_names_list_the_valid_ones_closest_first(tmp_path: Path) -> None:
    suite = error_line(tlcbench("run", "--policy", "zero", "--suite", "libero_objct", cwd=tmp_path))
    assert "did you mean 'libero_object'?" in suite and "valid: libero_object, " in suite
    assert {"libero_spatial", "libero_goal", "libero_10", "libero_90", "libero"} <= set(
        suite.split(": ")[-1].split(", ")
    )
    policy = error_line(tlcbench("run", "--policy", "randm", "--suite", "libero_object", cwd=tmp_path))
    assert "valid: random, " in policy and "zero" in policy


def test_an_out_folder_under_a_regular_file_is_refused(tmp_path: Path) -> None:
    (tmp_path / "file").write_text("")
    done = tlcbench(*ZERO_RUN, "--out", str(tmp_path / "file" / "run"), cwd=tmp_path)
    assert done.returncode == 2
    assert "is not a folder" in error_line(done)
    assert [p.name for p in tmp_path.iterdir()] == ["file"]


# -- list --


def test_list_suites_policies_and_perturbations(tmp_path: Path) -> None:
    suites = tlcbench("list", "suites", cwd=tmp_path)
    assert suites.returncode == 0
    names = [line.split()[0] for line in suites.stdout.splitlines()]
    assert {"libero_object", "libero_spatial", "libero_goal", "libero_10", "libero_90", "libero"} <= set(names)
    assert "grocery" in next(line for line in suites.stdout.splitlines() if line.startswith("libero_object "))

    policies = tlcbench("list", "policies", cwd=tmp_path)
    assert policies.returncode == 0
    lines = {line.split()[0]: line for line in policies.stdout.splitlines()}
    assert "Does nothing" in lines["zero"] and "Uniform random" in lines["random"]

    perturbations = tlcbench("list", "perturbations", cwd=tmp_path)
    assert perturbations.returncode == 0
    rows = [line.split()[:3] for line in perturbations.stdout.splitlines()[1:]]
    groups = [group for group, _, _ in rows]
    # the paper's Table 3 order, every perturbation graded 1..5; then the probes, level 5 only
    assert list(dict.fromkeys(groups)) == [
        "camera", "robot", "language", "light", "background", "noise", "layout", "probe"
    ]  # fmt: skip
    assert ["noise", "glass_blur", "1-5"] in rows and ["robot", "robot_init", "1-5"] in rows
    assert ["probe", "blank_agentview", "5"] in rows

    unknown = tlcbench("list", "suite", cwd=tmp_path)
    assert unknown.returncode == 2
    assert error_line(unknown) == (
        "error: unknown kind 'suite'; did you mean 'suites'? valid: suites, variants, policies, perturbations"
    )


# -- A real run, its resume and its table --


@pytest.fixture(scope="module")
def zero_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, subprocess.CompletedProcess[str]]:
    cwd = tmp_path_factory.mktemp("zero")
    out = cwd / "run"
    return out, tlcbench(*ZERO_RUN, "--out", str(out), cwd=cwd)


def test_a_run_writes_the_manifest_then_one_record_per_episode(zero_run) -> None:
    out, done = zero_run
    assert done.returncode == 0, done.stderr
    assert sorted(p.name for p in out.iterdir()) == [".tlcbench.lock", "episodes.jsonl", "manifest.json"]
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["spec"]["episodes"] == 2 and manifest["spec"]["tasks"] == {"libero_object": [0]}
    assert manifest["spec"]["policy_identity"] == {"name": "zero", "checkpoint": None, "config_digest": ""}
    assert {"workers", "out"}.isdisjoint(manifest["spec"])  # they change no outcome
    assert manifest["versions"]["mujoco"] and manifest["versions"]["numpy"] and "git" in manifest
    assert manifest["host"]["cpus"] >= 1

    stored = records(out)
    assert [r["init_state"] for r in stored] == [0, 1]
    for record in stored:
        assert set(record) >= set(RECORD_FIELDS)
        assert (record["status"], record["success"], record["steps"]) == ("ok", False, 5)
        assert record["run_id"] == manifest["run_id"]
    assert len({r["key"] for r in stored}) == 2
    assert "pick_up_the_alphabet_soup" in done.stdout and str(out / "episodes.jsonl") in done.stdout


def test_the_same_command_again_runs_nothing_new(zero_run) -> None:
    out, _ = zero_run
    before = (out / "episodes.jsonl").read_bytes()
    again = tlcbench(*ZERO_RUN, "--out", str(out), cwd=out.parent)
    assert again.returncode == 0, again.stderr
    assert "2 already finished, 0 to run" in again.stderr
    assert (out / "episodes.jsonl").read_bytes() == before


def test_a_different_run_in_the_same_folder_is_refused(zero_run) -> None:
    out, _ = zero_run
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    other = [*ZERO_RUN[:-3], "3", *ZERO_RUN[-2:]]  # --episodes 3
    done = tlcbench(*other, "--out", str(out), cwd=out.parent)
    assert done.returncode == 2
    assert "episodes: 2 -> 3" in error_line(done)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


def test_table_of_a_run_and_its_errors(zero_run, tmp_path: Path) -> None:
    out, _ = zero_run
    table = tlcbench("table", str(out), "--by", "task", "--format", "csv", cwd=tmp_path)
    assert table.returncode == 0, table.stderr
    assert table.stdout.splitlines()[1].startswith("zero,libero_object,0,pick_up_the_alphabet_soup")
    assert table.stdout.splitlines()[1].endswith(",0.00,2,0")

    damaged = tmp_path / "damaged"
    damaged.mkdir()
    (damaged / "episodes.jsonl").write_text((out / "episodes.jsonl").read_text() + "{torn\n")
    table = tlcbench("table", str(damaged), cwd=tmp_path)
    # by suite (the paper's Table 2 layout): one row per policy, the suite in its column, pooled total
    assert table.returncode == 0 and "| zero | 0.00 (n=2) | - | - | - | 0.00 (n=2) | 0 |" in table.stdout
    assert f"{damaged / 'episodes.jsonl'}:3" in table.stderr

    missing = tlcbench("table", str(tmp_path / "nothing"), cwd=tmp_path)
    assert missing.returncode == 2 and "no run folder" in error_line(missing)


def test_sigterm_stops_cleanly_and_names_the_command_that_resumes(tmp_path: Path) -> None:
    out = tmp_path / "run"
    args = [*RANDOM_RUN, "--out", str(out)]
    process = subprocess.Popen(
        [TLCBENCH, *args], cwd=tmp_path, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True
    )
    episodes = out / "episodes.jsonl"
    deadline = time.monotonic() + 120
    while not (episodes.exists() and episodes.read_bytes().count(b"\n") >= 1):
        assert process.poll() is None and time.monotonic() < deadline, "the run ended before writing a record"
        time.sleep(0.02)
    process.send_signal(signal.SIGTERM)
    _, stderr = process.communicate(timeout=60)  # stops within a step, never hangs in the simulator
    assert process.returncode == 128 + signal.SIGTERM, stderr  # 143, as shells report SIGTERM
    assert stderr.rstrip().splitlines()[-1].strip() == " ".join(["tlcbench", *args])
    assert all(r["status"] == "ok" for r in records(out))
