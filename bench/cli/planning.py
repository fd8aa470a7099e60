"""The one run planner of the CLI: `tlcbench run` and `tlcbench record` turn their options into a `RunPlan` here.

Every input is checked, cheapest first, before anything is written: ranges, task ids, perturbations, suite and policy
names, the output folder, the official-variant options, the run spec, then the policy is built and asked whether it
can run every selected task. Any problem ends the command with one line (`options.fail`)::

    plan = plan_run(RunRequest("scripted", None, "libero_object", tasks="0,1", episodes=2), Path("runs/x"))
    plan.episodes  # the ordered EpisodeSpecs, keys included
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from tlcbench.bench.cli.options import fail, parse_task_ids

if TYPE_CHECKING:
    from tlcbench.bench.episodes import EpisodeSpec, RunSpec
    from tlcbench.policies.base import Policy

__all__ = ["OfficialOptions", "RunPlan", "RunRequest", "build_policy_or_fail", "check_ranges", "plan_run"]


@dataclass
class OfficialOptions:
    """The selectors and protocol options of official-variant suites (LIBERO-plus), as given."""

    category: str | None = None
    sample: int | None = None
    robot_init: str | None = None
    prompt: str | None = None
    assets: Path | None = None  # also from $TLCBENCH_LIBEROPLUS_ASSETS, so ignored on other suites


@dataclass
class RunRequest:
    """What a command was asked to run, as given on the command line."""

    policy: str
    checkpoint: str | None
    suite: str
    tasks: str | None = None
    episodes: int = 5
    seed: int = 0
    max_steps: int | None = None
    workers: int = 1
    image_size: int | None = None  # None: the protocol's render size (or the one the policy's profile needs)
    perturb: str = "none"
    levels: str = "1-5"
    variants: int = 1
    grid: str | None = None
    official: OfficialOptions = field(default_factory=OfficialOptions)
    url: str | None = None  # a policy behind a server: where it is
    profile: str | None = None  # ... and the observation profile it expects
    protocol: str = "openpi"  # bench.protocols: the reference client whose conventions the episodes follow
    seeding: str = "episode"  # LIBERO's fixture placement: each episode's own seed, or one stream per task


@dataclass
class RunPlan:
    """A validated run: everything needed to start writing."""

    spec: RunSpec
    suite: Any
    policy: Policy
    episodes: list[EpisodeSpec]
    out: Path
    note: str | None = None  # said before the run starts (official variants: coverage, what was left out)


def check_ranges(episodes: int, max_steps: int | None, workers: int, seed: int) -> None:
    from tlcbench.bench.episodes import MAX_EPISODES

    if not 1 <= episodes <= MAX_EPISODES:
        fail(f"--episodes must be in 1..{MAX_EPISODES} (one per LIBERO init state), got {episodes}")
    if max_steps is not None and max_steps < 1:
        fail(f"--max-steps must be at least 1, got {max_steps}")
    if workers < 1:
        fail(f"--workers must be at least 1, got {workers}")
    if seed < 0:
        fail(f"--seed must be non-negative, got {seed}")


def build_policy_or_fail(name: str, checkpoint: str | None, **options: Any) -> Policy:
    """The registered policy built from `checkpoint` and `options`; a policy that cannot be built (or whose server
    does not answer) says so in one line."""
    from tlcbench.bench.executors import build_policy
    from tlcbench.bench.registry import PluginLoadError, UnknownNameError

    try:
        return build_policy(name, checkpoint, **options)
    except (UnknownNameError, PluginLoadError, ValueError, ConnectionError) as exc:
        fail(str(exc))
    except Exception as exc:  # e.g. a checkpoint of another architecture: one line, not a traceback
        fail(f"cannot build policy '{name}': {type(exc).__name__}: {exc}")


def _served_policies() -> list[str]:
    """The registered policies that take --url (they live behind a server)."""
    from tlcbench.bench.registry import POLICIES

    served = []
    for name in POLICIES.names():
        try:
            if getattr(POLICIES.get(name), "takes_url", False):
                served.append(name)
        except Exception:  # a broken plugin is named by its own lookup, not here
            continue
    return served


def _policy_options(name: str, url: str | None, profile: str | None) -> tuple[tuple[str, Any], ...]:
    """--url and --profile as the policy's options; refused in one line for a policy that is not behind a server."""
    from tlcbench.bench.registry import POLICIES, PluginLoadError

    given = {key: value for key, value in (("url", url), ("profile", profile)) if value is not None}
    if not given:
        return ()
    try:
        takes_url = getattr(POLICIES.get(name), "takes_url", False)
    except PluginLoadError as exc:
        fail(str(exc))
    if not takes_url:
        flags = " and ".join(f"--{key}" for key in given)
        fail(f"policy '{name}' takes no {flags}; policies behind a server: {', '.join(_served_policies()) or 'none'}")
    return tuple(sorted(given.items()))


