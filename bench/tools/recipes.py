"""Reproduction recipes: the TOML files `tlcbench reproduce` reads, parsed and checked before anything starts.

A recipe names the training data, the policies and seeds, the training settings (LeRobot config fields, passed to
`lerobot-train` as `--policy.<field>=<value>`) and the evaluation of the paper's Table 2 (LIBERO suites) and Table 3
(perturbation groups: the official LIBERO-plus variants or our own grid). Three ship with the project
(`bench/tools/recipes/`): `paper` and `smoke`; any other path is read as a file::

    recipe = load_recipe("smoke")
    recipe.policies, recipe.seeds  # ('multi_task_dit', 'tlc_dit'), (1, 2, 3)

Every mistake (an unknown section or field, a policy that cannot be trained, a LeRobot config field that does not
exist, a dataset folder that is not there, a suite or group that is not registered) raises `RecipeError` with one
line that names the file, the field and the valid choices.

One concern in one module: the recipe files' schema, read with an error that names the file, table and field.
"""

from __future__ import annotations

import difflib
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tlcbench.bench.core.errors import UsageError

__all__ = [
    "RECIPES",
    "TRAINABLE",
    "DatasetSpec",
    "EvalSpec",
    "OfficialSpec",
    "Recipe",
    "RecipeError",
    "RecordSpec",
    "Table3Spec",
    "TrainSpec",
    "load_recipe",
    "official_variants_of",
    "recipe_path",
]

RECIPE_DIR = Path(__file__).with_name("recipes")
RECIPES = ("paper", "smoke", "quick")  # shipped with the project
# Registry names that `lerobot-train` can train, with the LeRobot type each one trains as.
TRAINABLE = {
    "multi_task_dit": "multi_task_dit",
    "tlc_dit": "tlc_dit",
    "tlc_dit_no_coordconv": "tlc_dit",
    "tlc_dit_no_adapter": "tlc_dit",
    "tlc_dit_no_film_no_cnn": "tlc_dit",
    "tlc_dit_no_film": "tlc_dit",
    "tlc_dit_no_film_no_coord": "tlc_dit",
    "smolvla": "smolvla",
    "act": "act",
}
MULTI_TASK_DIT_FAMILY = ("multi_task_dit", "tlc_dit")  # the LeRobot types that take Table I's settings and encoders
TRAIN_RESUME = ("checkpoint", "restart")


class RecipeError(UsageError):
    """A recipe that cannot run; the message is one line naming the file, the field and what would be valid."""


@dataclass(frozen=True)
class RecordSpec:
    """A dataset that the recipe records itself with `tlcbench record` (the scripted expert by default)."""

    suite: str
    tasks: str
    episodes: int
    max_steps: int | None
    image_size: int
    policy: str = "scripted"


@dataclass(frozen=True)
class DatasetSpec:
    """The training data: a hub repo id, a local LeRobotDataset folder, or one recorded here."""

    repo_id: str
    root: Path | None = None  # a local folder (None: the hub, or the recipe's own recording)
    record: RecordSpec | None = None


@dataclass(frozen=True)
class TrainSpec:
    """`lerobot-train` settings shared by every (policy, seed) stage."""

    steps: int
    batch_size: int
    save_freq: int
    log_freq: int
    num_workers: int
    device: str
    resume: str  # after a kill: "checkpoint" (LeRobot's --resume from the last checkpoint) or "restart"
    policy: dict[str, Any]  # --policy.<field> for every policy but SmolVLA (the paper: Table I, Multitask DiT's)
    # More --policy.<field> values per LeRobot type (tlc_dit: the model and its ablations), then per policy name.
    overrides: dict[str, dict[str, Any]]
    flags: dict[str, Any]  # any other lerobot-train flag, e.g. {"optimizer.lr" = 1e-4}


@dataclass(frozen=True)
class Table3Spec:
    """Table 3: the official LIBERO-plus variants (`suite` libero_plus*) or our grid (`perturb` on Table 2's suites)."""

    suite: str | None
    tasks: str | None
    episodes: int
    perturb: str | None
    levels: str


@dataclass(frozen=True)
class OfficialSpec:
    """LIBERO-plus's official variants of some base tasks, beside a Table 3 on our grid (one episode each)."""

    suite: str  # one part: libero_plus_object, _spatial, _goal or _10
    base_tasks: str  # task ids of the LIBERO suite it perturbs, e.g. "0,3"


@dataclass(frozen=True)
class EvalSpec:
    """`tlcbench run` settings of the evaluation stages."""

    episodes: int  # per task (Table 2) and per perturbation and level (grid)
    max_steps: int | None  # None: each suite's own step limit
    image_size: int | None  # rendered camera side; None: the protocol's
    workers: int
    seed: int
    table2_suites: tuple[str, ...]
    table2_tasks: str | None  # None: all tasks
    table3: Table3Spec | None
    official: OfficialSpec | None = None
    protocol: str | None = None  # bench.core.protocols: the protocol its numbers used; None: `tlcbench run`'s default


