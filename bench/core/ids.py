"""Identities: what names a task and a policy, and the digest every key and variant is made of.

`json_digest` is the one hash of the project: episode keys and variants (bench/engine/episodes.py), a served
model's metadata digest and a policy's config digest are all 16 hex digits of the sha256 of canonical JSON.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["PolicyIdentity", "TaskInfo", "as_json", "json_digest"]


def as_json(value: Any) -> Any:
    """`value` (a served model's metadata) as JSON: numpy arrays as lists, bytes as their length and digest, keys
    as str, so records and `json_digest` can hold it."""
    if isinstance(value, dict):
        return {str(k.decode() if isinstance(k, bytes) else k): as_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [as_json(v) for v in value]
    if isinstance(value, np.ndarray | np.generic):
        return value.tolist()
    if isinstance(value, bytes):
        return f"<{len(value)} bytes, sha256 {hashlib.sha256(value).hexdigest()[:16]}>"
    return value


def json_digest(value: Any) -> str:
    """16 hex digits of the sha256 of `value`'s canonical JSON: the same across processes, machines and Pythons.

    Episode keys and variants (bench/engine/episodes.py) and a served model's metadata digest use it; a value that
    is not JSON-able is refused (TypeError), never stringified into a digest.
    """
    text = json.dumps(value, sort_keys=True, separators=(",", ":"), ensure_ascii=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


@dataclass(frozen=True)
class TaskInfo:
    """What a policy may know about a task before the first episode (no simulator needed)."""

    suite: str
    task_id: int
    name: str
    instruction: str
    goal: tuple[tuple[str, ...], ...] = ()  # BDDL goal predicates, lower-case, e.g. ("on", "bowl_1", "plate_1")
    objects: tuple[str, ...] = ()  # movable objects of the scene
    fixtures: tuple[str, ...] = ()  # fixed furniture (cabinets, stoves, ...)


@dataclass(frozen=True)
class PolicyIdentity:
    """What identifies a policy in episode keys and records."""

    name: str
    checkpoint: str | None = None
    config_digest: str = ""
