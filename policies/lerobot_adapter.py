"""One adapter for every LeRobot `PreTrainedPolicy`, and the registry entries built on it.

A checkpoint is a LeRobot `pretrained_model` folder or a hub id (see `lerobot_checkpoint`: both take the same path,
and loading is strict). A config of another policy type, or of another TLC-DiT ablation than the entry stands for,
raises `CheckpointError` (a ValueError) naming the entry that fits::

    policy = SmolVLAAdapter("outputs/train/smolvla/checkpoints/last/pretrained_model")
    policy.reset(np.random.SeedSequence(0), task)
    action = policy.act(observation, task.instruction)  # (7,), served from the policy's action queue

Every observation goes through LeRobot's LIBERO contract (`libero_contract`), then the checkpoint's own
preprocessor; the action through its postprocessor. `needs_frame` tells the rollout which steps feed a plan.

One concern in one module: LeRobot's policies as tlcbench policies (one episode or several at once).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Self

import numpy as np

from tlcbench.bench.core.vocab import TRAINED_IMAGE_SIZE
from tlcbench.policies.base import PolicyIdentity, TaskInfo
from tlcbench.policies.batching import (
    episode_noise,
    merged_batch,
    merged_queues,
    per_episode_calls,
    split_queues,
    transposed_products,
)
from tlcbench.policies.lerobot_checkpoint import (
    CheckpointError,
    checkpoint_config,
    checkpoint_digest,
    default_device,
    load_checkpoint,
    quiet_loading,
    register_policy_type,
    resolve_checkpoint,
)
from tlcbench.policies.libero_contract import (
    LIBERO_CAMERAS,
    FeatureMismatchError,
    check_libero_features,
    frame_needed,
    libero_env_preprocessor,
    libero_to_lerobot,
)

__all__ = [
    "ACTAdapter",
    "CheckpointError",
    "LeRobotPolicy",
    "MultiTaskDiTAdapter",
    "SmolVLAAdapter",
    "TLCDiTAdapter",
    "TLCDiTNoAdapter",
    "TLCDiTNoCoordConv",
    "TLCDiTNoFilm",
    "TLCDiTNoFilmNoCNN",
    "TLCDiTNoFilmNoCoord",
]

ACTION_KEY = "action"  # LeRobot's key of the action queue


@dataclass
class EpisodeState:
    """One episode of a LeRobot policy: its sampling generator, LeRobot's queues, the frames it has seen."""

    generator: Any  # torch.Generator, on the CPU
    queues: dict[str, deque[Any]] | None  # the policy's `_queues` for this episode (None: a type without them)
    fresh: deque[bool]  # whether each of the last observations carried rendered images
    last_pixels: dict[str, np.ndarray] | None = None
    step: int = 0


def _as_numpy(action: Any) -> np.ndarray:
    return action.reshape(-1).float().cpu().numpy().astype(np.float64)


# -- The adapter --


