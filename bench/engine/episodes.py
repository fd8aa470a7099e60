"""What a run is (`RunSpec`) and the episodes it expands to (`EpisodeSpec`), with their stable identities.

An episode's `variant` hashes everything that changes its outcome except the policy, and its `key` adds the
policy identity. Both are sha256 of canonical JSON, so they are equal across processes, machines and Python
runs; worker count, executor and output folder are not part of them. The variant also seeds the episode, so
every policy meets exactly the same scenes (paired comparisons)::

    spec = RunSpec(policy="random", checkpoint=None, suite="libero_object", tasks={"libero_object": (0,)},
                   episodes=2, seed=0)
    episodes = spec.expand(SUITES.get("libero_object"), PolicyIdentity("random"))
    env_child, perturbation_child, policy_child = episodes[0].seeds()
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from tlcbench.bench.core.errors import UsageError
from tlcbench.bench.core.protocols import DEFAULT_PROTOCOL, LEGACY_PROTOCOL, get_protocol
from tlcbench.bench.core.vocab import N_INIT_STATES, TRAINED_IMAGE_SIZE
from tlcbench.bench.suites.protocol import BuiltOnBase, PlansEpisodes
from tlcbench.policies.base import PolicyIdentity, TaskInfo, json_digest

if TYPE_CHECKING:
    from tlcbench.bench.suites.protocol import Suite

__all__ = ["MAX_EPISODES", "SEEDINGS", "EpisodeSpec", "PerturbationSpec", "RunSpec"]

# An episode index is an init state index.
MAX_EPISODES = N_INIT_STATES
# How LIBERO's fixture placement is seeded: from each episode's own seed, or as the reference clients do, one
# stream per task seeded with the run seed, its episodes (init states 0, 1, ...) drawing in order
# (bench/suites/fixture_stream).
SEEDINGS = ("episode", "task")


@dataclass(frozen=True)
class PerturbationSpec:
    """Which perturbation an episode meets; the concrete parameters are drawn from its seed at run time."""

    group: str = "none"
    name: str = "none"
    level: int = 0  # 0 = unperturbed, 1..5 = severity
    variant_index: int = 0  # several draws of the same perturbation and level
    # Parameters per composed part that a suite fixed (LIBERO-plus's official variants): nothing is drawn.
    params: Mapping[str, Any] | None = field(default=None, hash=False)
    versions: tuple[int, ...] = ()  # each composed part's class version (perturbations.base.Perturbation.version)

    def to_dict(self) -> dict[str, Any]:
        out = {"group": self.group, "name": self.name, "level": self.level, "variant_index": self.variant_index}
        if self.params is not None:  # only then: the identities of drawn perturbations stay as they were
            out["params"] = self.params
        if any(v > 1 for v in self.versions):  # version 1 is what keys were before versions existed
            out["versions"] = list(self.versions)
        return out

    @property
    def parts(self) -> tuple[str, ...]:
        """The perturbation names composed in this episode (none when unperturbed)."""
        return () if self.name == "none" else tuple(self.name.split("+"))


NO_PERTURBATION = PerturbationSpec()


@dataclass(frozen=True)
class EpisodeSpec:
    """One episode to run, complete: a worker needs nothing else to reproduce it."""

    suite: str  # the suite part, e.g. libero_object (also inside the composite suite `libero`)
    task_id: int
    task_name: str
    instruction: str  # the task's own
    init_state: int
    perturbation: PerturbationSpec
    seed: int  # the run seed
    max_steps: int
    policy: PolicyIdentity
    image_size: int = TRAINED_IMAGE_SIZE
    # An official benchmark variant (LIBERO-plus): its name, category, base task and protocol options.
    official: Mapping[str, Any] | None = field(default=None, hash=False)
    # Where a user's LIBERO-plus assets are (for variants that need them): a location, not an identity.
    assets: str | None = field(default=None, compare=False)
    # The protocol the run follows (bench.core.protocols): recorded; what of it changes the outcome (render size, step
    # limit) is in the fields above, so an episode run under another protocol with the same values is the same.
    protocol: str = field(default=DEFAULT_PROTOCOL, compare=False)
    seeding: str = "episode"  # SEEDINGS: where LIBERO's fixture placement draws from

    def _outcome_fields(self) -> dict[str, Any]:
        fields = {
            "suite": self.suite,
            "task_id": self.task_id,
            "task_name": self.task_name,
            "instruction": self.instruction,
            "init_state": self.init_state,
            "perturbation": self.perturbation.to_dict(),
            "seed": self.seed,
            "max_steps": self.max_steps,
            "image_size": self.image_size,
        }
        if self.official is not None:
            fields["official"] = self.official
        if self.seeding != "episode":  # only then: the identities of episodes seeded as before stay
            fields["seeding"] = self.seeding
        return fields

    def fixture_stream(self) -> tuple[int, int] | None:
        """(seed, episode) of the reference clients' per-task stream this episode's fixtures come from; None when
        they come from its own seed."""
        return (self.seed, self.init_state) if self.seeding == "task" else None

    @property
    def variant(self) -> str:
        """16 hex digits identifying the episode without the policy: every policy meets the same variant."""
        variant: str = json_digest(self._outcome_fields())
        return variant

    @property
    def key(self) -> str:
        """16 hex digits identifying the episode including the policy: the resume key."""
        policy = {
            "name": self.policy.name,
            "checkpoint": self.policy.checkpoint,
            "config_digest": self.policy.config_digest,
        }
        key: str = json_digest({"variant": self.variant, "policy": policy})
        return key

    def seeds(self) -> tuple[np.random.SeedSequence, np.random.SeedSequence, np.random.SeedSequence]:
        """Independent (env, perturbation, policy) seed sequences, a function of the run seed and the variant.

        An official variant takes its env and policy seeds from the unperturbed episode of its base task (the same
        fixture placement and policy noise): it differs from that episode only by its perturbation, so the two
        pair exactly.
        """
        root = np.random.SeedSequence(entropy=self.seed, spawn_key=(int(self.variant[:8], 16),))
        env, perturbation, policy = root.spawn(3)
        base = (self.official or {}).get("base_variant")
        if base is not None:
            env, _, policy = np.random.SeedSequence(entropy=self.seed, spawn_key=(int(base[:8], 16),)).spawn(3)
        return env, perturbation, policy

    def env_seed(self) -> int:
        """The integer seed for `env.reset(seed=...)`."""
        return int(self.seeds()[0].generate_state(1)[0])


@dataclass(frozen=True)
class RunSpec:
    """A run as the CLI parsed it: the identity stored in the manifest and compared on resume."""

    policy: str
    checkpoint: str | None
    suite: str
    # Task ids per suite part; None (or a part left out) selects all tasks of that part.
    tasks: Mapping[str, tuple[int, ...]] | None = field(default=None, hash=False)
    episodes: int = 5  # init states 0..episodes-1 of every task
    seed: int = 0
    max_steps: int | None = None  # None: the protocol's limit per part (the suite's own where it has none)
    image_size: int | None = None  # rendered camera side; None: the protocol's render size
    # Perturbation choices (names composed in one episode), each run at every level with `variants` draws.
    perturbations: tuple[tuple[str, ...], ...] = ()
    levels: tuple[int, ...] = (1, 2, 3, 4, 5)
    variants: int = 1
    grid: str | None = None  # a named grid (bench.engine.perturbing.GRIDS) instead of perturbations x levels x variants
    # Official-variant suites (LIBERO-plus) only; None elsewhere, and then absent from the identity.
    categories: tuple[str, ...] | None = None  # only variants of these categories
    sample: int | None = None  # a stratified sample of this many variants
    robot_init: str | None = None  # official | held
    prompt: str | None = None  # LIBERO-plus: clean | leaky; LIBERO-PRO: clean | filename
    assets: str | None = None  # a user's unzipped LIBERO-plus assets folder (--liberoplus-assets)
    # What the policy is built with besides the checkpoint (a policy behind a server: url, profile). Not in the
    # identity: the policy's own identity covers what of it changes an outcome (the profile), a URL is a location.
    policy_options: tuple[tuple[str, Any], ...] = field(default=(), compare=False)
    protocol: str = DEFAULT_PROTOCOL  # bench.core.protocols: render size, step limits, wait steps of a reference client
    seeding: str = "episode"  # SEEDINGS: fixtures from each episode's seed, or the reference clients' task stream

    def __post_init__(self) -> None:
        if self.seeding not in SEEDINGS:
            raise UsageError(f"seeding must be one of {', '.join(SEEDINGS)}, got '{self.seeding}'")
        protocol = get_protocol(self.protocol)  # UnknownProtocolError (a ValueError) naming the valid ones
        if self.image_size is None:
            object.__setattr__(self, "image_size", protocol.render_size)
        if not 1 <= self.episodes <= MAX_EPISODES:
            raise UsageError(f"episodes must be in 1..{MAX_EPISODES}, got {self.episodes}")
        if self.max_steps is not None and self.max_steps < 1:
            raise UsageError(f"max steps must be at least 1, got {self.max_steps}")
        if self.seed < 0:
            raise UsageError(f"seed must be non-negative, got {self.seed}")  # SeedSequence entropy is unsigned
        if self.image_size is not None and self.image_size < 1:
            raise UsageError(f"image size must be at least 1, got {self.image_size}")
        if self.variants < 1:
            raise UsageError(f"variants must be at least 1, got {self.variants}")
        object.__setattr__(self, "perturbations", tuple(tuple(c) for c in self.perturbations))
        object.__setattr__(self, "levels", tuple(self.levels))
        if self.tasks is not None:
            for part, ids in self.tasks.items():
                repeated = sorted({i for i in ids if list(ids).count(i) > 1})
                if repeated:  # the same episode twice would have the same key
                    raise UsageError(f"task id(s) {', '.join(map(str, repeated))} of {part} given twice")
            # Frozen: normalize through object.__setattr__ so equal specs compare and serialize equally.
            object.__setattr__(self, "tasks", {p: tuple(int(i) for i in ids) for p, ids in self.tasks.items()})

    def to_dict(self) -> dict[str, Any]:
        """The JSON-able identity of the run (no workers, output folder or executor: they change no outcome)."""
        return (
            {
                "policy": self.policy,
                "checkpoint": self.checkpoint,
                "suite": self.suite,
                "tasks": None if self.tasks is None else {p: list(ids) for p, ids in self.tasks.items()},
                "episodes": self.episodes,
                "seed": self.seed,
                "max_steps": self.max_steps,
                "image_size": self.image_size,
                "perturbations": [list(c) for c in self.perturbations],
                "levels": list(self.levels),
                "variants": self.variants,
                "grid": self.grid,
            }
            | {k: v for k, v in self._official_options().items() if v is not None}
            | self._protocol_identity()
        )

    def _protocol_identity(self) -> dict[str, Any]:
        """The protocol's name where it decides something the other fields do not say: the step limits (the render
        size is `image_size`). Absent means LeRobot's limits, as before protocols existed, so a run folder made then
        resumes with the same values given explicitly."""
        seeding = {"seeding": self.seeding} if self.seeding != "episode" else {}
        if self.max_steps is not None or self.protocol == LEGACY_PROTOCOL:
            return seeding
        return {"protocol": self.protocol} | seeding

    def step_limit(self, suite: Suite, part: str) -> int:
        """The step limit of an episode of `part`: the run's, else the protocol's for the LIBERO suite the part is
        built on (`suite.base_part`, where a suite derives its parts from LIBERO's), else the suite's own."""
        if self.max_steps is not None:
            return self.max_steps
        base = suite.base_part(part) if isinstance(suite, BuiltOnBase) else part
        limit = get_protocol(self.protocol).step_limit(base)
        own: int = suite.max_steps(part)
        return limit if limit is not None else own

    def _official_options(self) -> dict[str, Any]:
        categories = None if self.categories is None else list(self.categories)
        return {
            "categories": categories,
            "sample": self.sample,
            "robot_init": self.robot_init,
            "prompt": self.prompt,
            "assets": self.assets,
        }

    def perturbation_cells(self) -> list[PerturbationSpec]:
        """What every (task, init state) meets: each choice at each level, `variants` times; or the grid's cells."""
        from tlcbench.bench.engine.perturbing import GRIDS, describe
        from tlcbench.bench.engine.registry import PERTURBATIONS

        if self.grid is not None:
            cells = GRIDS[self.grid]()["cells"]
        elif self.perturbations:
            cells = [(c, lvl, v) for c in self.perturbations for lvl in self.levels for v in range(self.variants)]
        else:
            return [NO_PERTURBATION]
        specs = []
        for choice, level, variant in cells:
            group, name = describe(choice)
            versions = tuple(int(PERTURBATIONS.get(n).version) for n in choice)
            specs.append(PerturbationSpec(group, name, level, variant, versions=versions))
        return specs

    def selected_tasks(self, suite: Suite) -> list[TaskInfo]:
        """The selected tasks in suite-part order; ValueError naming the valid range for an unknown task id."""
        unknown_parts = sorted(set(self.tasks or {}) - set(suite.parts))
        if unknown_parts:
            raise UsageError(f"suite '{suite.name}' has no part(s) {', '.join(unknown_parts)}")
        selected: list[TaskInfo] = []
        for part in suite.parts:
            tasks = suite.tasks(part)
            ids = (self.tasks or {}).get(part)
            if ids is None:
                selected.extend(tasks)
                continue
            for task_id in ids:
                if not 0 <= task_id < len(tasks):
                    raise UsageError(f"task id {task_id} out of range for {part}: valid 0..{len(tasks) - 1}")
                selected.append(tasks[task_id])
        return selected

    def episode(
        self,
        task: TaskInfo,
        init_state: int,
        perturbation: PerturbationSpec,
        suite: Suite,
        policy: PolicyIdentity,
        official: Mapping[str, Any] | None = None,
    ) -> EpisodeSpec:
        """The episode of this run on `task` at `init_state` under `perturbation` (its step limit: the run's or
        the suite's own for the task's part)."""
        assert self.image_size is not None  # resolved in __post_init__
        return EpisodeSpec(
            suite=task.suite,
            task_id=task.task_id,
            task_name=task.name,
            instruction=task.instruction,
            init_state=init_state,
            perturbation=perturbation,
            seed=self.seed,
            max_steps=self.step_limit(suite, task.suite),
            policy=policy,
            image_size=self.image_size,
            official=official,
            protocol=self.protocol,
            seeding=self.seeding,
        )

    def expand(self, suite: Suite, policy: PolicyIdentity) -> list[EpisodeSpec]:
        """Every episode of the run, in a deterministic order: a benchmark suite's own plan (`PlansEpisodes`),
        else suite part, task (as selected), init state, perturbation cell."""
        if isinstance(suite, PlansEpisodes):
            return suite.plan(self, policy)
        cells = self.perturbation_cells()
        return [
            self.episode(task, init_state, cell, suite, policy)
            for task in self.selected_tasks(suite)
            for init_state in range(self.episodes)
            for cell in cells
        ]
