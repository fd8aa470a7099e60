"""`tlcbench perf`: what a run costs on this machine, as ratios measured side by side in one run.

tlcbench perf                                        # every comparison, small offline policies, ~10 min here
tlcbench perf --only lazy,lerobot --max-steps 120    # some of them, longer episodes
tlcbench perf --real-size --only lazy,lerobot        # Multitask DiT at its real size instead (random weights)
tlcbench perf --real-size --only batch --envs 1,2,4,8,16    # batched inference, Multitask DiT and SmolVLA real size
tlcbench perf --real-size --only plan --envs 1,2,4,8,16     # the same networks' batched plans alone (no simulator)
tlcbench perf --only remote,serve --real-size   # behind `tlcbench serve`: one worker; N workers and one server
tlcbench perf --policy multi_task_dit --checkpoint outputs/train/x/checkpoints/last/pretrained_model

Without `--checkpoint` the policies are built offline at toy size with random weights (`tlcbench.policies.tiny`):
Multitask DiT with the paper's chunking (2 observations, 8 actions) and SmolVLA with its own (1 observation, 50
actions). Their inference is a small part of a step, so the ratios measure the harness, not the network. With
`--real-size`, Multitask DiT has CLIP-B/16's shapes, and for the batch and plan sections SmolVLA has SmolVLM2-500M's.
"""

from __future__ import annotations

import os
import platform
import tempfile
from pathlib import Path
from typing import Annotated, Any

import typer

from tlcbench.bench.cli.options import CheckpointOption, ImageSizeOption, SuiteOption, TaskOption
from tlcbench.bench.core.errors import UsageError
from tlcbench.bench.core.vocab import TRAINED_IMAGE_SIZE

__all__ = ["register"]

SECTIONS = ("observation", "harness", "lazy", "lerobot", "workers", "batch", "plan", "remote", "serve")
POLICY_SECTIONS = {"lazy", "lerobot", "workers", "batch", "plan", "remote", "serve"}
BUDGET_MS = 5.0  # per 224x224 frame, for perturbations that run every step
# The targets on a 2-core machine.
TARGETS = {"harness": 1.03, "lerobot": 3.0, "workers": 1.8, "batch": 2.0, "remote": 0.9, "serve": 1.0}
PAPER_CHUNKING = {"n_obs_steps": 2, "horizon": 16, "n_action_steps": 8}
SMOLVLA_CHUNKING = {"chunk_size": 50, "n_action_steps": 50}
SMOLVLA_REAL_SIZE = "SmolVLA, real size (SmolVLM2-500M shapes, 512x512)"  # in the batch and plan sections only


def _parse_envs(envs: str) -> tuple[int, ...]:
    """The K values of the batch section, K = 1 (the baseline) first."""
    try:
        values = {int(v) for v in envs.split(",") if v.strip()}
    except ValueError:
        values = set()
    if not values or min(values) < 1:
        raise UsageError(f"--envs must be a comma-separated list of integers >= 1 (e.g. 1,2,4,8), got {envs!r}")
    return tuple(sorted(values | {1}))


def _parse_sections(only: str) -> list[str]:
    chosen = [s.strip() for s in only.split(",") if s.strip()] if only != "all" else list(SECTIONS)
    unknown = [s for s in chosen if s not in SECTIONS]
    if unknown or not chosen:
        named = ", ".join(unknown) or "(none)"
        raise UsageError(f"unknown --only section(s) {named}; valid: all or {', '.join(SECTIONS)}")
    return chosen


def _machine() -> str:
    return f"{os.cpu_count()} CPUs, {platform.processor() or platform.machine()}, Python {platform.python_version()}"


def _print_comparison(console: Any, comparison: Any) -> None:
    from rich.table import Table

    table = Table(title=comparison.name, title_justify="left")
    for column in ("", f"median {comparison.unit}", "values"):
        table.add_column(column)
    for label, median, values in (
        (comparison.baseline, comparison.baseline_median, comparison.baseline_values),
        (comparison.candidate, comparison.candidate_median, comparison.candidate_values),
    ):
        table.add_row(label, f"{median:.3f}" if median < 100 else f"{median:.0f}", " ".join(f"{v:.3g}" for v in values))
    console.print(table)
    console.print(f"  ratio {comparison.candidate} / {comparison.baseline}: x{comparison.ratio:.2f} (median over "
                  f"{len(comparison.baseline_values)} repeats)  {_notes(comparison.notes)}")  # fmt: skip


