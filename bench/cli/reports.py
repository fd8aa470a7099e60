"""The report commands of `tlcbench`: `table`, `plot` and `report`, all pure functions of the run records.

Each reads one or more run folders (one per policy makes a comparison), warns about corrupt lines with their file
and line number, and answers bad input with one line `error: ...` on stderr and exit code 2, before writing
anything::

    tlcbench table runs/multitask_dit runs/tlc_dit --by group --ci --vs multitask_dit
    tlcbench table runs/x --by task --format csv
    tlcbench plot runs/multitask_dit runs/tlc_dit --out figures/
    tlcbench report runs/multitask_dit runs/tlc_dit --out report.html

`maps` is the one report that runs policies: the local feature maps of TLC-DiT checkpoints on a task's first frame::

    tlcbench maps --policy tlc_dit --checkpoint CKPT --suite libero_goal --task 1 --perturb light,noise --out maps.png
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal

import typer

from tlcbench.bench.cli.options import InitStateOption, LevelsOption, PerturbOption, SeedOption, SuiteOption, warn
from tlcbench.bench.core.errors import UsageError

if TYPE_CHECKING:
    from tlcbench.reports.layouts import Layout, LayoutBy
    from tlcbench.reports.records import RunRecords

__all__ = ["register"]


# -- Shared option types --

RunsArgument = Annotated[
    list[Path], typer.Argument(help="Run folders (or episodes.jsonl files), one per policy.", show_default=False)
]
SuiteFilterOption = Annotated[
    str | None, typer.Option(help="Only the episodes of this suite (e.g. libero_object).", rich_help_panel="Filter")
]
GroupFilterOption = Annotated[
    str | None,
    typer.Option(help="Only the episodes of this perturbation group ('none': unperturbed).", rich_help_panel="Filter"),
]
VsOption = Annotated[
    str | None,
    typer.Option(
        "--vs",
        help="Reference policy: adds the paired change on the same episode variants and an exact McNemar p.",
        show_default=False,
    ),
]


def _load(runs: list[Path], suite: str | None, group: str | None) -> tuple[list[RunRecords], list[dict[str, Any]]]:
    """The runs and their records (duplicates dropped, filters applied); exits with a message on bad input."""
    from tlcbench.reports.records import drop_duplicate_keys, load_runs

    try:
        loaded = load_runs(runs)
    except (FileNotFoundError, ValueError) as exc:
        raise UsageError(str(exc)) from exc
    for run in loaded:
        for line in run.corrupt:
            warn(f"skipped corrupt record at {line.path}:{line.line_no}")
    records, repeats = drop_duplicate_keys([r for run in loaded for r in run.records])
    if repeats:
        warn(f"{repeats} episode(s) appear in several runs (same key); each is counted once")
    for name, value, read in (
        ("suite", suite, lambda r: r.get("suite")),
        ("group", group, lambda r: (r.get("perturbation") or {}).get("group")),
    ):
        if value is None:
            continue
        present = sorted({str(read(r)) for r in records})
        if value not in present:
            raise UsageError(f"no episodes of {name} '{value}' in these runs; valid: {', '.join(present)}")
        records = [r for r in records if str(read(r)) == value]
    return loaded, records


def _layout(records: list[dict[str, Any]], by: LayoutBy, vs: str | None = None, mean: bool = False) -> Layout:
    from tlcbench.reports.layouts import LayoutError, success_layout

    try:
        layout = success_layout(records, by, reference=vs, with_mean=mean)
    except LayoutError as exc:
        raise UsageError(str(exc)) from exc
    # A paired comparison without pairs is blank, not wrong; say why, once per policy.
    unpaired = {row.policy for row in layout.rows if row.changes is not None}
    unpaired -= {row.policy for row in layout.rows if row.changes and any(c.pairs for c in row.changes)}
    for policy in sorted(unpaired):
        warn(f"{policy} shares no episode variant with {vs} (same suites, tasks, seed and perturbations?)")
    return layout


# -- Commands --


def table(
    runs: RunsArgument,
    by: Annotated[
        Literal["suite", "group", "category", "level", "task", "change"],
        typer.Option(
            help="Columns of suites (Table 2), perturbation groups (Table 3; 'category' for LIBERO-plus variants, "
            "the same columns), levels, or bins of the measured change of what the policy saw (pixel MAE to the "
            "unperturbed first frame; a row per group and source); or a row per task."
        ),
    ] = "suite",
    fmt: Annotated[Literal["md", "latex", "csv"], typer.Option("--format", help="Output format.")] = "md",
    ci: Annotated[bool, typer.Option("--ci", help="Add Wilson 95% intervals.")] = False,
    vs: VsOption = None,
    mean: Annotated[bool, typer.Option("--mean", help="Add the unweighted mean of the columns.")] = False,
    suite: SuiteFilterOption = None,
    group: GroupFilterOption = None,
    base: Annotated[
        list[Path] | None,
        typer.Option(
            help="Runs of the base suites (e.g. libero_object --episodes 1): official variants paired with their "
            "base task's episode, per category (outcomes changed, McNemar)."
        ),
    ] = None,
) -> None:
    """Print the success table of one or more run folders (also partial runs), in percent with n per cell.

    The Total column is pooled over episodes, not the mean of the columns (ask for that with --mean).
    Error episodes are counted apart, never as failures.
    """
    from tlcbench.reports.coverage import coverage_line
    from tlcbench.reports.render import render_layout

    _, records = _load(runs, suite, group)
    typer.echo(render_layout(_layout(records, by, vs, mean), fmt, ci=ci), nl=False)
    if (coverage := coverage_line(records)) is not None:
        typer.echo(coverage, err=fmt == "csv")  # a CSV stays a table
    if base:
        from tlcbench.reports.base_pairs import base_pairs, render_base_pairs

        if coverage is None:
            raise UsageError(
                "--base pairs official variants (libero_plus_* runs) with their base task; these runs have none"
            )
        _, base_records = _load(base, None, None)
        typer.echo(render_base_pairs(base_pairs(records, base_records)), nl=False)


def plot(
    runs: RunsArgument,
    out: Annotated[Path, typer.Option(help="Folder for the figures (PNG and SVG).", show_default=False)],
    suite: SuiteFilterOption = None,
) -> None:
    """Write the figures: success per suite and per perturbation group as bars, success against severity."""
    from tlcbench.reports.plots import save_figure

    _, records = _load(runs, suite, None)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} is a file; the figures need a folder")
    shown = [by for by in _layouts_for(records) if by not in ("task", "change")]  # the change figure needs no layout
    figures = _figures(records, {by: _layout(records, by) for by in shown})
    try:
        for name, figure in figures.items():
            for path in save_figure(figure, out / name):
                typer.echo(str(path))
    except OSError as exc:
        raise UsageError(f"cannot write the figures to {out}: {exc}") from exc


def _layouts_for(records: list[dict[str, Any]]) -> list[LayoutBy]:
    """The layouts the records make: by group and level only with perturbed episodes, by change only with
    records that measured it."""
    from tlcbench.reports.change import change_size
    from tlcbench.reports.layouts import UNPERTURBED

    perturbed = any((r.get("perturbation") or {}).get("group") != UNPERTURBED for r in records)
    if not perturbed:
        return ["suite", "task"]
    measured = any(change_size(r) is not None for r in records)  # a policy that reads no camera measures none
    return ["suite", "group", "level", *(["change"] if measured else []), "task"]


def _figures(records: list[dict[str, Any]], layouts: dict[LayoutBy, Layout]) -> dict[str, Any]:
    """The figures, by file stem, of the layouts given (a by-level one gains the unperturbed level 0)."""
    from tlcbench.reports.change import change_summary
    from tlcbench.reports.plots import change_figure, severity_figure, success_bars_figure, unperturbed_baseline

    figures = {"suites": success_bars_figure(layouts["suite"])}
    if "group" in layouts:
        figures["groups"] = success_bars_figure(layouts["group"])
    if "level" in layouts:
        figures["severity"] = severity_figure(layouts["level"], unperturbed_baseline(records))
    if rows := change_summary(records):
        figures["change"] = change_figure(rows)
    return figures


def report(
    runs: RunsArgument,
    out: Annotated[Path, typer.Option(help="The HTML file to write.")] = Path("report.html"),
    vs: VsOption = None,
    suite: SuiteFilterOption = None,
    title: Annotated[str, typer.Option(help="The page's title.")] = "tlcbench report",
) -> None:
    """Write one self-contained HTML page (tables, figures, episodes, frames, video links), readable offline."""
    from tlcbench.reports.html import ReportInputs, write_report

    loaded, records = _load(runs, suite, None)
    if out.is_dir():
        raise UsageError(f"--out {out} is a folder; give the HTML file to write, e.g. {out / 'report.html'}")
    layouts = {by: _layout(records, by, vs) for by in _layouts_for(records)}
    figures = _figures(records, layouts)
    inputs = ReportInputs(title=title, runs=loaded, records=records, layouts=layouts, figures=figures)
    try:
        write_report(inputs, out)
    except OSError as exc:
        raise UsageError(f"cannot write {out}: {exc}") from exc
    typer.echo(f"report: {out}")


# -- maps --

MapsPolicyOption = Annotated[
    list[str],
    typer.Option(
        "--policy", help="A TLC-DiT policy (tlc_dit or an ablation): once, or once per --checkpoint in order."
    ),
]
MapsCheckpointOption = Annotated[
    list[str], typer.Option("--checkpoint", help="A LeRobot pretrained_model folder or hub id; a row each.")
]


def _tlc_dit_family() -> list[str]:
    """The registered policies that keep local feature maps: TLC-DiT and its ablations (plugins included)."""
    from tlcbench.bench.engine.registry import POLICIES
    from tlcbench.policies.lerobot_adapter import TLCDiTAdapter

    family = []
    for name in POLICIES.names():
        try:
            entry = POLICIES.get(name)
        except Exception:  # a broken plugin is no TLC-DiT; it is reported when named
            continue
        if isinstance(entry, type) and issubclass(entry, TLCDiTAdapter):
            family.append(name)
    return family


def _maps_policies(policies: list[str], checkpoints: list[str], labels: list[str]) -> list[str]:
    """The policy name of each checkpoint; exits on a count mismatch or a policy that keeps no local maps."""
    from tlcbench.bench.engine.registry import POLICIES, PluginLoadError, UnknownNameError

    if len(policies) not in (1, len(checkpoints)):
        raise UsageError(f"give --policy once, or once per --checkpoint ({len(checkpoints)}), got {len(policies)}")
    if labels and len(labels) != len(checkpoints):
        raise UsageError(f"give --label once per --checkpoint ({len(checkpoints)}), got {len(labels)}")
    family = _tlc_dit_family()
    for name in policies:
        try:
            POLICIES.check(name)
        except (UnknownNameError, PluginLoadError) as exc:
            raise UsageError(str(exc)) from exc
        if name not in family:
            raise UsageError(
                f"policy '{name}' keeps no local feature maps; maps takes a TLC-DiT policy: {', '.join(family)}"
            )
    return policies * len(checkpoints) if len(policies) == 1 else policies


def _maps_output(out: Path, seed: int, init_state: int) -> None:
    from tlcbench.bench.engine.store import check_writable
    from tlcbench.bench.suites.libero import N_INIT_STATES

    if out.suffix.lower() != ".png" or out.is_dir():
        raise UsageError(f"--out must be a .png file, got {out}")
    try:
        check_writable(out.parent)
    except OSError as exc:
        raise UsageError(str(exc)) from exc
    if seed < 0:
        raise UsageError(f"--seed must be non-negative, got {seed}")
    if not 0 <= init_state < N_INIT_STATES:
        raise UsageError(f"--init-state must be in 0..{N_INIT_STATES - 1}, got {init_state}")


def _load_tlc_dit(names: list[str], checkpoints: list[str]) -> list[Any]:
    """The adapters, one per checkpoint; exits with one line (closing those loaded) if one cannot be loaded."""
    from tlcbench.bench.engine.registry import build_policy

    adapters: list[Any] = []
    for name, path in zip(names, checkpoints, strict=True):
        message = None
        try:
            adapters.append(build_policy(name, path))
        except ValueError as exc:  # CheckpointError among them: wrong type or ablation, missing folder
            message = str(exc)
            if "use --policy" in message and len(checkpoints) > 1:
                message += " (give --policy once per --checkpoint, in the same order)"
        except Exception as exc:  # a checkpoint that cannot be loaded says so in one line, not a traceback
            message = f"cannot load checkpoint {path} as '{name}': {type(exc).__name__}: {exc}"
        if message is not None:
            for adapter in adapters:
                adapter.close()
            raise UsageError(message)
    return adapters


def _row_labels(adapters: list[Any]) -> list[str]:
    """Policy names, with the checkpoint (or config digest) where two rows share one: as in the tables."""
    from tlcbench.reports.layouts import policy_identity, policy_labels

    records = [{"policy": vars(adapter.identity)} for adapter in adapters]
    labels = policy_labels(records)
    return [labels[policy_identity(record)] for record in records]


def maps(
    policy: MapsPolicyOption,
    checkpoint: MapsCheckpointOption,
    suite: SuiteOption,
    task: Annotated[int, typer.Option(help="Task id within the suite (its first part).", show_default=False)],
    out: Annotated[Path, typer.Option(help="The PNG to write.", show_default=False)],
    perturb: PerturbOption = "none",
    levels: LevelsOption = "3",
    init_state: InitStateOption = 0,
    seed: SeedOption = 0,
    label: Annotated[
        list[str] | None, typer.Option("--label", help="A row label per --checkpoint (default: the policy name).")
    ] = None,
) -> None:
    """Draw TLC-DiT's local feature maps on a task's first frame: per camera the RGB input, overlay and map.

    A row per checkpoint (e.g. the full model and its ablations), a column per condition: unperturbed, then each
    perturbation at each level. A map is the L2 norm of M over its channels, normalised per panel (blue low, red
    high); images are shown as the policy sees them.
    """
    import numpy as np

    from tlcbench.bench.cli.gallery import resolve_task
    from tlcbench.bench.engine.perturbing import parse_levels, resolve_selection
    from tlcbench.bench.engine.registry import PluginLoadError, UnknownNameError
    from tlcbench.bench.tools.maps import conditions_of, policy_views, render_conditions
    from tlcbench.reports.feature_maps import MapCell, MapRow, feature_maps_figure

    _maps_output(out, seed, init_state)
    try:
        conditions = conditions_of(resolve_selection(perturb), parse_levels(levels))
    except (UnknownNameError, PluginLoadError, ValueError) as exc:
        raise UsageError(str(exc)) from exc
    names = _maps_policies(policy, checkpoint, label or [])
    suite_entry, part, task_info = resolve_task(suite, task)
    adapters = _load_tlc_dit(names, checkpoint)
    try:
        sizes = sorted({int(adapter.image_shape[-1]) for adapter in adapters})
        frames = {
            size: render_conditions(suite_entry, part, task, conditions, size, seed, init_state) for size in sizes
        }
        rows = []
        for adapter, row_label in zip(adapters, label or _row_labels(adapters), strict=True):
            cells = [
                MapCell(condition.label, policy_views(adapter, obs, text, np.random.SeedSequence(seed), task_info))
                for condition, (obs, text) in zip(conditions, frames[int(adapter.image_shape[-1])], strict=True)
            ]
            rows.append(MapRow(row_label, cells))
    finally:
        for adapter in adapters:
            adapter.close()
    figure = feature_maps_figure(rows, title=f"{part} task {task}: {task_info.instruction}")
    try:
        figure.savefig(out, dpi=120)
    except OSError as exc:
        raise UsageError(f"cannot write {out}: {exc}") from exc
    typer.echo(f"maps: {out} ({len(rows)} checkpoint(s) x {len(conditions)} condition(s))")


def register(app: typer.Typer) -> None:
    """Add the report commands to the `tlcbench` app."""
    app.command(no_args_is_help=True, rich_help_panel="Reports")(table)
    app.command(no_args_is_help=True, rich_help_panel="Reports")(plot)
    app.command(no_args_is_help=True, rich_help_panel="Reports")(report)
    app.command(no_args_is_help=True, rich_help_panel="Reports")(maps)
