#!/usr/bin/env python3
"""LIBERO-plus's own environment, built as its own evaluation builds it, for official variants given by name.

Runs inside `.venv-liberoplus` (scripts/liberoplus_env.sh), never in tlcbench's venv: importing the wheel's modules
patches robosuite, registers thousands of env and robot classes and consumes Python's global `random`, so they are
imported here, in this process only. What runs is the wheel's code (its benchmark, its `OffScreenRenderEnv`, its
`set_init_state` and `step`); this file only chooses the requests and writes down what the env shows.

As the wheel's evaluation (`lifelong/metric.py`) does: the task is `benchmark.get_task(i)` of its benchmark for the
suite, the env `OffScreenRenderEnv(bddl_file_name=<bddl folder>/<problem folder>/<task.bddl_file>, camera_heights=H,
camera_widths=W)`, init states from `benchmark.get_task_init_states(i)`; then `env.reset()`, `env.set_init_state(row)`
and settle steps. The settle steps and action come from the request (the wheel's own evaluation steps 5 x zeros(7);
tlcbench and LeRobot 10 x [0]*6 + [-1]), and so does an optional `np.random.seed` before the reset: LIBERO places
some fixtures from the global, unseeded `np.random` at every reset.

Input: a JSON file, a list of requests `{"suite": "libero_object", "variant": <name>, "image_size": 128,
"seed": 7 | null, "init_state": 0, "settle_steps": 10, "settle_action": [0, 0, 0, 0, 0, 0, -1]}`.
`"noise_draws": n` (default 1) asks a noise variant for n more draws of its corruption of the clean frame.
`"build_env": false` asks only for the instruction its benchmark gives (no env is built).
Output, in OUT_DIR: `<n>.npz` per request (the frames after settling: `agentview`, `wrist`; for a noise variant also
`agentview_clean`, the frame before the wheel's step corrupted it, and `agentview_again`, the wheel's corruption
function applied n more times to that clean frame, stacked; `qpos`, `qvel`, `joints`, `eef`) and `results.json`
(per request: instruction, camera pose, object positions after the init state and after settling, joints, eef,
problem and robot class, seconds taken).

Usage: .venv-liberoplus/bin/python scripts/liberoplus_own_env.py REQUESTS.json OUT_DIR
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import pickle
import sys
import time
import types
import zipfile
from pathlib import Path
from typing import Any

ENV_DIR = Path(sys.prefix)
os.environ.setdefault("MUJOCO_GL", "egl")
# The package writes and reads its config here (liberoplus_env.sh wrote it), not in ~/.liberoplus.
os.environ.setdefault("LIBERO_CONFIG_PATH", str(ENV_DIR / "liberoplus-config"))

import numpy as np  # noqa: E402


def _torch_stub() -> types.ModuleType:
    """A `torch` with only `load`: the benchmark module imports torch just to read init files, which are a
    `torch.save` zip of one pickled numpy array (torch itself is gigabytes and not among the wheel's dependencies)."""

    def load(path: str | os.PathLike[str], weights_only: bool = False, **_: Any) -> Any:
        with zipfile.ZipFile(path) as z:
            name = next(n for n in z.namelist() if n.endswith("data.pkl"))
            return pickle.load(io.BytesIO(z.read(name)))

    module = types.ModuleType("torch")
    module.load = load  # type: ignore[attr-defined]
    return module


def _import_benchmark() -> Any:
    """The wheel's `get_benchmark`, its module imported with the torch stub, which then leaves `sys.modules` again
    (the module keeps its own reference): other libraries (scipy) take any module named torch for the real one."""
    if "torch" in sys.modules:
        from liberoplus.liberoplus.benchmark import get_benchmark
    else:
        sys.modules["torch"] = _torch_stub()
        try:
            from liberoplus.liberoplus.benchmark import get_benchmark
        finally:
            del sys.modules["torch"]
    return get_benchmark


def _json(value: Any) -> Any:
    return np.asarray(value, dtype=float).tolist()


class _CleanFrames:
    """Wraps the robosuite env's `step` to keep the agentview image as rendered, before ControlEnv corrupts it.
    It returns what it got, unchanged: the wheel's step then corrupts its copy of the observation as always."""

    def __init__(self, step: Any) -> None:
        self.step = step
        self.last: np.ndarray | None = None

    def __call__(self, action: Any) -> Any:
        out = self.step(action)
        self.last = np.array(out[0]["agentview_image"])
        return out


def _object_positions(inner: Any) -> dict[str, list[float]]:
    """World xyz of each movable object's free joint, now."""
    positions = {}
    for name, obj in inner.objects_dict.items():
        if obj.joints:
            adr = inner.sim.model.get_joint_qpos_addr(obj.joints[-1])
            positions[name] = _json(inner.sim.data.qpos[adr[0] : adr[0] + 3])
    return positions


def _corrupt_again(noise: int, frame: np.ndarray) -> np.ndarray:
    """The wheel's own corruption of noise variant `noise` applied once more to the same clean frame, with the
    function and severity its `ControlEnv.step` picks (it draws from the global `np.random`: a second draw)."""
    from liberoplus.liberoplus.envs import env_wrapper
    from PIL import Image

    kinds = (env_wrapper.motion_blur, env_wrapper.gaussian_blur, env_wrapper.zoom_blur, env_wrapper.fog,
             env_wrapper.glass_blur)  # fmt: skip
    function = kinds[(noise - 1) // 10]
    return np.asarray(function(Image.fromarray(frame), severity=(noise - 1) % 10 + 1)).astype(np.uint8)


def run_request(benchmarks: dict[str, Any], request: dict[str, Any]) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Build the variant's env as the wheel's evaluation does, reset, set the init state, settle; what it shows."""
    from liberoplus.liberoplus import get_libero_path
    from liberoplus.liberoplus.envs import OffScreenRenderEnv

    get_benchmark = _import_benchmark()

    suite = request["suite"]
    if suite not in benchmarks:
        benchmarks[suite] = get_benchmark(suite)()  # task order 0: the task map's own order
    bench = benchmarks[suite]
    index = bench.get_task_names().index(request["variant"])
    task = bench.get_task(index)
    if not request.get("build_env", True):  # the instruction its benchmark gives is all that is asked for
        return {"variant": request["variant"], "instruction": task.language}, {}
    size = int(request.get("image_size", 128))
    bddl = os.path.join(get_libero_path("bddl_files"), task.problem_folder, task.bddl_file)
    env = OffScreenRenderEnv(bddl_file_name=bddl, camera_heights=size, camera_widths=size)
    try:
        init_states = bench.get_task_init_states(index)
        clean = _CleanFrames(env.env.step)
        env.env.step = clean  # an instance attribute: ControlEnv.step calls self.env.step
        if request.get("seed") is not None:
            np.random.seed(int(request["seed"]) % 2**32)
        env.reset()
        obs = env.set_init_state(init_states[int(request.get("init_state", 0))])
        inner = env.env
        at_init = _object_positions(inner)
        action = np.asarray(request.get("settle_action", [0.0] * 7), dtype=float)
        for _ in range(int(request.get("settle_steps", 10))):
            obs, _, _, _ = env.step(action)
        sim = inner.sim
        robot = inner.robots[0]
        joints = np.array(sim.data.qpos[robot._ref_joint_pos_indexes])
        eef = np.array(sim.data.site_xpos[robot.eef_site_id])
        cid = sim.model.camera_name2id("agentview")
        arrays = {
            "agentview": np.asarray(obs["agentview_image"], dtype=np.uint8),
            "wrist": np.asarray(obs["robot0_eye_in_hand_image"], dtype=np.uint8),
            "qpos": np.array(sim.data.qpos),
            "qvel": np.array(sim.data.qvel),
            "joints": joints,
            "eef": eef,
        }
        if env.noise and clean.last is not None:
            arrays["agentview_clean"] = np.asarray(clean.last, dtype=np.uint8)
            draws = int(request.get("noise_draws", 1))
            arrays["agentview_again"] = np.stack([_corrupt_again(env.noise, clean.last) for _ in range(draws)])
        result = {
            "variant": request["variant"],
            "instruction": task.language,
            "problem_class": type(inner).__name__,
            "robot_class": type(robot.robot_model).__name__,
            "robot_init_qpos": _json(robot.robot_model.init_qpos),
            "noise": int(env.noise),
            "camera_pos": _json(sim.model.cam_pos[cid]),
            "camera_quat": _json(sim.model.cam_quat[cid]),
            "joints": _json(joints),
            "eef": _json(eef),
            "object_positions_at_init": at_init,
            "object_positions": _object_positions(inner),
        }
        return result, arrays
    finally:
        env.close()


def main(argv: list[str]) -> int:
    if len(argv) != 3:
        print(__doc__.split("Usage: ")[-1], file=sys.stderr)
        return 2
    requests = json.loads(Path(argv[1]).read_text())
    out = Path(argv[2])
    out.mkdir(parents=True, exist_ok=True)
    benchmarks: dict[str, Any] = {}
    results = []
    # The wheel prints as it imports and builds (task orders, config): keep stdout for nothing, stderr for that.
    with contextlib.redirect_stdout(sys.stderr):
        for n, request in enumerate(requests):
            started = time.perf_counter()
            result, arrays = run_request(benchmarks, request)
            result["seconds"] = round(time.perf_counter() - started, 2)
            if arrays:
                np.savez(out / f"{n}.npz", **arrays)
            results.append(result)
    (out / "results.json").write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
