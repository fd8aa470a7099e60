"""Runs over official benchmarks: LIBERO-plus's variants (which a run selects, and its episodes) and LIBERO-PRO's
suites (whose every episode meets its suite's fixed perturbation, `expand_protocol`).

`--tasks` picks variants by their index in the official list, `--category` by the group their name belongs to,
`--sample N` a stratified sample; variants that cannot run here (they need LIBERO-plus's assets zip) are left out
and counted. Episodes are ordered so that the variants of one base task follow each other: a worker then reuses
its compiled scene for all of them::

    selection = select_variants(spec, SUITES.get("libero_plus_goal"))
    selection.variants, selection.left_out      # [(part, Variant), ...], {"reason": count}
    episodes = expand_official(spec, suite, policy_identity)
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from tlcbench.bench.episodes import NO_PERTURBATION, EpisodeSpec, PerturbationSpec, RunSpec
from tlcbench.bench.registry import UnknownNameError
from tlcbench.bench.suites.libero_plus import ASSETS_REASON, LiberoPlusSuite, sample_variants
from tlcbench.bench.suites.libero_plus_assets import check_assets
from tlcbench.bench.suites.libero_plus_variants import CATEGORIES, Variant
from tlcbench.policies.base import PolicyIdentity

__all__ = [
    "Selection",
    "check_categories",
    "expand_official",
    "expand_protocol",
    "protocol_options",
    "select_variants",
]


@dataclass
class Selection:
    """The variants a run selects that can run here, and how many were left out, per reason."""

    variants: list[tuple[str, Variant]] = field(default_factory=list)  # (suite part, variant)
    left_out: dict[str, int] = field(default_factory=dict)
    total: int = 0  # variants of the suite's parts, before any selection

    def coverage(self) -> str:
        return f"{len(self.variants):,} of {self.total:,} variants"


def check_categories(text: str, valid: tuple[str, ...] = CATEGORIES) -> tuple[str, ...]:
    """`camera,robot` -> ("camera", "robot"); UnknownNameError naming the `valid` ones (LIBERO-plus's seven)."""
    chosen = tuple(c.strip() for c in text.split(",") if c.strip())
    for category in chosen:
        if category not in valid:
            raise UnknownNameError("category", category, list(valid))
    if not chosen:
        raise ValueError(f"--category takes categories such as {','.join(valid[:2])}; valid: {', '.join(valid)}")
    return chosen


def _cli_flag(name: str) -> str:
    return f"--{name.replace('_', '-')}"


def protocol_options(
    suite: Any,
    *,
    category: str | None = None,
    sample: int | None = None,
    robot_init: str | None = None,
    prompt: str | None = None,
    assets: Path | None = None,
    perturbed: bool = False,
    flag: Callable[[str], str] = _cli_flag,
) -> dict[str, Any]:
    """The RunSpec fields of a benchmark's own options on `suite`, checked; ValueError or UnknownNameError (a
    LookupError) in one line otherwise. `perturbed`: --perturb or --grid was given (refused on these suites);
    `flag(field)` names an option in messages (`tlcbench run`'s `--robot-init`, lerobot-eval's `--env.robot_init`).

    LIBERO-plus (an official-variant suite) takes all of them, LIBERO-PRO only category and prompt, any other
    suite none.
    """
    given = {"category": category, "sample": sample, "robot_init": robot_init, "prompt": prompt}
    perturb_flags = f"{flag('perturb')} and {flag('grid')}"
    if hasattr(suite, "episode_perturbation"):  # LIBERO-PRO
        plus_only = [flag(k) for k in ("sample", "robot_init") if given[k] is not None]
        if plus_only:
            raise ValueError(f"{', '.join(plus_only)} only apply to the official-variant suites (libero_plus_*)")
        if perturbed:
            raise ValueError(
                f"suite '{suite.name}' is LIBERO-PRO's, its episodes meet its own change: leave out {perturb_flags}"
            )
        prompt = prompt or "clean"
        if prompt not in suite.prompts:
            raise UnknownNameError(f"{flag('prompt')} mode", prompt, list(suite.prompts))
        categories = check_categories(category, suite.categories) if category is not None else None
        return {"categories": categories, "prompt": prompt}
    if not getattr(suite, "official", False):
        named = [flag(k) for k, v in given.items() if v is not None]
        if named:
            raise ValueError(f"{', '.join(named)} only apply to the official-variant suites (libero_plus_*)")
        return {}
    if perturbed:
        raise ValueError(f"suite '{suite.name}' runs LIBERO-plus's own variants: leave out {perturb_flags}")
    from tlcbench.bench.suites.libero_plus import PROMPTS
    from tlcbench.perturbations.liberoplus import ROBOT_INIT_MODES

    robot_init, prompt = robot_init or "official", prompt or "clean"
    if robot_init not in ROBOT_INIT_MODES:
        raise UnknownNameError(f"{flag('robot_init')} mode", robot_init, list(ROBOT_INIT_MODES))
    if prompt not in PROMPTS:
        raise UnknownNameError(f"{flag('prompt')} mode", prompt, list(PROMPTS))
    if sample is not None and sample < 1:
        raise ValueError(f"{flag('sample')} must be at least 1, got {sample}")
    categories = check_categories(category) if category is not None else None
    folder = None
    if assets is not None:
        if not assets.is_dir():
            raise ValueError(
                f"{flag('liberoplus_assets')} {assets} is not a folder (an unzipped copy of LIBERO-plus's assets)"
            )
        folder = str(assets.resolve())
    return {"categories": categories, "sample": sample, "robot_init": robot_init, "prompt": prompt, "assets": folder}


def select_variants(spec: RunSpec, suite: LiberoPlusSuite) -> Selection:
    selection = Selection()
    chosen: list[Variant] = []
    parts = {}
    for part in suite.parts:
        variants = suite.variants(part)
        selection.total += len(variants)
        ids = (spec.tasks or {}).get(part)
        if ids is not None:
            for i in ids:
                if not 0 <= i < len(variants):
                    raise ValueError(f"variant index {i} out of range for {part}: valid 0..{len(variants) - 1}")
            variants = tuple(variants[i] for i in ids)
        if spec.categories is not None:
            variants = tuple(v for v in variants if v.category in spec.categories)
        for v in variants:
            if v.needs_assets and spec.assets is None:
                selection.left_out[ASSETS_REASON] = selection.left_out.get(ASSETS_REASON, 0) + 1
            else:
                chosen.append(v)
                parts[(v.part, v.index)] = part
    if spec.sample is not None:
        chosen = sample_variants(chosen, spec.sample, spec.seed)
    if spec.assets is not None:  # every file the selection needs, before anything runs (MissingAssetsError)
        check_assets(chosen, spec.assets)
    selection.variants = [(parts[(v.part, v.index)], v) for v in chosen]
    return selection


def _scene_order(suite: LiberoPlusSuite, part: str, v: Variant) -> tuple[Any, ...]:
    # Base scenes first, grouped by base task (a worker reuses one compiled scene for them), then layouts.
    return (suite.parts.index(part), v.category == "layout", suite.scene_key(part, v.index), v.index)


def expand_official(spec: RunSpec, suite: Any, policy: PolicyIdentity) -> list[EpisodeSpec]:
    """One episode per selected variant, at init state 0, ordered so that variants sharing a scene are adjacent."""
    if spec.episodes != 1:
        raise ValueError(f"official variants run one episode each (init state 0), got --episodes {spec.episodes}")
    robot_init, prompt = spec.robot_init or "official", spec.prompt or "clean"
    episodes = []
    for part, v in sorted(select_variants(spec, suite).variants, key=lambda pv: _scene_order(suite, *pv)):
        group, name, level, params = suite.variant_perturbation(part, v.index, robot_init, prompt)
        base = suite.base_task(part, v.index)
        max_steps = spec.step_limit(suite, part)
        # The unperturbed episode `tlcbench run --suite <base suite> --episodes 1` runs: the variant's pair.
        unperturbed = EpisodeSpec(
            base.suite, base.task_id, base.name, base.instruction, 0, NO_PERTURBATION, spec.seed, max_steps, policy,
            spec.image_size, protocol=spec.protocol, seeding=spec.seeding,
        )  # fmt: skip
        episodes.append(
            EpisodeSpec(
                suite=part,
                task_id=v.index,
                task_name=v.name,
                instruction=base.instruction,
                init_state=0,
                perturbation=PerturbationSpec(group=group, name=name, level=level, params=params),
                seed=spec.seed,
                max_steps=max_steps,
                policy=policy,
                image_size=spec.image_size,
                official=suite.official_fields(part, v.index, robot_init, prompt)
                | {"max_steps": max_steps, "base_variant": unperturbed.variant},
                assets=spec.assets,
                protocol=spec.protocol,
                seeding=spec.seeding,
            )
        )
    return episodes


def expand_protocol(spec: RunSpec, suite: Any, policy: PolicyIdentity) -> list[EpisodeSpec]:
    """The episodes of a suite whose tasks carry a fixed perturbation (LIBERO-PRO): init states 0..episodes-1 of
    every selected task (of the selected categories), each paired with the unperturbed episode of its base task at
    the same init state and step limit (`official.base_variant`: the same env and policy seeds)."""
    prompt = spec.prompt or "clean"
    episodes = []
    for task in spec.selected_tasks(suite):
        group, name, level, params = suite.episode_perturbation(task.suite, task.task_id, prompt)
        if spec.categories is not None and group not in spec.categories:
            continue
        base = suite.base_task(task.suite, task.task_id)
        max_steps = spec.step_limit(suite, task.suite)
        # The base task's unperturbed episode at the same step limit (the base suite's part has another).
        paired = replace(spec, max_steps=max_steps)
        for init_state in range(spec.episodes):
            unperturbed = paired.episode(base, init_state, NO_PERTURBATION, suite, policy)
            fields = suite.protocol_fields(task.suite, task.task_id, init_state, prompt)
            fields |= {"max_steps": max_steps, "base_variant": unperturbed.variant}
            perturbation = PerturbationSpec(group=group, name=name, level=level, params=params)
            episodes.append(paired.episode(task, init_state, perturbation, suite, policy, fields))
    return episodes
