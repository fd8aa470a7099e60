"""How a LIBERO-plus run is planned: its options checked, its variants selected, its episodes in run order.

`--tasks` picks variants by their index in the official list, `--category` by the group their name belongs to,
`--sample N` a stratified sample; variants that cannot run here (they need LIBERO-plus's assets zip) are left out
and counted. Episodes are ordered so that the variants of one base task follow each other: a worker then reuses
its compiled scene for all of them::

    selection = select_variants(spec, SUITES.get("libero_plus_goal"))
    selection.variants, selection.left_out      # [(part, Variant), ...], {"reason": count}
    episodes = plan_variants(spec, suite, policy_identity)
"""

from __future__ import annotations

import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from tlcbench.bench.core.errors import UnknownNameError, UsageError
from tlcbench.bench.engine.episodes import NO_PERTURBATION, EpisodeSpec, PerturbationSpec, RunSpec
from tlcbench.bench.suites.libero_plus_assets import check_assets
from tlcbench.bench.suites.libero_plus_variants import CATEGORIES, Variant
from tlcbench.bench.suites.protocol import BenchmarkOptions, Selection, check_categories, cli_flag
from tlcbench.perturbations.liberoplus import ROBOT_INIT_MODES
from tlcbench.policies.base import PolicyIdentity

if TYPE_CHECKING:
    from tlcbench.bench.suites.libero_plus import LiberoPlusSuite

__all__ = ["ASSETS_REASON", "PROMPTS", "VariantSelection", "plan_variants", "run_fields", "sample_variants",
           "select_variants", "selection"]  # fmt: skip

PROMPTS = ("clean", "leaky")
ASSETS_REASON = "they need LIBERO-plus's assets zip (light, texture scenes, new objects): --liberoplus-assets DIR"


@dataclass
class VariantSelection:
    """The variants a run selects that can run here, and how many were left out, per reason."""

    variants: list[tuple[str, Variant]] = field(default_factory=list)  # (suite part, variant)
    left_out: dict[str, int] = field(default_factory=dict)
    total: int = 0  # variants of the suite's parts, before any selection

    def coverage(self) -> str:
        return f"{len(self.variants):,} of {self.total:,} variants"


def run_fields(
    suite: LiberoPlusSuite, options: BenchmarkOptions, *, perturbed: bool, flag: Callable[[str], str] = cli_flag
) -> dict[str, Any]:
    """The RunSpec fields of LIBERO-plus's options, checked (UsageError naming the option by `flag`)."""
    if perturbed:
        raise UsageError(
            f"suite '{suite.name}' runs LIBERO-plus's own variants: leave out {flag('perturb')} and {flag('grid')}"
        )
    robot_init, prompt = options.robot_init or "official", options.prompt or "clean"
    if robot_init not in ROBOT_INIT_MODES:
        raise UnknownNameError(f"{flag('robot_init')} mode", robot_init, list(ROBOT_INIT_MODES))
    if prompt not in PROMPTS:
        raise UnknownNameError(f"{flag('prompt')} mode", prompt, list(PROMPTS))
    if options.sample is not None and options.sample < 1:
        raise UsageError(f"{flag('sample')} must be at least 1, got {options.sample}")
    categories = check_categories(options.category, CATEGORIES) if options.category is not None else None
    folder = None
    if options.assets is not None:
        if not options.assets.is_dir():
            raise UsageError(
                f"{flag('liberoplus_assets')} {options.assets} is not a folder (an unzipped copy of LIBERO-plus's "
                "assets)"
            )
        folder = str(options.assets.resolve())
    return {"categories": categories, "sample": options.sample, "robot_init": robot_init, "prompt": prompt,
            "assets": folder}  # fmt: skip


def sample_variants(variants: Sequence[Variant], n: int, seed: int) -> list[Variant]:
    """A deterministic sample of `n` variants stratified by suite and category (a function of n and seed).

    Each (suite, category) stratum gets a share proportional to its size (largest remainders break ties); inside
    a stratum the variants are taken in the order of a permutation seeded by (seed, suite, category).
    """
    if n < 1:
        raise UsageError(f"--sample must be at least 1, got {n}")
    strata: dict[tuple[str, str], list[Variant]] = {}
    for v in variants:
        strata.setdefault((v.part, v.category), []).append(v)
    total = sum(len(s) for s in strata.values())
    n = min(n, total)
    quotas = {k: n * len(s) / total for k, s in strata.items()}
    counts = {k: int(q) for k, q in quotas.items()}
    order = sorted(strata, key=lambda k: (-(quotas[k] - counts[k]), k))
    for k in order[: n - sum(counts.values())]:
        counts[k] += 1
    chosen: list[Variant] = []
    for (part, category), members in strata.items():
        rng = np.random.default_rng([seed, zlib.crc32(f"{part}/{category}".encode())])
        picked = rng.permutation(len(members))[: counts[(part, category)]]
        chosen.extend(members[i] for i in sorted(picked))
    return sorted(chosen, key=lambda v: (v.part, v.index))


def select_variants(spec: RunSpec, suite: LiberoPlusSuite) -> VariantSelection:
    """The variants `spec` selects (by --tasks, --category, --sample) that can run with its assets."""
    selection = VariantSelection()
    chosen: list[Variant] = []
    parts = {}
    for part in suite.parts:
        variants = suite.variants(part)
        selection.total += len(variants)
        ids = (spec.tasks or {}).get(part)
        if ids is not None:
            for i in ids:
                if not 0 <= i < len(variants):
                    raise UsageError(f"variant index {i} out of range for {part}: valid 0..{len(variants) - 1}")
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


def _one_each(spec: RunSpec) -> None:
    if spec.episodes != 1:
        raise UsageError(f"official variants run one episode each (init state 0), got --episodes {spec.episodes}")


def selection(spec: RunSpec, suite: LiberoPlusSuite) -> Selection:
    """The variant tasks a run selects, and the line that says its coverage and what was left out."""
    _one_each(spec)
    chosen = select_variants(spec, suite)
    note = f"{chosen.coverage()} of {suite.name}"
    if chosen.left_out:
        note += "; left out: " + "; ".join(f"{n:,} ({why})" for why, n in chosen.left_out.items())
    return Selection([suite.tasks(part)[v.index] for part, v in chosen.variants], note)


def _scene_order(suite: LiberoPlusSuite, part: str, v: Variant) -> tuple[Any, ...]:
    # Base scenes first, grouped by base task (a worker reuses one compiled scene for them), then layouts.
    return (suite.parts.index(part), v.category == "layout", suite.scene_key(part, v.index), v.index)


def plan_variants(spec: RunSpec, suite: LiberoPlusSuite, policy: PolicyIdentity) -> list[EpisodeSpec]:
    """One episode per selected variant, at init state 0, ordered so that variants sharing a scene are adjacent."""
    _one_each(spec)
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