def _notes(notes: dict[str, Any]) -> str:
    return "  ".join(f"{k}={v:.1f}" if isinstance(v, float) else f"{k}={v}" for k, v in notes.items())


def _observation_table(console: Any, frames: int, size: int) -> None:
    from rich.table import Table

    from tlcbench.bench.tools.perf import observation_costs

    costs = list(observation_costs(frames, size))
    table = Table(title=f"observation perturbations: median ms per {size}x{size} frame over {frames} frames")
    for column in ("perturbation", "level", "ms/frame", f"within {BUDGET_MS:g} ms"):
        table.add_column(column)
    for name, level, ms in costs:
        table.add_row(name, str(level), f"{ms:.2f}", "yes" if ms <= BUDGET_MS else "NO")
    console.print(table)
    worst = max(costs, key=lambda c: c[2])
    console.print(f"slowest: {worst[0]} level {worst[1]} at {worst[2]:.2f} ms")


def _build_policies(root: Path, size: int, real_size: bool, sections: list[str]) -> dict[str, tuple[str, Path]]:
    """Label -> (registry name, checkpoint folder) of the offline policies the comparisons use."""
    from tlcbench.policies.tiny import (
        build_real_size_clip,
        build_real_size_smolvlm,
        build_tiny_encoders,
        save_untrained,
        without_adaln_zero,
    )

    if real_size:
        from tlcbench.bench.engine.registry import POLICIES

        clip = build_real_size_clip(root / "clip-vit-b16", image_size=size)
        policy = POLICIES.get("multi_task_dit").untrained(
            image_size=size, device="cpu", vision_encoder_name=str(clip), text_encoder_name=str(clip), **PAPER_CHUNKING
        )
        without_adaln_zero(policy)  # else its DiT blocks pass their input through and batch effects cannot show
        label = "Multitask DiT, real size (CLIP-B/16 shapes), n_obs 2 / n_action 8"
        policies = {label: ("multi_task_dit", policy.save_pretrained(root / "mtdit-real"))}
        del policy
        if {"batch", "plan"} & set(sections):
            vlm = build_real_size_smolvlm(root / "smolvlm2-500m")
            smolvla = POLICIES.get("smolvla").untrained(
                image_size=size, device="cpu", vlm_model_name=str(vlm), **SMOLVLA_CHUNKING
            )
            label = f"{SMOLVLA_REAL_SIZE}, n_obs 1 / n_action 50"
            policies[label] = ("smolvla", smolvla.save_pretrained(root / "smolvla-real"))
        return policies
    encoders = build_tiny_encoders(root / "encoders", image_size=size)
    return {
        "Multitask DiT, tiny, n_obs 2 / n_action 8": (
            "multi_task_dit",
            save_untrained("multi_task_dit", root / "mtdit", encoders, **PAPER_CHUNKING),
        ),
        "SmolVLA, tiny, n_obs 1 / n_action 50": (
            "smolvla",
            save_untrained("smolvla", root / "smolvla", encoders, **SMOLVLA_CHUNKING),
        ),
    }


