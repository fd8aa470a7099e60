"""What tlcbench's speed rests on, measured side by side in one run on this machine (`tlcbench perf` prints it).

Every comparison runs its two sides alternately, `repeats` times, on the same task, init states, actions or policy,
so a noisy neighbour slows both; it reports the median of each side and the median of the per-repeat ratios:

- harness vs bare loop: the same actions stepped through `run_episode` on `LiberoTaskEnv` and through a plain loop
  over LIBERO's own `ControlEnv`, both rendering both cameras every step (stepping only: resets are timed apart;
  2 x repeats + 1 pairs, since the difference is smaller than the machine's noise);
- lazy vs eager rendering: whole episodes of one policy rendering only the frames it reads, then every frame;
- tlcbench vs lerobot_eval: the same checkpoint, task, init states and episode length through tlcbench's rollout
  (one worker, its env built and reset once beforehand, as lerobot_eval's env is) and LeRobot's own eval loop;
- 1 vs 2 worker processes: steady-state episodes per hour (from the second finished episode of each worker on);
- K episodes in lockstep vs 1 (batched policy calls): `perf_batch`; batched plans alone: `perf_plan`;
- peak memory of a worker process, and the per-frame cost of the observation perturbations.

One concern in one module: the harness's own cost per episode stage, measured side by side (`tlcbench perf`).
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tlcbench.bench.core.record import has_outcome
from tlcbench.bench.core.vocab import TRAINED_IMAGE_SIZE
from tlcbench.bench.engine.episodes import EpisodeSpec, RunSpec
from tlcbench.bench.engine.registry import SUITES
from tlcbench.bench.engine.rollout import run_episode
from tlcbench.bench.engine.worker import WorkerSetup
from tlcbench.bench.suites.libero import CAMERA_KEYS, NOOP_ACTION, SETTLE_STEPS, LiberoTaskEnv, control_env, init_states
from tlcbench.policies.base import PolicyIdentity, TaskInfo

__all__ = [
    "Comparison",
    "PerfSetup",
    "alternate",
    "harness_vs_bare_loop",
    "lazy_vs_eager",
    "observation_costs",
    "peak_rss_mb",
    "pool_rate",
    "steady_rate",
    "tlcbench_vs_lerobot",
    "workers_scaling",
]

BOTH_CAMERAS = tuple(CAMERA_KEYS)


@dataclass(frozen=True)
class PerfSetup:
    """Where and how long: one LIBERO task, episodes of `max_steps` steps, `repeats` alternating measurements."""

    suite: str = "libero_object"  # a suite part
    task_id: int = 0
    episodes: int = 2
    max_steps: int = 64
    repeats: int = 3
    image_size: int = TRAINED_IMAGE_SIZE
    seed: int = 0

    def specs(self, policy: PolicyIdentity, episodes: int | None = None) -> list[EpisodeSpec]:
        run = RunSpec(policy=policy.name, checkpoint=policy.checkpoint, suite=self.suite,
                      tasks={self.suite: (self.task_id,)}, episodes=episodes or self.episodes, seed=self.seed,
                      max_steps=self.max_steps, image_size=self.image_size)  # fmt: skip
        return run.expand(SUITES.get(self.suite), policy)

    def task(self) -> TaskInfo:
        return SUITES.get(self.suite).tasks(self.suite)[self.task_id]


@dataclass(frozen=True)
class Comparison:
    """Two sides timed alternately; `ratio` is the median over repeats of baseline / candidate."""

    name: str
    baseline: str
    candidate: str
    baseline_values: tuple[float, ...]
    candidate_values: tuple[float, ...]
    unit: str = "s"  # what the values measure (smaller is faster unless `higher_is_better`)
    higher_is_better: bool = False
    notes: dict[str, Any] = field(default_factory=dict)

    @property
    def ratio(self) -> float:
        pairs = zip(self.baseline_values, self.candidate_values, strict=True)
        ratios = [(c / b) if self.higher_is_better else (b / c) for b, c in pairs]
        return statistics.median(ratios)

    @property
    def baseline_median(self) -> float:
        return statistics.median(self.baseline_values)

    @property
    def candidate_median(self) -> float:
        return statistics.median(self.candidate_values)


def alternate(repeats: int, first: Callable[[], float], second: Callable[[], float]) -> tuple[list[float], ...]:
    """Run the two measurements `repeats` times, swapping their order every repeat."""
    a, b = [], []
    for r in range(repeats):
        if r % 2 == 0:
            a.append(first())
            b.append(second())
        else:
            b.append(second())
            a.append(first())
    return a, b


# -- harness vs bare loop --


class _Replay:
    """Plays a fixed action sequence and reads every camera (the harness side of the bare-loop comparison)."""

    name = "replay"
    cameras = BOTH_CAMERAS
    needs_privileged_state = False
    identity = PolicyIdentity("replay")

    def __init__(self, actions: np.ndarray) -> None:
        self._actions = actions
        self._t = 0

    def check_task(self, task: TaskInfo) -> None:
        pass

    def reset(self, seed: np.random.SeedSequence, task: TaskInfo) -> None:
        self._t = 0

    def needs_frame(self, step: int) -> bool:
        return True

    def act(self, observation: dict[str, Any], instruction: str) -> np.ndarray:
        self._t += 1
        return self._actions[self._t - 1]

    def close(self) -> None:
        pass


class _TimedEnv(LiberoTaskEnv):
    """LiberoTaskEnv noting how long its last reset took, so stepping can be timed apart from resetting."""

    last_reset_s = 0.0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[dict, dict]:
        start = time.perf_counter()
        try:
            return super().reset(seed=seed, options=options)
        finally:
            self.last_reset_s = time.perf_counter() - start


def harness_vs_bare_loop(setup: PerfSetup) -> Comparison:
    """Seconds of stepping `max_steps` fixed random actions, both cameras rendered every step, success checked."""
    actions = np.random.default_rng(setup.seed).uniform(-1, 1, (setup.max_steps, 7))
    bare = control_env(setup.suite, setup.task_id, BOTH_CAMERAS, setup.image_size)
    states = init_states(setup.suite, setup.task_id)
    env = _TimedEnv(setup.suite, setup.task_id, image_size=setup.image_size, max_steps=setup.max_steps)
    policy = _Replay(actions)
    (spec,) = setup.specs(policy.identity, episodes=1)
    task = setup.task()
    bare.reset()  # the first (hard) reset, outside the clock as the harness's is

    def bare_loop() -> float:
        bare.env.hard_reset = False  # the same scene reuse as the harness
        np.random.seed(setup.seed)
        bare.reset()
        bare.set_init_state(states[0])
        for _ in range(SETTLE_STEPS):
            bare.step(NOOP_ACTION)
        bare.env.sim._render_context_offscreen.gl_ctx.make_current()  # two envs live in this process
        start = time.perf_counter()
        for action in actions:
            bare.step(action)
            if bare.check_success():
                break
        return time.perf_counter() - start

    def harness() -> float:
        record = run_episode(env, policy, spec, task, eager=True)
        if not has_outcome(record):
            raise RuntimeError(f"harness episode failed: {record['error']}")
        return record["wall_s"] - env.last_reset_s

    try:
        harness()  # builds the env and does its hard reset
        # The two sides differ by a few percent at most while a 2-core machine's noise is of that size: more pairs.
        bare_s, harness_s = alternate(2 * setup.repeats + 1, bare_loop, harness)
    finally:
        env.close()
        bare.close()
    return Comparison(
        "harness vs bare loop", "bare ControlEnv loop", "tlcbench run_episode", tuple(bare_s), tuple(harness_s),
        notes={"steps": setup.max_steps, "ms_per_step_bare": 1000 * statistics.median(bare_s) / setup.max_steps},
    )  # fmt: skip


# -- lazy vs eager rendering --


def lazy_vs_eager(setup: PerfSetup, policy: Any, label: str) -> Comparison:
    """Seconds per whole episode (soft reset included) of `policy`, rendering lazily vs every step."""
    env = LiberoTaskEnv(setup.suite, setup.task_id, cameras=tuple(policy.cameras), image_size=setup.image_size,
                        max_steps=setup.max_steps, render_every_step=False)  # fmt: skip
    specs = setup.specs(policy.identity, episodes=max(setup.repeats, 1))
    task = setup.task()
    records: dict[bool, list[dict]] = {True: [], False: []}

    def episode(eager: bool) -> Callable[[], float]:
        def run() -> float:
            spec = specs[len(records[eager]) % len(specs)]  # both sides of a repeat run the same init state
            record = run_episode(env, policy, spec, task, eager=eager)
            if not has_outcome(record):
                raise RuntimeError(f"{label} episode failed: {record['error']}")
            records[eager].append(record)
            return record["wall_s"]

        return run

    try:
        run_episode(env, policy, specs[0], task)  # env build and first hard reset, outside the comparison
        eager_s, lazy_s = alternate(setup.repeats, episode(True), episode(False))
    finally:
        env.close()
    steps = sum(r["steps"] for r in records[True])
    policy_ms = 1000 * sum(r["policy_s"] for r in records[False]) / max(1, sum(r["steps"] for r in records[False]))
    step_ms = 1000 * sum(r["sim_s"] for r in records[True]) / max(1, steps)
    return Comparison(
        f"lazy vs eager rendering ({label})", "eager (every frame)", "lazy (frames the policy reads)",
        tuple(eager_s), tuple(lazy_s),
        notes={"policy_ms_per_step": policy_ms, "rendered_step_ms": step_ms, "steps": setup.max_steps},
    )  # fmt: skip


# -- tlcbench vs lerobot_eval --


def tlcbench_vs_lerobot(setup: PerfSetup, name: str, checkpoint: Path) -> Comparison:
    """Episodes per hour of the same checkpoint on the same episodes: LeRobot's eval loop vs tlcbench's rollout."""
    from tlcbench.bench.engine.registry import build_policy
    from tlcbench.bench.tools.perf_lerobot import lerobot_eval_episodes

    policy = build_policy(name, str(checkpoint))
    specs = setup.specs(policy.identity)
    task = setup.task()
    env = LiberoTaskEnv(setup.suite, setup.task_id, cameras=tuple(policy.cameras), image_size=setup.image_size,
                        max_steps=setup.max_steps, render_every_step=False)  # fmt: skip
    steps: dict[str, list[int]] = {"tlcbench": [], "lerobot": []}

    def tlcbench() -> float:
        start = time.perf_counter()
        records = [run_episode(env, policy, spec, task) for spec in specs]
        wall = time.perf_counter() - start
        failed = [r["error"] for r in records if not has_outcome(r)]
        if failed:
            raise RuntimeError(f"tlcbench episode failed: {failed[0]}")
        steps["tlcbench"].append(sum(r["steps"] for r in records))
        return len(specs) / wall * 3600

    def lerobot() -> float:
        result = lerobot_eval_episodes(
            checkpoint, setup.suite, setup.task_id, len(specs),
            episode_length=setup.max_steps, image_size=setup.image_size, seed=setup.seed,
        )  # fmt: skip
        steps["lerobot"].append(result.steps)
        return result.episodes / result.wall_s * 3600

    try:
        env.reset(seed=setup.seed, options={"init_state": 0})  # built and reset once, as lerobot_eval's env is
        lerobot_rate, tlcbench_rate = alternate(setup.repeats, lerobot, tlcbench)
    finally:
        env.close()
        policy.close()
    return Comparison(
        "tlcbench vs lerobot_eval", "lerobot_eval", "tlcbench", tuple(lerobot_rate), tuple(tlcbench_rate),
        unit="episodes/hour", higher_is_better=True,
        notes={"episodes": len(specs), "steps": {k: sorted(set(v)) for k, v in steps.items()}},
    )  # fmt: skip


# -- worker processes --


def steady_rate(arrivals: list[float], workers: int) -> float:
    """Episodes per hour after every worker has finished its first episode (process start and build excluded)."""
    arrivals = sorted(arrivals)
    done = len(arrivals) - workers
    if done < 1:
        raise ValueError(f"need more than {workers} episodes to measure {workers} workers")
    return done / (arrivals[-1] - arrivals[workers - 1]) * 3600


def peak_rss_mb(pid: int) -> float:
    """The peak resident memory (VmHWM) of a live process, in MB; 0 once it is gone."""
    try:
        with open(f"/proc/{pid}/status") as status:
            for line in status:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def pool_rate(
    setup: PerfSetup, worker_setup: WorkerSetup, workers: int, identity: PolicyIdentity, watch: Sequence[int] = ()
) -> tuple[float, float, float]:
    """(steady-state episodes per hour, peak MB of the largest worker, peak MB of the largest `watch` process)
    of a process pool of `workers`, 4 episodes a worker (a slot: `envs_per_worker` in lockstep count as many)."""
    import multiprocessing

    from tlcbench.bench.engine.executors import ProcessPoolExecutor

    slots = workers * worker_setup.envs_per_worker
    specs = setup.specs(identity, episodes=4 * slots)
    pool = ProcessPoolExecutor(worker_setup, workers=workers)
    arrivals, peak, watched = [], 0.0, 0.0
    try:
        for record in pool.run(specs):
            if not has_outcome(record):
                raise RuntimeError(f"worker episode failed: {record['error']}")
            arrivals.append(time.perf_counter())
            # Sampled while the workers live: their peaks so far (the last sample holds the whole run's).
            peak = max([peak, *(peak_rss_mb(p.pid) for p in multiprocessing.active_children() if p.pid)])
            watched = max([watched, *(peak_rss_mb(pid) for pid in watch)])
    finally:
        pool.close()
    return steady_rate(arrivals, slots), peak, watched


def workers_scaling(setup: PerfSetup, name: str, checkpoint: Path | None, identity: PolicyIdentity) -> Comparison:
    """Steady-state episodes per hour with 1 and 2 worker processes, and the peak memory of a worker."""
    peaks: dict[int, float] = {1: 0.0, 2: 0.0}

    def rate(workers: int) -> Callable[[], float]:
        def measure() -> float:
            own = WorkerSetup(suite=setup.suite, policy=name, checkpoint=str(checkpoint) if checkpoint else None)
            value, peak, _ = pool_rate(setup, own, workers, identity)
            peaks[workers] = max(peaks[workers], peak)
            return value

        return measure

    one, two = alternate(setup.repeats, rate(1), rate(2))
    return Comparison(
        "1 vs 2 worker processes", "1 worker", "2 workers", tuple(one), tuple(two), unit="episodes/hour",
        higher_is_better=True,
        notes={"peak_rss_mb_1_worker": peaks[1], "peak_rss_mb_per_worker_of_2": peaks[2], "episodes_per_worker": 4},
    )  # fmt: skip


# -- observation perturbations --


def observation_costs(frames: int, size: int) -> Iterator[tuple[str, int, float]]:
    """(perturbation, level, median ms per frame) of every observation perturbation, on a real rendered frame."""
    from tlcbench.bench.engine.perturbing import group_members
    from tlcbench.bench.engine.registry import PERTURBATIONS
    from tlcbench.perturbations.base import ObservationEdit

    env = LiberoTaskEnv("libero_spatial", 0, image_size=size)
    try:
        obs, _ = env.reset(seed=0, options={"init_state": 0, "render": True})
    finally:
        env.close()
    image = obs["pixels"]["image"]
    for names in group_members().values():
        for name in names:
            cls = PERTURBATIONS.get(name)
            if not issubclass(cls, ObservationEdit):
                continue
            for level in cls.levels:
                edit = cls(env, cls.draw(np.random.default_rng(level), level))
                edit.start_episode()
                times = []
                for _ in range(frames):
                    start = time.perf_counter()
                    edit.transform(image, "image")
                    times.append((time.perf_counter() - start) * 1000)
                yield name, level, statistics.median(times)
    yield from _liberoplus_noise_costs(env, image, frames)


def _liberoplus_noise_costs(env: Any, image: np.ndarray, frames: int) -> Iterator[tuple[str, int, float]]:
    """The same for LIBERO-plus's official corruptions at its ten severities (`_noise_1` .. `_noise_50`)."""
    from tlcbench.perturbations.liberoplus import LiberoPlusNoise
    from tlcbench.perturbations.liberoplus_noise import noise_kind, noise_params

    for m in range(1, 51):
        kind, severity = noise_kind(m)
        params = {"kind": kind, "severity": severity, "corruption": noise_params(kind, severity), "seed": m}
        edit = LiberoPlusNoise(env, params)
        edit.transform(image, "image")  # warm-up: per-parameter caches
        times = []
        for step in range(frames):
            edit.steps_since_reset = step  # a new frame's random draws, as in an episode
            start = time.perf_counter()
            edit.transform(image, "image")
            times.append((time.perf_counter() - start) * 1000)
        yield f"liberoplus {kind}", severity, statistics.median(times)