@dataclass(frozen=True)
class Recipe:
    """A whole reproduction: data, encoders, training per policy and seed, evaluation, tables."""

    name: str
    source: Path
    description: str
    policies: tuple[str, ...]
    seeds: tuple[int, ...]
    dataset: DatasetSpec
    tiny_encoders: bool  # build tiny random CLIP/DINOv2/SmolVLM locally (smoke) instead of the named ones
    encoders: dict[str, str]  # clip, dinov2, smolvlm: hub ids or folders (unused with tiny_encoders)
    train: TrainSpec
    evaluation: EvalSpec

    @property
    def local_only(self) -> bool:
        """Nothing is fetched from the hub (tiny encoders, local or recorded data): children get HF_HUB_OFFLINE=1."""
        return self.tiny_encoders and (self.dataset.record is not None or self.dataset.root is not None)


# -- Reading --


def recipe_path(name_or_path: str) -> Path:
    """The file of a shipped recipe (`paper`, `smoke`) or the path given; RecipeError if neither exists."""
    if name_or_path in RECIPES:
        return RECIPE_DIR / f"{name_or_path}.toml"
    path = Path(name_or_path).expanduser()
    if not path.is_file():
        raise RecipeError(f"no recipe '{name_or_path}': give a TOML file or one of {', '.join(RECIPES)}")
    return path


class _Table:
    """One TOML table being read: takes typed fields and, at the end, refuses the ones nobody asked for."""

    def __init__(self, source: Path, where: str, data: Any) -> None:
        if not isinstance(data, dict):
            raise RecipeError(f"{source.name}: [{where}] must be a table, got {type(data).__name__}")
        self.source, self.where, self.data = source, where, data
        self.seen: set[str] = set()

    def error(self, key: str, message: str) -> RecipeError:
        name = f"{self.where}.{key}" if self.where else key
        return RecipeError(f"{self.source.name}: {name}: {message}")

    def get(self, key: str, kind: type | tuple[type, ...], default: Any = ..., *, minimum: int | None = None) -> Any:
        self.seen.add(key)
        if key not in self.data:
            if default is ...:
                typo = difflib.get_close_matches(key, [k for k in self.data if isinstance(k, str)], n=1)
                if typo:  # a misspelt required field: name the misspelling, not just the absence
                    raise self.error(typo[0], f"unknown field (did you mean '{key}'?)")
                raise self.error(key, "missing (required)")
            return default
        value: Any = self.data[key]
        kinds = kind if isinstance(kind, tuple) else (kind,)
        if (isinstance(value, bool) and bool not in kinds) or not isinstance(value, kinds):
            expected = " or ".join(k.__name__ for k in kinds)
            raise self.error(key, f"must be {expected}, got {value!r}")
        if minimum is not None and self.data[key] < minimum:  # (isinstance narrowed `value` to object)
            raise self.error(key, f"must be at least {minimum}, got {value}")
        return value

    def table(self, key: str, default: Any = ...) -> _Table:
        where = f"{self.where}.{key}" if self.where else key
        return _Table(self.source, where, self.get(key, dict, default))

    def finish(self) -> None:
        unknown = sorted(set(self.data) - self.seen)
        if unknown:
            key = unknown[0]
            raise self.error(key, f"unknown field; valid: {', '.join(sorted(self.seen))}{_close(key, self.seen)}")


def _close(name: str, choices: set[str] | list[str]) -> str:
    match = difflib.get_close_matches(name, list(choices), n=1)
    return f" (did you mean '{match[0]}'?)" if match else ""


def _tasks(table: _Table, key: str) -> str | None:
    value = table.get(key, (str, int), "all")
    text = str(value).strip()
    return None if text == "all" else text


def _read_dataset(table: _Table) -> DatasetSpec:
    if "record" in table.data:
        record = table.table("record")
        spec = RecordSpec(
            suite=record.get("suite", str),
            tasks=str(record.get("tasks", (str, int))),
            episodes=record.get("episodes", int, minimum=1),
            max_steps=record.get("max_steps", int, None, minimum=1),
            image_size=record.get("image_size", int, 224, minimum=16),
            policy=record.get("policy", str, "scripted"),
        )
        record.finish()
        table.finish()
        return DatasetSpec(repo_id="local/dataset", record=spec)
    repo_id = table.get("repo_id", str)
    root = table.get("root", str, None)
    table.finish()
    if root is not None:
        folder = (table.source.parent / Path(root).expanduser()).resolve()
        if not (folder / "meta" / "info.json").is_file():
            raise table.error("root", f"{folder} is not a LeRobotDataset folder (no meta/info.json)")
        return DatasetSpec(repo_id=repo_id, root=folder)
    if repo_id.count("/") != 1:
        raise table.error("repo_id", f"'{repo_id}' is not a hub dataset id (owner/name)")
    return DatasetSpec(repo_id=repo_id)


