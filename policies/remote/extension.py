"""tlcbench's extension of openpi's wire (`tlcbench.episode/1`): episodes that start with the client's seed.

openpi's wire has no episode boundaries, and a seed cannot travel, so a server that samples draws its own noise
and keeps whatever history it had. A server that lists `tlcbench.episode/1` under `extensions` in its metadata
(`tlcbench serve` does) also takes, on the same connection and in the same lock-step:

    {"tlcbench/episode_start": {"seed": SEED, "task": TASK}}  ->  {"tlcbench/needs_frame": bool}
    {"tlcbench/step": n, "observation": OBS, "prompt": str}   ->  {"actions": (1, 7) float64,
                                                                   "tlcbench/needs_frame": bool}

SEED is a numpy SeedSequence (`seed_to_wire`), TASK the task's TaskInfo (`task_to_wire`), OBS the suite's own
observation (`robot_state`, and `pixels` only when the previous reply said the policy reads this step's images).
The server's policy is then the in-process one, step for step: same seeds, same observations, same actions.
A client uses the extension only when the server lists it. One codec serves both sides.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from tlcbench.policies.base import TaskInfo

__all__ = [
    "EPISODE_EXTENSION",
    "ExtensionError",
    "seed_from_wire",
    "seed_to_wire",
    "task_from_wire",
    "task_to_wire",
]

EPISODE_EXTENSION = "tlcbench.episode/1"


class ExtensionError(ValueError):
    """An extension message that does not say what it must."""


def seed_to_wire(seed: np.random.SeedSequence) -> dict[str, Any]:
    """A SeedSequence as the extension sends it (entropy as decimal text: it may pass msgpack's 64 bits)."""
    entropy = seed.entropy
    text = [str(int(e)) for e in entropy] if isinstance(entropy, Sequence) else str(int(entropy))
    return {
        "entropy": text,
        "spawn_key": [int(k) for k in seed.spawn_key],
        "pool_size": int(seed.pool_size),
        "n_children_spawned": int(seed.n_children_spawned),
    }


def seed_from_wire(value: Any) -> np.random.SeedSequence:
    """The SeedSequence `seed_to_wire` sent; ExtensionError naming what is wrong otherwise."""
    try:
        entropy = value["entropy"]
        entropy = [int(e) for e in entropy] if isinstance(entropy, list) else int(entropy)
        return np.random.SeedSequence(
            entropy,
            spawn_key=tuple(int(k) for k in value.get("spawn_key", ())),
            pool_size=int(value.get("pool_size", 4)),
            n_children_spawned=int(value.get("n_children_spawned", 0)),
        )
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise ExtensionError(f"episode_start: bad seed {value!r} ({type(exc).__name__}: {exc})") from None


def task_to_wire(task: TaskInfo) -> dict[str, Any]:
    return {
        "suite": task.suite,
        "task_id": task.task_id,
        "name": task.name,
        "instruction": task.instruction,
        "goal": [list(g) for g in task.goal],
        "objects": list(task.objects),
        "fixtures": list(task.fixtures),
    }


def task_from_wire(value: Any) -> TaskInfo:
    """The TaskInfo `task_to_wire` sent (only the instruction is required)."""
    if not isinstance(value, Mapping) or not isinstance(value.get("instruction"), str):
        raise ExtensionError(f"episode_start: the task must be a map with an instruction, got {value!r}")
    try:
        return TaskInfo(
            suite=str(value.get("suite", "served")),
            task_id=int(value.get("task_id", 0)),
            name=str(value.get("name", value["instruction"])),
            instruction=value["instruction"],
            goal=tuple(tuple(str(word) for word in g) for g in value.get("goal", ())),
            objects=tuple(str(o) for o in value.get("objects", ())),
            fixtures=tuple(str(f) for f in value.get("fixtures", ())),
        )
    except (TypeError, ValueError) as exc:
        raise ExtensionError(f"episode_start: bad task ({exc})") from None
