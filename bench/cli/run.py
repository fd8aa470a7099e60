"""`tlcbench run`: plan a run (`planning`), then drive its episodes into the run folder and print its table.

Re-running the same command resumes: finished episodes (by key) are skipped. The execution options (workers,
executor, retries, timeouts) are not part of the run's identity, so a run can resume under others.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from tlcbench.bench.cli.options import (
    CheckpointOption,
    LevelsOption,
    MaxStepsOption,
    PerturbOption,
    PolicyOption,
    ProfileOption,
    ProtocolOption,
    SeedOption,
    TasksOption,
    UrlOption,
)
from tlcbench.bench.core.errors import RunStopped, UsageError
from tlcbench.bench.core.protocols import DEFAULT_PROTOCOL
from tlcbench.bench.core.vocab import DEFAULT_LEVELS

if TYPE_CHECKING:
    from tlcbench.bench.cli.execution import ExecutionOptions
    from tlcbench.bench.engine.plan import RunPlan

__all__ = ["register", "run"]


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

        from tlcbench.bench.core.record import Tally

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


def _execute(plan: RunPlan, options: ExecutionOptions) -> None:
    import uuid

    from rich.console import Console

    from tlcbench.bench.cli.execution import make_executor
    from tlcbench.bench.core.protocols import legacy_hint
    from tlcbench.bench.engine.driver import STORAGE_FULL_EXIT, DriveOutcome, build_manifest, drive, resume_command
    from tlcbench.bench.engine.store import EPISODES_FILE, ResultStore, SpecMismatchError, StorageFullError
    from tlcbench.policies.base import ServedPolicy

    run_id = uuid.uuid4().hex
    store = ResultStore(plan.out)
    try:
        server = plan.policy.server if isinstance(plan.policy, ServedPolicy) else None  # the manifest says which
        done = store.open(build_manifest(plan.spec, plan.policy.identity, run_id, sys.argv[1:], server))
    except StorageFullError as exc:  # not even the manifest fits
        plan.policy.close()
        raise RunStopped(f"error: {exc}; nothing was stored", STORAGE_FULL_EXIT) from None
    except (SpecMismatchError, ValueError, RuntimeError, OSError) as exc:  # another run's, in use, or damaged
        plan.policy.close()
        hint = legacy_hint(exc.differences) if isinstance(exc, SpecMismatchError) else None
        raise UsageError(f"{exc}{f'; {hint}' if hint else ''}") from exc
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
                outcome = drive(
                    store, executor, todo, run_id, progress.add, options.max_errors, stop_grace=options.stop_grace
                )
            # The summary of this invocation: errors are no outcome, so never counted as failures.
            err.print(f"ran {outcome.records} episodes, {outcome.errors} errors")
        else:
            plan.policy.close()
    # Plain lines: a console would wrap the command line, and a wrapped command cannot be pasted back.
    if outcome.storage_full:
        raise RunStopped(
            f"error: stopped: {outcome.storage_full}; finished episodes are kept in {plan.out}; "
            f"free some space, then resume with: {resume_command()}",
            outcome.exit_code,
        )
    if outcome.too_many_errors:
        raise RunStopped(
            f"error: stopped: {outcome.errors} error records, more than --max-errors {options.max_errors}; "
            f"finished episodes are kept in {plan.out}; resume with: {resume_command()}",
            outcome.exit_code,
        )
    if outcome.interrupted:
        raise RunStopped(
            f"interrupted: finished episodes are kept in {plan.out}; resume with:\n  {resume_command()}",
            outcome.exit_code,
        )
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


def _print_plan(plan: RunPlan) -> None:
    """The planned episodes as JSON lines, in run order: what `--dry-run` shows (and what a resume compares)."""
    import json

    plan.policy.close()
    for episode in plan.episodes:
        line = {"key": episode.key, "variant": episode.variant, "suite": episode.suite, "task_id": episode.task_id,
                "init_state": episode.init_state, "perturbation": episode.perturbation.to_dict(),
                "max_steps": episode.max_steps, "image_size": episode.image_size}  # fmt: skip
        typer.echo(json.dumps(line, sort_keys=True))


# -- Commands --


def run(
    policy: PolicyOption,
    suite: Annotated[
        str | None, typer.Option(help="Suite name (see `tlcbench list suites`); a --grid brings its own.")
    ] = None,
    checkpoint: CheckpointOption = None,
    url: UrlOption = None,
    profile: ProfileOption = None,
    tasks: TasksOption = None,
    episodes: Annotated[
        int | None, typer.Option(help="Episodes per task and perturbation (init states 0..N-1), 1..50 (default: 5).")
    ] = None,
    seed: SeedOption = 0,
    max_steps: MaxStepsOption = None,
    image_size: Annotated[
        int | None,
        typer.Option(
            help="Rendered camera image side in pixels (default: the protocol's, 256 for openpi; a policy whose "
            "profile needs a render size gets it)."
        ),
    ] = None,
    protocol: ProtocolOption = DEFAULT_PROTOCOL,
    seeding: Annotated[
        str,
        typer.Option(
            help="LIBERO's fixture placement: episode (from each episode's own seed) or task (as openpi's client: "
            "one stream per task seeded with --seed, init states drawing in order; --seed 7 is openpi's).",
        ),
    ] = "episode",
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
    envs_per_worker: Annotated[
        int,
        typer.Option(
            help="Episodes each worker steps in lockstep, with one batched policy call for those that plan "
            "(LeRobot policies with action chunks; 1: one episode at a time).",
            rich_help_panel="Execution",
        ),
    ] = 1,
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
    stop_grace: Annotated[
        float,
        typer.Option(
            help="Seconds the episodes in progress may finish after Ctrl-C or SIGTERM (no new one starts); then they "
            "are abandoned and a resume runs them. Keep it under your scheduler's grace (SLURM, Kubernetes: 30 s).",
            rich_help_panel="Faults",
        ),
    ] = 0.0,
    dry_run: Annotated[
        bool,
        typer.Option(
            help="Plan only: print every episode the run holds (key, variant, task, init state, perturbation) as "
            "one JSON line each, run nothing and write nothing.",
            rich_help_panel="Execution",
        ),
    ] = False,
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
    perturb: PerturbOption = "none",
    levels: LevelsOption = DEFAULT_LEVELS,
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
            "noise,layout); LIBERO-PRO suites: object,position,language,task.",
            rich_help_panel="Benchmark suites (LIBERO-plus, LIBERO-PRO)",
        ),
    ] = None,
    sample: Annotated[
        int | None,
        typer.Option(
            help="libero_plus_* suites: a deterministic sample of N variants, stratified by suite and category.",
            rich_help_panel="Benchmark suites (LIBERO-plus, LIBERO-PRO)",
        ),
    ] = None,
    robot_init: Annotated[
        str | None,
        typer.Option(
            help="libero_plus_* suites: official (as LIBERO-plus's own env: the recorded pose, the controller "
            "started at the variant's pose pulls toward it) or held (the pose really holds); default: official.",
            rich_help_panel="Benchmark suites (LIBERO-plus, LIBERO-PRO)",
        ),
    ] = None,
    prompt: Annotated[
        str | None,
        typer.Option(
            help="libero_plus_* suites: clean (the base instruction; language variants their rewrite) or leaky "
            "(LIBERO-plus's file-name instruction); LIBERO-PRO suites: clean (the BDDL's for _lan and _task) or "
            "filename (LIBERO's file-name instruction, as LIBERO-PRO's published runs); default: clean.",
            rich_help_panel="Benchmark suites (LIBERO-plus, LIBERO-PRO)",
        ),
    ] = None,
    liberoplus_assets: Annotated[
        Path | None,
        typer.Option(
            envvar="TLCBENCH_LIBEROPLUS_ASSETS",
            help="libero_plus_* suites: an unzipped copy of LIBERO-plus's assets; enables the light, background "
            "and added-object variants.",
            rich_help_panel="Benchmark suites (LIBERO-plus, LIBERO-PRO)",
        ),
    ] = None,
) -> None:
    """Run a policy on a suite; re-running the same command resumes where it stopped.

    On a libero_plus_* suite a task is an official LIBERO-plus variant: --tasks takes indices of the official list.
    On a LIBERO-PRO suite (libero_pro, libero_*_{object,swap,lan,task}, libero_object_temp_*) every episode meets
    the suite's own change; `--episodes 50` is LIBERO-PRO's protocol.
    """
    from tlcbench.bench.cli.execution import ExecutionOptions, execution_problem
    from tlcbench.bench.engine.plan import RunRequest, plan_run
    from tlcbench.bench.suites.protocol import BenchmarkOptions
    from tlcbench.policies.base import BatchPolicy

    options = ExecutionOptions(
        workers, executor, address, gpus_per_worker, retries, max_errors, episode_timeout, videos=videos,
        envs_per_worker=envs_per_worker, stop_grace=stop_grace,
    )  # fmt: skip
    if (problem := execution_problem(options)) is not None:
        raise UsageError(problem)
    benchmark = BenchmarkOptions(
        category=category, sample=sample, robot_init=robot_init, prompt=prompt, assets=liberoplus_assets
    )
    request = RunRequest(
        policy=policy, suite=suite, checkpoint=checkpoint, tasks=tasks, episodes=episodes, seed=seed,
        max_steps=max_steps, workers=workers, image_size=image_size, perturb=perturb, levels=levels,
        variants=variants, grid=grid, benchmark=benchmark, url=url, profile=profile, protocol=protocol,
        seeding=seeding,
    )  # fmt: skip
    if out is None:
        from tlcbench.bench.engine.perturbing import GRIDS

        named = suite or (GRIDS[grid]().get("suite") if grid in GRIDS else None) or "none"
        out = Path("runs") / f"{policy}-{named}-seed{seed}"
    plan = plan_run(request, out)
    if dry_run:
        _print_plan(plan)
        return
    if envs_per_worker > 1 and not (isinstance(plan.policy, BatchPolicy) and plan.policy.batches):
        plan.policy.close()
        raise UsageError(
            f"policy '{policy}' acts for one episode at a time: --envs-per-worker needs a LeRobot policy with queues"
        )
    _execute(plan, options)


def register(app: typer.Typer) -> None:
    app.command(no_args_is_help=True)(run)
