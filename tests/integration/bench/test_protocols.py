"""Protocols (bench/core/protocols.py): a run follows its benchmark's published protocol unless told otherwise, every
record and manifest names it, and a run folder made before protocols existed still resumes.

What a user relies on: with no option, LIBERO episodes render at 256 and stop at openpi's limits (libero_spatial
at 220, not LeRobot's 280), in every suite built on LIBERO; `--protocol lerobot` gives lerobot-eval's limits; an
unknown protocol is one line naming the valid ones; `--seeding task` (the reference clients' one fixture stream per
task) is part of an episode's identity; the keys of a run made before protocols, with its values given
explicitly, are unchanged; the default command on such a folder is refused (not silently mixed) with the command
that resumes it.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.support.cli import error_line, run_tlcbench, stored_records
from tlcbench.bench.core.protocols import PROTOCOLS, UnknownProtocolError
from tlcbench.bench.engine.episodes import RunSpec
from tlcbench.bench.engine.registry import SUITES
from tlcbench.policies.base import PolicyIdentity

SCRIPTED = PolicyIdentity("scripted", None, "scripted-v1")
OPENPI_LIMITS = {"libero_spatial": 220, "libero_object": 280, "libero_goal": 300, "libero_10": 520}


def _limits(suite: str, **options: object) -> dict[str, int]:
    spec = RunSpec(policy="scripted", checkpoint=None, suite=suite, episodes=1, **options)  # type: ignore[arg-type]
    return {e.suite: e.max_steps for e in spec.expand(SUITES.get(suite), SCRIPTED)}


def test_the_default_is_openpis_protocol_in_every_suite_built_on_libero() -> None:
    assert _limits("libero") == OPENPI_LIMITS
    spec = RunSpec(policy="scripted", checkpoint=None, suite="libero", episodes=1)
    assert (spec.protocol, spec.image_size, spec.to_dict()["protocol"]) == ("openpi", 256, "openpi")
    # LIBERO-plus's parts stop where the LIBERO suite they derive from does; LIBERO-PRO's at its own limits, whatever
    # the protocol (its published protocol is its own).
    assert set(_limits("libero_spatial_object").values()) == {220}
    assert set(_limits("libero_spatial_object", protocol="lerobot").values()) == {220}
    plus = RunSpec(policy="scripted", checkpoint=None, suite="libero_plus_spatial", episodes=1, categories=("camera",))
    assert {e.max_steps for e in plus.expand(SUITES.get("libero_plus_spatial"), SCRIPTED)} == {220}


def test_lerobots_protocol_has_lerobot_evals_limits_and_explicit_values_win() -> None:
    assert _limits("libero", protocol="lerobot")["libero_spatial"] == 280
    assert RunSpec(policy="zero", checkpoint=None, suite="libero_object", protocol="lerobot").image_size == 360
    assert set(_limits("libero", max_steps=30).values()) == {30}
    with pytest.raises(UnknownProtocolError, match="unknown protocol 'openvla'; valid: openpi, lerobot"):
        RunSpec(policy="zero", checkpoint=None, suite="libero_object", protocol="openvla")


def test_a_run_made_before_protocols_keeps_its_identity_with_its_values_given() -> None:
    # Identity and keys of `--suite libero_spatial --tasks 0,1 --episodes 2` as tlcbench at a8dbb88 (before
    # protocols) computed them: it rendered at 224 and stopped at LeRobot's limits.
    before = {
        "checkpoint": None, "episodes": 2, "grid": None, "image_size": 224, "levels": [1, 2, 3, 4, 5],
        "max_steps": None, "perturbations": [], "policy": "scripted", "seed": 0, "suite": "libero_spatial",
        "tasks": {"libero_spatial": [0, 1]}, "variants": 1,
    }  # fmt: skip
    keys_before = ["4fb4f7142ff21856", "4712cb328cacaf6f", "377bb77a958971e8", "bf0c69077272e87b"]
    legacy = RunSpec(policy="scripted", checkpoint=None, suite="libero_spatial", tasks={"libero_spatial": (0, 1)},
                     episodes=2, protocol="lerobot", image_size=224)  # fmt: skip
    assert legacy.to_dict() == before
    assert [e.key for e in legacy.expand(SUITES.get("libero_spatial"), SCRIPTED)] == keys_before
    default = RunSpec(policy="scripted", checkpoint=None, suite="libero_spatial", tasks={"libero_spatial": (0, 1)},
                      episodes=2)  # fmt: skip
    assert not {e.key for e in default.expand(SUITES.get("libero_spatial"), SCRIPTED)} & set(keys_before)


def test_task_seeding_is_in_the_identity_and_each_episode_knows_its_place_in_the_stream() -> None:
    # The fixtures themselves are checked against the reference client's stream in test_reference_stack.py.
    base = {"policy": "scripted", "checkpoint": None, "suite": "libero_object", "episodes": 3, "seed": 7}
    episode_seeded = RunSpec(**base)  # type: ignore[arg-type]
    task_seeded = RunSpec(**base, seeding="task")  # type: ignore[arg-type]
    assert "seeding" not in episode_seeded.to_dict() and task_seeded.to_dict()["seeding"] == "task"
    ours = task_seeded.expand(SUITES.get("libero_object"), SCRIPTED)
    assert [e.fixture_stream() for e in ours[:3]] == [(7, 0), (7, 1), (7, 2)]
    theirs = episode_seeded.expand(SUITES.get("libero_object"), SCRIPTED)
    assert theirs[0].fixture_stream() is None and not {e.key for e in ours} & {e.key for e in theirs}
    with pytest.raises(ValueError, match="seeding must be one of episode, task, got 'global'"):
        RunSpec(**base, seeding="global")  # type: ignore[arg-type]


def test_records_name_the_protocol_and_an_old_folder_is_refused_with_the_command_that_resumes_it(
    tmp_path: Path,
) -> None:
    run = ["run", "--policy", "zero", "--suite", "libero_spatial", "--tasks", "0", "--episodes", "1"]
    fresh = tmp_path / "fresh"
    done = run_tlcbench(*run, "--out", str(fresh))
    assert done.returncode == 0, done.stderr
    [record] = stored_records(fresh)
    assert record["steps"] == 220
    assert record["protocol"] == {"name": "openpi", "image_size": 256, "max_steps": 220, "seeding": "episode"}
    manifest = json.loads((fresh / "manifest.json").read_text())
    assert manifest["protocol"] == PROTOCOLS["openpi"].describe() and manifest["spec"]["protocol"] == "openpi"

    # A folder as tlcbench made it before protocols: the legacy values, given explicitly, write that identity.
    old = tmp_path / "old"
    legacy = ["--protocol", "lerobot", "--image-size", "224"]
    assert run_tlcbench(*run, *legacy, "--out", str(old)).returncode == 0
    [old_record] = stored_records(old)
    assert old_record["steps"] == 280 and "protocol" not in json.loads((old / "manifest.json").read_text())["spec"]
    refused = run_tlcbench(*run, "--out", str(old))
    assert refused.returncode == 2
    line = error_line(refused)
    assert "image_size: 224 -> 256" in line and 'protocol: <absent> -> "openpi"' in line
    assert line.endswith("--protocol lerobot --image-size 224 resumes it as it was")
    resumed = run_tlcbench(*run, *legacy, "--out", str(old))
    assert resumed.returncode == 0 and "0 to run" in resumed.stderr, resumed.stderr
    assert stored_records(old) == [old_record]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--protocol", "openvla"], "error: --protocol: unknown protocol 'openvla'; valid: openpi, lerobot"),
        (["--seeding", "global"], "error: --seeding must be one of episode, task, got 'global'"),
    ],
)
def test_an_unknown_protocol_or_seeding_is_one_line_and_writes_nothing(
    tmp_path: Path, args: list[str], message: str
) -> None:
    done = run_tlcbench("run", "--policy", "zero", "--suite", "libero_object", *args, cwd=tmp_path)
    assert done.returncode == 2
    assert error_line(done) == message
    assert list(tmp_path.iterdir()) == []
