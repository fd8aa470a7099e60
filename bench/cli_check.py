"""`tlcbench check NAME`: the conformance check of a perturbation (plugins included), as a plugin author runs it."""

from __future__ import annotations

from typing import Annotated, NoReturn

import typer

__all__ = ["register"]

FAILED_EXIT = 1


def _fail(message: str) -> NoReturn:
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(2)


def check(
    name: Annotated[
        str, typer.Argument(help="A perturbation (see `tlcbench list perturbations`).", show_default=False)
    ],
    suite: Annotated[str, typer.Option(help="Suite whose first part's task runs the episodes.")] = "libero_spatial",
    task: Annotated[int, typer.Option(help="Task id within the suite.")] = 0,
    image_size: Annotated[int, typer.Option(help="Camera image size in pixels.")] = 128,
) -> None:
    """Check a perturbation as the harness relies on it: deterministic JSON-able draws, replayable parameters,
    edits undone before the next episode, an effect of its kind only, severity growing with the level."""
    from tlcbench.bench.conformance import check_perturbation
    from tlcbench.bench.registry import PERTURBATIONS, SUITES, PluginLoadError, UnknownNameError

    try:
        PERTURBATIONS.check(name)
        SUITES.check(suite)
        cls = PERTURBATIONS.get(name)
        tasks = SUITES.get(suite).tasks(SUITES.get(suite).parts[0])
    except (UnknownNameError, PluginLoadError) as exc:
        _fail(str(exc))
    if not getattr(cls, "selectable", True):
        _fail(f"'{name}' takes the fixed parameters of an official variant; check the libero_plus_* suites instead")
    if not 0 <= task < len(tasks):
        _fail(f"--task must be in 0..{len(tasks) - 1} for {suite}, got {task}")
    results = check_perturbation(name, suite, task, image_size=image_size)
    for result in results:
        typer.echo(f"{'PASS' if result.passed else 'FAIL'}  {result.check}: {result.detail}")
    failed = [r.check for r in results if not r.passed]
    if failed:
        typer.echo(f"{name}: {len(failed)} of {len(results)} checks failed: {'; '.join(failed)}", err=True)
        raise typer.Exit(FAILED_EXIT)
    typer.echo(f"{name}: all {len(results)} checks passed on {suite} task {task}")


def register(app: typer.Typer) -> None:
    app.command("check")(check)
