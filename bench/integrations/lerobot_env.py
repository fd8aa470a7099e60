"""tlcbench's suites as a LeRobot env type, so that LeRobot's own eval loop runs them::

    lerobot-eval --policy.path=CKPT --env.type=tlcbench --env.suite=libero_plus_spatial --env.category=camera \
        --eval.n_episodes=1 --eval.batch_size=1

The plugin distribution `lerobot_env_tlcbench` (plugins/, installed by `make setup`) imports this module when
lerobot-eval starts, which registers `TlcbenchEnvConfig` as `--env.type=tlcbench`. Its fields are `tlcbench run`'s
options: `suite`, `tasks` (task ids, or variant indices of a libero_plus_* suite), `perturb`/`levels`/`variants`
(graded perturbations), `category`/`sample`/`prompt`/`robot_init`/`liberoplus_assets` (LIBERO-plus, and category and
prompt on LIBERO-PRO), `seed`, `max_steps`, `image_size`, `cameras`; `episode_log` appends tlcbench's record of every
episode played (perturbation parameters, instruction given, seed, variant) to a JSON-lines file.

What an episode is comes from tlcbench's planner (`RunSpec.expand`) and is played by its rollout (`EpisodeRun`):
episode k that lerobot-eval plays on a task is the k-th episode `tlcbench run` plans for that task with the same
options (init state k, or for graded perturbations the k-th (init state, level, draw) cell; a LIBERO-plus variant is
one task of one episode). Its env seed, fixture placement and perturbation draws follow from the run seed
(`--env.seed`) and the episode's identity, not from lerobot-eval's `--seed` (which still seeds the policy's noise),
so the episode starts from the same MuJoCo state and ends the same way as in `tlcbench run`. Observations are
LeRobot's LIBERO contract (`pixels.image`, `pixels.image2`, `robot_state`), every frame rendered, and the env's
processor is LeRobot's own `LiberoProcessorStep`: a checkpoint `--env.type=libero` evaluates is evaluated the same
way. Importing this module builds no scene and imports no simulator.
"""

from __future__ import annotations

import atexit
import contextlib
import json
import os
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import gymnasium as gym
import numpy as np
from lerobot.configs import PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.envs.configs import LiberoEnv as LeRobotLiberoConfig

from tlcbench.bench.core.protocols import DEFAULT_PROTOCOL
from tlcbench.bench.core.vocab import DEFAULT_LEVELS
from tlcbench.bench.suites.protocol import scene_of

if TYPE_CHECKING:
    from tlcbench.bench.engine.episode_run import EpisodeRun
    from tlcbench.bench.engine.episodes import EpisodeSpec

__all__ = ["ENV_TYPE", "POLICY_NAME", "LeRobotEpisodeEnv", "TlcbenchEnvConfig", "scene_start"]

ENV_TYPE = "tlcbench"
POLICY_NAME = "lerobot-eval"  # the policy of the records an episode log holds: whatever lerobot-eval was given
# robosuite camera -> the key of LeRobot's LIBERO features (lerobot.utils.constants.LIBERO_KEY_PIXELS_*)
CAMERA_FEATURES = {"agentview": "pixels/agentview_image", "robot0_eye_in_hand": "pixels/robot0_eye_in_hand_image"}


def _env_flag(name: str) -> str:
    """How lerobot-eval names a field: `--env.robot_init` (its config fields are tlcbench's options)."""
    return f"--env.{name}"


