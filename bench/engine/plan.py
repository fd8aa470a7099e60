"""The one run planner: `tlcbench run`, `tlcbench record`, `reproduce` and `lerobot-eval --env.type=tlcbench` turn
what they were asked into episodes here.

Every input is checked, cheapest first, before anything is written: ranges, task ids, perturbations, suite and policy
names, the output folder, a benchmark suite's own options, the run spec, then the policy is built and asked whether
it can run every selected task. A problem raises `UsageError` (or a subclass) naming the option at fault, as `flag`
spells it (`--robot-init` for the CLI, `--env.robot_init` for lerobot-eval)::

    plan = plan_run(RunRequest(policy="scripted", suite="libero_object", tasks="0,1", episodes=2), Path("runs/x"))
    plan.episodes  # the ordered EpisodeSpecs, keys included
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

from tlcbench.bench.core.errors import TlcbenchError, UnknownNameError, UsageError
from tlcbench.bench.core.protocols import DEFAULT_PROTOCOL, get_protocol
from tlcbench.bench.core.vocab import DEFAULT_EPISODES, DEFAULT_LEVELS, N_INIT_STATES
from tlcbench.bench.engine.episodes import SEEDINGS, EpisodeSpec, RunSpec
from tlcbench.bench.engine.perturbing import GRIDS, check_levels, parse_levels, resolve_selection
from tlcbench.bench.engine.registry import POLICIES, SUITES, build_policy
from tlcbench.bench.engine.store import check_writable
from tlcbench.bench.suites.protocol import (
    BenchmarkOptions,
    PlansEpisodes,
    ReplaysFixtureStreams,
    Selection,
    Suite,
    cli_flag,
)
from tlcbench.policies.base import (
    Policy,
    RendersAt,
    TakesUrl,
    TaskInfo,
    TrainedOnImages,
    UnsupportedTaskError,
)

__all__ = ["RunPlan", "RunRequest", "SpecPlan", "build_checked_policy", "parse_task_ids", "plan_run", "plan_spec"]

Flag = Callable[[str], str]


@dataclass(frozen=True, kw_only=True)
class RunRequest:
    """What a run was asked, as given: the one config type every front end fills."""

    policy: str
    suite: str | None = None  # None: the grid's own suite (`grid`)
    checkpoint: str | None = None
    tasks: str | None = None  # task ids such as 0,3,5-9 (a benchmark suite's: variant indices); None: all
    # Per task; None: the grid's, else the suite's default (LIBERO-plus: one per variant, others 5); "all": every
    # init state the suite has (lerobot-eval's --eval.n_episodes then decides how many are played).
    episodes: int | Literal["all"] | None = None
    seed: int = 0
    max_steps: int | None = None
    image_size: int | None = None  # None: the protocol's render size (or the one the policy's profile needs)
    protocol: str = DEFAULT_PROTOCOL  # bench.core.protocols: the reference client whose conventions episodes follow
    seeding: str = "episode"  # LIBERO's fixture placement: each episode's own seed, or one stream per task
    perturb: str = "none"
    levels: str = DEFAULT_LEVELS
    variants: int = 1
    grid: str | None = None
    benchmark: BenchmarkOptions = field(default_factory=BenchmarkOptions)
    url: str | None = None  # a policy behind a server: where it is
    profile: str | None = None  # ... and the observation profile it expects
    workers: int = 1  # checked here with the rest (not part of the spec)


@dataclass
class SpecPlan:
    """A checked run spec, its suite and what it selects; no policy built yet."""

    spec: RunSpec
    suite: Suite
    selection: Selection


@dataclass
class RunPlan:
    """A validated run: everything needed to start writing."""

    spec: RunSpec
    suite: Suite
    policy: Policy
    episodes: list[EpisodeSpec]
    out: Path
    note: str | None = None  # said before the run starts (benchmark suites: coverage, what was left out)


def parse_task_ids(text: str, flag: Flag = cli_flag) -> tuple[int, ...]:
    """`0,3,5-9` -> (0, 3, 5, 6, 7, 8, 9); UsageError on anything else."""
    ids: list[int] = []
    try:
        for token in text.split(","):
            low, _, high = token.strip().partition("-")
            ids.extend(range(int(low), int(high or low) + 1))
    except ValueError:
        raise UsageError(f"{flag('tasks')} takes task ids such as 0,3,5-9, got '{text}'") from None
    return tuple(ids)


def _check_ranges(r: RunRequest, episodes: int, flag: Flag) -> None:
    if not 1 <= episodes <= N_INIT_STATES:
        raise UsageError(
            f"{flag('episodes')} must be in 1..{N_INIT_STATES} (one per LIBERO init state), got {episodes}"
        )
    if r.max_steps is not None and r.max_steps < 1:
        raise UsageError(f"{flag('max_steps')} must be at least 1, got {r.max_steps}")
    if r.workers < 1:
        raise UsageError(f"{flag('workers')} must be at least 1, got {r.workers}")
    if r.seed < 0:
        raise UsageError(f"{flag('seed')} must be non-negative, got {r.seed}")
    if r.image_size is not None and r.image_size < 16:
        raise UsageError(f"{flag('image_size')} must be at least 16, got {r.image_size}")
    if r.variants < 1:
        raise UsageError(f"{flag('variants')} must be at least 1, got {r.variants}")
    if r.seeding not in SEEDINGS:
        raise UsageError(f"{flag('seeding')} must be one of {', '.join(SEEDINGS)}, got '{r.seeding}'")
    try:
        get_protocol(r.protocol)
    except UsageError as exc:
        raise UsageError(f"{flag('protocol')}: {exc}") from None


def _perturbations(r: RunRequest, flag: Flag) -> tuple[tuple[tuple[str, ...], ...], tuple[int, ...]]:
    if r.grid is not None:
        if r.grid not in GRIDS:
            raise UnknownNameError("grid", r.grid, list(GRIDS))
        if r.perturb != "none":
            raise UsageError(f"{flag('grid')} chooses the perturbations itself: leave out {flag('perturb')}")
    choices, levels = resolve_selection(r.perturb), parse_levels(r.levels)
    check_levels(choices, levels)
    return choices, levels


def _served_policies() -> list[str]:
    """The registered policies that take --url (they live behind a server)."""
    served = []
    for name in POLICIES.names():
        try:
            factory = POLICIES.get(name)
        except TlcbenchError:  # a broken plugin is named by its own lookup, not here
            continue
        if isinstance(factory, TakesUrl) and factory.takes_url:
            served.append(name)
    return served


def _policy_options(r: RunRequest, flag: Flag) -> tuple[tuple[str, Any], ...]:
    """--url and --profile as the policy's options; refused for a policy that is not behind a server."""
    given = {key: value for key, value in (("url", r.url), ("profile", r.profile)) if value is not None}
    if not given:
        return ()
    factory = POLICIES.get(r.policy)
    if not (isinstance(factory, TakesUrl) and factory.takes_url):
        flags = " and ".join(flag(key) for key in given)
        served = ", ".join(_served_policies()) or "none"
        raise UsageError(f"policy '{r.policy}' takes no {flags}; policies behind a server: {served}")
    return tuple(sorted(given.items()))