def perf(
    suite: SuiteOption = "libero_object",
    task: TaskOption = 0,
    episodes: Annotated[int, typer.Option(help="Episodes per side of the lerobot_eval comparison.")] = 2,
    max_steps: Annotated[int, typer.Option(help="Steps per episode (untrained policies never finish early).")] = 64,
    repeats: Annotated[int, typer.Option(help="Alternating repeats of every comparison (medians over them).")] = 3,
    policy: Annotated[str, typer.Option(help="'tiny' (offline toy policies) or a registry name with --checkpoint.")] = (
        "tiny"
    ),
    checkpoint: CheckpointOption = None,
    only: Annotated[str, typer.Option(help=f"Sections: all or some of {', '.join(SECTIONS)}.")] = "all",
    real_size: Annotated[
        bool, typer.Option(help="Time Multitask DiT at its real size (random weights) instead of the tiny policies.")
    ] = False,
    frames: Annotated[int, typer.Option(help="Frames timed per observation perturbation and level.")] = 50,
    envs: Annotated[
        str, typer.Option(help="Episodes (K) the batch and plan sections compare with K = 1, comma-separated.")
    ] = "1,2,4,8",
    size: ImageSizeOption = TRAINED_IMAGE_SIZE,
    seed: Annotated[int, typer.Option(help="Seed of the actions and episodes.")] = 0,
) -> None:
    """Measure harness overhead, lazy rendering, lerobot_eval, worker scaling, memory and perturbation costs."""
    from rich.console import Console

    from tlcbench.bench.engine.registry import POLICIES, SUITES, UnknownNameError
    from tlcbench.bench.tools import perf as measure
    from tlcbench.policies.lerobot_checkpoint import quiet_loading

    sections = _parse_sections(only)
    lockstep = _parse_envs(envs)
    for name, value, low in (("episodes", episodes, 1), ("max-steps", max_steps, 1), ("repeats", repeats, 1),
                             ("frames", frames, 1), ("size", size, 16)):  # fmt: skip
        if value < low:
            raise UsageError(f"--{name} must be at least {low}, got {value}")
    if size % 16:
        raise UsageError(f"--size must be a multiple of 16 (the tiny encoders' patch size), got {size}")
    try:
        part = SUITES.get(suite).parts[0]
        if policy != "tiny":
            POLICIES.get(policy)
    except UnknownNameError as exc:
        raise UsageError(str(exc) + ("" if policy == "tiny" else " (or 'tiny')")) from exc
    n_tasks = len(SUITES.get(suite).tasks(part))
    if not 0 <= task < n_tasks:
        raise UsageError(f"task id {task} out of range for {part}: valid 0..{n_tasks - 1}")
    if (policy == "tiny") != (checkpoint is None):
        raise UsageError("--checkpoint goes with --policy <name>; without both, the offline 'tiny' policies are used")
    if checkpoint is not None and not Path(checkpoint).is_dir():
        raise UsageError(f"--checkpoint {checkpoint} is not a folder")
    if real_size and checkpoint is not None:
        raise UsageError("--real-size builds its own policy: leave out --checkpoint")

    console = Console(width=140)  # one line per note, also when piped to a file
    setup = measure.PerfSetup(part, task, episodes, max_steps, repeats, size, seed)
    console.print(f"tlcbench perf on {_machine()}: {part} task {task}, {max_steps}-step episodes, {size}x{size}, "
                  f"{repeats} repeats")  # fmt: skip
    results: dict[str, list[Any]] = {}
    if "observation" in sections:
        _observation_table(console, frames, size)
    if "harness" in sections:
        results["harness"] = [measure.harness_vs_bare_loop(setup)]
        _print_comparison(console, results["harness"][0])
    if not POLICY_SECTIONS & set(sections):
        return
    with tempfile.TemporaryDirectory(prefix="tlcbench-perf-") as tmp:
        if checkpoint is None:
            with quiet_loading():
                policies = _build_policies(Path(tmp), size, real_size, sections)
        else:
            policies = {f"{policy} ({checkpoint})": (policy, Path(checkpoint))}
        _run_policy_sections(console, setup, sections, policies, results, lockstep)
    _summary(console, results)