def plan_run(request: RunRequest, out: Path, *, new_folder: bool = False) -> RunPlan:
    """Check every input of `request`, cheapest first; nothing is written here.

    `new_folder`: `out` must not exist yet (a dataset is written to a new folder); otherwise it must be writable and
    may hold a run to resume.
    """
    from tlcbench.bench.episodes import RunSpec
    from tlcbench.bench.registry import POLICIES, SUITES, PluginLoadError, UnknownNameError
    from tlcbench.bench.store import check_writable
    from tlcbench.policies.base import UnsupportedTaskError

    r = request
    check_ranges(r.episodes, r.max_steps, r.workers, r.seed)
    if r.image_size is not None and r.image_size < 16:
        fail(f"--image-size must be at least 16, got {r.image_size}")
    from tlcbench.bench.protocols import UnknownProtocolError, get_protocol

    try:
        get_protocol(r.protocol)
    except UnknownProtocolError as exc:
        fail(f"--protocol: {exc}")
    from tlcbench.bench.episodes import SEEDINGS

    if r.seeding not in SEEDINGS:
        fail(f"--seeding must be one of {', '.join(SEEDINGS)}, got '{r.seeding}'")
    task_ids = parse_task_ids(r.tasks) if r.tasks is not None else None
    choices, level_set = _plan_perturbations(r.perturb, r.levels, r.variants, r.grid)
    if new_folder and out.exists():
        fail(f"--out {out} already exists; a dataset is written to a new folder")
    try:
        SUITES.check(r.suite)
        POLICIES.check(r.policy)
        check_writable(out)
        suite = SUITES.get(r.suite)
    except (UnknownNameError, PluginLoadError, OSError) as exc:
        fail(str(exc))
    if r.seeding != "episode" and not getattr(suite, "fixture_streams", False):
        fail(f"--seeding {r.seeding}: suite '{r.suite}' has no reference fixture stream (LIBERO's suites have)")
    policy_options = _policy_options(r.policy, r.url, r.profile)
    official_fields = _check_official(suite, r.official, r.perturb, r.grid)
    try:
        spec = RunSpec(
            policy=r.policy,
            checkpoint=r.checkpoint,
            suite=r.suite,
            tasks=None if task_ids is None else {part: task_ids for part in suite.parts},
            episodes=r.episodes,
            seed=r.seed,
            max_steps=r.max_steps,
            image_size=r.image_size,
            perturbations=choices,
            levels=level_set,
            variants=r.variants,
            grid=r.grid,
            policy_options=policy_options,
            protocol=r.protocol,
            seeding=r.seeding,
            **official_fields,
        )
        selected = spec.selected_tasks(suite)
        note = None
        if getattr(suite, "official", False):
            selected, note = _official_selection(spec, suite)
    except ValueError as exc:
        fail(str(exc))
    policy = build_policy_or_fail(r.policy, r.checkpoint, **dict(policy_options))
    spec = _render_size_for(policy, spec, given=r.image_size)
    try:
        for task in selected:
            policy.check_task(task)
    except UnsupportedTaskError as exc:
        supported = _supported_task_ids(policy, suite.tasks(task.suite))
        policy.close()
        fail(
            f"policy '{r.policy}' cannot run {task.suite} task {task.task_id} ({task.name}): {exc}; "
            f"tasks of {task.suite} it supports: {', '.join(map(str, supported)) or 'none'}"
        )
    trained = getattr(policy, "image_shape", None)  # (C, H, W) of a checkpoint's camera inputs
    if trained is not None and tuple(trained[1:]) != (spec.image_size, spec.image_size):
        size = f"the cameras render {spec.image_size}x{spec.image_size} (--image-size)"
        mismatch = f"note: {r.policy} was trained on {trained[2]}x{trained[1]} images; {size}"
        note = f"{note}\n{mismatch}" if note else mismatch
    return RunPlan(spec, suite, policy, spec.expand(suite, policy.identity), out, note)