@EnvConfig.register_subclass(ENV_TYPE)
@dataclass
class TlcbenchEnvConfig(EnvConfig):
    """`--env.type=tlcbench`: a tlcbench suite, its perturbations or official variants, in LeRobot's eval loop."""

    suite: str = "libero_spatial"  # a tlcbench suite (`tlcbench list suites`)
    tasks: str | None = None  # task ids, or a libero_plus_* suite's variant indices: "0,3,5-9" (default: all)
    seed: int = 0  # the run seed of `tlcbench run --seed`: env seeds and perturbation draws follow from it
    max_steps: int | None = None  # the step limit (default: the protocol's for the suite)
    image_size: int | None = None  # the side of every camera's square image (default: the protocol's)
    protocol: str = DEFAULT_PROTOCOL  # `tlcbench run --protocol`: openpi (LIBERO's published protocol) or lerobot
    seeding: str = "episode"  # `tlcbench run --seeding`: episode, or task (the reference clients' fixture stream)
    cameras: str = "agentview,robot0_eye_in_hand"  # rendered as pixels.image and pixels.image2
    perturb: str = "none"  # graded perturbations: names or groups, `a,b` separately, `a+b` composed
    levels: str = DEFAULT_LEVELS  # their levels: 1-5, 3 or 1,3,5
    variants: int = 1  # draws per perturbation and level
    category: str | None = None  # LIBERO-plus / LIBERO-PRO: only variants of these categories (camera,robot)
    sample: int | None = None  # LIBERO-plus: a stratified sample of this many variants
    prompt: str | None = None  # LIBERO-plus: clean | leaky; LIBERO-PRO: clean | filename
    robot_init: str | None = None  # LIBERO-plus: official | held
    liberoplus_assets: str | None = None  # LIBERO-plus: an unzipped copy of its assets (light, background, _add_)
    episode_log: str | None = None  # append tlcbench's record of each episode played to this JSON-lines file
    fps: int = 20  # LIBERO steps at 20 Hz
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        unknown = [c for c in self.camera_names if c not in CAMERA_FEATURES]
        if unknown:
            raise ValueError(f"--env.cameras: unknown camera(s) {unknown}; valid: {', '.join(CAMERA_FEATURES)}")
        from tlcbench.bench.core.protocols import UnknownProtocolError, get_protocol

        try:
            protocol = get_protocol(self.protocol)
        except UnknownProtocolError as exc:
            raise ValueError(f"--env.protocol: {exc}") from None
        if self.image_size is None:
            self.image_size = protocol.render_size
        if self.image_size < 16:
            raise ValueError(f"--env.image_size must be at least 16, got {self.image_size}")
        # LeRobot's own LIBERO features at this image size, less the cameras left out.
        libero = LeRobotLiberoConfig(
            obs_type="pixels_agent_pos", observation_height=self.image_size, observation_width=self.image_size
        )
        dropped = {key for camera, key in CAMERA_FEATURES.items() if camera not in self.camera_names}
        self.features = {k: v for k, v in libero.features.items() if k not in dropped}
        self.features_map = {k: v for k, v in libero.features_map.items() if k not in dropped}

    @property
    def camera_names(self) -> tuple[str, ...]:
        return tuple(c.strip() for c in self.cameras.split(",") if c.strip())

    @property
    def gym_kwargs(self) -> dict[str, Any]:
        return {}

    def get_env_processors(self) -> tuple[Any, Any]:
        """LeRobot's LIBERO processors: LiberoProcessorStep (images turned 180 degrees, the 8-dim state)."""
        from lerobot.processor import PolicyProcessorPipeline

        from tlcbench.policies.libero_contract import libero_env_preprocessor

        return libero_env_preprocessor(), PolicyProcessorPipeline(steps=[])

    def plan(self) -> dict[str, dict[int, list[EpisodeSpec]]]:
        """tlcbench's episodes of this config, per suite part and task, in `tlcbench run`'s order, planned by the
        engine's one planner (`bench.engine.plan`); UsageError naming the option at fault as `--env.<field>`."""
        from tlcbench.bench.core.errors import UsageError
        from tlcbench.bench.engine.plan import RunRequest, plan_spec
        from tlcbench.bench.suites.protocol import BenchmarkOptions
        from tlcbench.policies.base import PolicyIdentity

        assets = Path(self.liberoplus_assets).expanduser() if self.liberoplus_assets is not None else None
        benchmark = BenchmarkOptions(
            category=self.category, sample=self.sample, robot_init=self.robot_init, prompt=self.prompt, assets=assets
        )
        request = RunRequest(
            policy=POLICY_NAME, suite=self.suite, tasks=self.tasks, seed=self.seed, max_steps=self.max_steps,
            image_size=self.image_size, protocol=self.protocol, seeding=self.seeding, perturb=self.perturb,
            levels=self.levels, variants=self.variants, benchmark=benchmark,
            # Every init state: lerobot-eval's --eval.n_episodes decides how many are played (LIBERO-plus: one).
            episodes="all",
        )  # fmt: skip
        planned_spec = plan_spec(request, flag=_env_flag)
        planned: dict[str, dict[int, list[EpisodeSpec]]] = {}
        for episode in planned_spec.spec.expand(planned_spec.suite, PolicyIdentity(POLICY_NAME)):
            planned.setdefault(episode.suite, {}).setdefault(episode.task_id, []).append(episode)
        if not planned:
            raise UsageError(f"the options select no episode of suite '{self.suite}'")
        return planned

    def create_envs(self, n_envs: int, use_async_envs: bool = False) -> dict[str, dict[int, Any]]:
        """{suite part: {task id: VectorEnv of n_envs}}; sub-env i plays the task's episodes i, i + n_envs, ..."""
        os.environ.setdefault("MUJOCO_GL", "egl")  # before robosuite is first imported (here or in a worker)
        envs: dict[str, dict[int, Any]] = {}
        for part, tasks in self.plan().items():
            for task_id, specs in tasks.items():
                factories = [
                    partial(LeRobotEpisodeEnv, self.suite, specs, i, n_envs, self.camera_names, self.episode_log)
                    for i in range(n_envs)
                ]
                envs.setdefault(part, {})[task_id] = _vector_env(factories, use_async_envs and n_envs > 1)
        return envs


