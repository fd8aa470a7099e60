"""`check_perturbation`: the conformance check a perturbation must pass (as Gymnasium's `check_env` for envs).

A plugin author runs it (`tlcbench check NAME`), the tests run it on every built-in over every suite's first task.
It runs real episodes (a few no-op steps, every frame rendered) and checks what the harness relies on::

    for result in check_perturbation("lighting", suite="libero_goal"):
        print(result.passed, result.check, result.detail)

- `draw` is deterministic given its generator, and its parameters survive a JSON round trip (records store them);
- applying the same parameters again reproduces the episode (frames, states, instruction);
- the edits are undone before the next episode: an unperturbed episode after it equals one before it;
- it does what its kind says: a visual one changes what a camera sees and leaves the physics alone, a language one
  changes only the instruction, a physical one changes the state (an edit that changes nothing here fails:
  a floor no camera sees must not be repainted, or must say so);
- severity grows with the level: the distance to the unperturbed episode at level 5 exceeds that at level 1.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from tlcbench.bench.core.vocab import NOOP_ACTION
from tlcbench.bench.engine.registry import PERTURBATIONS, SUITES
from tlcbench.perturbations.base import InstructionEdit, ObservationEdit

__all__ = ["VISUAL_GROUPS", "CheckResult", "check_perturbation"]

VISUAL_GROUPS = ("camera", "light", "background", "noise")  # groups that may change pixels only
NOOP = np.array(NOOP_ACTION)
EPISODE_SEED = 12345


@dataclass(frozen=True)
class CheckResult:
    """One check of one perturbation: whether it passed and what was measured."""

    check: str
    passed: bool
    detail: str


@dataclass
class _Episode:
    frames: list[dict[str, np.ndarray]]
    states: list[np.ndarray]
    instruction: str
    measured: dict[str, Any]

    @property
    def recorded_unseen(self) -> bool:
        """The perturbation's record says no camera sees its edit (e.g. a floor outside every view)."""
        return self.measured.get("seen_by_cameras") is False

    def image_distance(self, other: _Episode) -> float:
        """Mean absolute pixel difference over every frame and camera."""
        diffs = [
            np.abs(a[k].astype(np.int16) - b[k].astype(np.int16)).mean()
            for a, b in zip(self.frames, other.frames, strict=True)
            for k in a
        ]
        return float(np.mean(diffs))

    def state_distance(self, other: _Episode) -> float:
        return float(max(np.abs(a - b).max() for a, b in zip(self.states, other.states, strict=True)))

    def equals(self, other: _Episode) -> bool:
        return (
            self.image_distance(other) == 0
            and self.state_distance(other) == 0
            and (self.instruction == other.instruction)
        )


def _run(env: Any, cls: type | None, params: dict[str, Any] | None, steps: int) -> _Episode:
    wrapped = env if cls is None else cls(env, params)
    obs, info = wrapped.reset(seed=EPISODE_SEED, options={"init_state": 0, "render": True})
    frames, states = [obs["pixels"]], [env.sim.get_state().flatten()]
    for _ in range(steps):
        env.request_frame(True)
        obs, *_ = wrapped.step(NOOP)
        frames.append(obs["pixels"])
        states.append(env.sim.get_state().flatten())
    return _Episode(frames, states, info["instruction"], dict(info.get("perturbation_measured") or {}))


def _draws(cls: type, level: int, seed: int) -> Iterator[CheckResult]:
    first = cls.draw(np.random.default_rng(seed), level)
    again = cls.draw(np.random.default_rng(seed), level)
    yield CheckResult(
        f"draw is deterministic (level {level})",
        first == again,
        "same generator, same parameters" if first == again else f"two draws differ: {first} vs {again}",
    )
    try:
        round_trip = json.loads(json.dumps(first))
        ok, detail = round_trip == first, "JSON round trip keeps the parameters"
        if not ok:
            detail = f"JSON changes the parameters: {first} -> {round_trip}"
    except (TypeError, ValueError) as exc:
        ok, detail = False, f"parameters are not JSON-able: {exc}"
    yield CheckResult(f"draw is JSON-able (level {level})", ok, detail)


