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
"""

from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path
from types import TracebackType
from typing import Any, BinaryIO, Self

from tlcbench.reports.record_format import EPISODES_FILE, MANIFEST_FILE, STATUSES

try:  # POSIX only; without it we simply do not guard against a second concurrent driver
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None  # type: ignore[assignment]

__all__ = ["EPISODES_FILE", "MANIFEST_FILE", "ResultStore", "SpecMismatchError", "check_writable"]

# Both statuses mean the episode ran to an end; retrying errors is the driver's decision, not the store's.
FINISHED_STATUSES = frozenset(STATUSES)


class SpecMismatchError(Exception):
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


def _fsync_dir(folder: Path) -> None:
    # Makes a rename or a new file durable; not every platform lets a folder be opened, hence the suppress.
    with contextlib.suppress(OSError):
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _write_atomically(path: Path, data: bytes) -> None:
    """Readers see either no file or the whole file, never a half-written one."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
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
            self.out.mkdir(parents=True, exist_ok=True)
            self.manifest = _normalize(manifest)
            _write_atomically(self.manifest_path, json.dumps(self.manifest, indent=2, sort_keys=True).encode() + b"\n")

        self._lock_and_load()
        return set(self._finished)

    def _load_manifest(self) -> dict[str, Any]:
        try:
            stored = json.loads(self.manifest_path.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ValueError(f"{self.manifest_path} is not valid JSON: {exc}") from exc
        if not isinstance(stored, dict):
            raise ValueError(f"{self.manifest_path} does not hold a JSON object")
        return stored

    def _lock_and_load(self) -> None:
        f = open(self.episodes_path, "a+b", buffering=0)  # noqa: SIM115 - held until close()
        try:
            if fcntl is not None:
                try:
                    fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
                except BlockingIOError:
                    raise RuntimeError(f"another process is writing to {self.episodes_path}") from None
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
        # Split on "\n" only, the separator we write, so line numbers match what `sed -n Np` shows.
        for line_no, line in enumerate(data.split(b"\n")[:-1], start=1):
            if not line.strip():
                continue
            try:
                record = json.loads(line)
            except (json.JSONDecodeError, UnicodeDecodeError) as exc:
                raise ValueError(f"{self.episodes_path}, line {line_no}: corrupt record ({exc})") from exc
            if not isinstance(record, dict) or not isinstance(record.get("key"), str):
                raise ValueError(f"{self.episodes_path}, line {line_no}: not an episode record (no 'key')")
            self._present.add(record["key"])
            if record.get("status") in FINISHED_STATUSES:
                self._finished.add(record["key"])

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
        view = memoryview(line)
        while view:  # one write in practice; the loop only covers a short write
            view = view[os.write(self._file.fileno(), view) :]
        os.fsync(self._file.fileno())
        self._present.add(key)
        if record.get("status") in FINISHED_STATUSES:
            self._finished.add(key)

    def save_media(self, key: str, media: dict[str, bytes]) -> None:
        """Store an episode's video and first frame (`bench.videos`) where the reports look for them."""
        from tlcbench.reports.record_format import frame_path, video_path

        for path, data in (
            (video_path(self.out, key), media.get("video")),
            (frame_path(self.out, key), media.get("first_frame")),
        ):
            if data:
                path.parent.mkdir(exist_ok=True)
                _write_atomically(path, data)

    @property
    def finished_keys(self) -> frozenset[str]:
        """Keys of the stored episodes with status "ok" or "error"."""
        return frozenset(self._finished)

    # -- Closing --

    def close(self) -> None:
        """Release the file (and its lock); safe to call twice."""
        if self._file is not None:
            self._file.close()
            self._file = None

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
