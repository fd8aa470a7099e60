"""Batched planning over episodes: LeRobot's per-episode queues merged into one batch, and noise per episode.

A LeRobot policy keeps one episode's history in `policy._queues` (observation deques of `n_obs_steps`, the action
queue of a chunk) and plans when its action queue is empty. To plan for several episodes in one call, each episode
keeps its own queues; those of the episodes that need a plan are merged row by row, `select_action` runs once on
the merged batch, and the queues are split back (`merged_queues`, `split_queues`; LeRobot 0.6.1's layout: a dict
of deques of (batch, ...) tensors).

Sampling noise (the diffusion and flow-matching draws) comes from each episode's own torch generator, row by row
(`episode_noise`), so an episode's actions do not depend on which episodes shared its batch::

    with episode_noise([generator_a, generator_b]):
        actions = policy.select_action(batch_of_two)   # row 0 drawn from generator_a, row 1 from generator_b

On the CPU a vision tower runs once per episode inside a batched plan (`per_episode_calls`): it is compute-bound
there, so a batch saves nothing, and a large one costs more per image (measured on 2 cores with CLIP-B/16:
~160 ms an image at one episode's 4 images, ~290 ms at 16 episodes' 64 inside a plan; alone, 136-144 against
160-167 ms, with ~3 million page faults a call of 64, whose buffers pass glibc's 32 MB limit for reuse; the cause
is not settled). Each episode's call is then the very call it makes alone.

A large Linear given a few rows (Multitask DiT's AdaLN projections: one row per episode, 4,368 x 3,072, at every
block and denoising step) runs on the CPU from a transposed copy of its weight once a plan has 4 episodes or more
(`transposed_products`): MKL multiplies a few rows by a weight stored (in, out) faster than by one stored (out, in),
as `F.linear` asks (measured on 2 cores, each of the 6 weights read from memory in turn: 5.6 against 3.8 ms at 8
rows, 4.4 against 4.0 at 4; at 1 or 2 rows its matrix-vector product is the faster, and is left alone).
"""

from __future__ import annotations

import contextlib
import threading
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from typing import Any

__all__ = [
    "episode_noise",
    "merged_batch",
    "merged_queues",
    "per_episode_calls",
    "split_queues",
    "transposed_products",
]

MIN_TRANSPOSED_ROWS = 4  # from 4 rows on the product by the transposed copy is the faster (module docstring)


_noise = threading.local()  # this thread's generators, innermost last (each inference thread draws its own rows)
_noise_lock = threading.Lock()
_noise_users = 0  # blocks inside `episode_noise`, all threads together: torch's draws are ours while any is
_torch_draws: tuple[Any, Any, Any] | None = None  # torch's own randn, randn_like, normal while ours stand in


@contextlib.contextmanager
def episode_noise(generators: Sequence[Any]) -> Iterator[None]:
    """Inside: `torch.randn`, `torch.randn_like` and `torch.normal(mean, std, size)` without a generator draw a
    tensor whose leading dimension is the batch (len(generators)) row by row, row i from `generators[i]`.

    Every other call (another leading dimension, an explicit generator, another thread outside such a block) is
    left as it is. The generators live on the CPU, so rows are the same on any device (each row is moved to the
    device asked for). Threads may be inside at once, each with its own generators (a server's inference threads).
    """
    global _noise_users
    stack = _noise.__dict__.setdefault("generators", [])
    with _noise_lock:
        if _noise_users == 0:
            _install_episode_draws()
        _noise_users += 1
    stack.append(list(generators))
    try:
        yield
    finally:
        stack.pop()
        with _noise_lock:
            _noise_users -= 1
            if _noise_users == 0:
                _restore_torch_draws()


