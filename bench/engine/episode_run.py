"""One episode on its env, step by step (`EpisodeRun`): what the rollout loop (`bench.engine.rollout`) and
lerobot-eval's env (`bench.integrations.lerobot_env`) both drive.

`reset` wraps the env in the episode's perturbations (their parameters drawn from the episode's seed, or fixed by a
benchmark suite) and resets it; `advance` steps it with an action; `fail` ends it as an error and decides its
kind; `finish` returns its record (`bench.engine.records`).
"""

from __future__ import annotations

import sys
import time
from typing import Any, Protocol

import numpy as np

from tlcbench.bench.core.record import CHANGE_KEY, STATUS_OK, EpisodeRecord
from tlcbench.bench.engine.change import ChangeMeter, FirstLook
from tlcbench.bench.engine.episodes import EpisodeSpec
from tlcbench.bench.engine.faults import NonFiniteActionError, describe, error_kind
from tlcbench.bench.engine.records import attach_film, base_record, mark_error
from tlcbench.bench.engine.videos import EpisodeFilm

__all__ = ["EpisodeEnv", "EpisodeRun"]


class EpisodeEnv(Protocol):
    """The env calls the rollout makes (LiberoTaskEnv provides them)."""

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[dict, dict]: ...

    def step(self, action: np.ndarray) -> tuple[dict, float, bool, bool, dict]: ...

    def request_frame(self, render: bool) -> None: ...


def _perturbed(env: Any, spec: EpisodeSpec, seed: np.random.SeedSequence, record: dict[str, Any]) -> Any:
    """The env wrapped by the episode's perturbations, their drawn parameters stored in the record."""
    names = spec.perturbation.parts
    if not names:
        return env
    from tlcbench.bench.engine.perturbing import episode_params, wrap

    params = episode_params(spec.perturbation, seed)
    record["perturbation"]["params"] = params[0] if len(names) == 1 else dict(zip(names, params, strict=True))
    return wrap(env, names, params)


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
        self.record = base_record(spec)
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
        in `sim_s`) and its record the measured change (bench.engine.change); its first frame is then rendered, read or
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
        self.record[CHANGE_KEY] = {"error": describe(exc)}
        print(f"warning: episode {self.record['key']}: no measured change ({describe(exc)})", file=sys.stderr)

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

    def fail(self, exc: BaseException, *, by_policy: bool) -> None:
        """End the episode as an error (never counted as a policy failure); `by_policy`: a call of the policy
        raised `exc`. What kind of error it is is decided here, once (`faults.error_kind`)."""
        mark_error(self.record, exc, error_kind(exc, by_policy=by_policy))
        self.done = True

    def finish(self) -> EpisodeRecord:
        if self.frames is not None:
            attach_film(self.record, self.frames)
        self.record.update(
            success=self.success and self.record["status"] == STATUS_OK,
            steps=self.steps,
            wall_s=round(time.perf_counter() - self.started, 4),
            sim_s=round(self.sim_s, 4),
            policy_s=round(self.policy_s, 4),
        )
        return self.record
