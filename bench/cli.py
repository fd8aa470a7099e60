"""The `tlcbench` command line: `run` and `list`; the report commands (`table`, ...) are in `cli_reports`.

Heavy imports (simulator, policies, rich) happen inside the commands, so `tlcbench --help` answers at once. Every
bad input is reported as one line `error: ...` on stderr with exit code 2, before any file is written::

    tlcbench run --policy zero --suite libero_object --tasks 0 --episodes 2 --max-steps 5
    tlcbench table runs/zero-libero_object-seed0 --by task --format md
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, NoReturn

import typer

if TYPE_CHECKING:
    from tlcbench.bench.cli_execution import ExecutionOptions
    from tlcbench.bench.episodes import EpisodeSpec, RunSpec
    from tlcbench.policies.base import Policy

__all__ = ["app", "main"]

USAGE_ERROR = 2

app = typer.Typer(
    help="Robustness benchmark for language-conditioned robot manipulation policies (LIBERO).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _fail(message: str) -> NoReturn:
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(USAGE_ERROR)


def _print_version(value: bool) -> None:
    if value:
        from importlib.metadata import version

        typer.echo(f"tlcbench {version('tlcbench')}")
        raise typer.Exit()


@app.callback()
def _options(
    version: Annotated[
        bool, typer.Option("--version", callback=_print_version, is_eager=True, help="Print the version and exit.")
    ] = False,
) -> None:
    """Robustness benchmark for language-conditioned robot manipulation policies (LIBERO)."""


# -- run: validation --


@dataclass
class _RunPlan:
    """A validated `tlcbench run`: everything needed to start writing."""

    spec: RunSpec
    suite: Any
    policy: Policy
    episodes: list[EpisodeSpec]
    out: Path
    note: str | None = None  # said before the run starts (official variants: coverage, what was left out)


def parse_task_ids(text: str) -> tuple[int, ...]:
    try:
        ids = tuple(int(part) for part in text.split(","))
    except ValueError:
        _fail(f"--tasks takes comma-separated task ids such as 0,3,5, got '{text}'")
    return ids


def check_ranges(episodes: int, max_steps: int | None, workers: int, seed: int) -> None:
    from tlcbench.bench.episodes import MAX_EPISODES

    if not 1 <= episodes <= MAX_EPISODES:
        _fail(f"--episodes must be in 1..{MAX_EPISODES} (one per LIBERO init state), got {episodes}")
    if max_steps is not None and max_steps < 1:
        _fail(f"--max-steps must be at least 1, got {max_steps}")
    if workers < 1:
        _fail(f"--workers must be at least 1, got {workers}")
    if seed < 0:
        _fail(f"--seed must be non-negative, got {seed}")


def _plan_run(
    policy_name: str,
    checkpoint: str | None,
    suite_name: str,
    tasks: str | None,
    episodes: int,
    seed: int,
    max_steps: int | None,
    workers: int,
    out: Path,
    perturb: str = "none",
    levels: str = "1-5",
    variants: int = 1,
    grid: str | None = None,
    official: _OfficialOptions | None = None,
) -> _RunPlan:
    """Check every input, cheapest first; nothing is written here."""
    from tlcbench.bench.episodes import RunSpec
    from tlcbench.bench.executors import build_policy
    from tlcbench.bench.registry import POLICIES, SUITES, PluginLoadError, UnknownNameError
    from tlcbench.bench.store import check_writable
    from tlcbench.policies.base import UnsupportedTaskError

    check_ranges(episodes, max_steps, workers, seed)
    task_ids = parse_task_ids(tasks) if tasks is not None else None
    choices, level_set = _plan_perturbations(perturb, levels, variants, grid)
    try:
        SUITES.check(suite_name)
        POLICIES.check(policy_name)
        check_writable(out)
        suite = SUITES.get(suite_name)
    except (UnknownNameError, PluginLoadError, OSError) as exc:
        _fail(str(exc))
    official_fields = _check_official(suite, official or _OfficialOptions(), perturb, grid)
    try:
        spec = RunSpec(
            policy=policy_name,
            checkpoint=checkpoint,
            suite=suite_name,
            tasks=None if task_ids is None else {part: task_ids for part in suite.parts},
            episodes=episodes,
            seed=seed,
            max_steps=max_steps,
            perturbations=choices,
            levels=level_set,
            variants=variants,
            grid=grid,
            **official_fields,
        )
        selected = spec.selected_tasks(suite)
        note = None
        if getattr(suite, "official", False):
            selected, note = _official_selection(spec, suite)
    except ValueError as exc:
        _fail(str(exc))
    try:
        policy = build_policy(policy_name, checkpoint)
    except (PluginLoadError, ValueError) as exc:
        _fail(str(exc))
    except Exception as exc:  # a policy that cannot be built must say so in one line, not a traceback
        _fail(f"cannot build policy '{policy_name}': {type(exc).__name__}: {exc}")
    try:
        for task in selected:
            policy.check_task(task)
    except UnsupportedTaskError as exc:
        supported = _supported_task_ids(policy, suite.tasks(task.suite))
        policy.close()
        _fail(
            f"policy '{policy_name}' cannot run {task.suite} task {task.task_id} ({task.name}): {exc}; "
            f"tasks of {task.suite} it supports: {', '.join(map(str, supported)) or 'none'}"
        )
    return _RunPlan(spec, suite, policy, spec.expand(suite, policy.identity), out, note)


@dataclass
class _OfficialOptions:
    """The selectors and protocol options of official-variant suites (LIBERO-plus), as given."""

    category: str | None = None
    sample: int | None = None
    robot_init: str | None = None
    prompt: str | None = None
    assets: Path | None = None  # also from $TLCBENCH_LIBEROPLUS_ASSETS, so ignored on other suites


def _check_official(suite: Any, options: _OfficialOptions, perturb: str, grid: str | None) -> dict[str, Any]:
    """RunSpec fields of an official-variant suite; refuses its options on other suites."""
    from tlcbench.bench.registry import UnknownNameError

    given = [f"--{k.replace('_', '-')}" for k, v in vars(options).items() if v is not None and k != "assets"]
    if not getattr(suite, "official", False):
        if given:
            _fail(f"{', '.join(given)} only apply to the official-variant suites (libero_plus_*)")
        return {}
    if perturb != "none" or grid is not None:
        _fail(f"suite '{suite.name}' runs LIBERO-plus's own variants: leave out --perturb and --grid")
    from tlcbench.bench.official import check_categories
    from tlcbench.bench.suites.libero_plus import PROMPTS
    from tlcbench.perturbations.liberoplus import ROBOT_INIT_MODES

    robot_init, prompt = options.robot_init or "official", options.prompt or "clean"
    if robot_init not in ROBOT_INIT_MODES:
        _fail(str(UnknownNameError("--robot-init mode", robot_init, list(ROBOT_INIT_MODES))))
    if prompt not in PROMPTS:
        _fail(str(UnknownNameError("--prompt mode", prompt, list(PROMPTS))))
    if options.sample is not None and options.sample < 1:
        _fail(f"--sample must be at least 1, got {options.sample}")
    try:
        categories = check_categories(options.category) if options.category is not None else None
    except (UnknownNameError, ValueError) as exc:
        _fail(str(exc))
    assets = None
    if options.assets is not None:
        if not options.assets.is_dir():
            _fail(f"--liberoplus-assets {options.assets} is not a folder (an unzipped copy of LIBERO-plus's assets)")
        assets = str(options.assets.resolve())
    return {
        "categories": categories,
        "sample": options.sample,
        "robot_init": robot_init,
        "prompt": prompt,
        "assets": assets,
    }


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
    from tlcbench.bench.perturbing import GRIDS, parse_levels, resolve_selection
    from tlcbench.bench.registry import PluginLoadError, UnknownNameError

    if variants < 1:
        _fail(f"--variants must be at least 1, got {variants}")
    if grid is not None:
        if grid not in GRIDS:
            _fail(str(UnknownNameError("grid", grid, list(GRIDS))))
        if perturb != "none":
            _fail("--grid chooses the perturbations itself: leave out --perturb")
    try:
        return resolve_selection(perturb), parse_levels(levels)
    except (UnknownNameError, PluginLoadError, ValueError) as exc:
        _fail(str(exc))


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


# -- run: execution --


def _stored_records(out: Path, keys: set[str]) -> list[dict[str, Any]]:
    from tlcbench.reports.records import load_records

    try:
        records, _ = load_records([out])
    except (FileNotFoundError, ValueError):  # a new run: nothing stored yet
        return []
    return [r for r in records if r.get("key") in keys]


class _RunProgress:
    """A progress bar with ETA and the running success rate (finished "ok" episodes, resumed ones included)."""

    def __init__(self, console: Any, label: str, total: int, stored: list[dict[str, Any]]) -> None:
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        from tlcbench.reports.record_format import Tally

        self.tally = Tally()
        for record in stored:
            self.tally.add(record)
        self.bar = Progress(
            TextColumn("[bold]{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("success {task.fields[rate]}"),
            TimeElapsedColumn(),
            TextColumn("eta"),
            TimeRemainingColumn(),
            console=console,
        )
        self.task = self.bar.add_task(label, total=total, rate=self._rate())

    def _rate(self) -> str:
        rate = self.tally.rate  # errors are no outcome: never in the rate
        return f"{rate:.0%} of {self.tally.n}" if rate is not None else "-"

    def add(self, record: dict[str, Any]) -> None:
        self.tally.add(record)
        self.bar.update(self.task, advance=1, rate=self._rate())


def _execute(plan: _RunPlan, options: ExecutionOptions) -> None:
    import uuid

    from rich.console import Console

    from tlcbench.bench.cli_execution import make_executor
    from tlcbench.bench.driver import (
        INTERRUPTED_EXIT,
        TOO_MANY_ERRORS_EXIT,
        DriveOutcome,
        build_manifest,
        drive,
        resume_command,
    )
    from tlcbench.bench.store import EPISODES_FILE, ResultStore, SpecMismatchError

    run_id = uuid.uuid4().hex
    store = ResultStore(plan.out)
    try:
        done = store.open(build_manifest(plan.spec, plan.policy.identity, run_id, sys.argv[1:]))
    except (SpecMismatchError, ValueError, RuntimeError) as exc:
        plan.policy.close()
        _fail(str(exc))
    outcome = DriveOutcome()
    with store:
        todo = [e for e in plan.episodes if e.key not in done]
        err = Console(stderr=True)
        if plan.note:
            err.print(plan.note, highlight=False)
        err.print(
            f"run {run_id[:8]}: {len(plan.episodes)} episodes, {len(plan.episodes) - len(todo)} already finished, "
            f"{len(todo)} to run -> {plan.out}"
        )
        if todo:
            stored = _stored_records(plan.out, {e.key for e in plan.episodes})
            progress = _RunProgress(err, plan.spec.suite, len(todo), stored)
            with progress.bar:
                executor = make_executor(options, plan.spec, plan.policy, plan.suite)
                outcome = drive(store, executor, todo, run_id, progress.add, max_errors=options.max_errors)
            # The summary of this invocation: errors are no outcome, so never counted as failures.
            err.print(f"ran {outcome.records} episodes, {outcome.errors} errors")
        else:
            plan.policy.close()
    if outcome.too_many_errors:
        typer.echo(
            f"error: stopped: {outcome.errors} error records, more than --max-errors {options.max_errors}; "
            f"finished episodes are kept in {plan.out}; resume with: {resume_command()}",
            err=True,
        )
        raise typer.Exit(TOO_MANY_ERRORS_EXIT)
    if outcome.interrupted:
        # Plain echo: a console would wrap the command line, and a wrapped command cannot be pasted back.
        typer.echo(f"interrupted: finished episodes are kept in {plan.out}; resume with:", err=True)
        typer.echo(f"  {resume_command()}", err=True)
        raise typer.Exit(INTERRUPTED_EXIT)
    _print_run_table(plan.out)
    typer.echo(f"results: {plan.out / EPISODES_FILE}")


def _print_run_table(out: Path) -> None:
    from rich.console import Console

    from tlcbench.reports.records import load_records
    from tlcbench.reports.tables import render_rich, success_table

    try:
        records, _ = load_records([out])
    except ValueError:  # no record at all (nothing was selected): no table to show
        return
    from tlcbench.reports.coverage import coverage_line

    coverage = coverage_line(records)
    if coverage is not None:  # thousands of variants: the table by category, as LIBERO-plus reports them
        from tlcbench.reports.layouts import success_layout
        from tlcbench.reports.render import render_layout

        typer.echo(render_layout(success_layout(records, "category"), "md", ci=False), nl=False)
        typer.echo(coverage)
        return
    # Piped to a file or a log, rich would cut task names to 80 columns; a log has room for them.
    console = Console() if sys.stdout.isatty() else Console(width=250)
    console.print(render_rich(success_table(records, by="task")))


# -- Commands --


@app.command(no_args_is_help=True)
def run(
    policy: Annotated[str, typer.Option(help="Policy name (see `tlcbench list policies`).", show_default=False)],
    suite: Annotated[
        str | None, typer.Option(help="Suite name (see `tlcbench list suites`); a --grid brings its own.")
    ] = None,
    checkpoint: Annotated[
        str | None, typer.Option(help="Checkpoint folder or hub id, for policies that load weights.")
    ] = None,
    tasks: Annotated[
        str | None, typer.Option(help="Comma-separated task ids, e.g. 0,3,5 (default: all tasks).")
    ] = None,
    episodes: Annotated[
        int | None, typer.Option(help="Episodes per task and perturbation (init states 0..N-1), 1..50 [default: 5].")
    ] = None,
    seed: Annotated[int, typer.Option(help="Run seed; every episode's seeds derive from it.")] = 0,
    max_steps: Annotated[
        int | None,
        typer.Option(help="Step limit per episode (default: the suite's own).", rich_help_panel="Execution"),
    ] = None,
    workers: Annotated[
        int,
        typer.Option(
            help="Worker processes or Ray actors (local 1: run in this process).", rich_help_panel="Execution"
        ),
    ] = 1,
    executor: Annotated[
        str, typer.Option(help="Where episodes run: local (this machine) or ray.", rich_help_panel="Execution")
    ] = "local",
    address: Annotated[
        str | None,
        typer.Option(
            help="Ray cluster to join: auto or HOST:PORT (default: start a local Ray).", rich_help_panel="Execution"
        ),
    ] = None,
    gpus_per_worker: Annotated[
        float, typer.Option(help="GPUs per Ray actor (fractions share a GPU).", rich_help_panel="Execution")
    ] = 0.0,
    retries: Annotated[
        int,
        typer.Option(
            help="Reruns of an episode after an infrastructure error (never after a task failure or a policy error).",
            rich_help_panel="Faults",
        ),
    ] = 1,
    max_errors: Annotated[
        int | None,
        typer.Option(
            help="Stop the run (resumable) once more error records than this are written.", rich_help_panel="Faults"
        ),
    ] = None,
    episode_timeout: Annotated[
        float | None,
        typer.Option(help="Seconds an episode may take before it ends as an error.", rich_help_panel="Faults"),
    ] = None,
    videos: Annotated[
        bool,
        typer.Option(
            help="Film every episode: videos/<key>.mp4 and frames/<key>.png (renders every step: slower).",
            rich_help_panel="Execution",
        ),
    ] = False,
    out: Annotated[
        Path | None,
        typer.Option(help="Run folder (default: runs/<policy>-<suite>-seed<S>).", rich_help_panel="Execution"),
    ] = None,
    perturb: Annotated[
        str,
        typer.Option(
            help="Groups or perturbations: camera,light | camera+light (composed) | all | none.",
            rich_help_panel="Perturbations",
        ),
    ] = "none",
    levels: Annotated[
        str, typer.Option(help="Severity levels: 1-5, 3 or 1,3,5.", rich_help_panel="Perturbations")
    ] = "1-5",
    variants: Annotated[
        int, typer.Option(help="Draws per perturbation and level.", rich_help_panel="Perturbations")
    ] = 1,
    grid: Annotated[
        str | None,
        typer.Option(
            help="A named grid instead of --perturb: 'plus' (LIBERO-plus-sized, ~10,000 episodes).",
            rich_help_panel="Perturbations",
        ),
    ] = None,
    category: Annotated[
        str | None,
        typer.Option(
            help="libero_plus_* suites: variants of these categories only (camera,robot,language,light,background,"
            "noise,layout).",
            rich_help_panel="LIBERO-plus variants",
        ),
    ] = None,
    sample: Annotated[
        int | None,
        typer.Option(
            help="libero_plus_* suites: a deterministic sample of N variants, stratified by suite and category.",
            rich_help_panel="LIBERO-plus variants",
        ),
    ] = None,
    robot_init: Annotated[
        str | None,
        typer.Option(
            help="libero_plus_* suites: official (as LIBERO-plus's eval: only the controller keeps the pose) or "
            "held (the pose really holds) [default: official].",
            rich_help_panel="LIBERO-plus variants",
        ),
    ] = None,
    prompt: Annotated[
        str | None,
        typer.Option(
            help="libero_plus_* suites: clean (the base instruction; language variants their rewrite) or leaky "
            "(LIBERO-plus's file-name instruction) [default: clean].",
            rich_help_panel="LIBERO-plus variants",
        ),
    ] = None,
    liberoplus_assets: Annotated[
        Path | None,
        typer.Option(
            envvar="TLCBENCH_LIBEROPLUS_ASSETS",
            help="libero_plus_* suites: an unzipped copy of LIBERO-plus's assets; enables the light, background "
            "and added-object variants.",
            rich_help_panel="LIBERO-plus variants",
        ),
    ] = None,
) -> None:
    """Run a policy on a suite; re-running the same command resumes where it stopped.

    On a libero_plus_* suite a task is an official LIBERO-plus variant: --tasks takes indices of the official list.
    """
    if grid is not None:
        from tlcbench.bench.perturbing import GRIDS

        preset = GRIDS[grid]() if grid in GRIDS else {}
        suite = suite or preset.get("suite")
        episodes = episodes or preset.get("episodes")
    if suite is None:
        _fail("missing option --suite (see `tlcbench list suites`)")
    episodes = episodes if episodes is not None else (1 if suite.startswith("libero_plus") else 5)
    out = out if out is not None else Path("runs") / f"{policy}-{suite}-seed{seed}"
    from tlcbench.bench.cli_execution import ExecutionOptions, execution_problem

    options = ExecutionOptions(
        workers, executor, address, gpus_per_worker, retries, max_errors, episode_timeout, videos=videos
    )
    if (problem := execution_problem(options)) is not None:
        _fail(problem)
    official = _OfficialOptions(category, sample, robot_init, prompt, liberoplus_assets)
    plan = _plan_run(
        policy, checkpoint, suite, tasks, episodes, seed, max_steps, workers, out, perturb, levels, variants, grid,
        official,
    )  # fmt: skip
    _execute(plan, options)


def _register_command_groups() -> None:
    # Commands of other concerns live in their own modules, each adding itself to the app.
    import importlib

    for module in _COMMAND_MODULES:
        try:
            importlib.import_module(module).register(app)
        except ModuleNotFoundError as exc:
            if exc.name != module:
                raise


_COMMAND_MODULES = (
    "tlcbench.bench.cli_list",
    "tlcbench.bench.cli_reports",
    "tlcbench.bench.cli_policies",
    "tlcbench.bench.cli_perf",
    "tlcbench.bench.cli_perturbations",
    "tlcbench.bench.cli_check",
)
_register_command_groups()


def main() -> None:
    """Entry point of the `tlcbench` script."""
    app()
