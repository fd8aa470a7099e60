"""The one builder of episode records (`bench.core.record.EpisodeRecord`): every record the engine writes starts
here, and every change to one (its outcome, its error, its server, its film) goes through these functions.

    record = base_record(spec)                    # status ok, no outcome yet
    record = error_record(spec, exc, "infra")     # an episode that could not run (its worker died)

A policy behind a server (`policies.base.ServedPolicy`) adds `server` to the record: `wire`, `url`, `profile`,
`metadata_digest`, `metadata` (when its JSON is at most `SERVER_METADATA_MAX_CHARS`; the manifest always has it),
`wait_s` (time the episode spent waiting on the server) and `requests`.
"""

from __future__ import annotations

import json
import sys
from typing import Any

from tlcbench.bench.core.record import STATUS_ERROR, STATUS_OK, EpisodeRecord, ErrorKind
from tlcbench.bench.engine.episodes import EpisodeSpec
from tlcbench.bench.engine.faults import describe, error_message
from tlcbench.bench.engine.videos import MEDIA_KEY, EpisodeFilm
from tlcbench.policies.base import ServerInfo, TalksToServer

__all__ = ["SERVER_METADATA_MAX_CHARS", "attach_film", "base_record", "error_record", "mark_error", "note_server"]

# Server metadata larger than this (as JSON) stays in the manifest only, not in every record.
SERVER_METADATA_MAX_CHARS = 4096


def base_record(spec: EpisodeSpec) -> EpisodeRecord:
    """The record of `spec` before it runs: no outcome yet, status ok (the episode's run fills it in)."""
    record: EpisodeRecord = {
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
        # The protocol the episode followed (bench.core.protocols) and the two values of it the env applied.
        "protocol": {
            "name": spec.protocol,
            "image_size": spec.image_size,
            "max_steps": spec.max_steps,
            "seeding": spec.seeding,
        },
    }
    if spec.official is not None:
        record["official"] = dict(spec.official)
    return record


def mark_error(record: EpisodeRecord, exc: BaseException | str, kind: ErrorKind) -> None:
    """End `record` as an error of `kind` (no outcome: never counted as a policy failure)."""
    record["status"] = STATUS_ERROR
    record["error"] = error_message(exc, kind)
    record["error_kind"] = kind


def error_record(spec: EpisodeSpec, exc: BaseException | str, kind: ErrorKind = "infra") -> EpisodeRecord:
    """The record of an episode that could not run to an outcome (e.g. its worker died)."""
    record = base_record(spec)
    mark_error(record, exc, kind)
    return record


def attach_film(record: EpisodeRecord, frames: EpisodeFilm) -> None:
    """The episode's video, if it can be encoded: a failed encoding loses the video, never the outcome."""
    try:
        media = frames.encode()
    except Exception as exc:
        print(f"warning: episode {record['key']}: no video ({describe(exc)})", file=sys.stderr)
        return
    if media:
        record[MEDIA_KEY] = media


def note_server(record: EpisodeRecord, policy: Any, episode: Any = None) -> None:
    """Which server the episode's policy talked to, and how long the episode waited on it (`episode`: its state,
    when the policy acts for several at once)."""
    if not isinstance(policy, TalksToServer) or not isinstance(policy.server, ServerInfo):
        return  # not a policy behind a server (or one of a plugin's own `server` attributes)
    server = policy.server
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
