"""What every command of the `tlcbench` CLI shares: the options several commands take, and the warning line.

An option that means the same thing in two commands is declared once here, so its name, type and help text agree
everywhere; a command gives only its own default::

    def gallery(suite: SuiteOption, task: TaskOption, levels: LevelsOption = "1-5") -> None: ...

Nothing heavy is imported here: `tlcbench --help` builds every command's options.
"""

from __future__ import annotations

from typing import Annotated

import typer

__all__ = [
    "CheckpointOption",
    "EpisodesOption",
    "ImageSizeOption",
    "InitStateOption",
    "LevelsOption",
    "MaxStepsOption",
    "PerturbOption",
    "PolicyOption",
    "ProfileOption",
    "ProtocolOption",
    "SeedOption",
    "SuiteOption",
    "TaskOption",
    "TasksOption",
    "UrlOption",
    "warn",
]


def warn(message: str) -> None:
    typer.echo(f"warning: {message}", err=True)


PolicyOption = Annotated[str, typer.Option(help="Policy name (see `tlcbench list policies`).", show_default=False)]
SuiteOption = Annotated[str, typer.Option(help="Suite name (see `tlcbench list suites`).", show_default=False)]
CheckpointOption = Annotated[
    str | None, typer.Option(help="Checkpoint folder or hub id, for policies that load weights.")
]
TasksOption = Annotated[str | None, typer.Option(help="Comma-separated task ids, e.g. 0,3,5 (default: all tasks).")]
TaskOption = Annotated[int, typer.Option(help="Task id within the suite (its first part).")]
EpisodesOption = Annotated[int, typer.Option(help="Episodes per task (init states 0..N-1), 1..50.")]
SeedOption = Annotated[int, typer.Option(help="Run seed; every episode's and perturbation's seeds derive from it.")]
MaxStepsOption = Annotated[
    int | None,
    typer.Option(help="Step limit per episode (default: the protocol's for the suite).", rich_help_panel="Execution"),
]
ProtocolOption = Annotated[
    str,
    typer.Option(
        help="The reference client whose conventions episodes follow (render size, step limits): openpi (LIBERO's "
        "published protocol) or lerobot (lerobot-eval's). See the manual's Fidelity page.",
    ),
]
InitStateOption = Annotated[int, typer.Option(help="LIBERO init state.")]
ImageSizeOption = Annotated[int, typer.Option(help="Rendered camera image side in pixels.")]
PerturbOption = Annotated[
    str,
    typer.Option(
        help="Groups or perturbations: camera,light | camera+light (composed) | all | none.",
        rich_help_panel="Perturbations",
    ),
]
LevelsOption = Annotated[str, typer.Option(help="Severity levels: 1-5, 3 or 1,3,5.", rich_help_panel="Perturbations")]
UrlOption = Annotated[
    str | None,
    typer.Option(
        help="Policies behind a server (openpi, vla_eval): its websocket address, e.g. ws://127.0.0.1:8000; an "
        "API key goes in $TLCBENCH_POLICY_API_KEY, never in the URL.",
        rich_help_panel="Policy server",
    ),
]
ProfileOption = Annotated[
    str | None,
    typer.Option(
        help="Policies behind a server: the observation profile, NAME[,FIELD=VALUE...], e.g. "
        "openpi_libero,replan_steps=10 (default: the policy's own: openpi_libero, or tlcbench against a "
        "`tlcbench serve`; vlaeval_libero).",
        rich_help_panel="Policy server",
    ),
]