class LeRobotPolicy:
    """Any LeRobot PreTrainedPolicy (type from the checkpoint) through LeRobot's LIBERO contract."""

    name: ClassVar[str] = "lerobot"
    policy_type: ClassVar[str | None] = None  # the LeRobot type a checkpoint must have; None: any
    default_checkpoint: ClassVar[str | None] = None  # only a documented public LIBERO checkpoint may go here
    config_defaults: ClassVar[dict[str, Any]] = {}  # config of an untrained policy (tests, parameter counts)
    needs_privileged_state = False

    def __init__(self, checkpoint: str | None = None, *, device: str | None = None, **options: Any) -> None:
        if options:
            raise ValueError(f"policy '{self.name}' takes only the option device, got {', '.join(sorted(options))}")
        checkpoint = checkpoint or self.default_checkpoint
        if checkpoint is None:
            raise ValueError(
                f"policy '{self.name}' needs --checkpoint: a LeRobot pretrained_model folder "
                "(e.g. outputs/train/<run>/checkpoints/last/pretrained_model) or a hub id"
            )
        folder = resolve_checkpoint(checkpoint)
        settings = checkpoint_config(folder)
        self._check_type(settings["type"], folder)
        self._check_variant(settings)  # before loading: the weights may take a while
        policy, pre, post = load_checkpoint(folder, device or default_device())
        self._attach(policy, pre, post, PolicyIdentity(self.name, checkpoint, checkpoint_digest(folder)))

    @classmethod
    def from_policy(cls, policy: Any, preprocessor: Any, postprocessor: Any) -> Self:
        """Wrap live LeRobot objects (a policy just built or trained in this process)."""
        self = cls.__new__(cls)
        self._check_type(policy.config.type, None)
        self._check_variant(vars(policy.config))
        digest = hashlib.sha256(json.dumps(policy.config.__dict__, default=str, sort_keys=True).encode())
        self._attach(policy, preprocessor, postprocessor, PolicyIdentity(cls.name, None, digest.hexdigest()[:16]))
        return self

    @classmethod
    def untrained_config(cls, image_size: int = TRAINED_IMAGE_SIZE, **overrides: Any) -> Any:
        """A LeRobot config for LIBERO features (2 cameras, state 8, action 7), this entry's defaults, `overrides`."""
        from lerobot.configs import FeatureType, PolicyFeature
        from lerobot.policies.factory import make_policy_config

        if cls.policy_type is None:
            raise ValueError(f"policy '{cls.name}' has no fixed LeRobot type to build untrained")
        register_policy_type(cls.policy_type)
        image = PolicyFeature(FeatureType.VISUAL, (3, image_size, image_size))
        inputs = {key: image for key in LIBERO_CAMERAS}
        inputs["observation.state"] = PolicyFeature(FeatureType.STATE, (8,))
        outputs = {"action": PolicyFeature(FeatureType.ACTION, (7,))}
        settings = {"device": default_device(), **cls.config_defaults, **overrides}
        return make_policy_config(cls.policy_type, input_features=inputs, output_features=outputs, **settings)

    @classmethod
    def untrained(
        cls, dataset_stats: dict | None = None, image_size: int = TRAINED_IMAGE_SIZE, **overrides: Any
    ) -> Self:
        """A freshly initialised policy with new processors (random weights apart from its pretrained encoders)."""
        from lerobot.policies.factory import get_policy_class, make_pre_post_processors

        config = cls.untrained_config(image_size, **overrides)
        with quiet_loading():
            policy = get_policy_class(config.type)(config)
            pre, post = make_pre_post_processors(config, dataset_stats=dataset_stats)
        policy.to(config.device)
        return cls.from_policy(policy, pre, post)

    def save_pretrained(self, folder: Path) -> Path:
        """Write the policy and its processors as a LeRobot `pretrained_model` folder (what `checkpoint` loads)."""
        for part in (self.policy, self.preprocessor, self.postprocessor):
            part.save_pretrained(folder)
        return folder

    def _check_type(self, policy_type: str, folder: Path | None) -> None:
        where = f"checkpoint {folder}" if folder is not None else "the policy"
        if self.policy_type is not None and policy_type != self.policy_type:
            suggestion = "tlc_dit (or an ablation)" if policy_type == "tlc_dit" else policy_type
            raise CheckpointError(
                f"{where} is a '{policy_type}' policy, not '{self.policy_type}': use --policy {suggestion} or lerobot"
            )

    def _attach(self, policy: Any, preprocessor: Any, postprocessor: Any, identity: PolicyIdentity) -> None:
        config = policy.config
        try:
            self.cameras = check_libero_features(config)
        except FeatureMismatchError as exc:
            raise CheckpointError(f"{identity.checkpoint or 'the policy'} does not fit LIBERO: {exc}") from exc
        self.policy = policy.eval()  # inference only: no dropout, BatchNorm on its running statistics
        self.preprocessor = preprocessor
        self.postprocessor = postprocessor
        self.identity = identity
        self.config = config
        self.image_keys = tuple(key for key in LIBERO_CAMERAS if LIBERO_CAMERAS[key] in self.cameras)
        self.image_shape = tuple(config.input_features[self.image_keys[0]].shape) if self.image_keys else None
        self.n_obs_steps = int(getattr(config, "n_obs_steps", 1))
        # ACT's temporal ensembling replans every step whatever n_action_steps says.
        every_step = getattr(config, "temporal_ensemble_coeff", None) is not None
        self.n_action_steps = 1 if every_step else int(getattr(config, "n_action_steps", 1))
        self._env_preprocessor = libero_env_preprocessor()
        # Episodes plan together only through LeRobot's per-episode queues (ACT's ensembler keeps its own state;
        # pi0's family plans from the `_action_queue` it keeps beside its `_queues`).
        self.batches = hasattr(policy, "_queues") and not hasattr(policy, "_action_queue") and not every_step
        # Such a policy's reset only makes empty queues: `begin_episode` makes them itself, of these lengths.
        self._queue_lengths = {key: q.maxlen for key, q in policy._queues.items()} if self.batches else {}
        self._episode: EpisodeState | None = None
        self._transposed: dict[int, Any] = {}  # weight copies of `_few_row_linears`, made at the first batched plan

    def _check_variant(self, settings: dict[str, Any]) -> None:
        """Entries that stand for one setting of a policy type (TLC-DiT's ablations) check its config here."""

    # -- Policy protocol --

    def check_task(self, task: TaskInfo) -> None:
        """Every task is accepted: a learned policy pursues whatever the instruction says."""

    def reset(self, seed: np.random.SeedSequence, task: TaskInfo) -> None:
        self.policy.reset()  # LeRobot's own, as lerobot-eval calls it (TLC-DiT's also forgets its feature maps)
        self._episode = self.begin_episode(seed, task)

    def needs_frame(self, step: int) -> bool:
        return bool(self.cameras) and frame_needed(step, self.n_obs_steps, self.n_action_steps)

    def act(self, observation: dict[str, Any], instruction: str) -> np.ndarray:
        if self._episode is None:
            raise RuntimeError("act() before reset()")
        return self.act_batch([self._episode], [observation], [instruction])[0]

    # -- Several episodes at once (bench.engine.rollout) --

    def begin_episode(self, seed: np.random.SeedSequence, task: TaskInfo) -> EpisodeState:
        """A new episode's state: its own LeRobot queues, and its own generator for every sampling draw."""
        import torch

        generator = torch.Generator().manual_seed(int(seed.generate_state(1)[0]))
        torch.manual_seed(int(seed.generate_state(2)[1]))  # what else LeRobot might draw (not the sampling noise)
        if self.batches:  # the queues LeRobot's reset would make; the policy untouched (a server may be planning)
            queues = {key: deque(maxlen=length) for key, length in self._queue_lengths.items()}
        else:
            self.policy.reset()
            queues = getattr(self.policy, "_queues", None)
        return EpisodeState(generator, queues, deque(maxlen=self.n_obs_steps))

    def act_batch(
        self, states: Sequence[EpisodeState], observations: Sequence[dict[str, Any]], instructions: Sequence[str]
    ) -> list[np.ndarray]:
        """The next action of each episode; the episodes at a chunk boundary are planned in one batched call.

        Each row's noise comes from its episode's generator, so an episode's actions do not depend on its batch.
        The states change only once every action is there, their generators included (a caller may retry the
        episodes one by one).
        """
        if len(states) > 1 and not self.batches:
            raise ValueError(f"policy '{self.name}' plans one episode at a time (its LeRobot type keeps no queues)")
        noise = [s.generator.get_state() for s in states]
        try:
            return self._act_batch(states, observations, instructions)
        except BaseException:
            # A call that raised after drawing noise (out of memory midway) must not shift a retry's draws.
            for state, drawn in zip(states, noise, strict=True):
                state.generator.set_state(drawn)
            raise

    def _act_batch(
        self, states: Sequence[EpisodeState], observations: Sequence[dict[str, Any]], instructions: Sequence[str]
    ) -> list[np.ndarray]:
        """`act_batch`, which may leave the generators advanced when it raises."""
        import torch

        seen = [self._frames(s, o) for s, o in zip(states, observations, strict=True)]
        inputs = [
            self.preprocessor(libero_to_lerobot(visible, instruction, self._env_preprocessor))
            for (visible, _, _), instruction in zip(seen, instructions, strict=True)
        ]
        actions: dict[int, np.ndarray] = {}
        queues: dict[int, dict[str, deque[Any]] | None] = {}
        planning = [i for i, s in enumerate(states) if len(states) > 1 and not s.queues[ACTION_KEY]]
        if planning:  # first: nothing of any state has changed if it raises
            primed = [self._primed(states[i], inputs[i]) for i in planning]
            self.policy._queues = merged_queues(primed)
            batch = merged_batch([inputs[i] for i in planning])
            towers = per_episode_calls(self._vision_towers(), len(planning))
            products = transposed_products(self._few_row_linears(), self._transposed)
            with torch.inference_mode(), episode_noise([states[i].generator for i in planning]), towers, products:
                planned = self.postprocessor(self.policy.select_action(batch))
            split_queues(self.policy._queues, primed)
            for row, i in enumerate(planning):
                actions[i], queues[i] = _as_numpy(planned[row : row + 1]), primed[row]
        for i, state in enumerate(states):
            if i not in actions:
                if state.queues is not None:
                    self.policy._queues = {key: deque(q, maxlen=q.maxlen) for key, q in state.queues.items()}
                with torch.inference_mode(), episode_noise([state.generator]):
                    actions[i] = _as_numpy(self.postprocessor(self.policy.select_action(inputs[i])))
                queues[i] = getattr(self.policy, "_queues", None)
        for i, state in enumerate(states):
            state.queues = queues[i]
            _, state.last_pixels, fresh = seen[i]
            state.fresh.append(fresh)
            state.step += 1
        return [actions[i] for i in range(len(states))]

    def _frames(
        self, state: EpisodeState, observation: dict[str, Any]
    ) -> tuple[dict[str, Any], dict[str, np.ndarray], bool]:
        """What the policy sees of an observation (the last rendered frame stands in for unrendered ones), and the
        frame it keeps; checks that a plan never reads a stand-in frame."""
        wanted = [key.removeprefix("observation.images.") for key in self.image_keys]
        pixels = observation.get("pixels") or {}
        fresh = all(name in pixels for name in wanted)
        last = {name: pixels[name] for name in wanted} if fresh else state.last_pixels
        if last is None:
            if wanted:
                raise RuntimeError(f"the first observation of an episode must carry camera images {wanted}")
            last = {}
        if state.step % self.n_action_steps == 0 and not all([*state.fresh, fresh][-self.n_obs_steps :]):
            # A stand-in frame may only fill queue slots that are gone before the next plan.
            raise RuntimeError(f"step {state.step}: planning from a frame that was not rendered (needs_frame ignored)")
        # The suite's `robot_state`, or the 8-dim state as served requests carry it (`agent_pos`, already LeRobot's).
        state = {key: observation[key] for key in ("robot_state", "agent_pos") if key in observation}
        return {**state, "pixels": last}, last, fresh

    def _primed(self, state: EpisodeState, batch: dict[str, Any]) -> dict[str, deque[Any]]:
        """A copy of the episode's queues whose observation queues are full: a new episode's are filled with its
        first observation, as LeRobot's `select_action` fills them (filling again with it then changes nothing)."""
        from lerobot.policies.utils import populate_queues

        assert state.queues is not None
        queues = {key: deque(q, maxlen=q.maxlen) for key, q in state.queues.items()}
        if any(not q for key, q in queues.items() if key != ACTION_KEY):
            populate_queues(queues, self.policy._prepare_batch(dict(batch)), exclude_keys=[ACTION_KEY])
        return queues

    def _vision_towers(self) -> list[tuple[Any, str]]:
        """The image encoders (owner, method) that a batched plan runs once per episode on the CPU (see
        `batching.per_episode_calls`); each takes a batch of images, episode-major, as its first argument."""
        return []

    def _few_row_linears(self) -> list[Any]:
        """The large Linears a batched plan gives one row per episode (see `batching.transposed_products`)."""
        return []

    def close(self) -> None:
        self.policy = None
        self._transposed.clear()
        with contextlib.suppress(Exception):
            import torch

            if torch.cuda.is_available():
                torch.cuda.empty_cache()