def _benchmark_fields(suite: Suite, r: RunRequest, flag: Flag) -> dict[str, Any]:
    """RunSpec fields of a benchmark suite's own options; refuses them on other suites."""
    perturbed = r.perturb != "none" or r.grid is not None
    if isinstance(suite, PlansEpisodes):
        return suite.run_fields(r.benchmark, perturbed=perturbed, flag=flag)
    named = [flag(k) for k in r.benchmark.named()]
    if named:
        raise UsageError(f"{', '.join(named)} only apply to the benchmark suites (libero_plus_*, LIBERO-PRO's)")
    return {}  # the assets folder (also from the environment) is ignored where no variant needs it


def _episodes(r: RunRequest, suite: Suite, grid_episodes: int | None) -> int:
    if r.episodes == "all":
        return 1 if isinstance(suite, PlansEpisodes) and suite.default_episodes == 1 else N_INIT_STATES
    if r.episodes is not None:
        return r.episodes
    if grid_episodes is not None:
        return grid_episodes
    return suite.default_episodes if isinstance(suite, PlansEpisodes) else DEFAULT_EPISODES


def plan_spec(r: RunRequest, *, flag: Flag = cli_flag) -> SpecPlan:
    """The checked spec of `r` and what it selects, without building the policy (lerobot-eval brings its own)."""
    preset = GRIDS[r.grid]() if r.grid is not None and r.grid in GRIDS else {}
    suite_name = r.suite or preset.get("suite")
    if suite_name is None:
        raise UsageError(f"missing option {flag('suite')} (see `tlcbench list suites`)")
    task_ids = parse_task_ids(r.tasks, flag) if r.tasks is not None else None
    choices, levels = _perturbations(r, flag)
    suite = SUITES.get(suite_name)
    episodes = _episodes(r, suite, preset.get("episodes"))
    _check_ranges(r, episodes, flag)
    if r.seeding != "episode" and not (isinstance(suite, ReplaysFixtureStreams) and suite.fixture_streams):
        raise UsageError(
            f"{flag('seeding')} {r.seeding}: suite '{suite_name}' has no reference fixture stream (LIBERO's suites "
            "have)"
        )
    policy_options = _policy_options(r, flag)
    spec = RunSpec(
        policy=r.policy,
        checkpoint=r.checkpoint,
        suite=suite_name,
        tasks=None if task_ids is None else {part: task_ids for part in suite.parts},
        episodes=episodes,
        seed=r.seed,
        max_steps=r.max_steps,
        image_size=r.image_size,
        perturbations=choices,
        levels=levels,
        variants=r.variants,
        grid=r.grid,
        policy_options=policy_options,
        protocol=r.protocol,
        seeding=r.seeding,
        **_benchmark_fields(suite, r, flag),
    )
    selection = suite.select(spec) if isinstance(suite, PlansEpisodes) else Selection(spec.selected_tasks(suite))
    return SpecPlan(spec, suite, selection)


