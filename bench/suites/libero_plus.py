"""The `libero_plus_*` suites: LIBERO-plus's official variants, one task each, in the official order.

A variant resolves to its base LIBERO task, the scene to build (the base scene; a layout variant's own BDDL and
init state; a light or background variant's own scene XML and floor and wall styles; an `_add_` variant's new
objects: `libero_plus_scenes`) and the perturbations that re-create it, with LIBERO-plus's parameters fixed by its
name::

    suite = SUITES.get("libero_plus_goal")
    suite.tasks("libero_plus_goal")[17]                           # a TaskInfo named after the variant
    suite.variant_perturbation("libero_plus_goal", 17, "official", "clean")   # (group, name, level, params)

Protocol as LIBERO-plus: one episode per variant, init state 0, 10 settle steps; the step limits are tlcbench's.
Variants of one base task share a worker's compiled scene (`scene_key`): camera, robot, noise and language variants
change only model parameters, images or text, so soft resets apply; a layout, light or background variant has a
scene of its own. Light, background and `_add_` variants need a user's copy of LIBERO-plus's assets
(`make_env(..., assets=folder)`, `--liberoplus-assets`), but for 62 background variants base LIBERO's files build;
`check_assets` finds a missing file before any episode runs.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cache, partial
from typing import TYPE_CHECKING, Any, ClassVar

from tlcbench.bench.core.errors import UsageError
from tlcbench.bench.suites import libero_plus_plan
from tlcbench.bench.suites.libero import CAMERA_KEYS, MAX_STEPS, LiberoTaskEnv
from tlcbench.bench.suites.libero_plus_assets import check_assets, runnable, scene_options
from tlcbench.bench.suites.libero_plus_plan import PROMPTS, sample_variants
from tlcbench.bench.suites.libero_plus_poses import agentview_pose, robot_init_qpos
from tlcbench.bench.suites.libero_plus_scenes import variant_scene
from tlcbench.bench.suites.libero_plus_variants import (
    DEFAULT_VIEW,
    Variant,
    leaky_instruction,
    load_pruned_init,
    official_variants,
    package_root,
    read_bddl,
    variant_instruction,
)
from tlcbench.bench.suites.libero_tasks import suite_tasks
from tlcbench.bench.suites.protocol import BenchmarkOptions, Selection, cli_flag
from tlcbench.perturbations.liberoplus import ROBOT_INIT_MODES
from tlcbench.perturbations.liberoplus_noise import noise_kind, noise_params
from tlcbench.policies.base import PolicyIdentity, TaskInfo

if TYPE_CHECKING:
    from tlcbench.bench.engine.episodes import EpisodeSpec, RunSpec

__all__ = ["PROMPTS", "LiberoPlusSuite", "check_assets", "runnable", "sample_variants", "severity_bucket"]

BENCHMARK = "libero_plus"


def _problem_class(bddl_text: str) -> str:
    head = bddl_text[bddl_text.index("(problem") + len("(problem") :]
    return head.split(")")[0].strip()


@cache
def _base_problem(part: str, base_task: str) -> str:
    return _problem_class(read_bddl(f"bddl_files/{part}/{base_task}.bddl"))


def _signed_degrees(angle: int) -> int:
    return angle - 360 if angle > 180 else angle


def severity_bucket(variant: Variant) -> int:
    """A severity level 1..5 from a variant's own parameters, for severity curves (`--by level`); 0 for language.

    LIBERO-plus's difficulty levels are not shipped and not a function of the parameters, so tlcbench buckets
    the parameters themselves: camera by its largest change (each started 15 deg of azimuth, elevation, yaw or
    pitch, or 20 points of distance, is one level), robot by the magnitude (0.1 rad a level), noise by severity
    (two a level), a `_level` layout by its own level.
    """
    p = variant.params
    if variant.category == "camera":
        az, el, dist, yaw, pitch = p["view"]
        angle = max(abs(_signed_degrees(a)) for a in (az, el, yaw, pitch))
        return min(5, max(1, -(-angle // 15), -(-(dist - 100) // 20)))
    if variant.category == "robot":
        return -(-p["initstate"] // 100)
    if variant.category == "noise":
        return -(-((p["noise"] - 1) % 10 + 1) // 2)
    if variant.kind == "level":
        return int(p["level"])
    return 0  # language, light, background and `_add_` layouts: no size to bucket


@dataclass(frozen=True)
class LiberoPlusSuite:
    """LIBERO-plus's official variants of some LIBERO suites; part `libero_plus_x` perturbs `libero_x`."""

    name: str
    parts: tuple[str, ...]
    description: str
    cameras: ClassVar[tuple[str, ...]] = tuple(CAMERA_KEYS)
    fixture_streams: ClassVar[bool] = True  # its envs take reset(options={"fixture_stream": ...})
    official: ClassVar[bool] = True  # its tasks are official variants with fixed perturbations
    default_episodes: ClassVar[int] = 1  # one per variant, at init state 0

    def run_fields(
        self, options: BenchmarkOptions, *, perturbed: bool, flag: Callable[[str], str] = cli_flag
    ) -> dict[str, Any]:
        return libero_plus_plan.run_fields(self, options, perturbed=perturbed, flag=flag)

    def select(self, spec: RunSpec) -> Selection:
        return libero_plus_plan.selection(spec, self)

    def plan(self, spec: RunSpec, policy: PolicyIdentity) -> list[EpisodeSpec]:
        return libero_plus_plan.plan_variants(spec, self, policy)

    @staticmethod
    def base_part(part: str) -> str:
        return part.replace("libero_plus_", "libero_", 1)

    def variants(self, part: str) -> tuple[Variant, ...]:
        return official_variants(self.base_part(part))

    def variant(self, part: str, index: int) -> Variant:
        return self.variants(part)[index]

    def tasks(self, part: str) -> tuple[TaskInfo, ...]:
        return _variant_tasks(part, self.base_part(part))

    def max_steps(self, part: str) -> int:
        return MAX_STEPS[self.base_part(part)]

    def base_task(self, part: str, index: int) -> TaskInfo:
        base = self.base_part(part)
        name = self.variant(part, index).base_task
        return next(t for t in suite_tasks(base) if t.name == name)

    def scene_key(self, part: str, index: int) -> tuple[Any, ...]:
        """Variants with equal keys share one compiled scene."""
        variant = self.variant(part, index)
        if variant.category == "layout" or variant_scene(variant) is not None:
            return (part, "variant", index)
        return (part, "base", self.base_task(part, index).task_id)

    def make_env(self, part: str, index: int, *, assets: str | None = None, **kwargs: Any) -> LiberoTaskEnv:
        """The env of variant `index`; `assets` is a user's unzipped LIBERO-plus assets folder, which light,
        background and `_add_` variants need (ValueError naming `--liberoplus-assets`, or the missing file)."""
        variant = self.variant(part, index)
        check_assets([variant], assets)  # nothing for variants that need no assets
        base = self.base_task(part, index)
        if variant.category == "layout":
            kwargs["bddl_file"] = str(package_root() / variant.scene_bddl)
            kwargs["load_init_states"] = partial(load_pruned_init, variant.init_file)
        if variant_scene(variant) is not None:
            # Styles and new objects are registered in the process that builds the env.
            folder = str(assets) if variant.needs_assets and assets is not None else None
            kwargs["scene_options"] = partial(scene_options, self.base_part(part), index, folder)
        kwargs.setdefault("render_every_step", False)  # the harness renders only the frames asked for
        return LiberoTaskEnv(self.base_part(part), base.task_id, **kwargs)

    def runnable(self, part: str, index: int, assets: str | None = None) -> bool:
        """Whether variant `index` can be built here (with the assets folder, if given)."""
        return runnable(self.variant(part, index), assets)

    def variant_perturbation(
        self, part: str, index: int, robot_init: str, prompt: str
    ) -> tuple[str, str, int, dict[str, dict[str, Any]]]:
        """(group, name, severity bucket, params per composed part) that re-create variant `index` of `part`."""
        if robot_init not in ROBOT_INIT_MODES:
            raise UsageError(f"--robot-init must be one of {', '.join(ROBOT_INIT_MODES)}, got '{robot_init}'")
        if prompt not in PROMPTS:
            raise UsageError(f"--prompt must be one of {', '.join(PROMPTS)}, got '{prompt}'")
        v = self.variant(part, index)
        parts: dict[str, dict[str, Any]] = {}
        # Every LIBERO-plus scene gets its agentview from the formula (names without a view: the default, rounded).
        view = list(v.params.get("view", DEFAULT_VIEW))
        pose = agentview_pose(_base_problem(self.base_part(part), v.base_task), view)
        parts["liberoplus_camera"] = {
            "camera": "agentview",
            "view": view,
            "pos": list(pose.pos),
            "quat": list(pose.normalised_quat()),
        }
        if v.category == "robot":
            k = v.params["initstate"]
            parts["liberoplus_robot"] = {"initstate": k, "joints": robot_init_qpos(k), "mode": robot_init}
        if v.category == "noise":
            kind, severity = noise_kind(v.params["noise"])
            parts["liberoplus_noise"] = {
                "noise": v.params["noise"],
                "kind": kind,
                "severity": severity,
                "corruption": noise_params(kind, severity),
                "cameras": ["image"],  # agentview only, as LIBERO-plus
            }
        if v.category == "layout":
            parts["liberoplus_layout"] = {**v.params, "bddl": v.scene_bddl, "init_file": v.init_file}
        scene = variant_scene(v)
        if scene is not None:
            parts["liberoplus_scene"] = scene.record()
        if v.category == "language":
            parts["liberoplus_language"] = {"instruction": variant_instruction(v), "source": "variant"}
        elif prompt == "leaky":
            parts["liberoplus_language"] = {"instruction": leaky_instruction(v), "source": "leaky"}
        return v.category, "+".join(parts), severity_bucket(v), parts

    def official_fields(self, part: str, index: int, robot_init: str, prompt: str) -> dict[str, Any]:
        """What every record of the variant carries about it (stable: part of the episode's identity)."""
        v = self.variant(part, index)
        base = self.base_task(part, index)
        return {
            "benchmark": BENCHMARK,
            "variant": v.name,
            "index": v.index,
            "suite_variants": len(self.variants(part)),  # how many the suite has: tables say their coverage
            "category": v.category,
            "kind": v.kind,
            "name_params": v.params,
            "base_suite": base.suite,
            "base_task_id": base.task_id,
            "robot_init": robot_init,
            "prompt": prompt,
        }