def _run_policy_sections(
    console: Any,
    setup: Any,
    sections: list[str],
    policies: dict[str, tuple[str, Path]],
    results: dict,
    lockstep: tuple[int, ...],
) -> None:
    from tlcbench.bench.engine.registry import build_policy
    from tlcbench.bench.tools import perf as measure
    from tlcbench.bench.tools.perf_batch import batch_scaling
    from tlcbench.bench.tools.perf_plan import CannotBatchError

    # The comparisons that rest on the paper's chunking: the first policy (tiny Multitask DiT, or the user's).
    paper_label, (paper_name, paper_checkpoint) = next(iter(policies.items()))
    for label, (name, folder) in policies.items():
        if "lazy" in sections and not label.startswith(SMOLVLA_REAL_SIZE):
            live = build_policy(name, str(folder))
            try:
                comparison = measure.lazy_vs_eager(setup, live, label)
            finally:
                live.close()
            results.setdefault("lazy", []).append(comparison)
            _print_comparison(console, comparison)
        if "lerobot" in sections and label == paper_label:
            comparison = measure.tlcbench_vs_lerobot(setup, name, folder)
            comparison.notes["policy"] = label
            results.setdefault("lerobot", []).append(comparison)
            _print_comparison(console, comparison)
    if "batch" in sections:
        for label, (name, folder) in policies.items():
            try:
                comparisons = batch_scaling(setup, name, folder, lockstep)
            except CannotBatchError as exc:
                raise UsageError(f"--only batch: {exc}") from exc
            for comparison in comparisons:
                comparison.notes["policy"] = label
                results.setdefault("batch", []).append(comparison)
                _print_comparison(console, comparison)
    if "plan" in sections:
        for label, (name, folder) in policies.items():
            try:
                comparisons = _plan_comparisons(label, name, folder, setup, lockstep)
            except CannotBatchError as exc:
                raise UsageError(f"--only plan: {exc}") from exc
            for comparison in comparisons:
                results.setdefault("plan", []).append(comparison)
                _print_comparison(console, comparison)
    if {"remote", "serve"} & set(sections):
        _served_sections(console, setup, sections, paper_label, paper_name, paper_checkpoint, results)
    if "workers" in sections:
        live = build_policy(paper_name, str(paper_checkpoint))  # the identity names its checkpoint's digest
        identity = live.identity
        live.close()
        comparison = measure.workers_scaling(setup, paper_name, paper_checkpoint, identity)
        comparison.notes["policy"] = paper_label
        results["workers"] = [comparison]
        _print_comparison(console, comparison)


