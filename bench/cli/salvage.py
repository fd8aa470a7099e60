"""`tlcbench salvage RUN`: keep the readable records of a run folder whose log was damaged in the middle.

A run refuses to resume on such a log and names the line (`bench.engine.store`); this moves the unreadable lines to
`episodes.damaged.jsonl` (kept, for inspection) so that the run's own command resumes and re-runs their episodes.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from tlcbench.bench.core.errors import UsageError

__all__ = ["register"]


def salvage(
    out: Annotated[Path, typer.Argument(help="The run folder (the --out of `tlcbench run`).", show_default=False)],
) -> None:
    """Move the damaged lines of a run folder's log aside (torn, not JSON, not a record, a key twice), keeping
    every readable record; then the run's command resumes it. Refused while a run holds the folder."""
    from tlcbench.bench.engine.store import DAMAGED_FILE, EPISODES_FILE, salvage_log

    try:
        done = salvage_log(out)
    except (OSError, RuntimeError) as exc:  # no log there, or a run holds the folder
        raise UsageError(str(exc)) from exc
    if not done.moved:
        typer.echo(f"{out / EPISODES_FILE}: {done.kept} records, nothing damaged")
        return
    lines = ", ".join(str(n) for n in done.moved[:10]) + (", ..." if len(done.moved) > 10 else "")
    typer.echo(
        f"{out / EPISODES_FILE}: kept {done.kept} records; moved {len(done.moved)} damaged lines ({lines}) "
        f"to {out / DAMAGED_FILE}"
    )
    typer.echo(f"resume with: {done.command}" if done.command else "resume with the run's own command")


def register(app: typer.Typer) -> None:
    app.command("salvage", no_args_is_help=True)(salvage)
