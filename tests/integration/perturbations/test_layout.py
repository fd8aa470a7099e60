"""object_shift: objects move by the drawn amount, into no other object, and the scene is at rest after settling."""

from __future__ import annotations

import mujoco
import numpy as np

from tlcbench.perturbations.layout import ObjectShift


def _positions(env) -> dict[str, np.ndarray]:
    m, d = env.model, env.data
    out = {}
    for obj, joint in env.movable_objects().items():
        adr = m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, joint)]
        out[obj] = d.qpos[adr : adr + 3].copy()
    return out


def _object_object_penetration(env) -> float:
    m, d = env.model, env.data
    objects = {
        int(m.body_rootid[m.jnt_bodyid[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j)]])
        for j in env.movable_objects().values()
    }
    deepest = 0.0
    for i in range(d.ncon):
        c = d.contact[i]
        r1, r2 = m.body_rootid[m.geom_bodyid[c.geom1]], m.body_rootid[m.geom_bodyid[c.geom2]]
        if r1 in objects and r2 in objects and r1 != r2:
            deepest = min(deepest, c.dist)
    return -deepest


def test_shifts_by_the_drawn_amount_without_collisions_and_settles(spatial_env) -> None:
    spatial_env.reset(seed=2, options={"init_state": 0})
    before = _positions(spatial_env)
    params = ObjectShift.draw(np.random.default_rng(0), level=4)
    low, high = params["shift_m"]
    _, info = ObjectShift(spatial_env, params).reset(seed=2, options={"init_state": 0})
    shifts = info["perturbation_measured"]["shifts_m"]
    after = _positions(spatial_env)
    moved = [obj for obj, s in shifts.items() if s > 0]
    assert len(moved) >= 3  # the free-standing objects of the scene
    for obj in moved:
        assert low <= shifts[obj] <= high
        # after settling, the horizontal displacement is the drawn one (objects rest, they don't slide away)
        assert abs(np.linalg.norm(after[obj][:2] - before[obj][:2]) - shifts[obj]) < 0.01
    assert _object_object_penetration(spatial_env) < 0.003
    free_dofs = np.concatenate(
        [
            np.arange(
                spatial_env.model.jnt_dofadr[mujoco.mj_name2id(spatial_env.model, mujoco.mjtObj.mjOBJ_JOINT, j)],
                spatial_env.model.jnt_dofadr[mujoco.mj_name2id(spatial_env.model, mujoco.mjtObj.mjOBJ_JOINT, j)] + 3,
            )
            for j in spatial_env.movable_objects().values()
        ]
    )
    assert np.abs(spatial_env.data.qvel[free_dofs]).max() < 0.05  # at rest after the settle steps


def test_params_are_seeded_and_reproduce_the_scene(spatial_env) -> None:
    params = ObjectShift.draw(np.random.default_rng(9), level=2)
    assert params == ObjectShift.draw(np.random.default_rng(9), level=2)
    assert params != ObjectShift.draw(np.random.default_rng(10), level=2)
    ObjectShift(spatial_env, params).reset(seed=3, options={"init_state": 2})
    first = spatial_env.sim.get_state().flatten()
    ObjectShift(spatial_env, dict(params)).reset(seed=3, options={"init_state": 2})
    np.testing.assert_array_equal(first, spatial_env.sim.get_state().flatten())