def _served_sections(
    console: Any, setup: Any, sections: list[str], label: str, name: str, folder: Path, results: dict
) -> None:
    """The policy behind `tlcbench serve`: one worker against in process, the wire's cost per request; N workers
    against one server, and the server alone under synthetic sessions."""
    from rich.table import Table

    from tlcbench.bench.tools import perf_serve

    if "remote" in sections:
        comparison = perf_serve.remote_vs_in_process(setup, name, folder)
        comparison.notes["policy"] = label
        results["remote"] = [comparison]
        _print_comparison(console, comparison)
        cost = perf_serve.request_overhead(setup.image_size)
        console.print(f"one openpi request of two {setup.image_size}x{setup.image_size} images ({cost['bytes']:,.0f} "
                      f"bytes): encode {cost['encode_ms']:.2f} ms, decode {cost['decode_ms']:.2f} ms, round trip to a "
                      f"served zero policy {cost['round_trip_ms']:.2f} ms (medians)")  # fmt: skip
        with tempfile.TemporaryDirectory(prefix="tlcbench-perf-bridge-") as scratch:
            bridge_label, bridge_name, bridge_folder = perf_serve.bridge_policy(label, name, folder, setup.image_size,
                                                                                Path(scratch))  # fmt: skip
            comparison = perf_serve.vlaeval_vs_in_process(setup, bridge_name, bridge_folder)
        comparison.notes["policy"] = bridge_label
        results["remote"].append(comparison)
        _print_comparison(console, comparison)
    if "serve" in sections:
        for comparison in perf_serve.serve_scaling(setup, name, folder):
            comparison.notes["policy"] = label
            results.setdefault("serve", []).append(comparison)
            _print_comparison(console, comparison)
        sessions = 4
        settings = ((1, 1), (sessions, 1), (1, 2), (sessions // 2, 2))
        rates = perf_serve.server_load(name, folder, sessions, settings, image_size=setup.image_size)
        table = Table(title=f"tlcbench serve alone, {sessions} synthetic sessions ({label})", title_justify="left")
        for column in ("--max-batch", "--inference-threads", "requests/s", "vs batch 1, 1 thread"):
            table.add_column(column)
        for (batch, threads), rate in rates.items():
            table.add_row(str(batch), str(threads), f"{rate:.1f}", f"x{rate / rates[(1, 1)]:.2f}")
        console.print(table)


def _plan_comparisons(label: str, name: str, folder: Path, setup: Any, lockstep: tuple[int, ...]) -> list[Any]:
    """Seconds per episode of one batched plan of K episodes against one (no simulator: the network alone)."""
    from tlcbench.bench.engine.registry import build_policy
    from tlcbench.bench.tools.perf import Comparison
    from tlcbench.bench.tools.perf_plan import check_batches, plan_device, plan_seconds

    live = build_policy(name, str(folder))
    try:
        check_batches(live, name)
        seconds = plan_seconds(live, lockstep, setup.image_size, setup.repeats, setup.seed)
        device = plan_device(live)
    finally:
        live.close()
    return [
        Comparison(f"one plan of {k} episodes in one call vs 1", "1 episode", f"{k} episodes", tuple(seconds[1]),
                   tuple(seconds[k]), unit="s per episode", notes={"device": device, "policy": label})
        for k in lockstep[1:]
    ]  # fmt: skip


def _summary(console: Any, results: dict[str, list[Any]]) -> None:
    lines = []
    for comparison in results.get("harness", []):
        overhead = (1 / comparison.ratio - 1) * 100
        verdict = "met" if 1 / comparison.ratio <= TARGETS["harness"] else "MISSED"
        lines.append(f"harness overhead over a bare loop: {overhead:+.1f}% (target <= +3%: {verdict})")
    for comparison in results.get("lazy", []):
        lines.append(f"{comparison.name}: x{comparison.ratio:.2f}")
    for comparison in results.get("lerobot", []):
        verdict = "met" if comparison.ratio >= TARGETS["lerobot"] else "MISSED"
        target = f" (target >= x3 for the paper's chunking: {verdict})" if "tiny" in comparison.notes["policy"] else ""
        lines.append(f"tlcbench vs lerobot_eval, {comparison.notes['policy']}: x{comparison.ratio:.2f}{target}")
    for comparison in results.get("workers", []):
        verdict = "met" if comparison.ratio >= TARGETS["workers"] else "MISSED"
        lines.append(f"2 workers vs 1: x{comparison.ratio:.2f} (target >= x1.8: {verdict}); peak memory per worker "
                     f"{comparison.notes['peak_rss_mb_1_worker']:.0f} MB alone, "
                     f"{comparison.notes['peak_rss_mb_per_worker_of_2']:.0f} MB with 2")  # fmt: skip
    for comparison in results.get("remote", []):
        verdict = "met" if comparison.ratio >= TARGETS["remote"] else "MISSED"
        # vla-eval's protocol wants every step's frames: its row says what that costs, the target is the wire's.
        target = "no target: every step rendered" if comparison.notes["wire"].startswith("vla_eval") else (
            f"target >= x0.9: {verdict}")  # fmt: skip
        lines.append(f"{comparison.name}, {comparison.notes['policy']}: x{comparison.ratio:.2f} episodes/hour "
                     f"({target})")  # fmt: skip
    for comparison in results.get("serve", []):
        verdict = "met" if comparison.ratio >= TARGETS["serve"] else "MISSED"
        lines.append(f"{comparison.name}: x{comparison.ratio:.2f} (target >= x1: {verdict}); simulator worker peak "
                     f"{comparison.notes['worker_peak_mb_shared']:.0f} MB against "
                     f"{comparison.notes['worker_peak_mb_own_policy']:.0f} MB with its own policy, server "
                     f"{comparison.notes['server_peak_mb']:.0f} MB")  # fmt: skip
    best: dict[str, Any] = {}
    for comparison in results.get("batch", []):
        if comparison.ratio > getattr(best.get(comparison.notes["policy"]), "ratio", 0.0):
            best[comparison.notes["policy"]] = comparison
    for policy, comparison in best.items():
        target = ""
        if policy.startswith("Multitask DiT, real size"):  # the goal is for this one
            target = f" (target >= x2: {'met' if comparison.ratio >= TARGETS['batch'] else 'MISSED'})"
        lines.append(f"batched inference, {policy}: best {comparison.candidate} x{comparison.ratio:.2f} episodes/hour"
                     f"{target}; outcomes differing from 1 env: {comparison.notes['outcomes_differing']}, largest "
                     f"action difference {comparison.notes['largest_action_difference']}")  # fmt: skip
    fastest: dict[str, Any] = {}
    for comparison in results.get("plan", []):
        policy = comparison.notes["policy"]
        if comparison.ratio > getattr(fastest.get(policy), "ratio", 0.0):
            fastest[policy] = comparison
    for policy, comparison in fastest.items():
        lines.append(f"batched planning alone, {policy}: best {comparison.candidate} x{comparison.ratio:.2f} per "
                     f"episode on {comparison.notes['device']}")  # fmt: skip
    if lines:
        console.print("\nsummary (medians over repeats):")
        for line in lines:
            console.print(f"  {line}")


def register(app: typer.Typer) -> None:
    app.command()(perf)
