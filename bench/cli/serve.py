"""`tlcbench serve`: a policy of the registry behind openpi's websocket wire, for simulators elsewhere.

tlcbench serve --policy multi_task_dit --checkpoint CKPT --port 8000 --max-batch 8 --batch-wait-ms 5
tlcbench run --policy openpi --url ws://127.0.0.1:8000 --suite libero_object --workers 4
"""

from __future__ import annotations

import os
from typing import Annotated

import typer

from tlcbench.bench.cli.options import CheckpointOption, PolicyOption, SeedOption, warn
from tlcbench.bench.core.errors import UsageError

__all__ = ["register"]

API_KEY_ENV = "TLCBENCH_POLICY_API_KEY"  # the client's variable too: one secret, never on a command line


def serve(
    policy: PolicyOption,
    checkpoint: CheckpointOption = None,
    host: Annotated[
        str, typer.Option(help="Address to listen on: loopback unless another is asked for (0.0.0.0: every one).")
    ] = "127.0.0.1",
    port: Annotated[int, typer.Option(help="Port to listen on (0: any free one, printed when listening).")] = 8000,
    max_batch: Annotated[
        int, typer.Option(help="Most requests of different sessions acted on in one batched call (1: none).")
    ] = 1,
    batch_wait_ms: Annotated[
        float, typer.Option(help="Longest wait for a batch to fill, in milliseconds (0: take what has arrived).")
    ] = 0.0,
    inference_threads: Annotated[
        int,
        typer.Option(
            help="Batches run at once, each by its own copy of the policy in its own thread, the CPU's cores shared "
            "among them (on a CPU, 2 plans at once outrun 1 plan on every core; each copy costs the policy's memory)."
        ),
    ] = 1,
    seed: SeedOption = 0,
    device: Annotated[str | None, typer.Option(help="Torch device of a LeRobot policy (default: cuda if any).")] = None,
) -> None:
    """Serve a policy to simulators elsewhere, on openpi's websocket wire (any openpi client can use it).

    One session per connection, each with its own history, action queue and noise; tlcbench's own client
    starts every episode with its seed, so a served episode is the in-process one. An API key, when
    $TLCBENCH_POLICY_API_KEY is set, is required of every client. Stop with Ctrl-C.
    """
    import asyncio

    from tlcbench.bench.engine.plan import build_checked_policy
    from tlcbench.bench.serving.model import ServedModel
    from tlcbench.bench.serving.server import PolicyServer
    from tlcbench.policies.remote.connection import is_loopback

    if not 0 <= port <= 65535:
        raise UsageError(f"--port must be in 0..65535, got {port}")
    if max_batch < 1:
        raise UsageError(f"--max-batch must be at least 1, got {max_batch}")
    if batch_wait_ms < 0:
        raise UsageError(f"--batch-wait-ms must not be negative, got {batch_wait_ms}")
    if inference_threads < 1:
        raise UsageError(f"--inference-threads must be at least 1, got {inference_threads}")
    if seed < 0:
        raise UsageError(f"--seed must be non-negative, got {seed}")
    api_key = os.environ.get(API_KEY_ENV) or None
    if not is_loopback(host) and api_key is None:
        warn(f"serving on {host} without an API key: anyone who reaches it can use the policy (set ${API_KEY_ENV})")
    options = {"device": device} if device is not None else {}
    loaded = build_checked_policy(policy, checkpoint, **options)
    try:
        model = ServedModel(loaded, lanes=inference_threads)
        server = PolicyServer(
            model, host=host, port=port, max_batch=max_batch, batch_wait_ms=batch_wait_ms, api_key=api_key, seed=seed
        )
    except ValueError as exc:
        raise UsageError(str(exc)) from exc

    def ready(bound: int) -> None:
        who = loaded.identity
        named = f"{who.name} ({who.checkpoint or 'no checkpoint'}, config {who.config_digest or '-'})"
        threads = f", {inference_threads} inference threads" if inference_threads > 1 else ""
        typer.echo(f"serving {named} on ws://{host}:{bound}, batches of up to {max_batch}{threads}", err=True)
        typer.echo(f"ws://{host}:{bound}", err=False)  # the address alone on stdout, for scripts

    try:
        asyncio.run(server.run(ready))
    except OSError as exc:
        raise UsageError(f"cannot listen on {host}:{port}: {exc.strerror or exc}") from exc
    finally:
        model.close()
        loaded.close()
    if server.batches:
        requests, batches = sum(server.batches), len(server.batches)
        lanes = f", {' + '.join(map(str, server.lane_batches))} by thread" if inference_threads > 1 else ""
        typer.echo(f"served {requests} requests in {batches} batches (mean {requests / batches:.2f}{lanes})", err=True)


def register(app: typer.Typer) -> None:
    app.command("serve")(serve)
