"""The `tlcbench` command line, one module per command group, all added to one Typer app here.

    run.py        tlcbench run (planning.py: the one planner that `run` and `record` share; execution.py: executors)
    listing.py    tlcbench list suites|policies|perturbations|variants
    reports.py    tlcbench table | plot | report | maps
    policies.py   tlcbench policies info | record
    reproduce.py  tlcbench reproduce RECIPE (train, evaluate, tabulate: bench/tools/reproduce.py)
    gallery.py    tlcbench gallery
    perf.py       tlcbench perf
    check.py      tlcbench check
    salvage.py    tlcbench salvage RUN (a run folder whose log was damaged in the middle)
    serve.py      tlcbench serve (a policy behind openpi's websocket wire: bench/serving/)
    options.py    what they share: the options several commands take, the one-line error exit

Heavy imports (simulator, policies, rich) happen inside the commands, so `tlcbench --help` answers at once. Every
bad input is reported as one line `error: ...` on stderr with exit code 2, before any file is written::

    tlcbench run --policy zero --suite libero_object --tasks 0 --episodes 2 --max-steps 5
    tlcbench table runs/zero-libero_object-seed0 --by task --format md

Nothing in tlcbench imports this package: it is the outermost layer.
"""

from __future__ import annotations

from typing import Annotated

import typer

from tlcbench.bench.cli import check, gallery, listing, perf, policies, reports, reproduce, run, salvage, serve

__all__ = ["app", "main"]

app = typer.Typer(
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
