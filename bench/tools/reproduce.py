"""`tlcbench reproduce`: a recipe's stages run one after another as real processes, resumable after a kill.

The stages of a recipe (``bench.tools.recipes``), each writing one folder under the output folder:

- ``encoders`` (tiny recipes only): tiny random CLIP, DINOv2 and SmolVLM, seeded, so two runs build the same ones;
- ``dataset`` (recipes that record their data): ``tlcbench record`` with the scripted expert;
- ``train <policy> seed <k>``: LeRobot's ``lerobot-train`` with the recipe's settings (``train/<policy>/seed<k>``);
- ``eval <table> <policy> seed <k> <suite>``: ``tlcbench run`` on the last checkpoint (``eval/<table>/...``; tables
  table2, table3 and, beside a Table 3 on our grid, ``official``: LIBERO-plus's variants of some base tasks);
- then the tables (``reports.reproduction``), printed and written to ``tables/``.

A stage is complete when its process exited 0: a ``.stage.json`` marker then holds the command it ran. A second run
skips complete stages (and refuses one whose recorded command differs from what the recipe now asks: the folder
holds someone else's result). An incomplete stage is taken up again: ``tlcbench run`` resumes by itself; a
training continues from LeRobot's last checkpoint (``resume = "checkpoint"``) or starts over (``"restart"``, whose
result is then bit-identical to an uninterrupted one); a recording starts over. Children die with this process
(Linux's parent-death signal), and a lock keeps two reproductions out of one folder::

    stages = plan_stages(load_recipe("smoke"), Path("runs/smoke"))
    run_stages(stages, Path("runs/smoke"), echo=print)

One concern in one module: a recipe's stages run in order, resumable, and the tables they end in.
"""

from __future__ import annotations

import contextlib
import ctypes
import fcntl
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from tlcbench.bench.core.errors import TlcbenchError
from tlcbench.bench.tools.recipes import MULTI_TASK_DIT_FAMILY, TRAINABLE, Recipe, RecipeError, official_variants_of

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from tlcbench.reports.change import ChangeRow
    from tlcbench.reports.reproduction import ReproductionTable, SeverityTable

__all__ = [
    "MARKER",
    "Stage",
    "StageError",
    "change_outputs",
    "checkpoint_of",
    "eval_records",
    "plan_stages",
    "reproduction_tables",
    "run_stages",
    "severity_outputs",
    "training_step",
]

MARKER = ".stage.json"
TINY_ENCODER_SEED = 0  # the smoke recipe's encoders are random, but the same random every time
PROGRESS_EVERY_S = 10.0
# lerobot-train's progress bar ("| 1706/7000 [") is exact; its log lines round ("step:2K") and come in buffered.
_BAR_STEP = re.compile(rb"\| *(\d+)/\d+ \[")
_LOG_STEP = re.compile(rb"step:(\d+)(K?) ")
_PR_SET_PDEATHSIG = 1


class StageError(TlcbenchError, RuntimeError):
    """A stage's process failed; the message names the stage, its exit code and the end of its log."""


@dataclass(frozen=True)
class Stage:
    """One step of a reproduction: a process (or the tiny-encoder build) writing `folder`."""

    name: str
    kind: str  # encoders, dataset, train, eval
    folder: Path
    command: tuple[str, ...]  # for "encoders": () (built in this process)
    total: int | None = None  # training steps, for the progress line
    policy: str | None = None
    seed: int | None = None
    table: str | None = None  # eval: "table2", "table3" or "official"
    resume: str = "restart"  # train: what an incomplete folder gets (recipes.TRAIN_RESUME)

    @property
    def log(self) -> Path:
        return self.folder.with_name(self.folder.name + ".log")

    def recorded_command(self) -> list[str] | None:
        """The command a complete stage ran, or None while it is incomplete."""
        marker = self.folder / MARKER
        if not marker.is_file():
            return None
        return list(json.loads(marker.read_text())["command"])


