"""`tlcbench check NAME`: the conformance check of a perturbation (plugins included), as a plugin author runs it."""

from __future__ import annotations

from typing import Annotated

import typer

from tlcbench.bench.cli.options import ImageSizeOption, SuiteOption, TaskOption
from tlcbench.bench.core.errors import CheckFailed, UsageError

__all__ = ["register"]


def check(
    name: Annotated[
        str, typer.Argument(help="A perturbation (see `tlcbench list perturbations`).", show_default=False)
    ],
    suite: SuiteOption = "libero_spatial",
    task: TaskOption = 0,
    image_size: ImageSizeOption = 128,
) -> None:
    """Check a perturbation as the harness relies on it: deterministic JSON-able draws, replayable parameters,
    edits undone before the next episode, an effect of its kind only, severity growing with the level."""
    from tlcbench.bench.engine.registry import PERTURBATIONS, SUITES, PluginLoadError, UnknownNameError
    from tlcbench.bench.tools.conformance import check_perturbation

    try:
        PERTURBATIONS.check(name)
        SUITES.check(suite)
        cls = PERTURBATIONS.get(name)
        tasks = SUITES.get(suite).tasks(SUITES.get(suite).parts[0])
    except (UnknownNameError, PluginLoadError) as exc:
        raise UsageError(str(exc)) from exc
    if not cls.selectable:
        raise UsageError(
            f"'{name}' takes the fixed parameters of an official variant; check the libero_plus_* suites instead"
        )
    if not 0 <= task < len(tasks):
        raise UsageError(f"--task must be in 0..{len(tasks) - 1} for {suite}, got {task}")
    results = check_perturbation(name, suite, task, image_size=image_size)
    for result in results:
        typer.echo(f"{'PASS' if result.passed else 'FAIL'}  {result.check}: {result.detail}")
    failed = [r.check for r in results if not r.passed]
    if failed:
        raise CheckFailed(f"{name}: {len(failed)} of {len(results)} checks failed: {'; '.join(failed)}")
    typer.echo(f"{name}: all {len(results)} checks passed on {suite} task {task}")


def register(app: typer.Typer) -> None:
    app.command("check")(check)