def _config_fields(lerobot_type: str) -> set[str]:
    """The fields of the LeRobot config class that `lerobot-train --policy.type=<lerobot_type>` builds."""
    import dataclasses

    if lerobot_type == "smolvla":
        from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig as config
    elif lerobot_type == "act":
        from lerobot.policies.act.configuration_act import ACTConfig as config
    elif lerobot_type == "tlc_dit":
        from tlcbench.policies.tlc_dit import TLCDiTConfig as config
    else:
        from lerobot.policies.multi_task_dit.configuration_multi_task_dit import MultiTaskDiTConfig as config
    return {f.name for f in dataclasses.fields(config)}


def _check_policy_fields(table: _Table, values: dict[str, Any], lerobot_type: str) -> None:
    known = _config_fields(lerobot_type) | ({"path"} if lerobot_type == "smolvla" else set())
    for key in values:
        if key not in known:
            raise table.error(key, f"not a field of LeRobot's {lerobot_type} config{_close(key, known)}")


def _read_train(table: _Table, policies: tuple[str, ...]) -> TrainSpec:
    policy_table = table.table("policy", {})
    policy = dict(policy_table.data)
    for lerobot_type in {TRAINABLE[p] for p in policies} - {"smolvla"}:
        _check_policy_fields(policy_table, policy, lerobot_type)
    overrides_table = table.table("overrides", {})
    overrides = {}
    targets = {**{p: TRAINABLE[p] for p in policies}, **{TRAINABLE[p]: TRAINABLE[p] for p in policies}}
    for name in overrides_table.data:
        if name not in targets:
            raise overrides_table.error(name, f"not one of the recipe's policies or their types ({', '.join(targets)})")
        sub = overrides_table.table(name)
        _check_policy_fields(sub, sub.data, targets[name])
        overrides[name] = dict(sub.data)
    overrides_table.finish()
    resume = table.get("resume", str, "checkpoint")
    if resume not in TRAIN_RESUME:
        raise table.error("resume", f"'{resume}' is not a choice; valid: {', '.join(TRAIN_RESUME)}")
    spec = TrainSpec(
        steps=table.get("steps", int, minimum=1),
        batch_size=table.get("batch_size", int, minimum=1),
        save_freq=table.get("save_freq", int, minimum=1),
        log_freq=table.get("log_freq", int, 200, minimum=1),
        num_workers=table.get("num_workers", int, 4, minimum=0),
        device=table.get("device", str, "cuda"),
        resume=resume,
        policy=policy,
        overrides=overrides,
        flags=dict(table.table("flags", {}).data),
    )
    table.finish()
    return spec


def _read_table3(table: _Table) -> Table3Spec:
    spec = Table3Spec(
        suite=table.get("suite", str, None),
        tasks=_tasks(table, "tasks"),
        episodes=table.get("episodes", int, 1, minimum=1),
        perturb=table.get("perturb", str, None),
        levels=str(table.get("levels", (str, int), "1-5")),
    )
    table.finish()
    if (spec.suite is None) == (spec.perturb is None):
        raise table.error("suite", "give either suite (official LIBERO-plus variants) or perturb (our grid)")
    return spec


def _read_official(table: _Table) -> OfficialSpec:
    spec = OfficialSpec(suite=table.get("suite", str), base_tasks=str(table.get("base_tasks", (str, int))))
    table.finish()
    return spec


def _protocol(table: _Table) -> str | None:
    from tlcbench.bench.core.protocols import PROTOCOLS

    name: str | None = table.get("protocol", str, None)
    if name is not None and name not in PROTOCOLS:
        raise table.error("protocol", f"unknown protocol '{name}'; valid: {', '.join(PROTOCOLS)}")
    return name


def _read_eval(table: _Table) -> EvalSpec:
    table3 = _read_table3(table.table("table3")) if "table3" in table.data else None
    official = _read_official(table.table("official")) if "official" in table.data else None
    table.seen.update(("table3", "official"))
    spec = EvalSpec(
        episodes=table.get("episodes", int, minimum=1),
        max_steps=table.get("max_steps", int, None, minimum=1),
        image_size=table.get("image_size", int, None, minimum=16),
        protocol=_protocol(table),
        workers=table.get("workers", int, 1, minimum=1),
        seed=table.get("seed", int, 0, minimum=0),
        table2_suites=tuple(table.get("table2_suites", list)),
        table2_tasks=_tasks(table, "table2_tasks"),
        table3=table3,
        official=official,
    )
    table.finish()
    return spec


