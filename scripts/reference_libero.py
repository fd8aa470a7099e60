#!/usr/bin/env python3
"""LIBERO episodes on the reference stack: the original LIBERO code (hf-libero 0.1.4), robosuite 1.4.1, mujoco 3.2.3.

It runs inside .venv-reference (built by scripts/reference_env.sh), never inside tlcbench's venv, and imports nothing
of tlcbench: what it records is what the field's LIBERO clients (openpi's ``examples/libero/main.py``, OpenVLA-OFT's)
would see. Each request builds the task's env as openpi's client does (``OffScreenRenderEnv(bddl_file_name=...,
camera_heights=..., camera_widths=...)``), seeds it (``env.seed``: LIBERO places fixtures from the global
``np.random`` at every reset), resets, sets the init state, steps the settle action, and optionally replays an action
sequence open loop. The results go to one ``.npz`` per request:

- ``init_state``: the state vector set; ``set_qpos``/``set_qvel``: the state right after ``set_init_state``;
- ``frame_<camera>``: the raw camera images (as robosuite returns them, upside down) after the settle steps;
- ``model_<field>``: compiled model arrays after the reset (``model_tex_data_sha256``: a digest of the texels,
  ``model_geom_names``: the geoms' names);
- ``qpos``, ``qvel``, ``success``: row 0 after settling, row t after replayed step t;
- ``versions``: a JSON string of the stack's versions.

A request is a JSON object (or a list of them, run in order in one process; consecutive requests of the same task and
cameras reuse its env, as openpi's client reuses one env per task):
``{"suite": "libero_object", "task_id": 0, "init_state": 0, "env_seed": 0, "camera_size": 224,
"cameras": ["agentview", "robot0_eye_in_hand"], "settle_steps": 10, "settle_action": [0, 0, 0, 0, 0, 0, -1],
"actions": [[...7 floats...], ...] | null, "actions_npz": ["file.npz", "key"] | null, "render_replay": true,
"out": "result.npz"}``. ``init_state`` is an index into the task's shipped init states or a state vector;
``cameras: []`` steps without camera observations (physics is the same, rendering is most of a step's time);
``render_replay: false`` renders the settled frames but not the replayed steps.

Usage: ``.venv-reference/bin/python scripts/reference_libero.py [REQUEST.json]`` (without a file: the request on
stdin). One JSON line per request on stdout says where its result went.
"""

from __future__ import annotations

import contextlib
import hashlib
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

import numpy as np

DEFAULT_CAMERAS = ("agentview", "robot0_eye_in_hand")
# openpi's LIBERO_DUMMY_ACTION: arm still, gripper open.
DEFAULT_SETTLE_ACTION = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0)
# Compiled model arrays worth comparing between stacks: geometry and inertia (mesh processing differs between MuJoCo
# versions), contact and joint parameters, actuators, cameras, lights, materials.
MODEL_FIELDS = (
    "geom_size", "geom_pos", "geom_quat", "geom_type", "geom_rbound", "geom_aabb", "geom_friction", "geom_solref",
    "geom_solimp", "geom_margin", "geom_rgba", "geom_matid", "geom_contype", "geom_conaffinity",
    "body_pos", "body_quat", "body_ipos", "body_iquat", "body_mass", "body_inertia",
    "jnt_range", "jnt_stiffness", "dof_damping", "dof_armature", "dof_frictionloss",
    "actuator_gainprm", "actuator_biasprm", "actuator_ctrlrange",
    "cam_pos", "cam_quat", "cam_fovy", "light_pos", "light_dir", "light_diffuse",
    "mat_rgba", "mat_texid", "tex_width", "tex_height", "mesh_vert", "opt.timestep", "opt.gravity", "opt.impratio",
)  # fmt: skip


