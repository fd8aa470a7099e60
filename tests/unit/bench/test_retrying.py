"""Retries: only infrastructure errors run again, at most `retries` times, and the record counts them."""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from typing import Any

import pytest

from tlcbench.bench.core.record import error_kind_of
from tlcbench.bench.engine.episodes import EpisodeSpec, RunSpec
from tlcbench.bench.engine.faults import RetryingExecutor, is_infrastructure_error
from tlcbench.bench.engine.records import error_record
from tlcbench.bench.engine.registry import SUITES
from tlcbench.policies.base import PolicyIdentity

SUITE = "libero_object"


class ScriptedFaults:
    """An executor whose n-th attempt of an episode gives the n-th record kind of its script."""

    def __init__(self, script: dict[int, list[str]]) -> None:
        self.script = script  # init state -> "ok" | "infra" | "policy", one per attempt
        self.attempts: dict[str, int] = {}

    def run(self, episodes: Iterable[EpisodeSpec]) -> Iterator[dict[str, Any]]:
        for spec in episodes:
            n = self.attempts[spec.key] = self.attempts.get(spec.key, 0) + 1
            kinds = self.script[spec.init_state]
            kind = kinds[min(n, len(kinds)) - 1]
            if kind == "ok":
                yield {**error_record(spec, "x"), "status": "ok", "error": None}
            else:
                yield error_record(spec, "boom", "policy") if kind == "policy" else error_record(spec, "EnvError: boom")

    def request_stop(self) -> None:
        pass

    def request_drain(self) -> None:
        pass

    def close(self) -> None:
        pass


def specs(n: int) -> list[EpisodeSpec]:
    spec = RunSpec(policy="zero", checkpoint=None, suite=SUITE, tasks={SUITE: (0,)}, episodes=n, max_steps=5)
    return spec.expand(SUITES.get(SUITE), PolicyIdentity("zero"))


@pytest.mark.parametrize("retries", [0, 1, 2])
def test_only_infrastructure_errors_are_retried_at_most_retries_times(retries: int) -> None:
    inner = ScriptedFaults({0: ["infra", "ok"], 1: ["infra"], 2: ["policy"], 3: ["ok"]})
    records = {r["init_state"]: r for r in RetryingExecutor(inner, retries=retries).run(specs(4))}
    assert sorted(records) == [0, 1, 2, 3]  # one record per episode
    assert (records[0]["status"], records[0]["retries"]) == ("ok" if retries else "error", min(retries, 1))
    assert (records[1]["status"], records[1]["retries"]) == ("error", retries)  # never recovers
    assert (records[2]["status"], records[2]["retries"]) == ("error", 0)  # a policy error is not retried
    assert (records[3]["status"], records[3]["retries"]) == ("ok", 0)
    assert not is_infrastructure_error(records[3]) and not is_infrastructure_error(records[2])
    assert is_infrastructure_error(records[1])


def test_the_kind_of_an_error_is_its_record_field_and_old_records_are_read_by_their_prefix() -> None:
    spec = specs(1)[0]
    policy = error_record(spec, "ValueError: boom", "policy")
    assert (policy["error_kind"], policy["error"]) == ("policy", "policy: ValueError: boom")
    # The field decides, not the message: a reworded message retries as before.
    assert not is_infrastructure_error({**policy, "error": "ValueError: reworded"})
    assert is_infrastructure_error(error_record(spec, "policy: looks like one, is not", "infra"))
    # Records written before the field existed: their prefix said it.
    old = {k: v for k, v in policy.items() if k != "error_kind"}
    assert error_kind_of(old) == "policy" and not is_infrastructure_error(old)
    assert error_kind_of({**old, "error": "timeout: the episode ran over --episode-timeout 5 s"}) == "timeout"
    assert error_kind_of({**old, "error": "out of memory: MemoryError: "}) == "oom"
    assert error_kind_of({**old, "error": "RuntimeError: the worker process died"}) == "infra"
    assert error_kind_of({**old, "status": "ok", "error": None}) is None