# -- Registry entries --


def _modulation_linears(policy: Any) -> list[Any]:
    """The AdaLN projections of a Multitask DiT's (or TLC-DiT's) blocks: conditioning (one row per episode) to
    6 x hidden modulations, at every block and denoising step."""
    return [block.adaLN_modulation[-1] for block in policy.noise_predictor.transformer_blocks]


def _clip_towers(policy: Any) -> list[tuple[Any, str]]:
    """Multitask DiT's CLIP vision encoder (one shared, or one per camera)."""
    encoder = policy.observation_encoder
    shared = [encoder.vision_encoder] if encoder.vision_encoder is not None else []
    return [(tower, "forward") for tower in [*shared, *(encoder.vision_encoders or [])]]


class SmolVLAAdapter(LeRobotPolicy):
    """SmolVLA (LeRobot's 0.45B vision-language-action model) from a LeRobot checkpoint."""

    name = "smolvla"
    policy_type = "smolvla"

    def _vision_towers(self) -> list[tuple[Any, str]]:
        return [(self.policy.model.vlm_with_expert, "embed_image")]  # SigLIP and its connector, one camera a call


class MultiTaskDiTAdapter(LeRobotPolicy):
    """Multitask DiT (LeRobot's CLIP-conditioned diffusion transformer, 0.25B) from a LeRobot checkpoint."""

    name = "multi_task_dit"
    policy_type = "multi_task_dit"
    config_defaults: ClassVar[dict[str, Any]] = {"horizon": 16, "n_action_steps": 8}  # the paper's LIBERO schedule

    def _vision_towers(self) -> list[tuple[Any, str]]:
        return _clip_towers(self.policy)

    def _few_row_linears(self) -> list[Any]:
        return _modulation_linears(self.policy)