def checkpoint_of(train_folder: Path) -> Path:
    """The `pretrained_model` folder of a training's last checkpoint (LeRobot's `checkpoints/last` link)."""
    return train_folder / "checkpoints" / "last" / "pretrained_model"


# -- Planning --


def _flag(value: Any) -> str:
    """A TOML value as draccus (lerobot-train's parser) reads it on the command line."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if value is None:
        return "null"
    if isinstance(value, list | tuple):
        return "[" + ",".join(_flag(v) for v in value) + "]"
    return str(value)


def _bin(name: str) -> str:
    """A console script of this environment (next to its Python), so children use the same packages."""
    beside = Path(sys.executable).parent / name
    return str(beside) if beside.exists() else shutil.which(name) or name


def _train_command(recipe: Recipe, policy: str, seed: int, folder: Path, encoders: dict[str, str]) -> tuple[str, ...]:
    from tlcbench.policies.tlc_dit.configuration_tlc_dit import ABLATIONS

    train, dataset, lerobot_type = recipe.train, recipe.dataset, TRAINABLE[policy]
    settings: dict[str, Any] = {}
    if lerobot_type != "smolvla":  # Table I's settings are Multitask DiT's fields; SmolVLA has its own
        settings |= recipe.train.policy
    if lerobot_type in MULTI_TASK_DIT_FAMILY:  # ACT has its own ResNet and no text encoder
        settings |= {"vision_encoder_name": encoders["clip"], "text_encoder_name": encoders["clip"]}
    if lerobot_type == "tlc_dit":
        settings |= {"local_encoder_name": encoders["dinov2"], **ABLATIONS[policy]}
    if lerobot_type == "smolvla" and "smolvlm" in encoders:
        settings["vlm_model_name"] = encoders["smolvlm"]
    settings |= train.overrides.get(lerobot_type, {})  # [train.overrides.tlc_dit]: the model and its ablations
    if policy != lerobot_type:
        settings |= train.overrides.get(policy, {})
    settings |= {"device": train.device, "push_to_hub": False}
    start = [f"--policy.path={settings.pop('path')}"] if "path" in settings else [f"--policy.type={lerobot_type}"]
    root = recipe.dataset.root if dataset.record is None else folder.parents[2] / "dataset"
    general = {
        "dataset.repo_id": dataset.repo_id,
        **({"dataset.root": root} if root is not None else {}),
        "output_dir": folder,
        "steps": train.steps,
        "batch_size": train.batch_size,
        "num_workers": train.num_workers,
        "seed": seed,
        "save_freq": train.save_freq,
        "log_freq": train.log_freq,
        "wandb.enable": False,
        **train.flags,
    }
    return (
        _bin("lerobot-train"),
        *start,
        *(f"--{key}={_flag(value)}" for key, value in general.items()),
        *(f"--policy.{key}={_flag(value)}" for key, value in settings.items()),
    )


def _eval_command(
    recipe: Recipe, policy: str, checkpoint: Path, suite: str, out: Path, **extra: Any
) -> tuple[str, ...]:
    evaluation = recipe.evaluation
    options: dict[str, Any] = {
        "policy": policy,
        "checkpoint": checkpoint,
        "suite": suite,
        "tasks": extra.pop("tasks", evaluation.table2_tasks),
        "episodes": extra.pop("episodes", evaluation.episodes),
        "seed": evaluation.seed,
        "max-steps": evaluation.max_steps,
        "image-size": evaluation.image_size,
        "protocol": evaluation.protocol,
        "workers": evaluation.workers,
        **extra,
        "out": out,
    }
    flags = [item for key, value in options.items() if value is not None for item in (f"--{key}", str(value))]
    return (_bin("tlcbench"), "run", *flags)


def plan_stages(recipe: Recipe, out: Path) -> list[Stage]:
    """Every stage of `recipe` under `out`, in the order they run (nothing is started or written)."""
    out = out.resolve()
    stages: list[Stage] = []
    if recipe.tiny_encoders:
        stages.append(Stage("encoders (tiny, random)", "encoders", out / "encoders", ()))
        encoders = {"clip": str(out / "encoders" / "tiny-clip"), "dinov2": str(out / "encoders" / "tiny-dinov2"),
                    "smolvlm": str(out / "encoders" / "tiny-smolvlm")}  # fmt: skip
    else:
        encoders = {"clip": "openai/clip-vit-base-patch16", "dinov2": "facebook/dinov2-small"} | recipe.encoders
    record = recipe.dataset.record
    if record is not None:
        recording = [_bin("tlcbench"), "record", "--policy", record.policy, "--suite", record.suite,
                     "--tasks", record.tasks, "--episodes", str(record.episodes),
                     "--image-size", str(record.image_size), "--out", str(out / "dataset")]  # fmt: skip
        if record.max_steps is not None:
            recording += ["--max-steps", str(record.max_steps)]
        stages.append(
            Stage(f"dataset (tlcbench record, {record.policy})", "dataset", out / "dataset", tuple(recording))
        )
    for policy in recipe.policies:
        for seed in recipe.seeds:
            folder = out / "train" / policy / f"seed{seed}"
            command = _train_command(recipe, policy, seed, folder, encoders)
            stages.append(Stage(f"train {policy} seed {seed}", "train", folder, command, recipe.train.steps,
                                policy, seed, resume=recipe.train.resume))  # fmt: skip
    table3 = recipe.evaluation.table3
    for policy in recipe.policies:
        for seed in recipe.seeds:
            checkpoint = checkpoint_of(out / "train" / policy / f"seed{seed}")
            base = out / "eval"
            for suite in recipe.evaluation.table2_suites:
                folder = base / "table2" / policy / f"seed{seed}" / suite
                command = _eval_command(recipe, policy, checkpoint, suite, folder)
                stages.append(Stage(f"eval table2 {policy} seed {seed} {suite}", "eval", folder, command,
                                    policy=policy, seed=seed, table="table2"))  # fmt: skip
            if table3 is None:
                continue
            if table3.suite is not None:  # the official variants
                runs = [(table3.suite, {"tasks": table3.tasks, "episodes": table3.episodes})]
            else:  # our grid, on Table 2's suites
                grid = {"perturb": table3.perturb, "levels": table3.levels, "episodes": table3.episodes}
                runs = [(s, grid) for s in recipe.evaluation.table2_suites]
            for suite, extra in runs:
                folder = base / "table3" / policy / f"seed{seed}" / suite
                command = _eval_command(recipe, policy, checkpoint, suite, folder, **extra)
                stages.append(Stage(f"eval table3 {policy} seed {seed} {suite}", "eval", folder, command,
                                    policy=policy, seed=seed, table="table3"))  # fmt: skip
    official = recipe.evaluation.official
    if official is not None:  # after every grid run: the grid's tables are complete first
        variants = ",".join(map(str, official_variants_of(official)))
        for policy in recipe.policies:
            for seed in recipe.seeds:
                checkpoint = checkpoint_of(out / "train" / policy / f"seed{seed}")
                folder = out / "eval" / "official" / policy / f"seed{seed}" / official.suite
                command = _eval_command(recipe, policy, checkpoint, official.suite, folder, tasks=variants, episodes=1)
                stages.append(Stage(f"eval official {policy} seed {seed} {official.suite}", "eval", folder, command,
                                    policy=policy, seed=seed, table="official"))  # fmt: skip
    return stages


# -- Running --


@contextlib.contextmanager
def _lock(out: Path) -> Iterator[None]:
    """Hold `out/.reproduce.lock` for the whole run: two reproductions must not write one folder."""
    handle = (out / ".reproduce.lock").open("w")
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        handle.close()
        raise RecipeError(f"another tlcbench reproduce is running on {out}") from None
    try:
        yield
    finally:
        handle.close()  # closing releases the lock


def _die_with_parent() -> None:
    """In the child, before exec: be killed when the reproduction is (also by SIGKILL, which it cannot forward)."""
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)


def training_step(log_tail: bytes) -> int | None:
    """The last training step the end of a `lerobot-train` log shows."""
    if bars := _BAR_STEP.findall(log_tail):
        return int(bars[-1])
    if lines := _LOG_STEP.findall(log_tail):
        number, thousands = lines[-1]
        return int(number) * (1000 if thousands else 1)
    return None


def _progress(stage: Stage) -> str | None:
    """A short progress note for a running stage, from what it has written so far."""
    if stage.kind == "train" and stage.log.exists():
        with stage.log.open("rb") as handle:
            handle.seek(max(0, stage.log.stat().st_size - 8192))
            step = training_step(handle.read())
        return f"step {step}/{stage.total}" if step is not None else None
    records = stage.folder / "episodes.jsonl"
    if stage.kind == "eval" and records.exists():
        with records.open("rb") as handle:
            return f"{sum(1 for _ in handle)} episodes recorded"
    return None


def _run_process(stage: Stage, command: list[str], env: dict[str, str], echo: Callable[[str], None]) -> None:
    with stage.log.open("ab") as log:
        log.write(f"\n$ {' '.join(command)}\n".encode())
        log.flush()
        process = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT, env=env, preexec_fn=_die_with_parent)
        try:
            last_note, last_time = None, time.monotonic()
            while True:
                try:
                    code = process.wait(timeout=1.0)
                    break
                except subprocess.TimeoutExpired:
                    note = _progress(stage)
                    if note and note != last_note and time.monotonic() - last_time >= PROGRESS_EVERY_S:
                        echo(f"    {stage.name}: {note}")
                        last_note, last_time = note, time.monotonic()
        finally:
            if process.poll() is None:  # interrupted (Ctrl-C): take the child down too
                process.kill()
                process.wait()
    if code != 0:
        tail = stage.log.read_text(errors="replace").strip().splitlines()[-5:]
        raise StageError(f"{stage.name} failed (exit {code}); end of {stage.log}:\n" + "\n".join(tail))


def _prepare(stage: Stage) -> list[str]:
    """The command to run now for an incomplete stage, after clearing what cannot be continued."""
    command = list(stage.command)
    if stage.kind == "eval":
        return command  # tlcbench run resumes its own folder
    last = checkpoint_of(stage.folder) / "train_config.json"
    if stage.kind == "train" and stage.resume == "checkpoint" and last.is_file():
        return [*command, "--resume=true", f"--config_path={last}"]
    if stage.folder.exists():  # a recording, or a training without a checkpoint to continue from
        shutil.rmtree(stage.folder)
    return command


def _build_tiny_encoders(folder: Path) -> None:
    import torch

    from tlcbench.policies.tiny import build_tiny_encoders

    if folder.exists():
        shutil.rmtree(folder)
    with torch.random.fork_rng():
        torch.manual_seed(TINY_ENCODER_SEED)
        build_tiny_encoders(folder)


def _mark_complete(stage: Stage) -> None:
    marker = stage.folder / MARKER
    partial = marker.with_suffix(".partial")
    partial.write_text(json.dumps({"command": list(stage.command), "finished": time.time()}))
    os.replace(partial, marker)  # atomic: a marker is there whole or not at all


def run_stages(stages: list[Stage], out: Path, *, echo: Callable[[str], None], local_only: bool = False) -> None:
    """Run every incomplete stage in order; StageError when one fails, RecipeError for a foreign folder."""
    out.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    if local_only:
        env["HF_HUB_OFFLINE"] = "1"  # nothing to fetch: don't let transformers retry the hub for a minute
    with _lock(out):
        for index, stage in enumerate(stages, 1):
            label = f"[{index}/{len(stages)}] {stage.name}"
            recorded = stage.recorded_command()
            if recorded is not None:
                if recorded != list(stage.command):
                    raise RecipeError(
                        f"{stage.folder} was completed by another command (a changed recipe?); "
                        "use a new --out or delete that folder"
                    )
                echo(f"{label}: complete")
                continue
            started = time.monotonic()
            echo(f"{label}: running (log: {stage.log.relative_to(out.resolve())})")
            stage.folder.parent.mkdir(parents=True, exist_ok=True)
            if stage.kind == "encoders":
                _build_tiny_encoders(stage.folder)
            else:
                _run_process(stage, _prepare(stage), env, echo)
            _mark_complete(stage)
            echo(f"{label}: done in {time.monotonic() - started:.0f} s")


# -- Tables --


Runs = dict[str, dict[str, dict[int, list[dict[str, Any]]]]]  # table -> policy -> seed -> episode records


def eval_records(stages: list[Stage]) -> Runs:
    """The records of the eval stages, by table, policy and seed (read once for every table)."""
    from tlcbench.reports.records import load_records

    runs: Runs = {}
    for stage in stages:
        if stage.kind == "eval" and stage.table and stage.policy is not None and stage.seed is not None:
            records, _ = load_records([stage.folder])
            seeds = runs.setdefault(stage.table, {}).setdefault(stage.policy, {})
            seeds.setdefault(stage.seed, []).extend(records)
    return runs


def reproduction_tables(runs: Runs) -> list[ReproductionTable]:
    """Table 2 and (when the recipe evaluates them) Table 3 and the official variants' table from the eval stages'
    records (`eval_records`); the later tables report each policy's Table 2 seed."""
    from tlcbench.reports.reproduction import reproduction_table

    tables = []
    if "table2" in runs:
        tables.append(reproduction_table(runs["table2"], "table2"))
    chosen = {row.policy: row.seed for row in tables[0].rows} if tables else None
    for name in ("table3", "official"):
        if name in runs:
            tables.append(reproduction_table(runs[name], name, chosen))
    return tables


