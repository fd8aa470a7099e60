"""One config type, `bench.engine.plan.RunRequest`: `tlcbench run`'s options and lerobot-eval's `--env.*` fields mean
what its fields mean and default to what they default to, so a default changed once is changed everywhere."""

from __future__ import annotations

import dataclasses
import inspect
from typing import Any

import typer

from tlcbench.bench.cli.run import run
from tlcbench.bench.engine.plan import RunRequest
from tlcbench.bench.suites.protocol import BenchmarkOptions

# The CLI's names for the request's fields, where they differ.
CLI_NAMES = {"assets": "liberoplus_assets"}


def _request_defaults() -> dict[str, Any]:
    fields = {f.name: f.default for f in dataclasses.fields(RunRequest) if f.default is not dataclasses.MISSING}
    benchmark = {f.name: f.default for f in dataclasses.fields(BenchmarkOptions)}
    return fields | benchmark


def _cli_defaults() -> dict[str, Any]:
    defaults = {}
    for name, parameter in inspect.signature(run).parameters.items():
        default = parameter.default
        defaults[name] = default.default if isinstance(default, typer.models.OptionInfo) else default
    return defaults


def test_tlcbench_runs_options_default_to_the_requests() -> None:
    cli = _cli_defaults()
    request = _request_defaults()
    shared = {name: value for name, value in request.items() if CLI_NAMES.get(name, name) in cli}
    assert len(shared) >= 18, sorted(shared)  # every field a user sets on the command line
    assert {name: cli[CLI_NAMES.get(name, name)] for name in shared} == shared


def test_lerobot_evals_env_fields_default_to_the_requests() -> None:
    from tlcbench.bench.integrations.lerobot_env import TlcbenchEnvConfig

    env = {f.name: f.default for f in dataclasses.fields(TlcbenchEnvConfig)}
    request = _request_defaults() | {"liberoplus_assets": None}
    # The env must name a suite (lerobot-eval has no "missing option"): its own default, the paper's first.
    shared = {name: value for name, value in request.items() if name in env and name != "suite"}
    assert len(shared) >= 12, sorted(shared)
    assert {name: env[name] for name in shared} == shared