def _install_episode_draws() -> None:
    """torch's draws replaced by ones that read this thread's innermost `episode_noise` generators, if any."""
    import torch

    global _torch_draws
    randn, randn_like, normal = _torch_draws = torch.randn, torch.randn_like, torch.normal

    def generators(shape: Sequence[int]) -> list[Any] | None:
        """This thread's innermost generators, if a draw of `shape` is one row per generator."""
        stack = getattr(_noise, "generators", None)
        return stack[-1] if stack and len(shape) >= 1 and shape[0] == len(stack[-1]) else None

    def rows(drawn_from: list[Any], shape: Sequence[int], dtype: Any, device: Any) -> Any:
        dtype = dtype or torch.get_default_dtype()
        drawn = [randn(tuple(shape[1:]), generator=g, dtype=dtype) for g in drawn_from]
        return torch.stack(drawn).to(device if device is not None else "cpu")

    def our_randn(*size: Any, generator: Any = None, dtype: Any = None, device: Any = None, **kwargs: Any) -> Any:
        if "size" in kwargs:  # torch.randn(size=(...)), as Multitask DiT's sampler calls it
            size = (kwargs.pop("size"),)
        shape = tuple(size[0]) if len(size) == 1 and isinstance(size[0], (tuple, list, torch.Size)) else size
        mine = generators(shape)
        if mine is not None and generator is None and not kwargs.get("out"):
            return rows(mine, shape, dtype, device)
        return randn(*size, generator=generator, dtype=dtype, device=device, **kwargs)

    def our_randn_like(tensor: Any, **kwargs: Any) -> Any:
        mine = generators(tensor.shape)
        if mine is not None and "generator" not in kwargs:
            return rows(mine, tensor.shape, kwargs.get("dtype", tensor.dtype), kwargs.get("device", tensor.device))
        return randn_like(tensor, **kwargs)

    def our_normal(*args: Any, **kwargs: Any) -> Any:
        size = kwargs.get("size")
        mine = generators(size) if size is not None else None
        plain = kwargs.get("mean", args[0] if args else None) == 0.0 and kwargs.get("std", 1.0) == 1.0
        if mine is not None and plain and kwargs.get("generator") is None:
            return rows(mine, size, kwargs.get("dtype"), kwargs.get("device"))
        return normal(*args, **kwargs)

    torch.randn, torch.randn_like, torch.normal = our_randn, our_randn_like, our_normal


def _restore_torch_draws() -> None:
    import torch

    global _torch_draws
    assert _torch_draws is not None
    torch.randn, torch.randn_like, torch.normal = _torch_draws
    _torch_draws = None


@contextlib.contextmanager
def per_episode_calls(calls: Sequence[tuple[Any, str]], episodes: int) -> Iterator[None]:
    """Inside: each `getattr(owner, name)` of `calls` (a module's `forward`, a method) given a CPU tensor whose
    leading dimension is a multiple of `episodes` runs once per episode, on that episode's rows, and returns the
    outputs (tensors) concatenated in order.

    The rows must be episode-major (episode 0's rows first, each episode as many), as batches merged by
    `merged_batch` are. Other calls (a GPU tensor, where a batch pays; another leading dimension) are left whole.
    """
    import torch

    def sliced(call: Any) -> Any:
        def run(rows: Any, *args: Any, **kwargs: Any) -> Any:
            whole = not isinstance(rows, torch.Tensor) or rows.device.type != "cpu"
            if whole or episodes < 2 or rows.dim() == 0 or rows.shape[0] % episodes:
                return call(rows, *args, **kwargs)
            return torch.cat([call(part, *args, **kwargs) for part in rows.chunk(episodes)])

        return run

    with _on_instances(calls, lambda _, call: sliced(call)):
        yield


