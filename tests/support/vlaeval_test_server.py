"""A small deterministic model served by the REAL vla-eval 0.8.0 model server (its `PredictModelServer`).

It imports nothing of tlcbench: it is the third party. vla-eval keeps the (10, 7) chunk and hands out one action
per observation, so `predict` runs every 10th step. Actions derive from the observation's state and image mean
only, so a run repeats exactly. Every message is noted, one JSON line in `--log`: each observation's keys, each
image's shape, dtype and sha256, the state, the task description; each episode_start and episode_end payload;
each predict call. What it answers is chosen by the `--control` file, read at every predict (a test writes it):

    {"mode": "ok"}                  a (10, 7) chunk
    {"mode": "raise", "from": 2}    raise ValueError from the 2nd predict under this control on (vla-eval sends an
                                    `error` message and keeps the connection); with "episode": 2, only in the 2nd
                                    episode started under this control, on any session (counting its own predicts)
    {"mode": "bad_shape"}           a chunk of shape (10, 6)
    {"mode": "nan"}                 a chunk with a NaN in row 3
    {"mode": "no_actions"}          a reply without "actions"
    {"mode": "sleep", "s": 2.0}     answer late

Usage: python vlaeval_test_server.py --port P --control FILE --log FILE [--observation-params JSON]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
from vla_eval.model_servers.predict import PredictModelServer
from vla_eval.model_servers.serve import serve
from vla_eval.specs import GRIPPER_CLOSE_POS, IMAGE_RGB, LANGUAGE, POSITION_DELTA, ROTATION_AA, STATE_EEF_POS_AA_GRIP

CHUNK = 10


class DeterministicServer(PredictModelServer):
    def __init__(self, control: Path, log: Path, observation_params: dict[str, Any]) -> None:
        super().__init__(chunk_size=CHUNK)
        self.control = control
        self.log = log
        self.observation_params = observation_params
        self.counts: dict[str, int] = {}
        self.episodes: dict[str, int] = {}  # episodes started under each control
        self.ordinal: dict[str, int] = {}  # session -> the ordinal of its episode in progress under its control

    def _note(self, **noted: Any) -> None:
        with self.log.open("a") as f:
            f.write(json.dumps(noted) + "\n")

    def get_observation_params(self) -> dict[str, Any]:
        return self.observation_params

    def get_action_spec(self) -> dict:
        return {"position": POSITION_DELTA, "rotation": ROTATION_AA, "gripper": GRIPPER_CLOSE_POS}

    def get_observation_spec(self) -> dict:
        return {"agentview": IMAGE_RGB, "language": LANGUAGE, "state": STATE_EEF_POS_AA_GRIP}

    def _control(self) -> str:
        return self.control.read_text() if self.control.exists() else '{"mode": "ok"}'

    async def on_episode_start(self, config: dict, ctx: Any) -> None:
        self._note(kind="episode_start", payload=config)
        text = self._control()
        self.episodes[text] = self.ordinal[ctx.session_id] = self.episodes.get(text, 0) + 1
        await super().on_episode_start(config, ctx)

    async def on_episode_end(self, result: dict, ctx: Any) -> None:
        self._note(kind="episode_end", payload=result)
        await super().on_episode_end(result, ctx)

    async def on_observation(self, obs: dict, ctx: Any) -> None:
        images = {
            name: {
                "shape": list(image.shape),
                "dtype": image.dtype.str,
                "sha256": hashlib.sha256(np.ascontiguousarray(image).tobytes()).hexdigest(),
                "mean": float(image.mean()),
            }
            for name, image in obs.get("images", {}).items()
        }
        state = obs.get("states")
        self._note(
            kind="observation",
            session=ctx.session_id,
            step=ctx.step,
            keys=sorted(obs),
            images=images,
            states=None if state is None else np.asarray(state).tolist(),
            states_dtype=None if state is None else np.asarray(state).dtype.str,
            task_description=obs.get("task_description"),
        )
        await super().on_observation(obs, ctx)

    def predict(self, obs: dict, ctx: Any) -> dict:
        self._note(kind="predict", step=ctx.step)
        text = self._control()
        control = json.loads(text)
        mode = control.get("mode", "ok")
        episode = self.ordinal.get(ctx.session_id, 0)
        counter = f"{text} {episode}" if "episode" in control else text
        self.counts[counter] = count = self.counts.get(counter, 0) + 1  # per control: a new one starts at 1
        in_episode = control.get("episode", episode) == episode
        if mode == "raise" and in_episode and count >= int(control.get("from", 1)):
            raise ValueError(f"test server refuses predict {count}")
        if mode == "sleep":
            time.sleep(float(control.get("s", 2.0)))
        state = np.asarray(obs.get("states", np.zeros(8)), dtype=np.float64)
        image = obs.get("images", {}).get("agentview")
        brightness = float(np.asarray(image).mean()) / 255.0 if image is not None else 0.5
        actions = np.zeros((CHUNK, 7), dtype=np.float32)
        steps = np.arange(CHUNK) / CHUNK
        actions[:, 0] = 0.3 * (brightness - 0.5) + 0.05 * steps
        actions[:, 1] = 0.2 * np.tanh(state[1])
        actions[:, 2] = 0.1 * np.cos(state[0]) - 0.05
        actions[:, 6] = np.where(steps < 0.5, -0.3, 0.0)  # 0 is "close" in vla-eval's binarisation
        if mode == "bad_shape":
            return {"actions": actions[:, :6]}
        if mode == "nan":
            actions[3, 2] = np.nan
        if mode == "no_actions":
            return {"velocity": actions}
        return {"actions": actions}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--port", type=int, required=True)
    parser.add_argument("--control", type=Path, required=True)
    parser.add_argument("--log", type=Path, required=True)
    parser.add_argument("--observation-params", default='{"send_wrist_image": true, "send_state": true}')
    args = parser.parse_args()
    server = DeterministicServer(args.control, args.log, json.loads(args.observation_params))
    serve(server, host="127.0.0.1", port=args.port)


if __name__ == "__main__":
    main()
