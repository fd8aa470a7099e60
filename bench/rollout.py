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
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np

from tlcbench.bench.episodes import EpisodeSpec
from tlcbench.bench.videos import MEDIA_KEY, EpisodeFilm
from tlcbench.policies.base import Policy, TaskInfo
from tlcbench.reports.record_format import STATUS_ERROR, STATUS_OK

__all__ = ["EpisodeEnv", "EpisodeInterrupted", "error_record", "run_episode"]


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


def run_episode(
    env: EpisodeEnv,
    policy: Policy,
    spec: EpisodeSpec,
    task: TaskInfo,
    should_stop: Callable[[], bool] | None = None,
    *,
    eager: bool = False,
    film: bool = False,
) -> dict[str, Any]:
    """Run `spec` on `env` (built for its task) with `policy`; returns the episode record.

    `should_stop` is polled before the reset and every step; when it answers True, EpisodeInterrupted is raised.
    Stopping is polled rather than signalled because an exception raised inside LIBERO's reset is swallowed
    there and the reset retried forever.
    """
    stop = should_stop or _never
    record = _base_record(spec)
    frames = EpisodeFilm() if film else None
    eager = eager or film
    instruction = record["policy_instruction"]
    clock = time.perf_counter
    sim_s = policy_s = 0.0
    steps = 0
    success = False
    start = clock()
    try:
        if stop():
            raise EpisodeInterrupted
        _, perturbation_seed, policy_seed = spec.seeds()
        base = env
        env = _perturbed(env, spec, perturbation_seed, record)
        t0 = clock()
        policy.reset(policy_seed, task)
        t1 = clock()
        obs, info = env.reset(
            seed=spec.env_seed(), options={"init_state": spec.init_state, "render": eager or policy.needs_frame(0)}
        )
        t2 = clock()
        policy_s += t1 - t0
        sim_s += t2 - t1
        if frames is not None:
            frames.add(obs)
        if info.get("perturbation_measured"):
            record["perturbation"]["measured"] = info["perturbation_measured"]
        instruction = record["policy_instruction"] = info.get("instruction", instruction)
        for t in range(spec.max_steps):
            if stop():
                raise EpisodeInterrupted
            t0 = clock()
            action = policy.act(obs, instruction)
            t1 = clock()
            if not np.isfinite(action).all():
                raise NonFiniteActionError("non-finite action")
            base.request_frame(eager or policy.needs_frame(t + 1))
            obs, _, terminated, truncated, info = env.step(action)
            t2 = clock()
            policy_s += t1 - t0
            sim_s += t2 - t1
            steps = t + 1
            if frames is not None:
                frames.add(obs)
            if terminated:  # LIBERO terminates on success only; another suite may say otherwise in info
                success = bool(info.get("is_success", True))
                break
            if truncated:
                break
    except NonFiniteActionError as exc:
        record.update(status=STATUS_ERROR, error=str(exc))
    except Exception as exc:  # any harness failure is recorded, never counted as a policy failure
        record.update(status=STATUS_ERROR, error=_describe(exc))
    if frames is not None:
        _attach_film(record, frames)
    record.update(
        success=success and record["status"] == STATUS_OK,
        steps=steps,
        wall_s=round(clock() - start, 4),
        sim_s=round(sim_s, 4),
        policy_s=round(policy_s, 4),
    )
    return record
