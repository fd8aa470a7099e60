"""One episode: reset the env, let the policy act until success or the step limit, return the episode record.

The record is the documented contract with the reports (DESIGN.md, "Episode record"). A failure of the harness
(an exception in the policy or the env, a non-finite action) becomes status "error", which the tables count apart
and never as a policy failure::

    record = run_episode(env, policy, spec, task)
    record["success"], record["steps"], record["status"]

`sim_s` is time spent in the env (reset and steps), `policy_s` time spent in the policy (reset and act),
`wall_s` the whole episode.

Cameras render only the frames the policy will read (`policy.needs_frame`); `eager=True` renders every step, which
gives the same inputs, actions and outcome (tests/bench/test_lazy_rendering.py) at several times the cost.
`film=True` renders every step too and hands the episode's video back under `videos.MEDIA_KEY` (bench/videos.py).

With a `bench.change.ChangeMeter` (every Worker has one), a perturbed episode's record gains `change`: how much
its perturbation changed the first observation against its paired unperturbed episode's.

A policy behind a server (`policies.base.ServedPolicy`) adds `server` to the record: `wire`, `url`, `profile`,
`metadata_digest`, `metadata` (when its JSON is at most `SERVER_METADATA_MAX_CHARS`; the manifest always has it),
`wait_s` (time the episode spent waiting on the server) and `requests`.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np

from tlcbench.bench.change import ChangeMeter, FirstLook
from tlcbench.bench.episodes import EpisodeSpec
from tlcbench.bench.faults import OUT_OF_MEMORY_PREFIX, is_out_of_memory
from tlcbench.bench.videos import MEDIA_KEY, EpisodeFilm
from tlcbench.policies.base import Policy, ServerInfo, TaskInfo
from tlcbench.reports.record_format import CHANGE_KEY, STATUS_ERROR, STATUS_OK

__all__ = ["EpisodeEnv", "EpisodeInterrupted", "EpisodeRun", "error_record", "note_server", "run_episode"]

# Server metadata larger than this (as JSON) stays in the manifest only, not in every record.
SERVER_METADATA_MAX_CHARS = 4096


class EpisodeEnv(Protocol):
    """The env calls the rollout makes (LiberoTaskEnv provides them)."""

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[dict, dict]: ...

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]: ...

    def request_frame(self, render: bool) -> None: ...


def _base_record(spec: EpisodeSpec) -> dict[str, Any]:
    return {
        "key": spec.key,
        "run_id": None,  # filled by the driver, which knows the invocation
        "suite": spec.suite,
        "task_id": spec.task_id,
        "task_name": spec.task_name,
        "instruction": spec.instruction,
        "policy_instruction": spec.instruction,
        "init_state": spec.init_state,
        "perturbation": {
            "group": spec.perturbation.group,
            "name": spec.perturbation.name,
            "level": spec.perturbation.level,
            "params": {},
        },
        "policy": {
            "name": spec.policy.name,
            "checkpoint": spec.policy.checkpoint,
            "config_digest": spec.policy.config_digest,
        },
        "seed": spec.seed,
        "variant": spec.variant,
        "success": False,
        "steps": 0,
        "status": STATUS_OK,
        "error": None,
        "retries": 0,
        "wall_s": 0.0,
        "sim_s": 0.0,
        "policy_s": 0.0,
        # The protocol the episode followed (bench.protocols) and the two values of it the env applied.
        "protocol": {
            "name": spec.protocol,
            "image_size": spec.image_size,
            "max_steps": spec.max_steps,
            "seeding": spec.seeding,
        },
    } | ({"official": dict(spec.official)} if spec.official is not None else {})


def _never() -> bool:
    return False


def _describe(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"


def error_record(spec: EpisodeSpec, exc: BaseException | str) -> dict[str, Any]:
    """The record of an episode that could not run to an outcome (e.g. its worker died)."""
    record = _base_record(spec)
    record["status"] = STATUS_ERROR
    record["error"] = exc if isinstance(exc, str) else _describe(exc)
    return record


class EpisodeInterrupted(BaseException):
    """A stop was requested: the episode is abandoned without a record (a resume runs it again).

    A BaseException, like KeyboardInterrupt, so that no `except Exception` turns it into an error record.
    """


class NonFiniteActionError(ValueError):
    """The policy returned NaN or inf: stepping the simulator with it would corrupt the episode."""


def _perturbed(env: Any, spec: EpisodeSpec, seed: np.random.SeedSequence, record: dict[str, Any]) -> Any:
    """The env wrapped by the episode's perturbations, their drawn parameters stored in the record."""
    names = spec.perturbation.parts
    if not names:
        return env
    from tlcbench.bench.perturbing import episode_params, wrap

    params = episode_params(spec.perturbation, seed)
    record["perturbation"]["params"] = params[0] if len(names) == 1 else dict(zip(names, params, strict=True))
    return wrap(env, names, params)


