"""The paper's table layouts as data: one row per policy (and group or task), columns of suites, groups or levels.

A layout is a pure function of the episode records (``reports.records``)::

    layout = success_layout(records, by="group", reference="multitask_dit")
    print(render_layout(layout, "md", ci=True))      # reports.render

- ``by="suite"`` (the paper's Table 2): Object, Spatial, Goal, Long-10 (any other suite gets its own column).
- ``by="group"`` (Table 3): Camera, Robot, Language, Light, Background, Noise, Layout; a plugin's group or a composed
  one ("camera+light") gets its own column when present. Unperturbed episodes are in no column.
- ``by="level"``: a row per policy and group, a column per severity level 1..5.
- ``by="task"``: a row per policy and task, one column.
- ``by="change"``: a row per policy, group and source (our graded levels, or an official benchmark's variants), a
  column per bin of the measured change of what the policy saw (``reports.change``: the largest per-camera mean
  absolute pixel difference to the paired unperturbed episode's first frame); episodes without one are left out.

The "Total (pooled)" column counts every episode of the row, so with unequal cells it is not the mean of the
columns; the mean of the columns is a separate, optional column. Episodes with status "error" have no outcome:
they are counted apart in each cell and never as failures. With a reference policy, every cell also carries the
paired change against it on the variants both policies ran (``reports.stats.PairedChange``).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import PurePath
from typing import Any, Literal

from tlcbench.bench.core.errors import UsageError
from tlcbench.bench.core.record import Tally, has_outcome
from tlcbench.bench.core.vocab import LEVELS
from tlcbench.reports.change import change_bin, change_bins, change_size, change_source
from tlcbench.reports.stats import PairedChange, paired_change, wilson_interval

__all__ = [
    "BY_CHOICES",
    "GROUP_COLUMNS",
    "MEAN",
    "POOLED",
    "PRO_GROUP_COLUMNS",
    "SUITE_COLUMNS",
    "UNPERTURBED",
    "Cell",
    "Layout",
    "LayoutBy",
    "LayoutError",
    "Row",
    "policy_identity",
    "policy_labels",
    "success_layout",
]

LayoutBy = Literal["suite", "group", "category", "level", "task", "change"]
# "category" is "group" under LIBERO-plus's name for it (official variants carry their category as the group).
BY_CHOICES: tuple[LayoutBy, ...] = ("suite", "group", "category", "level", "task", "change")
POOLED = "Total (pooled)"
MEAN = "Mean (columns)"
UNPERTURBED = "none"  # the perturbation group of an unperturbed episode
# Column labels in the paper's order; other suites and groups follow, sorted, when present.
SUITE_COLUMNS = {"libero_object": "Object", "libero_spatial": "Spatial", "libero_goal": "Goal", "libero_10": "Long-10"}
GROUP_COLUMNS = {
    "camera": "Camera",
    "robot": "Robot",
    "language": "Language",
    "light": "Light",
    "background": "Background",
    "noise": "Noise",
    "layout": "Layout",
}

# LIBERO-PRO's categories (its records carry them as the group): their own table, in LIBERO-PRO's order.
PRO_GROUP_COLUMNS = {"object": "Object", "position": "Position", "language": "Language", "task": "Task"}


class LayoutError(UsageError):
    """The records cannot make the layout asked for; the message says why and what would work."""


@dataclass(frozen=True)
class Cell:
    """The episodes of one table cell."""

    n: int  # episodes with status "ok": the denominator
    successes: int  # of those n, how many succeeded
    errors: int  # episodes without an outcome (status "error"); not in n

    @property
    def rate(self) -> float | None:
        """successes / n in [0, 1]; None without episodes."""
        return self.successes / self.n if self.n else None

    @property
    def ran(self) -> bool:
        """Whether any episode fell in the cell (an outcome or an error), e.g. a level the run asked for."""
        return bool(self.n or self.errors)

    def interval(self, confidence: float = 0.95) -> tuple[float, float] | None:
        """The Wilson interval of the rate; None without episodes."""
        return wilson_interval(self.successes, self.n, confidence) if self.n else None


@dataclass(frozen=True)
class Row:
    """One policy's line of a layout (in ``by="level"``/``"task"`` one policy has a row per group/task)."""

    policy: str  # the policy's label (see policy_labels)
    keys: tuple[str, ...]  # values for Layout.key_names: () or (group,) or (suite, task id, task name)
    cells: tuple[Cell, ...]  # one per Layout.columns
    mean: float | None = None  # mean of the data columns' rates (only with Layout.with_mean)
    changes: tuple[PairedChange, ...] | None = None  # per column, against Layout.reference; None on its own row

    @property
    def errors(self) -> int:
        """Error episodes of the row (each episode counted once, also when a pooled column repeats it)."""
        return self.cells[-1].errors if self.cells else 0