def _vector_env(factories: list[Callable[[], gym.Env]], use_async: bool) -> Any:
    from lerobot.envs.utils import freeze_after_episode_end

    if use_async:
        # LeRobot's own lazy async env (its LIBERO envs use it): a task's worker processes start when it runs.
        from lerobot.envs.utils import _LazyAsyncVectorEnv

        return _LazyAsyncVectorEnv(factories)
    # Frozen after its episode: a sub-env that ended before the others is not stepped on (nor autoreset into
    # the next episode of its task) while they finish.
    frozen = [freeze_after_episode_end(f) for f in factories]
    return gym.vector.SyncVectorEnv(frozen, autoreset_mode=gym.vector.AutoresetMode.NEXT_STEP)


def scene_start(env: Any) -> dict[str, Any]:
    """How a LIBERO episode starts, measured on its env after reset: a digest of MuJoCo's state (time, qpos, qvel)
    and the agentview camera's pose."""
    import hashlib

    state = np.asarray(env.sim.get_state().flatten(), dtype=np.float64)
    camera = env.sim.model.camera_name2id("agentview")
    return {
        "sim_state_digest": hashlib.sha256(state.tobytes()).hexdigest()[:16],
        "agentview_pos": [float(x) for x in env.model.cam_pos[camera]],
        "agentview_quat": [float(x) for x in env.model.cam_quat[camera]],
    }


class _WarmScenes:
    """One compiled scene per sub-env slot, kept from the task that closed it for the next task that opens it.

    LeRobot builds an env per task and closes it when the task has run; tlcbench's official variants of one base
    task share a scene (`scene_key`), as they do in a `tlcbench run` worker: the next variant then soft-resets it
    (0.3 s) instead of compiling it again (4-9 s). Another scene closes the kept one.
    """

    def __init__(self) -> None:
        self._kept: dict[int, tuple[tuple[Any, ...], Any]] = {}
        self._lock = threading.Lock()
        self._closes_at_exit = False

    def take(self, slot: int, scene_id: tuple[Any, ...], own: Any) -> Any:
        """The kept scene of `slot` if it is `scene_id`'s (then `own`, never built, is dropped), else `own`."""
        with self._lock:
            kept = self._kept.pop(slot, None)
        if kept is None:
            return own
        if kept[0] == scene_id:
            own.close()
            return kept[1]
        kept[1].close()
        return own

    def keep(self, slot: int, scene_id: tuple[Any, ...], scene: Any) -> None:
        if not self._closes_at_exit:
            # Registered after robosuite's own exit handler (it terminates EGL), so this one runs first.
            atexit.register(self.close)
            self._closes_at_exit = True
        with self._lock:
            previous = self._kept.pop(slot, None)
            self._kept[slot] = (scene_id, scene)
        if previous is not None:
            previous[1].close()

    def close(self) -> None:
        with self._lock:
            kept, self._kept = self._kept, {}
        for _, scene in kept.values():
            with contextlib.suppress(Exception):  # at exit: a GL context may be gone already
                scene.close()