def _render_size_for(policy: Policy, spec: RunSpec, given: int | None) -> RunSpec:
    """The spec at the render size the policy's profile needs (openpi's LIBERO client renders 256 and resizes),
    refused in one line when --image-size asked for another."""
    from dataclasses import replace

    needed = getattr(policy, "render_size", None)
    if needed is None or needed == spec.image_size:
        return spec
    if given is not None:
        policy.close()
        fail(
            f"--image-size {given}: policy '{spec.policy}' is evaluated on frames rendered at {needed}x{needed}, "
            f"as its profile's reference client renders them; leave out --image-size, give {needed}, or add "
            "render_size=none to the --profile"
        )
    return replace(spec, image_size=needed)


def _check_official(suite: Any, options: OfficialOptions, perturb: str, grid: str | None) -> dict[str, Any]:
    """RunSpec fields of an official-variant or LIBERO-PRO suite; refuses their options on other suites."""
    from tlcbench.bench.official import protocol_options

    try:
        return protocol_options(
            suite,
            category=options.category,
            sample=options.sample,
            robot_init=options.robot_init,
            prompt=options.prompt,
            # Also from $TLCBENCH_LIBEROPLUS_ASSETS, so it is ignored (not refused) where no variant needs it.
            assets=options.assets if getattr(suite, "official", False) else None,
            perturbed=perturb != "none" or grid is not None,
        )
    except (ValueError, LookupError) as exc:
        fail(str(exc))


def _official_selection(spec: RunSpec, suite: Any) -> tuple[list[Any], str]:
    """The variant tasks a run selects, and the line that says its coverage and what was left out."""
    from tlcbench.bench.official import select_variants

    if spec.episodes != 1:
        raise ValueError(f"official variants run one episode each (init state 0), got --episodes {spec.episodes}")
    selection = select_variants(spec, suite)
    tasks = [suite.tasks(part)[v.index] for part, v in selection.variants]
    note = f"{selection.coverage()} of {suite.name}"
    if selection.left_out:
        note += "; left out: " + "; ".join(f"{n:,} ({why})" for why, n in selection.left_out.items())
    return tasks, note


def _plan_perturbations(
    perturb: str, levels: str, variants: int, grid: str | None
) -> tuple[tuple[tuple[str, ...], ...], tuple[int, ...]]:
    from tlcbench.bench.perturbing import GRIDS, check_levels, parse_levels, resolve_selection
    from tlcbench.bench.registry import PluginLoadError, UnknownNameError

    if variants < 1:
        fail(f"--variants must be at least 1, got {variants}")
    if grid is not None:
        if grid not in GRIDS:
            fail(str(UnknownNameError("grid", grid, list(GRIDS))))
        if perturb != "none":
            fail("--grid chooses the perturbations itself: leave out --perturb")
    try:
        choices, level_set = resolve_selection(perturb), parse_levels(levels)
        check_levels(choices, level_set)
    except (UnknownNameError, PluginLoadError, ValueError) as exc:
        fail(str(exc))
    return choices, level_set


def _supported_task_ids(policy: Policy, tasks: Any) -> list[int]:
    from tlcbench.policies.base import UnsupportedTaskError

    supported = []
    for task in tasks:
        try:
            policy.check_task(task)
        except UnsupportedTaskError:
            continue
        supported.append(task.task_id)
    return supported