def _attach_film(record: dict[str, Any], frames: EpisodeFilm) -> None:
    """The episode's video, if it can be encoded: a failed encoding loses the video, never the outcome."""
    try:
        media = frames.encode()
    except Exception as exc:
        print(f"warning: episode {record['key']}: no video ({_describe(exc)})", file=sys.stderr)
        return
    if media:
        record[MEDIA_KEY] = media


def note_server(record: dict[str, Any], policy: Any, episode: Any = None) -> None:
    """Which server the episode's policy talked to, and how long the episode waited on it (`episode`: its state,
    when the policy acts for several at once)."""
    server = getattr(policy, "server", None)
    if not isinstance(server, ServerInfo):  # not a ServedPolicy (or one of a plugin's own `server` attributes)
        return
    wait_s, requests = policy.server_time() if episode is None else policy.server_time(episode)
    noted = {
        "wire": server.wire,
        "url": server.url,
        "profile": server.profile,
        "metadata_digest": server.metadata_digest,
    }
    if len(json.dumps(server.metadata, default=str)) <= SERVER_METADATA_MAX_CHARS:
        noted["metadata"] = server.metadata
    record["server"] = noted | {"wait_s": round(wait_s, 4), "requests": requests}


class EpisodeRun:
    """One episode on its env, step by step, for any driver of the policy (one episode, or several in lockstep).

    `reset` wraps the env in the episode's perturbations and resets it; `advance` steps it with an action; `fail`
    ends it as an error; `finish` returns its record. `obs`, `instruction` and `steps` are what the policy needs.
    """

    def __init__(
        self,
        env: EpisodeEnv,
        spec: EpisodeSpec,
        *,
        eager: bool = False,
        film: bool = False,
        meter: ChangeMeter | None = None,
    ) -> None:
        self.spec = spec
        self.meter = meter
        self.record = _base_record(spec)
        self.frames = EpisodeFilm() if film else None
        self.eager = eager or film
        self.base = env
        self.env: Any = env
        self.instruction: str = self.record["policy_instruction"]
        self.obs: dict[str, Any] = {}
        self.steps = 0
        self.success = False
        self.done = False
        self.sim_s = self.policy_s = 0.0
        self.started = time.perf_counter()
        _, self.perturbation_seed, self.policy_seed = spec.seeds()

    def reset(self, render: bool) -> None:
        """Perturb and reset the env; `render`: the policy reads the first observation's images.

        With a meter, a perturbed episode first gets its paired unperturbed first look (a reset of its own, counted
        in `sim_s`) and its record the measured change (bench.change); its first frame is then rendered, read or
        not. A measurement that fails leaves the episode as it is, its `change` saying why.
        """
        self.env = _perturbed(self.base, self.spec, self.perturbation_seed, self.record)
        t0 = time.perf_counter()
        reference = self._reference()
        options = {"init_state": self.spec.init_state, "render": self.eager or render or reference is not None}
        if (stream := self.spec.fixture_stream()) is not None:
            options["fixture_stream"] = stream
        obs, info = self.env.reset(seed=self.spec.env_seed(), options=options)
        self.sim_s += time.perf_counter() - t0
        if reference is not None and self.meter is not None:
            try:
                self.record[CHANGE_KEY] = self.meter.measure(reference[1], obs, self.base, reference[0])
            except Exception as exc:
                self._unmeasured(exc)
        self.obs = obs
        if self.frames is not None:
            self.frames.add(obs)
        if info.get("perturbation_measured"):
            self.record["perturbation"]["measured"] = info["perturbation_measured"]
        self.instruction = self.record["policy_instruction"] = info.get("instruction", self.instruction)
        self.done = self.spec.max_steps < 1

    def _reference(self) -> tuple[str, FirstLook] | None:
        if self.meter is None or not self.spec.perturbation.parts:
            return None
        try:
            return self.meter.reference(self.spec, self.base)
        except Exception as exc:  # a side measurement: the episode itself runs on (its reset resets everything)
            self._unmeasured(exc)
            return None

    def _unmeasured(self, exc: BaseException) -> None:
        self.record[CHANGE_KEY] = {"error": _describe(exc)}
        print(f"warning: episode {self.record['key']}: no measured change ({_describe(exc)})", file=sys.stderr)

    def advance(self, action: np.ndarray, render_next: bool) -> None:
        """Step with `action`; `render_next`: the policy reads the next observation's images."""
        if not np.isfinite(action).all():
            raise NonFiniteActionError("non-finite action")
        t0 = time.perf_counter()
        self.base.request_frame(self.eager or render_next)
        obs, _, terminated, truncated, info = self.env.step(action)
        self.sim_s += time.perf_counter() - t0
        self.obs = obs
        self.steps += 1
        if self.frames is not None:
            self.frames.add(obs)
        if terminated:  # LIBERO terminates on success only; another suite may say otherwise in info
            self.success = bool(info.get("is_success", True))
        self.done = bool(terminated or truncated) or self.steps >= self.spec.max_steps

    def fail(self, exc: BaseException) -> None:
        """End the episode as an error (a harness failure, never counted as a policy failure)."""
        error = str(exc) if isinstance(exc, NonFiniteActionError) else _describe(exc)
        if is_out_of_memory(exc):  # the machine's limit as much as the policy's: infrastructure (retried)
            error = OUT_OF_MEMORY_PREFIX + error
        self.record.update(status=STATUS_ERROR, error=error)
        self.done = True

    def finish(self) -> dict[str, Any]:
        if self.frames is not None:
            _attach_film(self.record, self.frames)
        self.record.update(
            success=self.success and self.record["status"] == STATUS_OK,
            steps=self.steps,
            wall_s=round(time.perf_counter() - self.started, 4),
            sim_s=round(self.sim_s, 4),
            policy_s=round(self.policy_s, 4),
        )
        return self.record