def severity_outputs(
    recipe: Recipe, runs: Runs, tables: list[ReproductionTable]
) -> tuple[SeverityTable, Figure] | None:
    """On our grid (Table 3 by `perturb` and `levels`): success against severity per group, of each policy's
    reported seed, with Table 2's unperturbed episodes as level 0, as a table and a figure."""
    from tlcbench.reports.layouts import success_layout
    from tlcbench.reports.plots import severity_figure, unperturbed_baseline
    from tlcbench.reports.reproduction import severity_table

    table3 = recipe.evaluation.table3
    if table3 is None or table3.perturb is None or "table3" not in runs or not tables:
        return None
    seeds = {row.policy: row.seed for row in tables[0].rows}
    unperturbed = {policy: runs.get("table2", {}).get(policy, {}).get(seed, []) for policy, seed in seeds.items()}
    perturbed = {policy: runs["table3"][policy][seed] for policy, seed in seeds.items() if policy in runs["table3"]}
    table = severity_table(unperturbed, perturbed, seeds)
    every = [record for records in perturbed.values() for record in records]
    baseline = unperturbed_baseline([record for records in unperturbed.values() for record in records] + every)
    return table, severity_figure(success_layout(every, "level"), baseline)


def change_outputs(runs: Runs, tables: list[ReproductionTable]) -> tuple[list[ChangeRow], Figure] | None:
    """Our grid's and the official variants' episodes of each policy's reported seed on one axis: the measured
    change of what the policy saw (`reports.change`), per group, source and level, as rows and a figure."""
    from tlcbench.reports.change import change_summary
    from tlcbench.reports.plots import change_figure

    if not tables:
        return None
    seeds = {row.policy: row.seed for row in tables[0].rows}
    records = [
        record
        for name in ("table3", "official")
        for policy, seed in seeds.items()
        for record in runs.get(name, {}).get(policy, {}).get(seed, [])
    ]
    rows = change_summary(records)
    return (rows, change_figure(rows)) if rows else None