def build_checked_policy(name: str, checkpoint: str | None, **options: Any) -> Policy:
    """The registered policy built from `checkpoint` and `options`. A policy's own refusal of its options (a
    ValueError) or an unreachable server is the user's to fix: UsageError; anything else is a bug."""
    try:
        return build_policy(name, checkpoint, **options)
    except TlcbenchError:
        raise
    except (ValueError, ConnectionError) as exc:
        raise UsageError(str(exc)) from exc


def _supported_task_ids(policy: Policy, tasks: tuple[TaskInfo, ...]) -> list[int]:
    supported = []
    for task in tasks:
        try:
            policy.check_task(task)
        except UnsupportedTaskError:
            continue
        supported.append(task.task_id)
    return supported


def _render_size_for(policy: Policy, spec: RunSpec, given: int | None, flag: Flag) -> RunSpec:
    """The spec at the render size the policy's profile needs (openpi's LIBERO client renders 256 and resizes),
    refused when --image-size asked for another."""
    needed = policy.render_size if isinstance(policy, RendersAt) else None
    if needed is None or needed == spec.image_size:
        return spec
    if given is not None:
        raise UsageError(
            f"{flag('image_size')} {given}: policy '{spec.policy}' is evaluated on frames rendered at "
            f"{needed}x{needed}, as its profile's reference client renders them; leave out {flag('image_size')}, "
            f"give {needed}, or add render_size=none to the {flag('profile')}"
        )
    return replace(spec, image_size=needed)


def plan_run(r: RunRequest, out: Path, *, new_folder: bool = False, flag: Flag = cli_flag) -> RunPlan:
    """Check every input of `r`, cheapest first, build the policy and expand the episodes; nothing is written.

    `new_folder`: `out` must not exist yet (a dataset is written to a new folder); otherwise it must be writable and
    may hold a run to resume.
    """
    POLICIES.check(r.policy)
    if new_folder and out.exists():
        raise UsageError(f"{flag('out')} {out} already exists; a dataset is written to a new folder")
    try:
        check_writable(out)
    except OSError as exc:
        raise UsageError(str(exc)) from exc
    planned = plan_spec(r, flag=flag)
    spec, suite, note = planned.spec, planned.suite, planned.selection.note
    policy = build_checked_policy(r.policy, r.checkpoint, **dict(spec.policy_options))
    try:
        spec = _render_size_for(policy, spec, r.image_size, flag)
        for task in planned.selection.tasks:
            try:
                policy.check_task(task)
            except UnsupportedTaskError as exc:
                supported = ", ".join(map(str, _supported_task_ids(policy, suite.tasks(task.suite)))) or "none"
                raise UnsupportedTaskError(
                    f"policy '{r.policy}' cannot run {task.suite} task {task.task_id} ({task.name}): {exc}; "
                    f"tasks of {task.suite} it supports: {supported}"
                ) from None
        trained = policy.image_shape if isinstance(policy, TrainedOnImages) else None
        if trained is not None and tuple(trained[1:]) != (spec.image_size, spec.image_size):
            size = f"the cameras render {spec.image_size}x{spec.image_size} ({flag('image_size')})"
            mismatch = f"note: {r.policy} was trained on {trained[2]}x{trained[1]} images; {size}"
            note = f"{note}\n{mismatch}" if note else mismatch
        return RunPlan(spec, suite, policy, spec.expand(suite, policy.identity), out, note)
    except BaseException:
        policy.close()
        raise
