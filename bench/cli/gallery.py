"""`tlcbench gallery`: what a policy sees under each perturbation (their cost: `tlcbench perf`, bench/cli/perf.py).

tlcbench gallery --suite libero_spatial --task 0 --perturb camera,noise --out gallery.png
"""

from __future__ import annotations

import textwrap
from pathlib import Path
from typing import Annotated, Any

import typer

from tlcbench.bench.cli.options import (
    ImageSizeOption,
    InitStateOption,
    LevelsOption,
    PerturbOption,
    SeedOption,
    SuiteOption,
)
from tlcbench.bench.core.errors import UsageError
from tlcbench.bench.core.vocab import DEFAULT_LEVELS

__all__ = ["register"]


def resolve_task(suite_name: str, task: int) -> tuple[Any, str, Any]:
    """(suite, part, task info) of `--suite/--task` (the suite's first part); exits with code 2 on bad input."""
    from tlcbench.bench.engine.registry import SUITES, UnknownNameError

    try:
        suite = SUITES.get(suite_name)
    except UnknownNameError as exc:
        raise UsageError(str(exc)) from exc
    part = suite.parts[0]
    tasks = suite.tasks(part)
    if not 0 <= task < len(tasks):
        raise UsageError(f"task id {task} out of range for {part}: valid 0..{len(tasks) - 1}")
    return suite, part, tasks[task]


def _base_frame_env(suite_name: str, task: int, size: int) -> tuple[Any, Any]:
    suite, part, task_info = resolve_task(suite_name, task)
    return suite.make_env(part, task, image_size=size), task_info


def _gallery_cell(env: Any, names: tuple[str, ...], level: int, seed: Any, init_state: int) -> tuple[Any, str]:
    """Both cameras side by side (upright, as LeRobot shows them) and the instruction the policy is given."""
    from tlcbench.bench.engine.perturbing import perturbed_reset
    from tlcbench.bench.engine.videos import upright_side_by_side

    obs, info = perturbed_reset(env, names, level, seed, init_state)
    return upright_side_by_side(obs["pixels"]), info["instruction"]


def gallery(
    suite: SuiteOption,
    task: Annotated[int, typer.Option(help="Task id within the suite (its first part).", show_default=False)],
    out: Annotated[Path, typer.Option(help="Output PNG.", show_default=False)],
    perturb: PerturbOption = "all",
    levels: LevelsOption = DEFAULT_LEVELS,
    init_state: InitStateOption = 0,
    seed: SeedOption = 0,
    size: ImageSizeOption = 128,
) -> None:
    """A grid image: a row per perturbation, a column per level, both cameras as the policy sees them."""
    import numpy as np

    from tlcbench.bench.engine.perturbing import parse_levels, resolve_selection
    from tlcbench.bench.engine.registry import PluginLoadError, UnknownNameError
    from tlcbench.bench.engine.store import check_writable

    try:
        choices = resolve_selection(perturb)
        level_set = parse_levels(levels)
        check_writable(out.parent)
    except (UnknownNameError, PluginLoadError, ValueError, OSError) as exc:
        raise UsageError(str(exc)) from exc
    if not out.name.endswith(".png"):
        raise UsageError(f"--out must be a .png file, got {out}")
    env, task_info = _base_frame_env(suite, task, size)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [(), *choices]
    fig, axes = plt.subplots(len(rows), len(level_set), figsize=(3.2 * len(level_set), 2.0 * len(rows)), squeeze=False)
    try:
        for r, names in enumerate(rows):
            for c, level in enumerate(level_set):
                ax = axes[r][c]
                ax.set_xticks([])
                ax.set_yticks([])
                if not names and c > 0:
                    ax.axis("off")
                    continue
                cell_seed = np.random.SeedSequence([seed, r, level])
                image, instruction = _gallery_cell(env, names, level, cell_seed, init_state)
                ax.imshow(image)
                if instruction != task_info.instruction:
                    ax.set_xlabel(textwrap.fill(instruction, 70), fontsize=5)
                if r == 0 or (r == 1 and not rows[0]):
                    ax.set_title("unperturbed" if not names else f"level {level}", fontsize=8)
                if c == 0:
                    ax.set_ylabel("+".join(names) or "none", fontsize=7)
        fig.suptitle(f"{task_info.suite} task {task}: {task_info.instruction}", fontsize=9)
        # tight_layout ignores the suptitle: keep a band for it above the first row's titles (0.4 in).
        fig.tight_layout(rect=(0, 0, 1, 1 - 0.4 / fig.get_figheight()))
        fig.savefig(out, dpi=110)
    finally:
        plt.close(fig)
        env.close()
    typer.echo(f"gallery: {out} ({len(rows) - 1} perturbations x {len(level_set)} levels)")


def register(app: typer.Typer) -> None:
    app.command(no_args_is_help=True)(gallery)
