"""The low-poly Panda: same kinematics as the stock robot, far fewer triangles."""
import numpy as np
import pybullet as p

import sim_env


def _grasp_pose(lowpoly: bool, q):
    c = p.connect(p.DIRECT)
    try:
        robot = sim_env.load_panda(c, lowpoly=lowpoly)
        for j, v in zip(sim_env.PANDA_ARM_JOINTS, q):
            p.resetJointState(robot, j, v, physicsClientId=c)
        state = p.getLinkState(robot, sim_env.PANDA_GRASP_LINK, computeForwardKinematics=True, physicsClientId=c)
        names = [p.getJointInfo(robot, j, physicsClientId=c)[12].decode() for j in range(p.getNumJoints(robot, physicsClientId=c))]
        return np.array(state[4]), names
    finally:
        p.disconnect(c)


def test_lowpoly_panda_matches_stock_kinematics():
    q = [0.1, -0.4, 0.2, -2.0, 0.1, 1.7, 0.6]
    pos_low, names_low = _grasp_pose(True, q)
    pos_stock, names_stock = _grasp_pose(False, q)
    assert names_low == names_stock
    assert names_low[sim_env.PANDA_GRASP_LINK] == "panda_grasptarget"
    assert [names_low[j] for j in sim_env.PANDA_FINGER_JOINTS] == ["panda_leftfinger", "panda_rightfinger"]
    np.testing.assert_allclose(pos_low, pos_stock, atol=1e-9)


def test_lowpoly_urdf_has_no_visual_meshes():
    text = open(sim_env.lowpoly_panda_urdf()).read()
    assert "meshes/visual/" not in text and "package://" not in text