@dataclass(frozen=True)
class Layout:
    """A success table: rows of policies, columns of suites, groups or levels."""

    by: LayoutBy
    key_names: tuple[str, ...]  # headers of the columns that name a row besides the policy
    columns: tuple[str, ...]  # value columns; with ``pooled`` the last one is POOLED
    rows: tuple[Row, ...]
    pooled: bool  # whether the last column pools the row's episodes
    with_mean: bool = False  # whether rows carry the mean of the data columns
    reference: str | None = None  # the policy the changes are measured against
    policies: tuple[str, ...] = field(default=())  # all policy labels, in order of first appearance

    @property
    def data_columns(self) -> tuple[str, ...]:
        """The columns a mean of columns averages over (all but the pooled one)."""
        return self.columns[:-1] if self.pooled else self.columns

    def best(self) -> set[tuple[int, int]]:
        """(row index, column index) of the best rate per column among rows sharing their keys.

        Column index ``len(columns)`` is the mean column. Rates tie when they print the same (two decimals), and
        nothing is marked in a column of a block where fewer than two rows have a rate to compare.
        """
        blocks: dict[tuple[str, ...], list[int]] = {}
        for index, row in enumerate(self.rows):
            blocks.setdefault(row.keys, []).append(index)
        marked: set[tuple[int, int]] = set()
        for indices in blocks.values():
            for column in range(len(self.columns) + self.with_mean):
                values = {i: _column_rate(self.rows[i], column) for i in indices}
                shown = {i: round(100 * v, 2) for i, v in values.items() if v is not None}
                if len(shown) >= 2:
                    top = max(shown.values())
                    marked.update((i, column) for i, v in shown.items() if v == top)
        return marked


def _column_rate(row: Row, column: int) -> float | None:
    return row.mean if column == len(row.cells) else row.cells[column].rate


# -- Reading records --


def _field(record: Mapping[str, Any], *path: str) -> Any:
    value: Any = record
    for name in path:
        if not isinstance(value, Mapping) or name not in value:
            where = f"record {record.get('key', '?')}"
            raise LayoutError(f"{where} has no field '{'.'.join(path)}' (not a tlcbench episode record?)")
        value = value[name]
    return value


def policy_identity(record: Mapping[str, Any]) -> tuple[str, str, str]:
    """(name, checkpoint, config digest) of the record's policy: what tells two policies apart."""
    policy = _field(record, "policy")
    if isinstance(policy, Mapping):
        return str(_field(record, "policy", "name")), str(policy.get("checkpoint")), str(policy.get("config_digest"))
    return str(policy), "None", "None"


def policy_labels(records: Iterable[Mapping[str, Any]]) -> dict[tuple[str, str, str], str]:
    """A label per policy identity (name, checkpoint, config digest), in order of first appearance.

    The label is the policy name; identities sharing a name (ablation checkpoints of one policy) get the
    checkpoint's last path part, or the config digest, in brackets.
    """
    identities = list(dict.fromkeys(policy_identity(r) for r in records))
    labels: dict[tuple[str, str, str], str] = {}
    for identity in identities:
        name, checkpoint, digest = identity
        same_name = [i for i in identities if i[0] == name]
        if len(same_name) == 1:
            labels[identity] = name
            continue
        checkpoints = {PurePath(i[1]).name for i in same_name}
        suffix = PurePath(checkpoint).name if len(checkpoints) == len(same_name) else digest[:8]
        label = f"{name} [{suffix}]"
        # A last resort keeps labels unique when neither checkpoint nor digest tells the identities apart.
        labels[identity] = label if label not in labels.values() else f"{label} #{same_name.index(identity) + 1}"
    return labels


