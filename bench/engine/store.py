"""The result store of one run folder: ``manifest.json`` plus ``episodes.jsonl``.

The driver is the only writer. It opens the store once, learns which episode keys are already finished
(resume by identity), and appends one JSON line per finished episode::

    with ResultStore(Path("runs/demo")) as store:
        done = store.open({"spec": spec_dict, "versions": {...}, "git": "abc123"})
        for episode in episodes:
            if episode.key not in done:
                store.append(run(episode))

Guarantees:
- ``manifest.json`` is written atomically before any episode, and a later open with a different ``spec`` is
  refused without touching a file (so one folder never mixes two experiments).
- every record is one line written with one ``write`` and fsynced, so a crash leaves at most one torn last
  line, which the next ``open`` cuts off (``repaired_bytes``); corruption anywhere else is an error, never
  silently dropped.
- a key is stored at most once.
- one writer per folder: ``.tlcbench.lock`` is held (``flock``, on the folder's file, whatever path reached it)
  from before the manifest is read until ``close``; a second run is refused naming the first (pid, host, start).
  The kernel releases the lock of a killed process, so a stale lock never blocks a resume.
- a write that fails for lack of space (ENOSPC, EDQUOT) is undone to the last whole line and raised as
  ``StorageFullError``, which names the folder and its free space.
- a damaged line in the middle is refused with its line number; ``salvage_log`` (`tlcbench salvage`) moves such
  lines aside so that a resume re-runs their episodes.

One concern in one module: the run folder, written exactly once per episode and read back (resume, salvage).
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import platform
import shlex
import shutil
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from types import TracebackType
from typing import Any, BinaryIO, Self

from tlcbench.bench.core.errors import TlcbenchError, UsageError
from tlcbench.bench.core.record import DAMAGED_FILE, EPISODES_FILE, LOCK_FILE, MANIFEST_FILE, STATUSES, log_lines

try:  # POSIX only; without it we simply do not guard against a second concurrent driver
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None  # type: ignore[assignment]

__all__ = [
    "DAMAGED_FILE",
    "EPISODES_FILE",
    "LOCK_FILE",
    "MANIFEST_FILE",
    "FolderBusyError",
    "ResultStore",
    "Salvage",
    "SpecMismatchError",
    "StorageFullError",
    "check_writable",
    "salvage_log",
]

# Both statuses mean the episode ran to an end; retrying errors is the driver's decision, not the store's.
FINISHED_STATUSES = frozenset(STATUSES)
# Out of space on the device, or out of the user's quota on it: the same remedy.
NO_SPACE_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT})


class FolderBusyError(UsageError, RuntimeError):
    """Another process holds the run folder's lock (it is running, or resuming, a run there)."""


class StorageFullError(TlcbenchError, OSError):
    """A write to the run folder failed for lack of space; the folder was left at its last whole record."""

    def __init__(self, path: Path, cause: OSError) -> None:
        self.path = path
        folder = path.parent
        try:
            free = f"{_size(shutil.disk_usage(folder).free)} free on its disk"
        except OSError:
            free = "free space unknown"
        reason = os.strerror(cause.errno or 0)
        super().__init__(f"no space left writing {path} ({reason}; {free})")
        self.errno = cause.errno


def _size(n: int) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024  # type: ignore[assignment]
    raise AssertionError("unreachable")


def _no_space(exc: OSError) -> bool:
    return exc.errno in NO_SPACE_ERRNOS


class SpecMismatchError(UsageError):
    """The run folder already holds results of a different run spec."""

    def __init__(self, out: Path, differences: list[str]) -> None:
        self.out = out
        self.differences = differences
        super().__init__(
            f"{out} holds results of a different run ({'; '.join(differences)}); "
            "use another --out, or re-run the original command to resume it"
        )


def _normalize(value: Any) -> Any:
    """JSON round-trip, so that a tuple and a list (or int keys and str keys) compare as they are stored."""
    return json.loads(json.dumps(value, sort_keys=True))


