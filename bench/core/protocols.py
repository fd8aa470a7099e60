"""Evaluation protocols: how a benchmark's reference client runs an episode, as named, recorded objects.

A published LIBERO number is only comparable with a run that renders, waits, stops and seeds as the client that
made it. A `Protocol` names those choices; every LIBERO-family suite runs `openpi` by default (the protocol of
openpi's and OpenVLA-OFT's LIBERO clients, behind most published LIBERO and LIBERO-plus rows) and `--protocol
lerobot` gives lerobot-eval's (for parity with `lerobot-eval --env.type=libero`)::

    protocol = PROTOCOLS["openpi"]
    protocol.render_size                        # 256: cameras render 256x256, the client resizes to 224
    protocol.step_limit("libero_spatial")       # 220
    protocol.describe()                         # the JSON stored in the manifest

What a protocol decides that the env does (render size, step limits) enters each episode's identity through those
values; what the policy does (resize, replan interval) belongs to the policy's profile and is stated here for the
record. Measured against the reference clients: docs/fidelity.md.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

from tlcbench.bench.core.errors import UsageError

__all__ = [
    "DEFAULT_PROTOCOL",
    "LEGACY_PROTOCOL",
    "PROTOCOLS",
    "Protocol",
    "UnknownProtocolError",
    "get_protocol",
    "legacy_hint",
]


@dataclass(frozen=True)
class Protocol:
    """One benchmark protocol, as its reference client runs it."""

    name: str
    reference: str  # the client whose conventions these are
    render_size: int  # the side of the square camera images the simulator renders
    model_input: str  # what the client does to a frame before the model sees it (done by the policy's profile)
    max_steps: Mapping[str, int] = field(hash=False)  # step limit per LIBERO suite, not counting the wait steps
    wait_steps: int = 10  # no-op steps after the init state, before the first observation the policy sees
    wait_action: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0)  # the no-op: arm still, gripper open
    replan: str = "the policy's own (n_action_steps; a served policy's profile)"
    episodes: str = "50 per task: init states 0..49, each after a full reset"
    seeding: str = ""  # how the reference seeds LIBERO's fixture placement (the global np.random)

    def step_limit(self, part: str) -> int | None:
        """The step limit of LIBERO suite `part` under this protocol; None for a suite it does not know."""
        return self.max_steps.get(part)

    def describe(self) -> dict[str, Any]:
        """The protocol as stored in a run's manifest."""
        out = asdict(self)
        out["max_steps"] = dict(self.max_steps)
        out["wait_action"] = list(self.wait_action)
        return out


class UnknownProtocolError(UsageError):
    """A protocol name that is not defined; names the valid ones."""

    def __init__(self, name: str) -> None:
        super().__init__(f"unknown protocol '{name}'; valid: {', '.join(PROTOCOLS)}")


_OPENPI = Protocol(
    name="openpi",
    reference="openpi's LIBERO example client (examples/libero/main.py); OpenVLA-OFT's and LIBERO-plus's use the "
    "same limits",
    render_size=256,
    model_input="both cameras rotated 180 degrees, resized with padding to 224x224 (PIL bilinear)",
    max_steps={"libero_spatial": 220, "libero_object": 280, "libero_goal": 300, "libero_10": 520, "libero_90": 400},
    replan="5 actions of each chunk executed, then a new plan",
    seeding="np.random.seed(7) when a task's env is made; its episodes draw fixture placements in order",
)

_LEROBOT = Protocol(
    name="lerobot",
    reference="lerobot-eval --env.type=libero (lerobot 0.6.1, lerobot.envs.libero)",
    render_size=360,
    model_input="both cameras rotated 180 degrees by LeRobot's LIBERO processor; the policy's own resize",
    max_steps={"libero_spatial": 280, "libero_object": 280, "libero_goal": 300, "libero_10": 520, "libero_90": 400},
    seeding="env.reset(seed=...) per episode",
)

PROTOCOLS: dict[str, Protocol] = {p.name: p for p in (_OPENPI, _LEROBOT)}
DEFAULT_PROTOCOL = "openpi"
# Runs made before protocols existed stopped at LeRobot's limits: a run identity without a protocol means these.
LEGACY_PROTOCOL = "lerobot"


def get_protocol(name: str) -> Protocol:
    """The protocol called `name`; UnknownProtocolError naming the valid ones."""
    try:
        return PROTOCOLS[name]
    except KeyError:
        raise UnknownProtocolError(name) from None


def legacy_hint(differences: list[str]) -> str | None:
    """How to resume a run folder made before protocols existed, given how its identity differs from the command's
    (`bench.engine.store.spec_differences`); None when that is not why they differ."""
    default_size = f"image_size: 224 -> {PROTOCOLS[DEFAULT_PROTOCOL].render_size}"
    if not any(d.startswith("protocol: <absent>") or d == default_size for d in differences):
        return None
    return (
        "a run folder made before protocols rendered at 224 and stopped at LeRobot's step limits: "
        f"--protocol {LEGACY_PROTOCOL} --image-size 224 resumes it as it was"
    )