_WARM = _WarmScenes()


class LeRobotEpisodeEnv(gym.Env):
    """The episodes tlcbench plans for one task, played one per reset, behind LeRobot's LIBERO gym interface.

    `task_description` is the instruction the policy is given (a language perturbation's rewrite), `task` the
    task's name, `_max_episode_steps` the step limit; `info["is_success"]` LIBERO's goal check. Reset seeds and
    options from lerobot-eval are not used: the episode is tlcbench's (see the module docstring).
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(
        self,
        suite: str,
        specs: Sequence[EpisodeSpec],
        first: int = 0,
        stride: int = 1,
        cameras: tuple[str, ...] = tuple(CAMERA_FEATURES),
        episode_log: str | None = None,
    ) -> None:
        from tlcbench.bench.engine.registry import SUITES

        if not specs:
            raise ValueError("a task needs at least one episode")
        self.specs = list(specs)
        self._next, self._stride = first, stride
        self.episode_log = episode_log
        spec = self.specs[0]
        self.suite = SUITES.get(suite)
        assets = {"assets": spec.assets} if spec.assets is not None else {}
        self.scene = self.suite.make_env(
            spec.suite, spec.task_id, cameras=cameras, image_size=spec.image_size, max_steps=spec.max_steps, **assets
        )  # its simulator is built on the first reset, unless a warm one of the same scene is taken over then
        where = scene_of(self.suite, spec.suite, spec.task_id)
        self._scene_id = (suite, where, spec.max_steps, spec.image_size, tuple(cameras), spec.assets)
        self._slot = first
        self._closed = False
        self.render_mode = "rgb_array"
        self.task = spec.task_name
        self.task_description = spec.instruction
        self._max_episode_steps = spec.max_steps
        self.observation_space = self.scene.observation_space
        self.action_space = self.scene.action_space
        self._run: EpisodeRun | None = None
        self._obs: dict[str, Any] = {}  # the last observation (also after the episode ended)
        self._episode = -1
        self._start: dict[str, Any] = {}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[dict, dict]:
        from tlcbench.bench.engine.episode_run import EpisodeRun

        super().reset(seed=seed)
        self._finish()  # an episode lerobot-eval stopped stepping is logged as it stands
        if self._episode < 0:
            self.scene = _WARM.take(self._slot, self._scene_id, self.scene)
        self._episode = self._next
        self._next += self._stride
        spec = self.specs[self._episode % len(self.specs)]
        self._run = run = EpisodeRun(self.scene, spec, eager=True)
        run.reset(render=True)
        self._start = scene_start(self.scene)
        self.task_description = run.instruction
        self._obs = run.obs
        return run.obs, {"is_success": False}

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]:
        run = self._run
        if run is None or run.done:
            raise RuntimeError("step() before reset() or after the episode ended")
        run.advance(np.asarray(action), render_next=True)
        success, self._obs = run.success, run.obs
        truncated = run.done and not success
        if run.done:
            self._finish()
        # LIBERO's reward is sparse: 1 on success.
        info = {"is_success": success, "task": self.task, "task_id": run.spec.task_id}
        return run.obs, float(success), success, truncated, info

    def render(self) -> np.ndarray | None:
        """The agentview frame the policy was last given (noise included), upright as LeRobot's LiberoEnv shows it."""
        image = self._obs.get("pixels", {}).get("image")
        return None if image is None else np.ascontiguousarray(image[::-1, ::-1])

    def close(self) -> None:
        """LeRobot closes a task's envs once it has run: the compiled scene stays warm for the next task."""
        if self._closed:
            return
        self._closed = True
        self._finish()
        if self._episode >= 0:
            _WARM.keep(self._slot, self._scene_id, self.scene)
        else:
            self.scene.close()

    def _finish(self) -> None:
        run, self._run = self._run, None
        if run is None:
            return
        record = run.finish()
        if self.episode_log is None:
            return
        record["lerobot"] = {"task_group": run.spec.suite, "task_id": run.spec.task_id, "episode": self._episode}
        record["start"] = self._start
        with open(self.episode_log, "a") as log:
            log.write(json.dumps(record) + "\n")
