"""A small deterministic policy served by the REAL `openpi-server` package (run with .venv-openpi's Python).

It imports nothing of tlcbench (its environment has numpy 1.x, not ours): it is the third party. Actions derive
from the request's state and image mean only, so a run repeats exactly. Every request is noted, one JSON line in
`--log`: its keys, each array's shape, dtype and sha256, the state and the prompt. What it answers is chosen by
the `--control` file, read at every request (a test writes it before each check):

    {"mode": "ok"}                  a (10, 7) chunk
    {"mode": "raise", "from": 2}    raise ValueError from the 2nd request under this control on (openpi answers
                                    with the traceback as a text frame)
    {"mode": "bad_shape"}           actions of shape (10, 6)
    {"mode": "nan"}                 a chunk with a NaN in row 3
    {"mode": "no_actions"}          a reply without "actions"
    {"mode": "sleep", "s": 2.0}     answer late

Usage: python openpi_test_server.py --port P --control FILE --log FILE [--metadata JSON]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import time
from pathlib import Path

import numpy as np
import openpi_server

CHUNK = 10


class DeterministicPolicy:
    """openpi's BasePolicy shape: `infer(obs) -> dict` (openpi_server serves any object with that method)."""

    def __init__(self, control: Path, log: Path) -> None:
        self.control = control
        self.log = log
        self.counts: dict[str, int] = {}

    def _note(self, obs: dict) -> None:
        noted: dict = {"keys": sorted(obs)}
        for key, value in obs.items():
            if isinstance(value, np.ndarray):
                noted[key] = {
                    "shape": list(value.shape),
                    "dtype": value.dtype.str,
                    "sha256": hashlib.sha256(np.ascontiguousarray(value).tobytes()).hexdigest(),
                    "mean": float(value.mean()),
                }
            else:
                noted[key] = value
        if "observation/state" in obs:
            noted["state"] = np.asarray(obs["observation/state"]).tolist()
        with self.log.open("a") as f:
            f.write(json.dumps(noted) + "\n")

    def infer(self, obs: dict) -> dict:
        self._note(obs)
        text = self.control.read_text() if self.control.exists() else '{"mode": "ok"}'
        control = json.loads(text)
        mode = control.get("mode", "ok")
        self.counts[text] = count = self.counts.get(text, 0) + 1  # counted per control: a new one starts at 1
        if mode == "raise" and count >= int(control.get("from", 1)):
            raise ValueError(f"test server refuses request {count}")
        if mode == "sleep":
            time.sleep(float(control.get("s", 2.0)))
        state = np.asarray(obs.get("observation/state", np.zeros(8)), dtype=np.float64)
        image = obs.get("observation/image")
        brightness = float(np.asarray(image).mean()) / 255.0 if image is not None else 0.5
        actions = np.zeros((CHUNK, 7), dtype=np.float32)
        steps = np.arange(CHUNK) / CHUNK
        actions[:, 0] = 0.3 * (brightness - 0.5) + 0.05 * steps
        actions[:, 1] = 0.2 * np.tanh(state[1])
        actions[:, 2] = 0.1 * np.cos(state[0]) - 0.05
        actions[:, 6] = -1.0
        if mode == "bad_shape":
            return {"actions": actions[:, :6]}
        if mode == "nan":
            actions[3, 2] = np.nan
        if mode == "no_actions":
            return {"action": actions}
        return {"actions": actions}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--port", type=int, required=True)
    parser.add_argument("--control", type=Path, required=True)
    parser.add_argument("--log", type=Path, required=True)
    parser.add_argument("--metadata", default='{"model": "deterministic-test", "action_horizon": 10}')
    args = parser.parse_args()
    policy = DeterministicPolicy(args.control, args.log)
    server = openpi_server.WebsocketPolicyServer(
        policy, host="127.0.0.1", port=args.port, metadata=json.loads(args.metadata)
    )
    server.serve_forever()


if __name__ == "__main__":
    main()
