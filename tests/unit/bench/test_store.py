"""The result store: resume by identity, exactly-once records, crash repair, refusal of a different run."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from tests.support.cli import small_filesystem
from tlcbench.bench.engine.store import (
    DAMAGED_FILE,
    FolderBusyError,
    ResultStore,
    SpecMismatchError,
    StorageFullError,
    check_writable,
    salvage_log,
)

SPEC = {"policy": "scripted", "suite": "libero_object", "tasks": [0, 1], "episodes": 5, "seed": 7}


def manifest(**spec_changes: object) -> dict:
    return {"spec": {**SPEC, **spec_changes}, "versions": {"tlcbench": "0.1.0"}, "git": "abc123"}


def record(key: str, status: str = "ok", success: bool = True) -> dict:
    return {"key": key, "status": status, "success": success, "task_id": 0, "error": None}


def snapshot(folder: Path) -> dict[str, tuple[bytes, int]]:
    return {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in sorted(folder.iterdir())}


def test_manifest_is_written_before_any_episode(tmp_path: Path) -> None:
    out = tmp_path / "runs" / "demo"  # parents are created too
    with ResultStore(out) as store:
        assert store.open(manifest()) == set()
        assert json.loads((out / "manifest.json").read_text())["spec"] == SPEC
        assert (out / "episodes.jsonl").read_bytes() == b""
    assert not [p for p in out.iterdir() if p.name.endswith(".tmp")]


def test_reopen_returns_finished_keys_and_keeps_the_manifest(tmp_path: Path) -> None:
    with ResultStore(tmp_path) as store:
        store.open(manifest())
        store.append(record("a"))
        store.append(record("b", status="error", success=False))
        assert store.finished_keys == {"a", "b"}
    manifest_bytes = (tmp_path / "manifest.json").read_bytes()

    # A resumed run may differ in what is not the spec (here the git revision) and still resumes.
    with ResultStore(tmp_path) as store:
        assert store.open({**manifest(), "git": "def456"}) == {"a", "b"}
        store.append(record("c"))
    assert (tmp_path / "manifest.json").read_bytes() == manifest_bytes

    lines = (tmp_path / "episodes.jsonl").read_text().splitlines()
    assert [json.loads(line)["key"] for line in lines] == ["a", "b", "c"]
    assert lines[0] == json.dumps(record("a"), sort_keys=True, separators=(",", ":"))


def test_torn_last_line_is_cut_off_and_complete_records_kept(tmp_path: Path) -> None:
    with ResultStore(tmp_path) as store:
        store.open(manifest())
        store.append(record("a"))
        store.append(record("b"))
    episodes = tmp_path / "episodes.jsonl"
    intact = episodes.read_bytes()
    torn = b'{"key":"c","status":"o'  # the process died while writing this line
    episodes.write_bytes(intact + torn)

    with ResultStore(tmp_path) as store:
        assert store.open(manifest()) == {"a", "b"}
        assert store.repaired_bytes == len(torn)
        assert episodes.read_bytes() == intact
        store.append(record("c"))  # the torn episode runs again and its record is whole
    assert [json.loads(line)["key"] for line in episodes.read_text().splitlines()] == ["a", "b", "c"]


def test_corrupt_line_in_the_middle_raises_with_its_line_number(tmp_path: Path) -> None:
    with ResultStore(tmp_path) as store:
        store.open(manifest())
        store.append(record("a"))
    episodes = tmp_path / "episodes.jsonl"
    damaged = episodes.read_bytes() + b"not json\n" + json.dumps(record("b")).encode() + b"\n"
    episodes.write_bytes(damaged)

    with pytest.raises(ValueError, match=r"episodes\.jsonl, line 2") as refused, ResultStore(tmp_path) as store:
        store.open(manifest())
    assert episodes.read_bytes() == damaged  # reported, not repaired or dropped
    assert str(refused.value).endswith(f"keep the readable records with: tlcbench salvage {tmp_path}")


def test_salvage_moves_damaged_duplicate_and_torn_lines_aside_and_a_resume_reruns_them(tmp_path: Path) -> None:
    with ResultStore(tmp_path) as store:
        store.open({**manifest(), "command": ["run", "--policy", "scripted", "--out", "x y"]})
        for key in "abc":
            store.append(record(key))
    episodes = tmp_path / "episodes.jsonl"
    a, b, c = episodes.read_bytes().splitlines(keepends=True)
    zeros = b"\0" * 40 + b"\n"  # a block of a crashed filesystem
    episodes.write_bytes(a + zeros + b + b"[1, 2]\n" + a + c + b'{"key": "d", "sta')

    done = salvage_log(tmp_path)
    assert (done.kept, done.moved) == (3, (2, 4, 5, 7))
    assert done.command == "tlcbench run --policy scripted --out 'x y'"
    assert episodes.read_bytes() == a + b + c
    assert (tmp_path / DAMAGED_FILE).read_bytes() == zeros + b"[1, 2]\n" + a + b'{"key": "d", "sta\n'
    with ResultStore(tmp_path) as store:
        assert store.open(manifest()) == {"a", "b", "c"}  # d never finished: a resume runs it
    assert salvage_log(tmp_path).moved == ()  # an intact log is left as it is
    assert episodes.read_bytes() == a + b + c


def test_salvage_is_refused_while_a_run_holds_the_folder(tmp_path: Path) -> None:
    with ResultStore(tmp_path) as store:
        store.open(manifest())
        with pytest.raises(FolderBusyError, match="in use by another tlcbench run"):
            salvage_log(tmp_path)


def test_different_spec_is_refused_naming_the_field_and_touching_nothing(tmp_path: Path) -> None:
    with ResultStore(tmp_path) as store:
        store.open(manifest())
        store.append(record("a"))
    (tmp_path / "episodes.jsonl").write_bytes((tmp_path / "episodes.jsonl").read_bytes() + b'{"key":')
    before = snapshot(tmp_path)

    with pytest.raises(SpecMismatchError) as excinfo, ResultStore(tmp_path) as store:
        store.open(manifest(episodes=10))
    message = str(excinfo.value)
    assert "episodes: 5 -> 10" in message
    assert "seed" not in message  # only the fields that differ
    assert "--out" in message
    assert snapshot(tmp_path) == before  # not even the torn line was repaired


def test_duplicate_key_is_refused(tmp_path: Path) -> None:
    with ResultStore(tmp_path) as store:
        store.open(manifest())
        store.append(record("a"))
        with pytest.raises(ValueError, match="already stored"):
            store.append(record("a", success=False))
    with ResultStore(tmp_path) as store:
        store.open(manifest())
        with pytest.raises(ValueError, match="already stored"):
            store.append(record("a"))
    assert len((tmp_path / "episodes.jsonl").read_text().splitlines()) == 1


def test_record_that_is_not_json_writes_nothing(tmp_path: Path) -> None:
    with ResultStore(tmp_path) as store:
        store.open(manifest())
        with pytest.raises(TypeError):
            store.append({"key": "a", "status": "ok", "params": object()})
        store.append(record("a"))  # the key was not consumed by the failed append
    assert len((tmp_path / "episodes.jsonl").read_text().splitlines()) == 1


def test_a_second_writer_on_the_same_folder_is_refused_also_through_another_path(tmp_path: Path) -> None:
    (tmp_path / "link").symlink_to(tmp_path / "run")
    with ResultStore(tmp_path / "run") as first:
        first.open(manifest())
        before = snapshot(tmp_path / "run")
        with pytest.raises(FolderBusyError, match=f"link is in use by another tlcbench run \\(pid {os.getpid()} on "):
            ResultStore(tmp_path / "link").open(manifest())
        with pytest.raises(FolderBusyError, match="run is in use by another tlcbench run"):
            ResultStore(tmp_path / "run").open(manifest())
        assert snapshot(tmp_path / "run") == before  # a refused run changes no file


def test_the_lock_of_a_killed_run_does_not_block_a_resume(tmp_path: Path) -> None:
    holder = (
        "from tlcbench.bench.engine.store import ResultStore; import sys, time\n"
        "s = ResultStore(sys.argv[1]); s.open({'spec': {'x': 1}}); print('held', flush=True); time.sleep(60)"
    )
    process = subprocess.Popen([sys.executable, "-c", holder, str(tmp_path)], stdout=subprocess.PIPE, text=True)
    assert process.stdout is not None and process.stdout.readline() == "held\n"
    with pytest.raises(FolderBusyError, match=f"pid {process.pid} on "):
        ResultStore(tmp_path).open({"spec": {"x": 1}})
    process.send_signal(signal.SIGKILL)
    process.wait()
    with ResultStore(tmp_path) as store:
        assert store.open({"spec": {"x": 1}}) == set()


def test_a_record_that_does_not_fit_on_the_disk_is_undone_whole(tmp_path: Path) -> None:
    with small_filesystem(tmp_path / "disk", 64 * 1024) as disk, ResultStore(disk / "run") as store:
        store.open(manifest())
        big = "x" * 1000
        stored = 0
        with pytest.raises(StorageFullError) as full:
            while True:  # about 60 records of 1 kB fit; the one that straddles the end is written in part
                store.append({**record(f"k{stored}"), "note": big})
                stored += 1
        assert str(full.value).startswith(f"no space left writing {disk / 'run' / 'episodes.jsonl'} (")
        assert str(full.value).endswith("(No space left on device; 0 B free on its disk)")
        lines = (disk / "run" / "episodes.jsonl").read_bytes().split(b"\n")
        assert lines[-1] == b"" and len(lines) - 1 == stored > 10  # whole lines only
        with pytest.raises(StorageFullError):
            store.save_media(f"k{stored}", {"video": b"v" * 100_000, "first_frame": b"f" * 10})
        assert not (disk / "run" / "videos").exists() or not any((disk / "run" / "videos").iterdir())
        assert not (disk / "run" / "frames").exists()


def test_check_writable_accepts_new_and_existing_folders_and_creates_nothing(tmp_path: Path) -> None:
    check_writable(tmp_path)
    check_writable(tmp_path / "runs" / "new")
    assert list(tmp_path.iterdir()) == []


def test_check_writable_refuses_a_path_under_a_file(tmp_path: Path) -> None:
    not_a_folder = tmp_path / "results.txt"
    not_a_folder.write_text("x")
    for out in (not_a_folder, not_a_folder / "run"):
        with pytest.raises(NotADirectoryError, match=r"results\.txt is not a folder") as excinfo:
            check_writable(out)
        assert "\n" not in str(excinfo.value)
    assert os.listdir(tmp_path) == ["results.txt"]