def _quiet_robosuite() -> None:
    """Keep robosuite's import-time warnings (macro file) off the output; set the GL backend before its import."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    import logging
    import warnings

    warnings.filterwarnings("ignore", category=SyntaxWarning)
    warnings.filterwarnings("ignore", category=DeprecationWarning)
    logging.getLogger("robosuite_logs").addFilter(lambda record: "macro" not in record.getMessage())


def _read_init_file(path: str | os.PathLike[str], **_: Any) -> Any:
    """What ``torch.load`` returns for LIBERO's init files: each is torch's zip format around a plain pickle of a
    numpy array (no tensors), so the pickle inside is read directly."""
    with zipfile.ZipFile(path) as archive:
        name = next(n for n in archive.namelist() if n.endswith("/data.pkl"))
        return pickle.loads(archive.read(name))


def _provide_torch_load() -> None:
    """LIBERO's benchmark module imports torch only to ``torch.load`` the init files: without torch installed, a
    stand-in module whose ``load`` reads them as above (torch is a 2 GB dependency the simulation never uses)."""
    try:
        import torch  # noqa: F401
    except ImportError:
        sys.modules["torch"] = types.SimpleNamespace(load=_read_init_file)  # type: ignore[assignment]


def _configure_libero() -> Path:
    """Point LIBERO at the config folder inside the environment and check its assets are local (never download)."""
    config = Path(os.environ.setdefault("LIBERO_CONFIG_PATH", str(Path(sys.prefix) / "libero-config")))
    if not (config / "config.yaml").is_file():
        sys.exit(f"error: no LIBERO config in {config}: build the environment with scripts/reference_env.sh")
    import importlib.util

    spec = importlib.util.find_spec("libero.libero")
    if spec is None or spec.origin is None:
        sys.exit("error: hf-libero is not installed in this environment")
    assets = Path(spec.origin).parent / "assets"
    if not (assets / "scenes").is_dir():
        # hf-libero's get_assets_path() would download them from the Hugging Face Hub.
        sys.exit(f"error: no LIBERO assets at {assets}: build the environment with scripts/reference_env.sh")
    return config


class Reference:
    """The reference env of one task at a time, reused while consecutive requests name the same task and cameras."""

    def __init__(self) -> None:
        _quiet_robosuite()
        _configure_libero()
        _provide_torch_load()
        from libero.libero import benchmark, get_libero_path
        from libero.libero.envs import OffScreenRenderEnv

        self._benchmarks = benchmark.get_benchmark_dict()
        self._libero_path = get_libero_path
        self._env_class = OffScreenRenderEnv
        self._env: Any = None
        self._key: tuple[Any, ...] | None = None

    def _benchmark(self, suite: str) -> Any:
        with contextlib.redirect_stdout(io.StringIO()):  # it prints the task order
            return self._benchmarks[suite]()

    def _env_for(self, suite: str, task_id: int, size: int, cameras: tuple[str, ...]) -> Any:
        key = (suite, task_id, size, cameras)
        if self._key != key:
            self.close()
            task = self._benchmark(suite).get_task(task_id)
            bddl = os.path.join(self._libero_path("bddl_files"), task.problem_folder, task.bddl_file)
            # openpi's _get_libero_env: bddl file and camera size; everything else at LIBERO's defaults.
            kwargs: dict[str, Any] = {"bddl_file_name": bddl, "camera_heights": size, "camera_widths": size}
            if not cameras:
                kwargs["use_camera_obs"] = False
            elif cameras != DEFAULT_CAMERAS:
                kwargs["camera_names"] = list(cameras)
            self._env = self._env_class(**kwargs)
            self._key = key
        return self._env

    def run(self, request: dict[str, Any]) -> dict[str, Any]:
        suite, task_id = str(request["suite"]), int(request["task_id"])
        size = int(request.get("camera_size", 224))
        cameras = tuple(request.get("cameras", DEFAULT_CAMERAS))
        env = self._env_for(suite, task_id, size, cameras)
        init = request.get("init_state", 0)
        if isinstance(init, int):
            init_state = np.asarray(self._benchmark(suite).get_task_init_states(task_id)[init])
        else:
            init_state = np.asarray(init, dtype=np.float64)
        seed = request.get("env_seed")
        if seed is not None:
            env.seed(int(seed) % 2**32)  # LIBERO's seed(): np.random.seed, read by the fixture placement in reset
        env.reset()
        obs = env.set_init_state(init_state)
        sim = env.sim
        out: dict[str, Any] = {
            "init_state": init_state,
            "set_qpos": np.array(sim.data.qpos),
            "set_qvel": np.array(sim.data.qvel),
        }
        settle = np.asarray(request.get("settle_action", DEFAULT_SETTLE_ACTION), dtype=np.float64)
        for _ in range(int(request.get("settle_steps", 10))):
            obs, _, _, _ = env.step(settle)
        for camera in cameras:
            out[f"frame_{camera}"] = np.array(obs[f"{camera}_image"])
        out.update(model_arrays(sim.model._model))
        if not request.get("render_replay", True):
            # The frames were taken: stop the camera observables so replayed steps don't render (rendering is
            # most of a step's time and reads the simulation without changing it).
            for camera in cameras:
                env.env.modify_observable(f"{camera}_image", "enabled", False)
        qpos, qvel, success = [np.array(sim.data.qpos)], [np.array(sim.data.qvel)], [bool(env.check_success())]
        for action in _actions(request):
            env.step(action)
            qpos.append(np.array(sim.data.qpos))
            qvel.append(np.array(sim.data.qvel))
            success.append(bool(env.check_success()))
        out.update(qpos=np.stack(qpos), qvel=np.stack(qvel), success=np.array(success))
        out["versions"] = json.dumps(versions(), sort_keys=True)
        path = Path(request["out"])
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(path, **out)
        first = next((t for t, s in enumerate(success) if s), None)
        return {"out": str(path), "steps": len(success) - 1, "first_success": first}

    def close(self) -> None:
        if self._env is not None:
            self._env.close()
            self._env, self._key = None, None


def _actions(request: dict[str, Any]) -> np.ndarray:
    if request.get("actions_npz"):
        path, key = request["actions_npz"]
        with np.load(path) as data:
            return np.asarray(data[key], dtype=np.float64).reshape(-1, 7)
    return np.asarray(request.get("actions") or [], dtype=np.float64).reshape(-1, 7)


def model_arrays(model: Any) -> dict[str, np.ndarray | str]:
    """The compiled model's arrays listed in MODEL_FIELDS (those this MuJoCo has), under ``model_<field>``."""
    arrays: dict[str, np.ndarray | str] = {}
    for field in MODEL_FIELDS:
        owner, name = (model.opt, field[4:]) if field.startswith("opt.") else (model, field)
        if hasattr(owner, name):
            arrays[f"model_{field}"] = np.array(getattr(owner, name))
    arrays["model_tex_data_sha256"] = hashlib.sha256(np.ascontiguousarray(model.tex_data).tobytes()).hexdigest()
    arrays["model_names_sha256"] = hashlib.sha256(bytes(model.names)).hexdigest()
    # Geom names, to say which geoms one stack has and the other lacks.
    arrays["model_geom_names"] = np.array([model.geom(i).name for i in range(model.ngeom)])
    return arrays


def versions() -> dict[str, str]:
    import importlib.metadata
    import platform

    import mujoco
    import robosuite

    return {
        "python": platform.python_version(),
        "mujoco": mujoco.__version__,
        "robosuite": robosuite.__version__,
        "numpy": np.__version__,
        "hf-libero": importlib.metadata.version("hf-libero"),
    }


def main(argv: list[str]) -> int:
    text = Path(argv[1]).read_text() if len(argv) > 1 else sys.stdin.read()
    requests = json.loads(text)
    reference = Reference()
    try:
        for request in requests if isinstance(requests, list) else [requests]:
            start = time.monotonic()
            result = reference.run(request)
            print(json.dumps({**result, "seconds": round(time.monotonic() - start, 2)}), flush=True)
    finally:
        reference.close()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
