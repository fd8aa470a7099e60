"""`tlcbench list suites|policies|perturbations`: what the registries hold, plugins included."""

from __future__ import annotations

from typing import Annotated

import typer

from tlcbench.bench.core.errors import UsageError

__all__ = ["register"]

LIST_KINDS = ["suites", "policies", "perturbations", "variants"]


def _first_line(text: str | None) -> str:
    lines = (text or "").strip().splitlines()
    return lines[0] if lines else ""


def list_(
    kind: Annotated[str, typer.Argument(help="suites, policies, perturbations or variants", show_default=False)],
    suite: Annotated[
        str | None, typer.Option(help="variants: the libero_plus_* suite whose official variants to list.")
    ] = None,
    category: Annotated[str | None, typer.Option(help="variants: only these categories, e.g. camera,robot.")] = None,
) -> None:
    """List the registered suites, policies or perturbations with a one-line description, or a suite's variants."""
    import inspect

    from tlcbench.bench.engine.registry import POLICIES, SUITES, UnknownNameError

    if kind not in LIST_KINDS:
        raise UsageError(str(UnknownNameError("kind", kind, LIST_KINDS)))
    if kind == "variants":
        _list_variants(suite, category)
        return
    if kind == "perturbations":
        _list_perturbations()
        return
    else:
        registry = SUITES if kind == "suites" else POLICIES
        rows = []
        for name in registry.names():
            try:
                obj = registry.get(name)
            except Exception as exc:  # one broken plugin must not hide the others
                rows.append((name, f"(cannot be loaded: {exc})"))
                continue
            description = getattr(obj, "description", None) if kind == "suites" else None
            rows.append((name, description or _first_line(inspect.getdoc(obj))))
    width = max(len(name) for name, _ in rows)
    for name, description in rows:
        typer.echo(f"{name:<{width}}  {description}")


def _list_perturbations() -> None:
    from tlcbench.bench.engine.perturbing import group_members
    from tlcbench.bench.engine.registry import PERTURBATIONS

    try:
        members = group_members()
    except Exception as exc:  # a plugin that fails to import names itself
        raise UsageError(str(exc)) from exc
    rows = [("group", "name", "levels", "description")]
    for group, names in members.items():
        for name in names:
            cls = PERTURBATIONS.get(name)
            low, high = min(cls.levels), max(cls.levels)
            levels = str(low) if low == high else f"{low}-{high}"
            rows.append((group, name, levels, cls.description or _first_line(cls.__doc__)))
    widths = [max(len(r[i]) for r in rows) for i in range(3)]
    for row in rows:
        typer.echo("  ".join(f"{v:<{w}}" for v, w in zip(row, widths, strict=False)) + "  " + row[3])


def _list_variants(suite_name: str | None, category: str | None) -> None:
    """Index, name, category, parameters and whether it runs here, for each official variant of a suite."""
    import json

    from tlcbench.bench.engine.registry import SUITES, UnknownNameError
    from tlcbench.bench.suites.libero_plus import LiberoPlusSuite
    from tlcbench.bench.suites.libero_plus_plan import ASSETS_REASON
    from tlcbench.bench.suites.libero_plus_variants import CATEGORIES, LiberoPlusDataError
    from tlcbench.bench.suites.protocol import check_categories

    official = [n for n in SUITES.names() if isinstance(SUITES.get(n), LiberoPlusSuite)]
    if suite_name is None:
        raise UsageError(f"`list variants` needs --suite, one of: {', '.join(official)}")
    if suite_name not in official:
        raise UsageError(str(UnknownNameError("official-variant suite", suite_name, official)))
    try:
        categories = check_categories(category, CATEGORIES) if category is not None else None
        suite = SUITES.get(suite_name)
        rows = [("suite", "index", "name", "category", "parameters", "runs here")]
        for part in suite.parts:
            for v in suite.variants(part):
                if categories is None or v.category in categories:
                    runs = "no: needs assets" if v.needs_assets else "yes"
                    rows.append((part, str(v.index), v.name, v.category, json.dumps(v.params), runs))
    except (UnknownNameError, ValueError, LiberoPlusDataError) as exc:
        raise UsageError(str(exc)) from exc
    for row in rows:
        typer.echo("\t".join(row))
    runnable = sum(r[5] == "yes" for r in rows[1:])
    typer.echo(f"{len(rows) - 1:,} variants, {runnable:,} run here; the others: {ASSETS_REASON}", err=True)


def register(app: typer.Typer) -> None:
    app.command("list")(list_)
