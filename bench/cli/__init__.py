"""The `tlcbench` command line, one module per command group, all added to one Typer app here.

    run.py        tlcbench run (bench/engine/plan.py: the one planner; execution.py: the executor options)
    listing.py    tlcbench list suites|policies|perturbations|variants
    reports.py    tlcbench table | plot | report | maps
    policies.py   tlcbench policies info | record
    reproduce.py  tlcbench reproduce RECIPE (train, evaluate, tabulate: bench/tools/reproduce.py)
    gallery.py    tlcbench gallery
    perf.py       tlcbench perf
    check.py      tlcbench check
    salvage.py    tlcbench salvage RUN (a run folder whose log was damaged in the middle)
    serve.py      tlcbench serve (a policy behind openpi's websocket wire: bench/serving/)
    options.py    what they share: the options several commands take

Heavy imports (simulator, policies, rich) happen inside the commands, so `tlcbench --help` answers at once. Errors
are mapped to exit codes here, in one place (`TlcbenchGroup`): a `bench.core.errors.TlcbenchError` is one line on
stderr and its exit code (a bad input: `error: ...`, exit 2, before any file is written); anything else is a bug
and ends in a traceback::

    tlcbench run --policy zero --suite libero_object --tasks 0 --episodes 2 --max-steps 5
    tlcbench table runs/zero-libero_object-seed0 --by task --format md

Nothing in tlcbench imports this package: it is the outermost layer.
"""

from __future__ import annotations

from typing import Annotated, Any

import click
import typer
from typer.core import TyperGroup

from tlcbench.bench.cli import check, gallery, listing, perf, policies, reports, reproduce, run, salvage, serve
from tlcbench.bench.core.errors import TlcbenchError

__all__ = ["TlcbenchGroup", "app", "main"]


class TlcbenchGroup(TyperGroup):
    """The app's command group: the one place where an error becomes an exit code."""

    def invoke(self, ctx: click.Context) -> Any:
        try:
            return super().invoke(ctx)
        except TlcbenchError as exc:
            typer.echo(exc.report(), err=True)
            raise typer.Exit(exc.exit_code) from None


app = typer.Typer(
    cls=TlcbenchGroup,
    help="Robustness benchmark for language-conditioned robot manipulation policies (LIBERO).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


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


# The order of `tlcbench --help`.
for _group in (run, serve, listing, reports, policies, reproduce, perf, gallery, check, salvage):
    _group.register(app)


def main() -> None:
    """Entry point of the `tlcbench` script."""
    app()