def _short(value: Any, missing: bool = False) -> str:
    if missing:
        return "<absent>"
    text = json.dumps(value, sort_keys=True)
    return text if len(text) <= 60 else text[:57] + "..."


def spec_differences(old: Any, new: Any) -> list[str]:
    """``"field: old -> new"`` for each top-level field of two specs that differs, sorted by field name."""
    if not isinstance(old, dict) or not isinstance(new, dict):
        return [f"spec: {_short(old)} -> {_short(new)}"]
    differences = []
    for field in sorted(old.keys() | new.keys()):
        if field in old and field in new and old[field] == new[field]:
            continue
        before = _short(old.get(field), missing=field not in old)
        after = _short(new.get(field), missing=field not in new)
        differences.append(f"{field}: {before} -> {after}")
    return differences


def hold_folder(out: Path) -> Any:
    """The open lock file of the run folder `out`, held until it is closed; FolderBusyError naming the holder."""
    lock = open(out / LOCK_FILE, "a+", encoding="utf-8")  # noqa: SIM115 - held until the caller closes it
    if fcntl is not None:
        try:
            fcntl.flock(lock.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            lock.seek(0)
            holder = lock.read().strip()
            lock.close()
            raise FolderBusyError(
                f"{out} is in use by another tlcbench run ({holder or 'holder unknown'}); "
                "wait for it to end, or use another --out"
            ) from None
    return lock


def _note_holder(lock: Any) -> None:
    """Who holds the lock, for the message of a run refused meanwhile (a stale text is harmless: the lock is the
    truth). Written once the open succeeded, so that a refused open changes no file."""
    since = datetime.now(UTC).isoformat(timespec="seconds")
    with contextlib.suppress(OSError):  # only a courtesy to the refused: a full disk must not stop the run here
        lock.seek(0)
        lock.truncate()
        lock.write(f"pid {os.getpid()} on {platform.node()} since {since}\n")
        lock.flush()


def _fsync_dir(folder: Path) -> None:
    # Makes a rename or a new file durable; not every platform lets a folder be opened, hence the suppress.
    with contextlib.suppress(OSError):
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _write_atomically(path: Path, data: bytes) -> None:
    """Readers see either no file or the whole file, never a half-written one (StorageFullError when out of space)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        if _no_space(exc):
            raise StorageFullError(path, exc) from exc
        raise
    finally:
        tmp.unlink(missing_ok=True)
    _fsync_dir(path.parent)


class ResultStore:
    """Append-only, exactly-once episode records of one run folder (see the module docstring)."""

    def __init__(self, out: Path) -> None:
        self.out = Path(out)
        self.manifest_path = self.out / MANIFEST_FILE
        self.episodes_path = self.out / EPISODES_FILE
        self.manifest: dict[str, Any] | None = None
        # Bytes of a torn last line cut off by the last open(); 0 when the file was intact.
        self.repaired_bytes = 0
        self._file: BinaryIO | None = None
        self._lock_file: Any = None
        self._finished: set[str] = set()
        self._present: set[str] = set()

    # -- Opening --

    def open(self, manifest: dict[str, Any]) -> set[str]:
        """Create or resume the run folder; returns the keys of the episodes already finished.

        ``manifest["spec"]`` is the run's identity: resuming with a different spec raises
        ``SpecMismatchError`` before any file is touched. The rest of the manifest (versions, git revision,
        host, ...) is stored on creation and not compared.
        """
        if self._file is not None:
            raise RuntimeError(f"result store {self.out} is already open")
        if "spec" not in manifest:
            raise ValueError("manifest needs a 'spec' field (the run's identity)")
        spec = _normalize(manifest["spec"])
        fresh = not self.out.exists()
        self.out.mkdir(parents=True, exist_ok=True)
        try:
            self._lock()  # before the manifest is read: two runs starting together must not both write it
            if self.manifest_path.exists():
                stored = self._load_manifest()
                if stored.get("spec") != spec:
                    raise SpecMismatchError(self.out, spec_differences(stored.get("spec"), spec))
                self.manifest = stored
            else:
                if self.episodes_path.exists():
                    # Records of unknown provenance: resuming on top of them could mix two experiments.
                    raise ValueError(
                        f"{self.episodes_path} exists but {self.manifest_path} does not; "
                        "restore the manifest or use another --out"
                    )
                self.manifest = _normalize(manifest)
                text = json.dumps(self.manifest, indent=2, sort_keys=True).encode() + b"\n"
                _write_atomically(self.manifest_path, text)
            self._load()
            _note_holder(self._lock_file)
        except BaseException:
            self.close()
            if fresh:  # refused before anything was stored: leave no folder behind
                with contextlib.suppress(OSError):
                    (self.out / LOCK_FILE).unlink()
                    self.out.rmdir()
            raise
        return set(self._finished)

    def _lock(self) -> None:
        self._lock_file = hold_folder(self.out)

    def _load_manifest(self) -> dict[str, Any]:
        try:
            stored = json.loads(self.manifest_path.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ValueError(f"{self.manifest_path} is not valid JSON: {exc}") from exc
        if not isinstance(stored, dict):
            raise ValueError(f"{self.manifest_path} does not hold a JSON object")
        return stored

    def _load(self) -> None:
        f = open(self.episodes_path, "a+b", buffering=0)  # noqa: SIM115 - held until close()
        try:
            f.seek(0)
            data = f.read()
            complete_end = data.rfind(b"\n") + 1
            # Parse before repairing, so that a corrupt file is reported and left exactly as it was.
            self._index(data[:complete_end])
            if complete_end < len(data):
                # A line without its newline was being written when the process died: it never finished.
                f.truncate(complete_end)
                os.fsync(f.fileno())
            self.repaired_bytes = len(data) - complete_end
        except BaseException:
            f.close()
            raise
        self._file = f
        _fsync_dir(self.out)

    def _index(self, data: bytes) -> None:
        self._finished.clear()
        self._present.clear()
        # A last line without "\n" was cut off by `open` (a torn write): every other line must be a record.
        for line in log_lines(data):
            if not line.ended:
                continue
            if line.problem is not None or line.record is None:
                raise ValueError(f"{self._at(line.line_no)}: {line.problem}{self._salvage_hint}")
            self._present.add(line.record["key"])
            if line.record.get("status") in FINISHED_STATUSES:
                self._finished.add(line.record["key"])

    def _at(self, line_no: int) -> str:
        return f"{self.episodes_path}, line {line_no}"

    @property
    def _salvage_hint(self) -> str:
        return f"; keep the readable records with: tlcbench salvage {shlex.quote(str(self.out))}"

    # -- Writing --

    def append(self, record: dict[str, Any]) -> None:
        """Store one finished episode durably (one line, one write, fsync); refuse a key already stored."""
        if self._file is None:
            raise RuntimeError(f"result store {self.out} is not open")
        key = record.get("key")
        if not isinstance(key, str):
            raise ValueError("an episode record needs a string 'key'")
        if key in self._present:
            raise ValueError(f"episode {key} is already stored in {self.episodes_path}")
        # Serialize first: a record that is not JSON-able must fail before a byte reaches the file.
        line = (json.dumps(record, sort_keys=True, separators=(",", ":")) + "\n").encode()
        fd = self._file.fileno()
        end = os.lseek(fd, 0, os.SEEK_END)
        view = memoryview(line)
        try:
            while view:  # one write in practice; the loop only covers a short write
                view = view[os.write(fd, view) :]
            os.fsync(fd)
        except OSError as exc:
            # A short write then ENOSPC leaves part of a line: cut it off, or the next record would follow it.
            with contextlib.suppress(OSError):
                os.ftruncate(fd, end)
                os.fsync(fd)
            if _no_space(exc):
                raise StorageFullError(self.episodes_path, exc) from exc
            raise
        self._present.add(key)
        if record.get("status") in FINISHED_STATUSES:
            self._finished.add(key)

    def save_media(self, key: str, media: dict[str, bytes]) -> None:
        """Store an episode's video and first frame (`bench.engine.videos`) where the reports look for them."""
        from tlcbench.bench.core.record import frame_path, video_path

        files = [(video_path(self.out, key), media.get("video")), (frame_path(self.out, key), media.get("first_frame"))]
        try:
            for path, data in files:
                if data:
                    path.parent.mkdir(exist_ok=True)
                    _write_atomically(path, data)
        except OSError:
            for path, _ in files:  # all of an episode's media or none, so that its record can say "missing"
                path.unlink(missing_ok=True)
            raise

    @property
    def finished_keys(self) -> frozenset[str]:
        """Keys of the stored episodes with status "ok" or "error"."""
        return frozenset(self._finished)

    # -- Closing --

    def close(self) -> None:
        """Release the file and the folder's lock; safe to call twice."""
        if self._file is not None:
            self._file.close()
            self._file = None
        if self._lock_file is not None:
            self._lock_file.close()  # the file stays: removing it would race with the next run's lock
            self._lock_file = None

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


def check_writable(out: Path) -> None:
    """Raise a one-line ``NotADirectoryError``/``PermissionError`` if results cannot be written to ``out``.

    Creates nothing, so the CLI can validate ``--out`` before the first file is written. When ``out`` does not
    exist yet, its nearest existing ancestor must be a writable folder (``open`` will create the rest).
    """
    out = Path(out)
    target = out
    while not target.exists():
        if target.parent == target:  # pragma: no cover - the root always exists
            break
        target = target.parent
    if not target.is_dir():
        raise NotADirectoryError(f"cannot write results to {out}: {target} is not a folder")
    # os.access also reports a read-only filesystem, even to root.
    if not os.access(target, os.W_OK | os.X_OK):
        raise PermissionError(f"cannot write results to {out}: {target} is not writable")
    # Resuming appends to the records; the manifest is only read then.
    episodes = out / EPISODES_FILE
    if target == out and episodes.exists() and not os.access(episodes, os.W_OK):
        raise PermissionError(f"cannot write results to {out}: {episodes} is not writable")


# -- Salvage --


@dataclass(frozen=True)
class Salvage:
    """What `salvage` did to a run folder's log."""

    kept: int  # records left in the log
    moved: tuple[int, ...]  # line numbers (1-based, as `sed -n Np` counts) moved to DAMAGED_FILE
    command: str | None  # the command that resumes the run (from its manifest), if known


def salvage_log(out: Path) -> Salvage:
    """Keep the readable records of `out`'s log and move every other line to `DAMAGED_FILE`, so that a resume
    re-runs the episodes they were; refused while a run holds the folder.

    A line is moved when it is not JSON, not an episode record, a second record of a key already kept, or torn
    (no newline at the end). The moved lines are appended to `DAMAGED_FILE` (durably) before the log is
    replaced (atomically), so no line is ever lost in between.
    """
    out = Path(out)
    episodes = out / EPISODES_FILE
    if not episodes.is_file():
        raise FileNotFoundError(f"{out} holds no {EPISODES_FILE}: nothing to salvage")
    lock = hold_folder(out)
    try:
        _note_holder(lock)
        kept: list[bytes] = []
        moved: list[tuple[int, bytes]] = []
        keys: set[str] = set()
        for line in log_lines(episodes.read_bytes()):
            key = line.record["key"] if line.ended and line.problem is None and line.record is not None else None
            if key is None or key in keys:
                moved.append((line.line_no, line.raw + b"\n"))
                continue
            keys.add(key)
            kept.append(line.raw + b"\n")
        if moved:
            with open(out / DAMAGED_FILE, "ab") as f:
                f.write(b"".join(line for _, line in moved))
                f.flush()
                os.fsync(f.fileno())
            _write_atomically(episodes, b"".join(kept))
    finally:
        lock.close()
    command = None
    with contextlib.suppress(OSError, ValueError, TypeError):
        argv = json.loads((out / MANIFEST_FILE).read_text(encoding="utf-8"))["command"]
        command = shlex.join(["tlcbench", *argv]) if argv else None
    return Salvage(kept=len(kept), moved=tuple(n for n, _ in moved), command=command)
