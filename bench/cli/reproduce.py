"""`tlcbench reproduce RECIPE`: train, evaluate and tabulate a recipe, one resumable stage at a time.

    tlcbench reproduce smoke                 # everything runs here, in a few minutes
    tlcbench reproduce paper --dry-run       # the stages and their commands, nothing started

The recipe is checked whole before the first stage (`bench.tools.recipes`); the stages (`bench.tools.reproduce`)
are real processes (`tlcbench record`, `lerobot-train`, `tlcbench run`); a second run skips what is complete and
takes up what is not. The tables end up printed and in `OUT/tables/` (markdown and CSV); on our perturbation grid
also success against severity (`severity.md|csv|png|svg`).
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Annotated, Any

import typer

from tlcbench.bench.core.errors import CheckFailed, UsageError

__all__ = ["register"]


def reproduce(
    recipe: Annotated[str, typer.Argument(help="A recipe: paper, smoke, quick or a TOML file.", show_default=False)],
    out: Annotated[Path | None, typer.Option(help="Output folder (default: runs/reproduce/<recipe>).")] = None,
    dry_run: Annotated[bool, typer.Option(help="Print the stages and their commands; start nothing.")] = False,
) -> None:
    """Train, evaluate and tabulate a recipe (the paper's Tables 2 and 3); re-running resumes where it stopped."""
    import shlex

    from tlcbench.bench.tools.recipes import RecipeError, load_recipe
    from tlcbench.bench.tools.reproduce import (
        StageError,
        change_outputs,
        eval_records,
        plan_stages,
        reproduction_tables,
        run_stages,
        severity_outputs,
    )
    from tlcbench.reports.change import render_change_summary
    from tlcbench.reports.reproduction import render_reproduction, render_severity

    try:
        plan = load_recipe(recipe)
    except RecipeError as exc:
        raise UsageError(str(exc)) from exc
    out = out if out is not None else Path("runs") / "reproduce" / plan.name
    stages = plan_stages(plan, out)
    if dry_run:
        for index, stage in enumerate(stages, 1):
            state = "complete" if stage.recorded_command() is not None else "to run"
            command = shlex.join(stage.command) if stage.command else "(built in this process)"
            typer.echo(f"[{index}/{len(stages)}] {stage.name} ({state})\n    {command}")
        return
    about = f" ({plan.description})" if plan.description else ""
    typer.echo(f"reproduce {plan.name}: {len(stages)} stages in {out}{about}")
    try:
        run_stages(stages, out, echo=lambda line: typer.echo(line, err=True), local_only=plan.local_only)
    except RecipeError as exc:
        raise UsageError(str(exc)) from exc
    except StageError as exc:
        raise CheckFailed(f"error: {exc}\nre-run the same command to continue from here") from None
    tables_dir = out / "tables"
    tables_dir.mkdir(parents=True, exist_ok=True)
    runs = eval_records(stages)
    tables = reproduction_tables(runs)
    for table in tables:
        for fmt in ("md", "csv"):
            (tables_dir / f"{table.name}.{fmt}").write_text(render_reproduction(table, fmt))
        title = {
            "table2": "Table 2: success (%) on LIBERO",
            "table3": "Table 3: success (%) under perturbations",
            "official": "LIBERO-plus's official variants: success (%) per category",
        }
        typer.echo(f"\n{title[table.name]} ({tables_dir / table.name}.md)\n")
        typer.echo(render_reproduction(table, "md"))
    severity = severity_outputs(plan, runs, tables)
    if severity is not None:
        table, figure = severity
        _write(tables_dir, "severity", "Success (%) against severity", partial(render_severity, table), figure)
    change = change_outputs(runs, tables)
    if change is not None:
        rows, figure = change
        title = "Measured change of what the policy saw"
        _write(tables_dir, "change", title, partial(render_change_summary, rows), figure)


def _write(tables_dir: Path, stem: str, title: str, render: Callable[[str], str], figure: Any) -> None:
    """`<stem>.md`, `.csv` and the figure (PNG, SVG) in `tables_dir`; the markdown printed under `title`."""
    from tlcbench.reports.plots import save_figure

    for fmt in ("md", "csv"):
        (tables_dir / f"{stem}.{fmt}").write_text(render(fmt))
    figures = save_figure(figure, tables_dir / stem)
    typer.echo(f"\n{title} ({tables_dir / stem}.md, figure {figures[0]})\n")
    typer.echo(render("md"))


def register(app: typer.Typer) -> None:
    """Add `reproduce` to the `tlcbench` app."""
    app.command(no_args_is_help=True)(reproduce)
