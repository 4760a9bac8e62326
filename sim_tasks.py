"""The seven contact-rich tasks in pybullet (the paper ran Isaac Sim; see README).

This file grows into: scene builders, scripted experts, success predicates,
cameras, the HDF5 demo recorder and the episode manifest. It starts with the
robot, because every other piece stands on it.
"""
from __future__ import annotations

import hashlib
import os
import re
import tempfile

import pybullet as p
import pybullet_data

PANDA_ARM_JOINTS = tuple(range(7))   # revolute joints 0-6
PANDA_FINGER_JOINTS = (9, 10)        # prismatic, 0-0.04 m each, 20 N
PANDA_GRASP_LINK = 11                # panda_grasptarget: hand + 0.105 m, the IK end effector
PANDA_FINGER_FRICTION = 1.5          # with friction anchors: ~2 mm slip holding a 0.2 kg cylinder


def lowpoly_panda_urdf() -> str:
    """Path of a Panda URDF whose visuals are its collision meshes.

    Rendering cost is set by triangle count: the stock visual meshes (~100k
    triangles) cap TinyRenderer near 50 frames/s, the collision meshes give
    ~400 frames/s at 64x64. The file is derived at run time from the installed
    pybullet_data (never committed) and cached in the temp folder.
    """
    src_dir = os.path.join(pybullet_data.getDataPath(), "franka_panda")
    with open(os.path.join(src_dir, "panda.urdf")) as f:
        text = f.read()
    text = text.replace("meshes/visual/", "meshes/collision/")
    text = re.sub(r"package://meshes/", os.path.join(src_dir, "meshes") + "/", text)
    digest = hashlib.sha1(text.encode()).hexdigest()[:12]
    out = os.path.join(tempfile.gettempdir(), f"ovtf_panda_lowpoly_{digest}.urdf")
    if not os.path.exists(out):
        tmp = out + f".{os.getpid()}.tmp"
        with open(tmp, "w") as f:
            f.write(text)
        os.replace(tmp, out)
    return out


def load_panda(client: int, base_pos=(0.0, 0.0, 0.0), lowpoly: bool = True) -> int:
    """Load the Franka Panda, fixed base, fingers coupled by a gear constraint.

    URDF <mimic> is ignored by pybullet, so the two fingers are tied with a
    JOINT_GEAR constraint of ratio -1; finger friction is raised with friction
    anchors so grasps hold (SPEC section 4).
    """
    urdf = lowpoly_panda_urdf() if lowpoly else os.path.join(pybullet_data.getDataPath(), "franka_panda/panda.urdf")
    robot = p.loadURDF(urdf, base_pos, useFixedBase=True, flags=p.URDF_USE_SELF_COLLISION_EXCLUDE_PARENT,
                       physicsClientId=client)
    gear = p.createConstraint(robot, PANDA_FINGER_JOINTS[0], robot, PANDA_FINGER_JOINTS[1], p.JOINT_GEAR,
                              [1, 0, 0], [0, 0, 0], [0, 0, 0], physicsClientId=client)
    p.changeConstraint(gear, gearRatio=-1, erp=0.1, maxForce=50, physicsClientId=client)
    for link in PANDA_FINGER_JOINTS:
        p.changeDynamics(robot, link, lateralFriction=PANDA_FINGER_FRICTION, frictionAnchor=True,
                         physicsClientId=client)
    return robot