class ACTAdapter(LeRobotPolicy):
    """ACT (action chunking transformer) from a LeRobot checkpoint."""

    name = "act"
    policy_type = "act"
    # Untrained builds skip torchvision's ImageNet download (same shapes; training recipes set their own).
    config_defaults: ClassVar[dict[str, Any]] = {"pretrained_backbone_weights": None}


class TLCDiTAdapter(LeRobotPolicy):
    """TLC-DiT (Multitask DiT + task-aligned local feature maps, 0.29B) from a LeRobot checkpoint."""

    name = "tlc_dit"
    policy_type = "tlc_dit"

    @classmethod
    def untrained_config(cls, image_size: int = TRAINED_IMAGE_SIZE, **overrides: Any) -> Any:
        from tlcbench.policies.tlc_dit.configuration_tlc_dit import ABLATIONS

        return super().untrained_config(image_size, **{**ABLATIONS[cls.name], **overrides})

    def _vision_towers(self) -> list[tuple[Any, str]]:
        return [*_clip_towers(self.policy), (self.policy.observation_encoder.local_encoder, "forward")]  # + DINOv2

    def _few_row_linears(self) -> list[Any]:
        return _modulation_linears(self.policy)

    def _check_variant(self, settings: dict[str, Any]) -> None:
        from tlcbench.policies.tlc_dit.configuration_tlc_dit import ABLATIONS, ablation_name

        flags = {switch: bool(settings.get(switch, True)) for switch in ABLATIONS["tlc_dit"]}
        variant = ablation_name(**flags)
        if variant != self.name:
            switches = ", ".join(f"{k}={v}" for k, v in flags.items())
            hint = (
                f"use --policy {variant}"
                if variant
                else "a setting outside the paper's ablations: use --policy lerobot"
            )
            raise CheckpointError(f"the checkpoint is TLC-DiT with {switches}, not '{self.name}'; {hint}")


class TLCDiTNoCoordConv(TLCDiTAdapter):
    """TLC-DiT ablation (b) without CoordConv, from a LeRobot checkpoint."""

    name = "tlc_dit_no_coordconv"


class TLCDiTNoAdapter(TLCDiTAdapter):
    """TLC-DiT ablation (c) without the CNN adapter, from a LeRobot checkpoint."""

    name = "tlc_dit_no_adapter"


class TLCDiTNoFilmNoCNN(TLCDiTAdapter):
    """TLC-DiT ablation (d) without FiLM and the CNN adapter, from a LeRobot checkpoint."""

    name = "tlc_dit_no_film_no_cnn"


class TLCDiTNoFilm(TLCDiTAdapter):
    """TLC-DiT ablation (e) without FiLM, from a LeRobot checkpoint."""

    name = "tlc_dit_no_film"


class TLCDiTNoFilmNoCoord(TLCDiTAdapter):
    """TLC-DiT ablation (f) without FiLM and CoordConv, from a LeRobot checkpoint."""

    name = "tlc_dit_no_film_no_coord"