def run_episode(
    env: EpisodeEnv,
    policy: Policy,
    spec: EpisodeSpec,
    task: TaskInfo,
    should_stop: Callable[[], bool] | None = None,
    *,
    eager: bool = False,
    film: bool = False,
    meter: ChangeMeter | None = None,
) -> dict[str, Any]:
    """Run `spec` on `env` (built for its task) with `policy`; returns the episode record.

    `should_stop` is polled before the reset and every step; when it answers True, EpisodeInterrupted is raised.
    Stopping is polled rather than signalled because an exception raised inside LIBERO's reset is swallowed
    there and the reset retried forever.
    """
    stop = should_stop or _never
    run = EpisodeRun(env, spec, eager=eager, film=film, meter=meter)
    clock = time.perf_counter
    try:
        if stop():
            raise EpisodeInterrupted
        t0 = clock()
        policy.reset(run.policy_seed, task)
        run.policy_s += clock() - t0
        run.reset(policy.needs_frame(0))
        while not run.done:
            if stop():
                raise EpisodeInterrupted
            t0 = clock()
            action = policy.act(run.obs, run.instruction)
            run.policy_s += clock() - t0
            run.advance(action, policy.needs_frame(run.steps + 1))
    except Exception as exc:  # any harness failure is recorded, never counted as a policy failure
        run.fail(exc)
    record = run.finish()
    note_server(record, policy)
    return record
