"""From `--perturb/--levels/--variants` (or a named grid) to episode perturbations, and from those to wrapped envs.

Selections name groups or perturbations: `camera,light` runs every perturbation of both groups separately,
`camera+light` composes them in one episode, `all` runs every registered perturbation, `none` none::

    compositions = resolve_selection("noise,camera+light")   # (("motion_blur",), ..., ("camera_pose", "lighting"))
    env, params = wrap(base_env, episode.perturbation, episode.seeds()[1])
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from typing import Any

import numpy as np

from tlcbench.bench.core.errors import UsageError
from tlcbench.bench.core.vocab import GROUPS
from tlcbench.bench.engine.registry import PERTURBATIONS, UnknownNameError
from tlcbench.perturbations.base import LEVELS

__all__ = [
    "GRIDS",
    "PerturbationChoice",
    "check_levels",
    "group_members",
    "parse_levels",
    "perturbed_reset",
    "resolve_selection",
    "wrap",
]

# Group order of the paper's Table 3.
GROUP_ORDER = GROUPS
PerturbationChoice = tuple[str, ...]  # perturbation names composed in one episode


def group_members() -> dict[str, list[str]]:
    """Group -> its perturbation names (plugins included), groups in the paper's order first."""
    members: dict[str, list[str]] = {}
    for name in PERTURBATIONS.names():
        cls = PERTURBATIONS.get(name)
        if cls.selectable:  # fixed-parameter ones (official variants) come with their suite
            members.setdefault(cls.group, []).append(name)
    ordered = [g for g in GROUP_ORDER if g in members] + sorted(set(members) - set(GROUP_ORDER))
    return {g: sorted(members[g]) for g in ordered}


def resolve_selection(text: str) -> tuple[PerturbationChoice, ...]:
    """Parse `--perturb`; UnknownNameError lists the valid groups and names, closest first."""
    text = text.strip()
    if text in ("", "none"):
        return ()
    members = group_members()
    if text == "all":  # every graded perturbation: probes (one level, a question to the policy) are asked by name
        graded = (name for names in members.values() for name in names)
        return tuple((name,) for name in graded if PERTURBATIONS.get(name).graded)
    choices: list[PerturbationChoice] = []
    for token in text.split(","):
        parts = []
        for part in token.strip().split("+"):
            part = part.strip()
            if part in members:
                parts.append(members[part])
            elif part in PERTURBATIONS and PERTURBATIONS.get(part).selectable:
                parts.append([part])
            else:
                valid = [*members, *(n for names in members.values() for n in names), "all", "none"]
                raise UnknownNameError("perturbation or group", part, valid)
        for combo in itertools.product(*parts):
            if len({PERTURBATIONS.get(n).group for n in combo}) < len(combo):
                raise UsageError(f"'{token}' composes two perturbations of one group; compose different groups")
            if combo not in choices:
                choices.append(combo)
    return tuple(choices)


def check_levels(choices: Sequence[PerturbationChoice], levels: Sequence[int]) -> None:
    """ValueError naming a chosen perturbation that lacks a level asked for (a probe has level 5 only)."""
    for name in dict.fromkeys(name for choice in choices for name in choice):
        own = tuple(PERTURBATIONS.get(name).levels)
        missing = [level for level in levels if level not in own]
        if missing:
            valid = ",".join(str(level) for level in own)
            absent = ",".join(map(str, missing))
            raise UsageError(f"perturbation '{name}' has no level {absent}; its levels: {valid} (--levels {valid})")


def parse_levels(text: str) -> tuple[int, ...]:
    """`1-5`, `3` or `1,3,5` -> sorted levels; ValueError outside 1..5."""
    levels: set[int] = set()
    try:
        for token in text.split(","):
            low, _, high = token.strip().partition("-")
            start, stop = int(low), int(high or low)
            levels.update(range(start, stop + 1))
    except ValueError:
        raise UsageError(f"--levels takes 1-5, 3 or 1,3,5; got '{text}'") from None
    bad = sorted(levels - set(LEVELS))
    if bad or not levels:
        raise UsageError(f"levels must be within 1..5, got '{text}'")
    return tuple(sorted(levels))


def describe(choice: PerturbationChoice) -> tuple[str, str]:
    """(group, name) of a choice as stored in records: parts joined by '+'."""
    return "+".join(PERTURBATIONS.get(n).group for n in choice), "+".join(choice)


def draw_params(names: Sequence[str], level: int, seed: np.random.SeedSequence) -> list[dict[str, Any]]:
    """Concrete parameters of each composed perturbation, each from its own child of the episode's seed."""
    children = seed.spawn(len(names))
    pairs = zip(names, children, strict=True)
    return [PERTURBATIONS.get(n).draw(np.random.default_rng(child), level) for n, child in pairs]


def episode_params(perturbation: Any, seed: np.random.SeedSequence) -> list[dict[str, Any]]:
    """The parameters of an episode's perturbations: drawn from its seed, or fixed by its suite (official
    variants) and completed with what is random per episode (`bind`), each part from its own child seed."""
    names = perturbation.parts
    if perturbation.params is None:
        return draw_params(names, perturbation.level, seed)
    children = seed.spawn(len(names))
    pairs = zip(names, children, strict=True)
    return [PERTURBATIONS.get(n).bind(dict(perturbation.params[n]), np.random.default_rng(c)) for n, c in pairs]


def wrap(env: Any, names: Sequence[str], params: Sequence[dict[str, Any]]) -> Any:
    """The env wrapped by each perturbation with its parameters (first name innermost)."""
    for name, p in zip(names, params, strict=True):
        env = PERTURBATIONS.get(name)(env, p)
    return env


def perturbed_reset(
    env: Any, names: Sequence[str], level: int, seed: np.random.SeedSequence, init_state: int
) -> tuple[dict[str, Any], dict[str, Any]]:
    """The first observation (frames rendered) and info of `env` under the perturbations `names` at `level`
    (the gallery's and the feature maps' single frames)."""
    wrapped = wrap(env, names, draw_params(names, level, seed)) if names else env
    return wrapped.reset(seed=int(seed.generate_state(1)[0]), options={"init_state": init_state, "render": True})


# -- Named grids --


def plus_grid(variants_per_level: int = 7) -> dict[str, Any]:
    """LIBERO-plus-sized: the four paper suites, every group, 5 levels x 7 variants per task and group.

    40 tasks x 7 groups x 35 = 9,800 episodes at init state 0, equal counts per group; inside a group the variants
    cycle through its perturbations, so a group with several (noise has seven) spreads them evenly.
    """
    members = group_members()
    cells: list[tuple[PerturbationChoice, int, int]] = []  # (choice, level, variant index)
    for group in GROUP_ORDER:
        names = members.get(group, [])
        for level in LEVELS:
            for variant in range(variants_per_level):
                if names:
                    cells.append(((names[(variant + level) % len(names)],), level, variant))
    return {"suite": "libero", "episodes": 1, "cells": cells}


GRIDS = {"plus": plus_grid}