def _suite_column(suite: str) -> str:
    return SUITE_COLUMNS.get(suite, suite)


def _group_column(group: str) -> str:
    return GROUP_COLUMNS.get(group, "+".join(part.capitalize() for part in group.split("+")))


def _ordered(present: Iterable[str], known: Sequence[str]) -> list[str]:
    """The known labels in their order, then the others present, sorted."""
    present = set(present)
    return [*known, *sorted(present - set(known))]


@dataclass
class _Bucket(Tally):
    """A cell's tally, plus its outcome per episode variant (for paired comparisons)."""

    outcomes: dict[str, bool] = field(default_factory=dict)  # variant -> success, "ok" episodes only

    def add(self, record: Mapping[str, Any]) -> None:
        _field(record, "status")  # a record without the documented status is malformed, not an error
        if has_outcome(record):
            _field(record, "success")
        super().add(record)
        variant = record.get("variant")
        if has_outcome(record) and isinstance(variant, str):
            self.outcomes.setdefault(variant, bool(record["success"]))

    def cell(self) -> Cell:
        return Cell(self.n, self.successes, self.errors)


def _place(record: Mapping[str, Any], by: LayoutBy) -> tuple[tuple[str, ...], str] | None:
    """(row keys, column) of a record in the layout, or None for a record the layout leaves out."""
    if by == "suite":
        return (), _suite_column(str(_field(record, "suite")))
    if by == "task":
        task = (str(_field(record, "suite")), str(_field(record, "task_id")), str(record.get("task_name") or ""))
        return task, "Success"
    group = str(_field(record, "perturbation", "group"))
    if group == UNPERTURBED:
        return None
    if by == "group":
        return (), _group_column(group)
    if by == "change":
        size = change_size(record)
        return None if size is None else ((_group_column(group), change_source(record)), change_bin(size))
    return (_group_column(group),), f"Level {int(_field(record, 'perturbation', 'level'))}"


def _checked_place(record: Mapping[str, Any], by: LayoutBy) -> tuple[tuple[str, ...], str] | None:
    try:
        return _place(record, by)
    except (TypeError, ValueError) as exc:
        if isinstance(exc, LayoutError):
            raise
        raise LayoutError(f"record {record.get('key', '?')} has a malformed field ({exc})") from exc


def _check_same_suites(records: Sequence[Mapping[str, Any]], labels: Mapping[tuple[str, str, str], str]) -> None:
    """Pooling over suites compares policies only when every policy ran the same suites."""
    suites: dict[str, set[str]] = {}
    for record in records:
        suites.setdefault(labels[policy_identity(record)], set()).add(str(_field(record, "suite")))
    if len({frozenset(s) for s in suites.values()}) > 1:
        detail = "; ".join(f"{policy}: {', '.join(sorted(s))}" for policy, s in suites.items())
        common = sorted(set.union(*suites.values()))
        raise LayoutError(
            f"the policies ran different suites ({detail}), so their pooled columns are not comparable; "
            f"restrict the table to one suite (choices: {', '.join(common)})"
        )


# -- Building --