@contextlib.contextmanager
def transposed_products(
    linears: Sequence[Any], copies: dict[int, Any], min_rows: int = MIN_TRANSPOSED_ROWS
) -> Iterator[None]:
    """Inside: each `torch.nn.Linear` of `linears` given a 2-D CPU input of at least `min_rows` rows returns
    `bias + rows @ weight.T` computed from a contiguous copy of `weight.T`; every other call is its own.

    The copies are kept in `copies` (by module id; made on first use, made again if the weight changed since). The
    sums are the same as `F.linear`'s, taken in another order: they differ in the last bits (up to 4e-6 measured
    for the real-size AdaLN), as a batch's rows do from an episode's alone anyway.
    """
    import torch

    def product(module: Any, forward: Any) -> Any:
        def run(rows: Any) -> Any:
            wide = isinstance(rows, torch.Tensor) and rows.dim() == 2 and rows.shape[0] >= min_rows
            if not wide or rows.device.type != "cpu":
                return forward(rows)
            stamp = _stamp(module.weight)
            kept = copies.get(id(module))
            if kept is None or kept[0] != stamp:
                kept = copies[id(module)] = (stamp, module.weight.detach().t().contiguous())
            return rows @ kept[1] if module.bias is None else torch.addmm(module.bias, rows, kept[1])

        return run

    with _on_instances([(module, "forward") for module in linears], product):
        yield


@contextlib.contextmanager
def _on_instances(calls: Sequence[tuple[Any, str]], wrap: Callable[[Any, Any], Any]) -> Iterator[None]:
    """Inside: each `getattr(owner, name)` of `calls` is `wrap(owner, it)`, set on the instance (listed twice:
    wrapped once); after, the instance's own attribute again, or the class's method."""
    unique = {(id(owner), name): (owner, name) for owner, name in calls}.values()
    own = [(owner, name, vars(owner).get(name)) for owner, name in unique]  # an attribute of the instance, or None
    for owner, name, _ in own:
        setattr(owner, name, wrap(owner, getattr(owner, name)))
    try:
        yield
    finally:
        for owner, name, before in reversed(own):
            if before is None:
                delattr(owner, name)  # the class's method shows through again
            else:
                setattr(owner, name, before)


def _stamp(weight: Any) -> tuple[int, int | None]:
    """Where a weight lives and its in-place version: a copy made under another stamp is out of date. A weight
    made under `torch.inference_mode` keeps no version (it cannot change in place outside that mode)."""
    try:
        return weight.data_ptr(), weight._version
    except RuntimeError:
        return weight.data_ptr(), None


def merged_queues(queues: Sequence[dict[str, deque[Any]]]) -> dict[str, deque[Any]]:
    """One queue dict whose entries concatenate those of `queues` along the batch dimension, in order.

    Every key must hold deques of the same length in every episode (a queue filled up to its length, or empty).
    """
    import torch

    merged: dict[str, deque[Any]] = {}
    for key, first in queues[0].items():
        lengths = {len(q[key]) for q in queues}
        if len(lengths) != 1:
            raise ValueError(f"queue '{key}' has different lengths across episodes: {sorted(lengths)}")
        entries = [torch.cat([q[key][i] for q in queues]) for i in range(len(first))]
        merged[key] = deque(entries, maxlen=first.maxlen)
    return merged


def split_queues(merged: dict[str, deque[Any]], queues: Sequence[dict[str, deque[Any]]]) -> None:
    """Put row i of every entry of `merged` back into `queues[i]` (each episode's own deques, replaced)."""
    for key, entries in merged.items():
        for i, own in enumerate(queues):
            own[key] = deque((entry[i : i + 1] for entry in entries), maxlen=entries.maxlen)


def merged_batch(batches: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """One preprocessed batch from several of one row each: tensors concatenated along the batch dimension (token
    ids and their attention masks right-padded to the longest, padding masked out), lists joined, the rest (the
    same in every batch: flags, rewards of the env step) taken from the first."""
    import torch

    merged: dict[str, Any] = {}
    for key, first in batches[0].items():
        values = [b[key] for b in batches]
        if isinstance(first, torch.Tensor):
            width = max(v.shape[1] for v in values) if first.dim() > 1 else None
            if width is not None and any(v.shape[1] != width for v in values):
                if not key.startswith("observation.language."):
                    raise ValueError(f"'{key}' has different shapes across episodes: cannot batch them")
                values = [torch.nn.functional.pad(v, (0, width - v.shape[1])) for v in values]  # 0 / False: masked
            merged[key] = torch.cat(values)
        elif isinstance(first, list):
            merged[key] = [item for v in values for item in v]
        else:
            merged[key] = first
    return merged
