"""`tlcbench serve`'s websocket server: openpi's wire, one session per connection, batches across sessions.

openpi's wire as its own server speaks it: on connect one binary msgpack frame of metadata, then one reply frame
per request frame; an error is a text frame (one line saying what failed) and close code 1011, which ends that
connection's episode only. `GET /healthz` answers 200 before any upgrade. Nothing else is served::

    server = PolicyServer(ServedModel(policy), host="127.0.0.1", port=8000, max_batch=8, batch_wait_ms=5)
    asyncio.run(server.run())

Batching: every session's request joins one queue; an inference thread takes up to `max_batch` of them at a time,
waiting at most `batch_wait_ms` for a batch to fill, and acts for them in one call (`ServedModel.act`). While a
batch runs, the next one gathers. With the model's `lanes` > 1, as many inference threads each take their own
batches from the queue, each with its own copy of the policy: on a CPU two plans at once use its cores better
than one plan on all of them (docs/serving.md). Sessions are opened, begun and closed on a thread of their own,
so an episode starts while plans run. Inference never runs on the event loop, so a slow batch holds up no
handshake, health check or disconnect, and a session's failing row ends only that session's episode.

Security: loopback unless another host is asked for; with an API key, an upgrade without `Authorization: Api-Key
<key>` (openpi's client header) is refused with 401; frames over `max_bytes` are refused by the websocket layer;
only numeric arrays are decoded (`openpi_wire`), nothing is unpickled.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import hmac
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from http import HTTPStatus
from typing import Any

import numpy as np

from tlcbench.bench.serving.model import RequestError, Row, ServedModel, Session, observation_from_openpi
from tlcbench.policies.base import TaskInfo
from tlcbench.policies.remote.extension import EPISODE_EXTENSION, seed_from_wire, task_from_wire
from tlcbench.policies.remote.openpi_wire import DEFAULT_MAX_BYTES, WireError, decode, encode

__all__ = ["PolicyServer"]

INTERNAL_ERROR = 1011  # openpi's server closes so after sending its error text


@dataclass
class _Request:
    row: Row
    calls: int  # 1 for tlcbench's step, the policy's chunk for an openpi request
    native: bool
    done: asyncio.Future[Any] = field(default_factory=lambda: asyncio.get_running_loop().create_future())


def _cores_shared(lanes: int) -> Callable[[], None] | None:
    """What each inference thread runs first: with several, torch's intra-op threads of each are its share of the
    cores (torch's setting is per thread: MKL's and OpenMP's; one plan a core outruns two plans on both here)."""
    torch = sys.modules.get("torch")  # imported by the policy if it is a torch one
    if lanes == 1 or torch is None:
        return None
    share = max(1, torch.get_num_threads() // lanes)
    return lambda: torch.set_num_threads(share)


class PolicyServer:
    """Serves one `ServedModel` on openpi's websocket wire (see the module docstring)."""

    def __init__(
        self,
        model: ServedModel,
        *,
        host: str = "127.0.0.1",
        port: int = 8000,
        max_batch: int = 1,
        batch_wait_ms: float = 0.0,
        api_key: str | None = None,
        max_bytes: int = DEFAULT_MAX_BYTES,
        seed: int = 0,
        log: Callable[[str], None] | None = None,
    ) -> None:
        if max_batch < 1:
            raise ValueError(f"--max-batch must be at least 1, got {max_batch}")
        if batch_wait_ms < 0:
            raise ValueError(f"--batch-wait-ms must not be negative, got {batch_wait_ms}")
        self.model = model
        self.host, self.port = host, port
        self.max_batch, self.batch_wait_s = max_batch, batch_wait_ms / 1000.0
        self.max_bytes = max_bytes
        self.seed = seed
        self._api_key = api_key
        self._log = log or (lambda line: print(line, file=sys.stderr, flush=True))
        self.metadata = model.metadata([EPISODE_EXTENSION])
        self._threads = [
            concurrent.futures.ThreadPoolExecutor(
                max_workers=1, thread_name_prefix=f"tlcbench-inference-{lane}", initializer=_cores_shared(model.lanes)
            )
            for lane in range(model.lanes)
        ]
        self._queue: asyncio.Queue[_Request] | None = None
        self._gathering: asyncio.Lock | None = None
        self.batches: list[int] = []  # the size of every batch run (perf and tests read it)
        self.lane_batches = [0] * model.lanes  # how many batches each inference thread ran
        # Sessions opened, begun and closed in order, beside the plans (they touch no lane's policy: model.py).
        self._sessions_thread = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="tlcbench-sessions")
        self.sessions = 0  # connections open now
        self._stop: Callable[[], Any] | None = None

    # -- Running --

    async def run(self, ready: Callable[[int], None] | None = None) -> None:
        """Serve until SIGINT or SIGTERM; `ready(port)` once listening (the port bound, if 0 was asked)."""
        from websockets.asyncio.server import serve

        loop = asyncio.get_running_loop()
        stop = loop.create_future()
        self._stop = lambda: loop.call_soon_threadsafe(lambda: stop.done() or stop.set_result(None))
        for signum in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError):  # not in the main thread
                loop.add_signal_handler(signum, self._stop)
        self._queue, self._gathering = asyncio.Queue(), asyncio.Lock()
        batchers = [asyncio.create_task(self._batch_loop(lane)) for lane in range(len(self._threads))]
        async with serve(
            self._handle,
            self.host,
            self.port,
            compression=None,
            max_size=self.max_bytes,
            process_request=self._process_request,
            ping_interval=None,  # a client waits on its own reply timeout, as openpi's does
        ) as server:
            self.port = next(iter(server.sockets)).getsockname()[1]
            if ready is not None:
                ready(self.port)
            await stop
        for batcher in batchers:
            batcher.cancel()
        for thread in [*self._threads, self._sessions_thread]:
            thread.shutdown(wait=False, cancel_futures=True)

    def stop(self) -> None:
        """End `run` (from any thread)."""
        if self._stop is not None:
            self._stop()

    async def _call(self, lane: int | None, fn: Callable[..., Any], *args: Any) -> Any:
        """`fn(*args)` on `lane`'s inference thread (every touch of that lane's policy happens there), or with
        `lane` None on the sessions' thread."""
        thread = self._sessions_thread if lane is None else self._threads[lane]
        return await asyncio.get_running_loop().run_in_executor(thread, fn, *args)

    def _process_request(self, connection: Any, request: Any) -> Any:
        if request.path.split("?")[0] == "/healthz":
            return connection.respond(HTTPStatus.OK, "OK\n")
        if self._api_key is not None:
            given = request.headers.get("Authorization", "")
            if not hmac.compare_digest(given.encode(), f"Api-Key {self._api_key}".encode()):
                return connection.respond(HTTPStatus.UNAUTHORIZED, "an API key is needed (Authorization: Api-Key)\n")
        return None

    # -- One connection --

    async def _handle(self, connection: Any) -> None:
        from websockets.exceptions import ConnectionClosed

        session = await self._call(None, self.model.open_session)
        self.sessions += 1
        try:
            await connection.send(encode(self.metadata))
            async for frame in connection:
                try:
                    reply = await self._answer(session, frame)
                except Exception as exc:  # the session's own fault: it ends this connection only
                    await connection.send(f"{type(exc).__name__}: {exc}")
                    await connection.close(INTERNAL_ERROR, "error")
                    return
                await connection.send(encode(reply))
        except ConnectionClosed:
            pass  # the client left, mid-episode or not: its session is freed below
        finally:
            await self._call(None, self.model.close_session, session)
            self.sessions -= 1

    async def _answer(self, session: Session, frame: Any) -> dict[str, Any]:
        if isinstance(frame, str):
            raise RequestError("requests are binary msgpack frames, not text")
        try:
            message = decode(frame, self.max_bytes)
        except WireError as exc:
            raise RequestError(f"not openpi's wire: {exc}") from None
        if not isinstance(message, dict):
            raise RequestError(f"a request is a map, got {type(message).__name__}")
        if "tlcbench/episode_start" in message:
            start = message["tlcbench/episode_start"]
            if not isinstance(start, dict):
                raise RequestError("tlcbench/episode_start must be a map of seed and task")
            seed, task = seed_from_wire(start.get("seed")), task_from_wire(start.get("task"))
            needs_frame = await self._begin(session, seed, task)
            return {"tlcbench/needs_frame": needs_frame}
        prompt = message.get("prompt")
        if not isinstance(prompt, str):
            raise RequestError("a request needs its instruction as a text 'prompt'")
        if "tlcbench/step" in message:
            observation = message.get("observation")
            if not isinstance(observation, dict):
                raise RequestError("tlcbench/step needs the suite's 'observation' map")
            if not session.started:  # refused here, before it could share a batch with other sessions
                raise RequestError("a tlcbench/step before any tlcbench/episode_start")
            if message["tlcbench/step"] != session.step:  # a repeated or lost request would shift every action
                raise RequestError(f"step {message['tlcbench/step']} sent, the episode is at step {session.step}")
            request = _Request(Row(session, observation, prompt), 1, native=True)
        else:  # openpi's LIBERO request: an episode per connection, from the server's seed
            if not session.started:
                task = TaskInfo("served", 0, prompt, prompt)
                await self._begin(session, np.random.SeedSequence(self.seed), task)
            observation = observation_from_openpi(message, self.model.cameras)
            request = _Request(Row(session, observation, prompt), self.model.chunk, native=False)
        assert self._queue is not None
        t0 = time.perf_counter()
        await self._queue.put(request)
        actions, needs_frame = await request.done
        reply: dict[str, Any] = {"actions": actions, "server_timing": {"infer_ms": 1000 * (time.perf_counter() - t0)}}
        if request.native:
            reply["tlcbench/needs_frame"] = needs_frame
        return reply

    async def _begin(self, session: Session, seed: np.random.SeedSequence, task: TaskInfo) -> bool:
        return bool(await self._call(None, self.model.begin, session, seed, task))

    # -- Batches --

    async def _gather(self) -> list[_Request]:
        """The next batch: the first request waiting, and those arriving within `batch_wait_s` (up to
        `max_batch`). One lane gathers at a time: an idle lane would otherwise take the second request of a
        batch still filling, and two plans of one row each run where one plan of two was asked for."""
        assert self._queue is not None and self._gathering is not None
        loop = asyncio.get_running_loop()
        async with self._gathering:
            batch = [await self._queue.get()]
            deadline = loop.time() + self.batch_wait_s
            while len(batch) < self.max_batch:
                try:
                    if self.batch_wait_s > 0:
                        batch.append(await asyncio.wait_for(self._queue.get(), max(0.0, deadline - loop.time())))
                    else:
                        batch.append(self._queue.get_nowait())
                except (TimeoutError, asyncio.QueueEmpty):
                    break
        return batch

    async def _batch_loop(self, lane: int) -> None:
        while True:
            batch = await self._gather()
            self.batches.append(len(batch))
            self.lane_batches[lane] += 1
            try:
                outcomes = await self._call(lane, self._run_batch, batch, lane)
            except Exception as exc:  # nothing the rows did: every one of them learns it
                outcomes = [exc] * len(batch)
            for request, outcome in zip(batch, outcomes, strict=True):
                if request.done.done():
                    continue
                if isinstance(outcome, Exception):
                    request.done.set_exception(outcome)
                else:
                    request.done.set_result(outcome)

    def _run_batch(self, batch: list[_Request], lane: int) -> list[Any]:
        """Each request's (actions, needs_frame of the next step) or its exception; on the inference thread.

        An openpi request takes the policy's chunk: the same observation acted on `calls` times (the first call
        plans, the rest take the queue), so a round of calls batches every request that still needs one."""
        actions: list[list[np.ndarray]] = [[] for _ in batch]
        failed: dict[int, Exception] = {}
        for round_ in range(max(r.calls for r in batch)):
            live = [i for i, r in enumerate(batch) if r.calls > round_ and i not in failed]
            if not live:
                break
            for i, result in zip(live, self.model.act([batch[i].row for i in live], lane), strict=True):
                if isinstance(result, Exception):
                    failed[i] = result
                else:
                    actions[i].append(np.asarray(result, dtype=np.float64))
        outcomes: list[Any] = []
        for i, request in enumerate(batch):
            if i in failed:
                outcomes.append(failed[i])
                continue
            needs_frame = None
            if request.native:
                try:
                    needs_frame = self.model.needs_frame(request.row.session, request.row.session.step)
                except Exception as exc:
                    outcomes.append(exc)
                    continue
            outcomes.append((np.stack(actions[i]), needs_frame))
        return outcomes