def check_perturbation(
    name: str,
    suite: str = "libero_spatial",
    task: int = 0,
    *,
    image_size: int = 128,
    steps: int = 2,
    seed: int = 0,
    env: Any = None,
) -> list[CheckResult]:
    """Run every conformance check of perturbation `name` on `suite`'s task `task`; one result per check.

    `env` reuses a built env of that task (it is left open); otherwise one is built and closed. At very small
    images (64 px) pixel-sized corruptions round to one pixel and their levels may not order: check at 128 or more.
    """
    cls = PERTURBATIONS.get(name)
    levels = (min(cls.levels), max(cls.levels))
    results = [r for level in dict.fromkeys(levels) for r in _draws(cls, level, seed)]
    own = env is None
    if own:
        source = SUITES.get(suite)
        env = source.make_env(source.parts[0], task, image_size=image_size)
    try:
        params = {level: cls.draw(np.random.default_rng(seed), level) for level in levels}
        before = _run(env, None, None, steps)
        strong = _run(env, cls, params[levels[1]], steps)
        replay = _run(env, cls, params[levels[1]], steps)
        after = _run(env, None, None, steps)
        mild = _run(env, cls, params[levels[0]], steps)
    finally:
        if own:
            env.close()
    results.append(
        CheckResult(
            "stored parameters reproduce the episode",
            strong.equals(replay),
            f"frames differ by {strong.image_distance(replay):.3g}, states by {strong.state_distance(replay):.3g}",
        )
    )
    results.append(
        CheckResult(
            "edits are undone before the next episode",
            before.equals(after),
            f"an unperturbed episode after it differs from one before it by {before.image_distance(after):.3g} "
            f"(pixels) and {before.state_distance(after):.3g} (state)",
        )
    )
    results.extend(_kind_checks(cls, before, strong))
    if levels[0] != levels[1]:  # a probe has one level: no severity to grade
        results.append(_severity_check(cls, before, mild, strong, levels))
    return results


def _kind_checks(cls: type, clean: _Episode, perturbed: _Episode) -> list[CheckResult]:
    pixels, state = clean.image_distance(perturbed), clean.state_distance(perturbed)
    if issubclass(cls, InstructionEdit):
        return [
            CheckResult("changes the instruction", perturbed.instruction != clean.instruction, perturbed.instruction),
            CheckResult("changes nothing else", pixels == 0 and state == 0, f"pixels {pixels:.3g}, state {state:.3g}"),
        ]
    if (issubclass(cls, ObservationEdit) or cls.group in VISUAL_GROUPS) and perturbed.recorded_unseen:
        return [
            CheckResult(
                "an edit no camera sees changes nothing, and its record says so",
                pixels == 0 and state == 0,
                f"recorded seen_by_cameras=False; pixels {pixels:.3g}, state {state:.3g}",
            )
        ]
    if issubclass(cls, ObservationEdit) or cls.group in VISUAL_GROUPS:
        return [
            CheckResult("changes what a camera sees", pixels > 0, f"mean pixel difference {pixels:.3g}"),
            CheckResult("leaves the physics alone", state == 0, f"largest state difference {state:.3g}"),
        ]
    return [CheckResult("changes the scene's state", state > 0, f"largest state difference {state:.3g}")]


def _word_distance(a: str, b: str) -> float:
    """1 - Jaccard similarity of the two instructions' word sets."""
    words_a, words_b = set(a.lower().split()), set(b.lower().split())
    return 1 - len(words_a & words_b) / max(len(words_a | words_b), 1)


def _severity_check(
    cls: type, clean: _Episode, mild: _Episode, strong: _Episode, levels: tuple[int, int]
) -> CheckResult:
    if issubclass(cls, InstructionEdit):
        distance, unit = (lambda e: _word_distance(clean.instruction, e.instruction)), "share of words not in common"
    elif issubclass(cls, ObservationEdit) or cls.group in VISUAL_GROUPS:
        distance, unit = (lambda e: clean.image_distance(e)), "mean pixel difference"
    else:
        distance, unit = (lambda e: clean.state_distance(e)), "largest state difference"
    low, high = distance(mild), distance(strong)
    if mild.recorded_unseen and strong.recorded_unseen:
        return CheckResult(
            "severity grows with the level",
            low == high == 0,
            f"no camera sees the edit (recorded): {unit} {low:.3g} at level {levels[0]}, {high:.3g} at {levels[1]}",
        )
    return CheckResult(
        "severity grows with the level",
        high > low,
        f"{unit} to the unperturbed episode: level {levels[0]} {low:.3g}, level {levels[1]} {high:.3g}",
    )
