"""robot_init: the arm starts off its default pose by the drawn amount, collision-free, and holds it."""

from __future__ import annotations

import mujoco
import numpy as np

from tlcbench.perturbations.robot import RobotInit


def _robot_touches_something(env) -> bool:
    m, d = env.model, env.data
    robot_roots = {
        int(m.body_rootid[m.jnt_bodyid[j]]) for j in range(m.njnt) if m.jnt_qposadr[j] in env.robot_joint_qpos_indexes()
    }
    for i in range(d.ncon):
        r1 = m.body_rootid[m.geom_bodyid[d.contact[i].geom1]]
        r2 = m.body_rootid[m.geom_bodyid[d.contact[i].geom2]]
        if (r1 in robot_roots) != (r2 in robot_roots):
            return True
    return False


def test_offset_holds_after_settling(spatial_env) -> None:
    spatial_env.reset(seed=0, options={"init_state": 0})
    default = spatial_env.data.qpos[spatial_env.robot_joint_qpos_indexes()].copy()
    params = RobotInit.draw(np.random.default_rng(3), level=3)
    env = RobotInit(spatial_env, params)
    _, info = env.reset(seed=0, options={"init_state": 0})
    measured = info["perturbation_measured"]
    q = spatial_env.data.qpos[spatial_env.robot_joint_qpos_indexes()]
    magnitude = params["magnitude_rad"]
    assert magnitude == 0.265  # level 3: halfway between level 1's 0.03 and level 5's 0.5 rad
    assert measured["applied"]
    assert abs(np.linalg.norm(np.array(measured["joint_target"]) - default) - magnitude) < 0.01
    assert measured["joint_drift_rad"] < 0.02  # LIBERO-plus's version drifts back 0.1-0.4 rad
    assert abs(np.linalg.norm(q - default) - magnitude) < 0.03
    assert measured["eef_offset_after_settle_m"] > 0.02
    assert not _robot_touches_something(spatial_env)
    mujoco.mj_forward(spatial_env.model, spatial_env.data)


def test_same_params_same_start_and_seeds_differ(spatial_env) -> None:
    params = RobotInit.draw(np.random.default_rng(4), level=2)
    assert params == RobotInit.draw(np.random.default_rng(4), level=2)
    assert params != RobotInit.draw(np.random.default_rng(5), level=2)
    RobotInit(spatial_env, params).reset(seed=1, options={"init_state": 1})
    first = spatial_env.sim.get_state().flatten()
    RobotInit(spatial_env, dict(params)).reset(seed=1, options={"init_state": 1})
    np.testing.assert_array_equal(first, spatial_env.sim.get_state().flatten())