def success_layout(
    records: Iterable[Mapping[str, Any]],
    by: LayoutBy,
    *,
    reference: str | None = None,
    with_mean: bool = False,
) -> Layout:
    """The success table ``by`` suite, perturbation group, severity level or task.

    ``reference`` (a policy label) adds, per cell, the paired change against that policy. ``with_mean`` adds the
    unweighted mean of the data columns that have episodes. Raises ``LayoutError`` when the records cannot make
    the layout: unknown ``by`` or reference, no perturbed episode for a group or level layout, policies that ran
    different suites where the layout pools over suites, records without the documented fields.
    """
    if by not in BY_CHOICES:
        raise LayoutError(f"unknown layout '{by}'; valid: {', '.join(BY_CHOICES)}")
    by = "group" if by == "category" else by
    records = list(records)
    if not records:
        raise LayoutError("no episode records to tabulate")
    labels = policy_labels(records)
    placed = [(record, _checked_place(record, by)) for record in records]
    kept = [(record, where) for record, where in placed if where is not None]
    if not kept and by == "change":
        raise LayoutError(
            "no perturbed episode in the records carries a measured change of a camera image (`change`: recorded "
            "by tlcbench run since the change measure was added, for policies that read a camera); a run from "
            "before it gets one when its perturbed episodes are run again in a new folder"
        )
    if not kept:
        raise LayoutError(
            f"no perturbed episode in the records (all have perturbation group '{UNPERTURBED}'): a by-{by} "
            "table needs a perturbed run; these records make a table by suite or by task"
        )
    if by in ("group", "level"):
        _check_same_suites([record for record, _ in kept], labels)
    policies = tuple(dict.fromkeys(labels.values()))
    if reference is not None and reference not in policies:
        raise LayoutError(f"unknown --vs policy '{reference}'; valid: {', '.join(policies)}")
    if with_mean and by == "task":
        raise LayoutError("a mean of columns needs several columns; valid with --by suite, group or level")

    buckets: dict[tuple[str, tuple[str, ...], str], _Bucket] = {}
    for record, (keys, column) in kept:
        policy = labels[policy_identity(record)]
        buckets.setdefault((policy, keys, column), _Bucket()).add(record)
        if by != "task":
            buckets.setdefault((policy, keys, POOLED), _Bucket()).add(record)
    pro_only = all((record.get("official") or {}).get("benchmark") == "libero_pro" for record, _ in kept)
    columns = _columns(by, {column for _, (_, column) in kept}, PRO_GROUP_COLUMNS if pro_only else GROUP_COLUMNS)
    all_columns = (*columns, POOLED) if by != "task" else tuple(columns)

    rows = []
    for policy, keys in _row_order(by, policies, {(policy, keys) for policy, keys, _ in buckets}):
        cells = tuple(buckets.get((policy, keys, c), _Bucket()).cell() for c in all_columns)
        rates = [cell.rate for cell in cells[: len(columns)] if cell.rate is not None]
        mean = sum(rates) / len(rates) if with_mean and rates else None
        changes = None
        if reference is not None and policy != reference:
            changes = tuple(_change(buckets, policy, reference, keys, c) for c in all_columns)
        rows.append(Row(policy, keys, cells, mean, changes))
    names = {"level": ("Group",), "change": ("Group", "Source"), "task": ("Suite", "Task", "Task name")}
    key_names = names.get(by, ())
    return Layout(by, key_names, all_columns, tuple(rows), by != "task", with_mean, reference, policies)


def _columns(by: LayoutBy, present: set[str], groups: Mapping[str, str]) -> list[str]:
    if by == "suite":
        return _ordered(present, list(SUITE_COLUMNS.values()))
    if by == "group":
        return _ordered(present, list(groups.values()))
    if by == "level":
        levels = sorted({*LEVELS, *(int(c.removeprefix("Level ")) for c in present)})
        return [f"Level {level}" for level in levels]
    if by == "change":  # the bins from the smallest to the largest present
        bins = change_bins()
        used = [bins.index(c) for c in present]
        return bins[min(used) : max(used) + 1]
    return ["Success"]


def _row_order(
    by: LayoutBy, policies: Sequence[str], rows: set[tuple[str, tuple[str, ...]]]
) -> list[tuple[str, tuple[str, ...]]]:
    """(policy, keys) of the rows in table order: a block of policies per group, a block of tasks per policy."""
    rank = {policy: i for i, policy in enumerate(policies)}
    if by in ("level", "change"):  # groups in the paper's column order, the policies of a group side by side
        groups = {label: i for i, label in enumerate(GROUP_COLUMNS.values())}
        return sorted(rows, key=lambda r: (groups.get(r[1][0], len(groups)), r[1], rank[r[0]]))
    if by == "task":
        return sorted(rows, key=lambda r: (rank[r[0]], r[1][0], int(r[1][1]) if r[1][1].isdigit() else -1, r[1]))
    return sorted(rows, key=lambda r: rank[r[0]])


def _change(
    buckets: Mapping[tuple[str, tuple[str, ...], str], _Bucket],
    policy: str,
    reference: str,
    keys: tuple[str, ...],
    column: str,
) -> PairedChange:
    ours = buckets.get((policy, keys, column))
    theirs = buckets.get((reference, keys, column))
    if ours is None or theirs is None:
        return paired_change([])
    return paired_change((success, theirs.outcomes[v]) for v, success in ours.outcomes.items() if v in theirs.outcomes)