def _check_names(recipe: Recipe) -> None:
    """Suites, perturbations and the recording policy exist in the registries (plugins included)."""
    from tlcbench.bench.engine.registry import POLICIES, SUITES

    where = recipe.source.name
    suites = list(recipe.evaluation.table2_suites)
    if recipe.dataset.record is not None:
        suites.append(recipe.dataset.record.suite)
        if recipe.dataset.record.policy not in POLICIES.names():
            raise RecipeError(f"{where}: dataset.record.policy: unknown policy '{recipe.dataset.record.policy}'")
    table3 = recipe.evaluation.table3
    if table3 is not None and table3.suite is not None:
        suites.append(table3.suite)
    for suite in suites:
        if suite not in SUITES.names():
            raise RecipeError(f"{where}: unknown suite '{suite}'{_close(suite, SUITES.names())}")
    official = recipe.evaluation.official
    if official is not None:
        _check_official(where, official)
    if table3 is not None and table3.perturb is not None:
        from tlcbench.bench.engine.perturbing import parse_levels, resolve_selection

        try:
            resolve_selection(table3.perturb)
            parse_levels(table3.levels)
        except (LookupError, ValueError) as exc:  # UnknownNameError lists the valid names
            raise RecipeError(f"{where}: eval.table3: {exc}") from None


def official_variants_of(spec: OfficialSpec) -> tuple[int, ...]:
    """Indices, in the official list, of the variants of `spec.base_tasks` (RecipeError on a bad suite or id)."""
    from tlcbench.bench.engine.registry import SUITES
    from tlcbench.bench.suites.libero_tasks import suite_tasks

    parts = ", ".join(n for n in SUITES.names() if n.startswith("libero_plus_"))
    if not spec.suite.startswith("libero_plus_") or spec.suite not in SUITES.names():
        raise RecipeError(f"eval.official.suite: '{spec.suite}' is not one official-variant suite; valid: {parts}")
    suite = SUITES.get(spec.suite)
    (part,) = suite.parts
    tasks = suite_tasks(suite.base_part(part))
    try:
        ids = [int(part) for part in spec.base_tasks.split(",")]
    except ValueError:
        raise RecipeError(f"eval.official.base_tasks: task ids such as 0,3, got '{spec.base_tasks}'") from None
    if bad := [i for i in ids if not 0 <= i < len(tasks)]:
        raise RecipeError(
            f"eval.official.base_tasks: no task {bad[0]} in {suite.base_part(part)} (0..{len(tasks) - 1})"
        )
    names = {tasks[i].name for i in ids}
    return tuple(v.index for v in suite.variants(part) if v.base_task in names)


def _check_official(where: str, spec: OfficialSpec) -> None:
    try:
        official_variants_of(spec)
    except RecipeError as exc:
        raise RecipeError(f"{where}: {exc}") from None


def load_recipe(name_or_path: str) -> Recipe:
    """Read and check a recipe; RecipeError (one line) on the first problem."""
    source = recipe_path(name_or_path)
    try:
        data = tomllib.loads(source.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise RecipeError(f"{source.name}: not valid TOML: {exc}") from None
    top = _Table(source, "", data)
    policies = tuple(top.get("policies", list))
    for policy in policies:
        if policy not in TRAINABLE:
            raise top.error("policies", f"'{policy}' cannot be trained here{_close(policy, list(TRAINABLE))}; "
                            f"valid: {', '.join(TRAINABLE)}")  # fmt: skip
    seeds = tuple(top.get("seeds", list))
    if not policies or not seeds or not all(isinstance(s, int) and not isinstance(s, bool) for s in seeds):
        raise top.error("seeds" if policies else "policies", "must be a non-empty list (seeds: of integers)")
    if len(set(seeds)) != len(seeds) or len(set(policies)) != len(policies):
        raise top.error("seeds", "policies and seeds must not repeat")
    encoders = top.table("encoders", {})
    tiny = encoders.get("tiny", bool, False)
    names = {key: encoders.get(key, str, None) for key in ("clip", "dinov2", "smolvlm")}
    encoders.finish()
    dataset = _read_dataset(top.table("dataset"))
    recipe = Recipe(
        name=source.stem,
        source=source,
        description=top.get("description", str, ""),
        policies=policies,
        seeds=seeds,
        dataset=dataset,
        tiny_encoders=tiny,
        encoders={key: value for key, value in names.items() if value is not None},
        train=_read_train(top.table("train"), policies),
        evaluation=_read_eval(top.table("eval")),
    )
    top.finish()
    _check_names(recipe)
    return recipe