@cache
def _variant_tasks(part: str, base_part: str) -> tuple[TaskInfo, ...]:
    bases = {t.name: t for t in suite_tasks(base_part)}
    tasks = []
    for v in official_variants(base_part):
        b = bases[v.base_task]
        tasks.append(TaskInfo(part, v.index, v.name, b.instruction, b.goal, b.objects, b.fixtures))
    return tuple(tasks)


LiberoPlusSpatial = LiberoPlusSuite(
    "libero_plus_spatial", ("libero_plus_spatial",), "LIBERO-plus: 2,402 official variants of libero_spatial"
)
LiberoPlusObject = LiberoPlusSuite(
    "libero_plus_object", ("libero_plus_object",), "LIBERO-plus: 2,518 official variants of libero_object"
)
LiberoPlusGoal = LiberoPlusSuite(
    "libero_plus_goal", ("libero_plus_goal",), "LIBERO-plus: 2,591 official variants of libero_goal"
)
LiberoPlus10 = LiberoPlusSuite(
    "libero_plus_10", ("libero_plus_10",), "LIBERO-plus: 2,519 official variants of libero_10"
)
LiberoPlusAll = LiberoPlusSuite(
    "libero_plus",
    ("libero_plus_object", "libero_plus_spatial", "libero_plus_goal", "libero_plus_10"),
    "LIBERO-plus: all 10,030 official variants of the paper's four suites",
)
