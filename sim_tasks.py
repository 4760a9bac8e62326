"""The seven contact-rich tasks in pybullet (the paper ran Isaac Sim; see README).

One file holds the robot, the task framework (SimConfig, Env with exact IK, the
Task registry), scene building blocks (boxes, cylinders, box-union holes),
reusable expert primitives (Cartesian moves, force-limited grasps, servoing a
held object's tip), the seven task scenes with their success predicates and
scripted experts (put_shelf, pull_out_key, lift_bottle, insert_hdmi,
insert_hole, insert_tube, lift_can: the paper's order), and the HDF5 demo
recorder with replay verification.

Rates: physics 240 Hz, policy 10 Hz (24 physics steps per policy
call), one stored demo frame every 2 policy calls, so frame t is the
observation of policy call 2t and Eq. 2 (tau_ref = floor(p / 2)) aligns exactly.
An action is 7 arm joint position targets (rad) + the gripper opening width (m).
"""
from __future__ import annotations

import argparse
import dataclasses
import fcntl
import hashlib
import json
import math
import multiprocessing as mp
import os
import re
import sys
import tempfile
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Iterator

import numpy as np
import pybullet as p
import pybullet_data
from PIL import Image
from tqdm import tqdm

import storage
import tactile

PANDA_ARM_JOINTS = tuple(range(7))   # revolute joints 0-6
PANDA_FINGER_JOINTS = (9, 10)        # prismatic, 0-0.04 m each, 20 N
PANDA_GRASP_LINK = 11                # panda_grasptarget: hand + 0.105 m, the IK end effector
PANDA_HAND_LINK = 8
PANDA_FINGER_FRICTION = 1.5          # with friction anchors: ~2 mm slip holding a 0.2 kg cylinder
PANDA_ARM_FORCES = (87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0)
PANDA_FINGER_FORCE = 20.0
PANDA_MAX_WIDTH = 0.08               # gripper opening width = sum of both finger joints
PANDA_HOME = (0.0, -0.5, 0.0, -2.3, 0.0, 1.8, math.pi / 4)   # hand down, grasp target ~(0.36, 0, 0.40)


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
    return cached_text_file(text, "ovtf_panda_lowpoly", ".urdf")


def cached_text_file(text: str, stem: str, suffix: str) -> str:
    """Write generated text (URDFs built at run time) once per content hash, atomically."""
    digest = hashlib.sha1(text.encode()).hexdigest()[:12]
    out = os.path.join(tempfile.gettempdir(), f"{stem}_{digest}{suffix}")
    if not os.path.exists(out):
        storage.atomic_write_bytes(out, text.encode())
    return out


def load_panda(client: int, base_pos=(0.0, 0.0, 0.0), lowpoly: bool = True) -> int:
    """Load the Franka Panda, fixed base, fingers coupled by a gear constraint.

    URDF <mimic> is ignored by pybullet, so the two fingers are tied with a
    JOINT_GEAR constraint of ratio -1; finger friction is raised with friction
    anchors so grasps hold.
    """
    urdf = lowpoly_panda_urdf() if lowpoly else os.path.join(pybullet_data.getDataPath(), "franka_panda/panda.urdf")
    robot = p.loadURDF(urdf, base_pos, useFixedBase=True, flags=p.URDF_USE_SELF_COLLISION_EXCLUDE_PARENT,
                       physicsClientId=client)
    gear = p.createConstraint(robot, PANDA_FINGER_JOINTS[0], robot, PANDA_FINGER_JOINTS[1], p.JOINT_GEAR,
                              [1, 0, 0], [0, 0, 0], [0, 0, 0], physicsClientId=client)
    p.changeConstraint(gear, gearRatio=-1, erp=0.1, maxForce=50, physicsClientId=client)
    for link in PANDA_FINGER_JOINTS:
        # contactProcessingThreshold 0: only penetrating contact points push. pybullet otherwise also
        # solves points still open (positive distance): on the HDMI plug's flat housing they carried a
        # finger's whole 20 N across a 0.03-0.09 mm gap, which the tactile depth camera rightly read as
        # no contact (the right image stayed blank in 33 of 109 held calls)
        p.changeDynamics(robot, link, lateralFriction=PANDA_FINGER_FRICTION, frictionAnchor=True,
                         contactProcessingThreshold=0.0, physicsClientId=client)
    return robot


def panda_rig(client: int, opening: float = 0.06) -> int:
    """tactile.py's rig (`tactile.Rig`): the low-poly Panda in tactile.RIG_ARM_POSE, joints held by their
    motors, fingers at `opening` (m, both together)."""
    robot = load_panda(client, lowpoly=True)
    for j, q in zip(PANDA_ARM_JOINTS, tactile.RIG_ARM_POSE):
        p.resetJointState(robot, j, q, physicsClientId=client)
        p.setJointMotorControl2(robot, j, p.POSITION_CONTROL, q, force=87, physicsClientId=client)
    for j in PANDA_FINGER_JOINTS:
        p.resetJointState(robot, j, opening / 2, physicsClientId=client)
        p.setJointMotorControl2(robot, j, p.POSITION_CONTROL, opening / 2, force=20, physicsClientId=client)
    return robot


# ----------------------------------------------------------------------------- config

@dataclass(frozen=True)
class SimConfig:
    """Everything that fixes what a demo or a rollout looks like.

    Demos, training and evaluation must read one SimConfig (it is stored in
    every HDF5 file and manifest); image sizes are deviations from the paper's
    setup (UniVTAC renders larger frames) chosen for CPU speed.
    """
    physics_hz: int = 240                 # pybullet's default step
    control_hz: int = 10                  # policy calls per second (24 physics steps each)
    frame_every: int = 2                  # one stored demo frame every 2 policy calls (Eq. 2)
    image_size: tuple[int, int] = (64, 64)     # (H, W) of cam_high / cam_wrist
    tactile: Any = None                   # tactile.TactileConfig, its (H, W) size, or None = TactileConfig()
    lowpoly: bool = True                  # collision meshes as visuals: ~8x faster rendering, same kinematics
    arm_position_gain: float = 0.3        # pybullet POSITION_CONTROL gain of the arm joints
    settle_calls: int = 2                 # policy calls of physics (holding the home pose) inside reset

    def __post_init__(self) -> None:
        sizes = {"image_size": self.image_size, "tactile size": self.tactile_config().size}
        for name, size in sizes.items():
            if len(size) != 2 or min(size) < 1:
                raise ValueError(f"SimConfig {name} {tuple(size)}: need two positive integers (H W), e.g. 64 64")

    @property
    def steps_per_call(self) -> int:
        if self.physics_hz % self.control_hz:
            raise ValueError(f"SimConfig: physics_hz={self.physics_hz} is not a multiple of control_hz={self.control_hz}")
        return self.physics_hz // self.control_hz

    def tactile_config(self):
        if self.tactile is None:
            return tactile.TactileConfig()
        if isinstance(self.tactile, tactile.TactileConfig):
            return self.tactile
        return tactile.TactileConfig(size=tuple(self.tactile))

    def to_dict(self) -> dict:
        """JSON-ready, with the tactile config resolved (stored in every HDF5 file and manifest)."""
        d = dataclasses.asdict(self)
        d["image_size"] = list(self.image_size)
        d["tactile"] = json.loads(json.dumps(dataclasses.asdict(self.tactile_config())))
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "SimConfig":
        d = dict(d)
        d["image_size"] = tuple(d["image_size"])
        t = d.get("tactile")
        if isinstance(t, dict):
            d["tactile"] = tactile.TactileConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in t.items()})
        elif isinstance(t, list):
            d["tactile"] = tuple(t)
        return cls(**d)


# (camera (H, W), tactile (H, W)) of each of train.py's presets, defined here so the recorder's --preset and the
# presets read one table. paper: UniVTAC renders 320x240 RGB, tactile fed at 256x256; cpu and smoke: CPU cost.
PRESET_SIZES: dict[str, tuple[tuple[int, int], tuple[int, int]]] = {
    "paper": ((240, 320), (256, 256)),
    "cpu": ((64, 64), (32, 32)),
    "smoke": ((32, 32), (32, 32)),
}


# ----------------------------------------------------------------------------- task registry

TASKS: dict[str, "Task"] = {}      # the paper's seven, in Table 1's row order: every "all" and every average
CONTROLS: dict[str, "Task"] = {}   # not in the paper: positive controls, trained and evaluated like a task, never
                                   # part of "all" or of the seven-task averages (their own row and table)


def register(cls):
    """Class decorator: instantiate a Task subclass and file it under its name."""
    TASKS[cls.name] = cls()
    return cls


def register_control(cls):
    """Class decorator: a positive control, filed apart from the seven tasks."""
    CONTROLS[cls.name] = cls()
    return cls


class Task:
    """One task: scene, seeded randomisation, predicate, horizon, cameras, expert.

    Subclasses set the class attributes (name, head_camera, ...) and implement build / predicate / expert.
    build() may only draw random numbers from the rng it is given (seeded by
    the episode), so the same seed always rebuilds the same scene; it returns
    a dict of whatever the predicate and the expert need (body ids, targets).
    """
    name: str = ""
    cameras: tuple[str, ...] = ("cam_high",)
    # cam_high, fixed (up = +z): above and behind the robot's left shoulder, ~40 deg down, fitted per task so
    # every randomised start and goal and the gripper's path stay in frame at the largest scale (6-7 mm/px
    # at 64x64); version 1 shared one camera from beyond the workspace, behind Lift Bottle's wall
    head_camera: dict                     # eye, target, fov: every task sets its own
    horizon: int = 150                    # policy calls (10 Hz): every task uses 150, 1.5-2x its expert's mean
    dwell_s: float = 1.0                  # the predicate must hold this long (consecutive calls) to count
    predicate_version: str = "2"
    predicate_text: str = ""              # one line for --list and the README table
    grasp_offset: tuple[float, float] = (0.0, 0.0)   # expert's grasp error (hand x, finger axis), m; tests perturb it

    def build(self, env: "Env", rng: np.random.Generator) -> dict:
        raise NotImplementedError

    def dwell_calls(self, control_hz: int) -> int:
        """Consecutive calls the predicate must hold: dwell_s at the control rate (10 at 10 Hz).

        A success is a state that persists, not one instant of a passing motion.
        """
        return max(1, round(self.dwell_s * control_hz))

    def predicate(self, env: "Env") -> bool:
        """The success condition at this instant; an episode succeeds once it has held dwell_calls calls."""
        raise NotImplementedError

    def track(self, env: "Env") -> None:
        """Update the episode's memory once per policy call (e.g. was the bottle ever lifted); default none."""

    def expert(self, env: "Env") -> Iterator[np.ndarray]:
        """Yield one (8,) action per policy call; may read simulator state."""
        raise NotImplementedError

    def on_physics_step(self, env: "Env") -> None:
        """Task mechanics applied after every physics step (e.g. a lock), so no state outside them is ever seen."""

    def outcome(self, env: "Env") -> dict | None:
        """What a rollout's record notes beyond success (a positive control: the goal and where the object
        went); None for the seven tasks, whose records carry nothing more."""
        return None


def get_task(name: str) -> Task:
    if name in TASKS:
        return TASKS[name]
    if name in CONTROLS:
        return CONTROLS[name]
    raise ValueError(f"unknown task {name!r}; valid tasks: {', '.join(TASKS)}; controls: {', '.join(CONTROLS)}")


def make_env(task: str, sim: SimConfig | None = None) -> "Env":
    return Env(get_task(task), sim or SimConfig())


# ----------------------------------------------------------------------------- environment

TABLE_TOP_Z = 0.0        # the table's top surface; the robot base stands on it
FLOOR_Z = -0.75          # a floor under the table: a knocked-off object comes to rest instead of falling for ever
WRIST_CAMERA = dict(offset=(0.06, 0.0, 0.0), look=0.20, fov=70.0)   # in the hand frame, looking along hand z


class Env:
    """A pybullet episode: reset(seed) -> obs, step(action, render) -> obs, success().

    The same code path serves demo recording and policy rollouts, so a policy
    sees at evaluation exactly what it was trained on. Reset rebuilds the
    world (resetSimulation), which makes the same seed and actions bitwise
    reproducible (saveState/restoreState with active contacts is not).
    A second physics-free client holds a copy of the robot for IK, so the
    expert's kinematics never touch the simulated state.
    """

    def __init__(self, task: Task, sim: SimConfig):
        self.task, self.sim = task, sim
        self.cameras: tuple[str, ...] = tuple(task.cameras)
        self.horizon: int = task.horizon
        self.client = p.connect(p.DIRECT)
        self.ik_client = p.connect(p.DIRECT)
        self.ik_robot = load_panda(self.ik_client, lowpoly=True)
        self.tactile_sensors: tuple = ()
        self.robot = -1
        self.scene: dict = {}
        self.calls = 0
        self.streak = 0                   # consecutive calls (up to now) at which the task's predicate held
        self.last_action = np.zeros(8, np.float32)
        self.seed: int | None = None
        self.goal: int | None = None      # a positive control's forced goal (None: drawn from the seed)
        self.num_world_bodies = 0

    # -- lifecycle
    def reset(self, seed: int, render: bool = True, goal: int | None = None) -> dict:
        """The world of `seed`; `goal` forces a positive control's goal (its scene stays the seed's)."""
        goals = getattr(self.task, "n_compartments", 0)      # a positive control's; the seven tasks have none
        if goal is not None and not 0 <= goal < goals:
            raise ValueError(f"goal={goal}: task {self.task.name!r} has no such goal to force (a positive "
                             f"control's goals are 0..{goals - 1})")
        c = self.client
        p.resetSimulation(physicsClientId=c)
        p.setPhysicsEngineParameter(fixedTimeStep=1.0 / self.sim.physics_hz, physicsClientId=c)
        p.setGravity(0, 0, -9.81, physicsClientId=c)
        self.table = add_box(self, (0.5, 0.0, TABLE_TOP_Z - 0.02), (0.7, 0.6, 0.02), (0.82, 0.72, 0.58, 1), mass=0)
        self.floor = add_box(self, (0.5, 0.0, FLOOR_Z - 0.01), (3.0, 3.0, 0.01), (0.35, 0.35, 0.38, 1), mass=0)
        self.robot = load_panda(c, lowpoly=self.sim.lowpoly)
        for j, q in zip(PANDA_ARM_JOINTS, PANDA_HOME):
            p.resetJointState(self.robot, j, q, physicsClientId=c)
        for j in PANDA_FINGER_JOINTS:
            p.resetJointState(self.robot, j, PANDA_MAX_WIDTH / 2, physicsClientId=c)
        self.seed, self.goal = int(seed), goal
        self.scene = self.task.build(self, np.random.default_rng(self.seed))
        self.num_world_bodies = p.getNumBodies(physicsClientId=c)
        self.tactile_sensors = ()
        self.calls = self.streak = 0
        self.last_action = np.array(list(PANDA_HOME) + [PANDA_MAX_WIDTH], np.float32)
        for _ in range(self.sim.settle_calls):
            self._apply(self.last_action)
        return self.observe(render)

    def close(self) -> None:
        for c in (self.client, self.ik_client):
            if p.isConnected(c):
                p.disconnect(c)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -- acting
    def step(self, action, render: bool = True) -> dict:
        """One policy call: hold the 8-D target for steps_per_call physics steps."""
        a = np.asarray(action, dtype=np.float32).reshape(-1)
        if a.shape != (8,) or not np.all(np.isfinite(a)):
            raise ValueError(f"action must be 8 finite numbers (7 joint targets + gripper width), got {np.asarray(action).shape}")
        self.last_action = a
        self._apply(a)
        self.calls += 1
        self.task.track(self)
        self.streak = self.streak + 1 if self.predicate() else 0
        return self.observe(render)

    def _apply(self, a: np.ndarray) -> None:
        c, r = self.client, self.robot
        p.setJointMotorControlArray(r, PANDA_ARM_JOINTS, p.POSITION_CONTROL, targetPositions=a[:7].tolist(),
                                    forces=PANDA_ARM_FORCES, positionGains=[self.sim.arm_position_gain] * 7,
                                    physicsClientId=c)
        half = float(np.clip(a[7], 0.0, PANDA_MAX_WIDTH)) / 2
        p.setJointMotorControlArray(r, PANDA_FINGER_JOINTS, p.POSITION_CONTROL, targetPositions=[half, half],
                                    forces=[PANDA_FINGER_FORCE] * 2, physicsClientId=c)
        for _ in range(self.sim.steps_per_call):
            p.stepSimulation(physicsClientId=c)
            self.task.on_physics_step(self)

    @property
    def done(self) -> bool:
        """Early stop: success, or the horizon is used up."""
        return self.calls >= self.horizon or self.success()

    def predicate(self) -> bool:
        """The task's success condition now (one instant)."""
        return bool(self.task.predicate(self))

    @property
    def dwell_calls(self) -> int:
        """Consecutive calls the predicate must hold in this episode (Task.dwell_calls at the control rate)."""
        return self.task.dwell_calls(self.sim.control_hz)

    def success(self) -> bool:
        """Success: the predicate has held for dwell_calls consecutive calls (recorder and evaluation alike)."""
        return self.streak >= self.dwell_calls

    # -- observing
    def qpos(self) -> np.ndarray:
        states = p.getJointStates(self.robot, PANDA_ARM_JOINTS + PANDA_FINGER_JOINTS, physicsClientId=self.client)
        q = [s[0] for s in states]
        return np.array(q[:7] + [q[7] + q[8]], np.float32)   # (8,): 7 joints + opening width

    def observe(self, render: bool = True) -> dict:
        obs = {"qpos": self.qpos(), "images": {}}
        if render:
            for name in self.cameras:
                obs["images"][name] = self.render_camera(name)
            left, right = self._tactile()
            obs["images"]["tac_left"] = left.render()
            obs["images"]["tac_right"] = right.render()
        return obs

    def track_tactile(self) -> None:
        """Advance the tactile sensors' contact-onset state without making images.

        The markers' shear is measured from the call where contact began, so the
        recorder calls this at the calls it does not store: the sensors then see
        every call, as in a rollout, and a stored frame equals what a rollout
        replaying the same actions renders at that call.
        """
        for sensor in self._tactile():
            sensor.sense()

    def _tactile(self):
        if not self.tactile_sensors:
            self.tactile_sensors = tactile.attach_panda(self.client, self.robot, self.sim.tactile_config())
            for s in self.tactile_sensors:
                s.reset()
        return self.tactile_sensors

    def render_camera(self, name: str) -> np.ndarray:
        """(H, W, 3) uint8 from TinyRenderer; cam_high is fixed, cam_wrist rides on the hand."""
        h, w = self.sim.image_size
        if name == "cam_high":
            cam = self.task.head_camera
            view = p.computeViewMatrix(cam["eye"], cam["target"], (0, 0, 1))
            fov = cam["fov"]
        elif name == "cam_wrist":
            pos, orn = self.link_pose(PANDA_HAND_LINK)
            rot = frame_axes(orn)
            eye = np.array(pos) + rot @ np.array(WRIST_CAMERA["offset"])
            view = p.computeViewMatrix(eye, eye + rot[:, 2] * WRIST_CAMERA["look"], rot[:, 0])
            fov = WRIST_CAMERA["fov"]
        else:
            raise ValueError(f"unknown camera {name!r}; valid: cam_high, cam_wrist")
        proj = p.computeProjectionMatrixFOV(fov, w / h, 0.02, 3.0)
        img = p.getCameraImage(w, h, view, proj, renderer=p.ER_TINY_RENDERER, flags=p.ER_NO_SEGMENTATION_MASK,
                               physicsClientId=self.client)[2]
        return np.asarray(img, np.uint8).reshape(h, w, 4)[:, :, :3].copy()

    # -- state the predicates and experts read
    def link_pose(self, link: int = PANDA_GRASP_LINK):
        s = p.getLinkState(self.robot, link, computeForwardKinematics=True, physicsClientId=self.client)
        return np.array(s[4]), np.array(s[5])

    def body_pose(self, body: int):
        pos, orn = p.getBasePositionAndOrientation(body, physicsClientId=self.client)
        return np.array(pos), np.array(orn)

    def body_speed(self, body: int) -> float:
        return float(np.linalg.norm(p.getBaseVelocity(body, physicsClientId=self.client)[0]))

    def finger_contacts(self, body: int, link: int | None = None) -> set[int]:
        """Finger links (9 left, 10 right) touching `body` (optionally its link)."""
        kw = {} if link is None else {"linkIndexB": link}
        pts = p.getContactPoints(self.robot, body, physicsClientId=self.client, **kw)
        return {pt[3] for pt in pts if pt[3] in PANDA_FINGER_JOINTS}

    def touching(self, a: int, b: int) -> bool:
        return len(p.getContactPoints(a, b, physicsClientId=self.client)) > 0

    def released(self, body: int) -> bool:
        """No robot link touches `body` (fingers, hand or arm): it stands by itself."""
        return not self.touching(self.robot, body)

    def state_vector(self) -> np.ndarray:
        """Every body's base pose and velocity plus all joint states: equal vectors mean equal worlds."""
        c, out = self.client, []
        for i in range(self.num_world_bodies):
            b = p.getBodyUniqueId(i, physicsClientId=c)
            pos, orn = p.getBasePositionAndOrientation(b, physicsClientId=c)
            lin, ang = p.getBaseVelocity(b, physicsClientId=c)
            out += [*pos, *orn, *lin, *ang]
            for j in range(p.getNumJoints(b, physicsClientId=c)):
                out += list(p.getJointState(b, j, physicsClientId=c)[:2])
        return np.array(out, np.float64)

    # -- kinematics on the shadow robot
    def ik(self, pos, orn, seed_q=None) -> np.ndarray:
        """Joint targets (7,) that put the grasp target at pos/orn (quaternion), within IK_TOL.

        pybullet's solver alone is not exact: it stops at its 0.1 mm residual
        threshold, and with the hand tilted (the pitched slot, the can turned
        upright) its null-space solve leaves 1-5 mm that further plain solves
        shrink by only ~40% each, more than a 2 mm clearance allows. So one
        null-space solve (lists of length 9: pybullet silently ignores length-7
        lists) picks the arm posture, pulled toward home, and damped
        least-squares steps on the grasp-target Jacobian refine it to IK_TOL
        (1e-5 m and rad, usually 1-3 steps), clamped to the joint limits; an
        unreachable target returns the last iterate. Runs on the IK client,
        never on the simulated robot.
        """
        c, r = self.ik_client, self.ik_robot
        q = list(self.last_action[:7] if seed_q is None else seed_q)
        self._set_ik_joints(q)
        q = p.calculateInverseKinematics(r, PANDA_GRASP_LINK, pos, orn, lowerLimits=IK_LOWER, upperLimits=IK_UPPER,
                                         jointRanges=IK_RANGES, restPoses=IK_REST, maxNumIterations=100,
                                         physicsClientId=c)[:7]
        q = np.clip(np.array(q), IK_LOWER[:7], IK_UPPER[:7])
        for _ in range(IK_MAX_STEPS):
            cur_p, cur_o = self.fk(q)
            err = np.concatenate([np.asarray(pos) - cur_p, rotation_error(cur_o, orn)])   # (6,) world frame
            if np.abs(err).max() < IK_TOL:
                break
            lin, ang = p.calculateJacobian(r, PANDA_GRASP_LINK, [0.0, 0.0, 0.0], list(q) + [0.0, 0.0], [0.0] * 9,
                                           [0.0] * 9, physicsClientId=c)
            J = np.vstack([np.asarray(lin)[:, :7], np.asarray(ang)[:, :7]])   # (6, 7)
            dq = J.T @ np.linalg.solve(J @ J.T + IK_DAMPING ** 2 * np.eye(6), err)
            q = np.clip(q + dq, IK_LOWER[:7], IK_UPPER[:7])
        return q

    def fk(self, q) -> tuple[np.ndarray, np.ndarray]:
        """Grasp-target pose of joint vector q (7,), computed on the IK client."""
        self._set_ik_joints(q)
        s = p.getLinkState(self.ik_robot, PANDA_GRASP_LINK, computeForwardKinematics=True, physicsClientId=self.ik_client)
        return np.array(s[4]), np.array(s[5])

    def _set_ik_joints(self, q) -> None:
        for j, v in zip(PANDA_ARM_JOINTS, q):
            p.resetJointState(self.ik_robot, j, float(v), physicsClientId=self.ik_client)


IK_LOWER = [-2.9671, -1.8326, -2.9671, -3.1416, -2.9671, -0.0873, -2.9671, 0.0, 0.0]
IK_UPPER = [2.9671, 1.8326, 2.9671, 0.0, 2.9671, 3.8223, 2.9671, 0.04, 0.04]
IK_RANGES = [u - l for u, l in zip(IK_UPPER, IK_LOWER)]
IK_REST = list(PANDA_HOME) + [0.02, 0.02]
IK_TOL = 1e-5           # m and rad: 0.01 mm, well under the 0.8 mm HDMI clearance
IK_DAMPING = 1e-3       # damped least squares: keeps steps bounded near singular postures
IK_MAX_STEPS = 20


# ----------------------------------------------------------------------------- scene building blocks

Boxes = list[tuple[tuple[float, float, float], tuple[float, float, float]]]   # (centre, half extents) per box


def add_box(env: Env, pos, half, rgba, mass: float = 0.0, orn=(0, 0, 0, 1), friction: float = 0.8) -> int:
    c = env.client
    col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=c)
    vis = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=rgba, physicsClientId=c)
    body = p.createMultiBody(mass, col, vis, pos, orn, physicsClientId=c)
    p.changeDynamics(body, -1, lateralFriction=friction, physicsClientId=c)
    return body


def add_cylinder(env: Env, pos, radius: float, height: float, rgba, mass: float, orn=(0, 0, 0, 1),
                 friction: float = 0.8, spinning_friction: float = 0.0, rolling_friction: float = 0.0) -> int:
    c = env.client
    col = p.createCollisionShape(p.GEOM_CYLINDER, radius=radius, height=height, physicsClientId=c)
    # finely tessellated visual: pybullet's ~16-sided cylinder would print facets into the tactile gel
    vis = tactile.smooth_visual(c, "cylinder", radius, height, rgba)
    body = p.createMultiBody(mass, col, vis, pos, orn, physicsClientId=c)
    p.changeDynamics(body, -1, lateralFriction=friction, spinningFriction=spinning_friction,
                     rollingFriction=rolling_friction, physicsClientId=c)
    return body


def add_compound(env: Env, boxes: Boxes, pos, orn, rgba, mass: float = 0.0, friction: float = 0.8) -> int:
    """One rigid body made of boxes (centres in the body frame); static when mass is 0.

    Holes, slots and the plug are unions of boxes: exact clearances, and a
    static 4-box hole takes pegs down to 0.2 mm clearance.
    """
    c, n = env.client, len(boxes)
    centres, halfs = [list(b[0]) for b in boxes], [list(b[1]) for b in boxes]
    col = p.createCollisionShapeArray([p.GEOM_BOX] * n, halfExtents=halfs, collisionFramePositions=centres,
                                      physicsClientId=c)
    vis = p.createVisualShapeArray([p.GEOM_BOX] * n, halfExtents=halfs, visualFramePositions=centres,
                                   rgbaColors=[list(rgba)] * n, physicsClientId=c)
    body = p.createMultiBody(mass, col, vis, list(pos), list(orn), physicsClientId=c)
    p.changeDynamics(body, -1, lateralFriction=friction, physicsClientId=c)
    return body


def hole_walls(side_x: float, side_y: float, depth: float, wall: float, floor: float) -> Boxes:
    """Four walls (and a floor if > 0) around a side_x x side_y opening; mouth at z = 0, opening along +z."""
    ox, oy = side_x / 2 + wall, side_y / 2 + wall            # outer half sizes
    boxes = [((sx * (side_x + wall) / 2, 0.0, -depth / 2), (wall / 2, oy, depth / 2)) for sx in (1, -1)]
    boxes += [((0.0, sy * (side_y + wall) / 2, -depth / 2), (side_x / 2, wall / 2, depth / 2)) for sy in (1, -1)]
    if floor > 0:
        boxes.append(((0.0, 0.0, -depth - floor / 2), (ox, oy, floor / 2)))
    return boxes


def add_hole(env: Env, mouth, orn, side_x: float, side_y: float, depth: float, wall: float, floor: float,
             rgba) -> int:
    """A static fixture whose frame is the centre of a rectangular hole's mouth (+z out of the opening)."""
    return add_compound(env, hole_walls(side_x, side_y, depth, wall, floor), mouth, orn, rgba)


def box_urdf_link(name: str, mass: float, boxes: Boxes, rgba) -> str:
    """URDF <link> made of boxes, same shapes for collision and visual (for articulated bodies)."""
    shapes = "".join(
        f'<{kind}><origin xyz="{c[0]} {c[1]} {c[2]}"/><geometry><box size="{2 * h[0]} {2 * h[1]} {2 * h[2]}"/></geometry>'
        + (f'<material name="{name}_m"><color rgba="{" ".join(map(str, rgba))}"/></material>' if kind == "visual" else "")
        + f'</{kind}>' for c, h in boxes for kind in ("visual", "collision"))
    inertia = max(mass, 1e-6) * 1e-4
    return (f'<link name="{name}"><inertial><mass value="{mass}"/>'
            f'<inertia ixx="{inertia}" iyy="{inertia}" izz="{inertia}" ixy="0" ixz="0" iyz="0"/></inertial>{shapes}</link>')


def add_marker(env: Env, pos, radius: float, rgba) -> int:
    """A visual-only flat disc (no collision) marking a target on the table."""
    vis = p.createVisualShape(p.GEOM_CYLINDER, radius=radius, length=0.001, rgbaColor=rgba, physicsClientId=env.client)
    return p.createMultiBody(0, -1, vis, pos, physicsClientId=env.client)


def frame_axes(orn) -> np.ndarray:
    """(3, 3) rotation matrix of a quaternion; column i is the frame's axis i in the world."""
    return np.array(p.getMatrixFromQuaternion(list(orn))).reshape(3, 3)


def point_in_world(env: Env, body: int, local) -> np.ndarray:
    """World position of a point given in a body's frame (a peg's tip, a plug's top)."""
    pos, orn = env.body_pose(body)
    return np.array(p.multiplyTransforms(pos, orn, list(local), (0, 0, 0, 1))[0])


def axis_z(env: Env, body: int) -> np.ndarray:
    """World direction of a body's local z axis (a cylinder's axis)."""
    return frame_axes(env.body_pose(body)[1])[:, 2]


def tilt_deg(env: Env, body: int) -> float:
    """Angle between a body's local z axis and world up, degrees."""
    return math.degrees(math.acos(float(np.clip(axis_z(env, body)[2], -1.0, 1.0))))


def quat(euler) -> np.ndarray:
    return np.array(p.getQuaternionFromEuler(euler))


def top_down(yaw: float = 0.0) -> np.ndarray:
    """Hand pointing down, fingers closing along the world direction (sin yaw, -cos yaw, 0)."""
    return quat((math.pi, 0.0, yaw))


def rotate_about(orn, axis, angle: float) -> np.ndarray:
    """Quaternion `orn` rotated by `angle` about the world `axis`."""
    r = p.getQuaternionFromAxisAngle(list(map(float, axis)), angle)
    return np.array(p.multiplyTransforms((0, 0, 0), r, (0, 0, 0), orn)[1])


def grasp_xy(xy, yaw: float, offset=(0.0, 0.0)) -> np.ndarray:
    """Where a top_down(yaw) hand aims: xy moved by offset = (along the hand x axis, along the finger axis)."""
    along, across = offset
    return np.asarray(xy[:2], float) + along * np.array([math.cos(yaw), math.sin(yaw)]) \
        + across * np.array([math.sin(yaw), -math.cos(yaw)])


# ----------------------------------------------------------------------------- expert primitives
# Each primitive is a generator: it yields one (8,) action per policy call and
# reads the simulator between calls (contact-aware experts). Compose them with
# `yield from`. Targets follow the last commanded pose (env.last_action), not
# the measured one, so commanded paths are smooth and deterministic.

def action(q, width) -> np.ndarray:
    return np.array(list(q) + [width], np.float32)


def rotation_error(q_from, q_to) -> np.ndarray:
    """World-frame rotation vector (3,), axis * angle in rad, that turns q_from into q_to.

    Computed in float64: pybullet's getDifferenceQuaternion works in float32,
    and getAxisAngleFromQuaternion on its result cannot resolve angles under
    ~7e-4 rad (it even reports a wrong axis there), too coarse for IK_TOL.
    """
    a, b = np.asarray(q_from, float), np.asarray(q_to, float)
    va, vb = -a[:3], b[:3]                                    # q_to * conj(q_from), Hamilton, (x, y, z, w)
    w = b[3] * a[3] - vb @ va
    v = b[3] * va + a[3] * vb + np.cross(vb, va)
    if w < 0:                                                 # the short way round
        w, v = -w, -v
    s = float(np.linalg.norm(v))
    return np.zeros(3) if s == 0.0 else v * (2 * math.atan2(s, w) / s)


def slerp(q0, q1, s: float) -> np.ndarray:
    q0, q1 = np.asarray(q0, float), np.asarray(q1, float)
    d = float(np.dot(q0, q1))
    if d < 0:
        q1, d = -q1, -d
    if d > 0.9995:
        q = q0 + s * (q1 - q0)
        return q / np.linalg.norm(q)
    th = math.acos(d)
    return (math.sin((1 - s) * th) * q0 + math.sin(s * th) * q1) / math.sin(th)


def move_to(env: Env, pos, orn=None, speed: float = 0.15, width: float | None = None,
            until: Callable[[Env], bool] | None = None, rot_speed: float = 1.5) -> Iterator[np.ndarray]:
    """Straight Cartesian line (and slerped orientation) from the last commanded pose to pos/orn.

    The line is cut into per-call waypoints of at most speed/control_hz metres
    (and rot_speed/control_hz radians); each waypoint is solved by IK seeded with
    the previous target. Stops early when until(env) turns true (contact).
    """
    p0, o0 = env.fk(env.last_action[:7])
    orn = o0 if orn is None else np.asarray(orn, float)
    width = float(env.last_action[7]) if width is None else width
    dist = float(np.linalg.norm(np.asarray(pos) - p0))
    ang = 2 * math.acos(min(1.0, abs(float(np.dot(o0, orn)))))
    hz = env.sim.control_hz
    n = max(1, math.ceil(max(dist / (speed / hz), ang / (rot_speed / hz))))
    for i in range(1, n + 1):
        s = i / n
        q = env.ik(p0 + s * (np.asarray(pos) - p0), slerp(o0, orn, s))
        yield action(q, width)
        if until is not None and until(env):
            return


def hold(env: Env, calls: int, width: float | None = None) -> Iterator[np.ndarray]:
    """Keep the arm target for `calls` policy calls (optionally with a new gripper width)."""
    a = env.last_action.copy()
    if width is not None:
        a[7] = width
    for _ in range(calls):
        yield a.copy()


def grasp(env: Env, body: int, close_speed: float = 0.08, squeeze: float = 0.012, settle_calls: int = 3,
          link: int | None = None) -> Iterator[np.ndarray]:
    """Close until both fingers touch `body`, then command `squeeze` m narrower (force-limited, 20 N).

    The commanded width falls by close_speed/control_hz per call; once both
    finger links report contact the target is set below the measured width, so
    the fingers press with their force limit instead of a fixed position.
    """
    width = float(env.last_action[7])
    while width > 0.0 and len(env.finger_contacts(body, link)) < 2:
        width = max(0.0, width - close_speed / env.sim.control_hz)
        yield action(env.last_action[:7], width)
    yield from hold(env, settle_calls, width=max(0.0, float(env.qpos()[7]) - squeeze))


def hold_still(env: Env) -> Iterator[np.ndarray]:
    """Keep the last target until the episode ends: an expert's last move, so its demo shows the success persist.

    The recorder stops at success (the predicate held for the dwell) or the
    horizon, so the calls after the release and retreat are part of the demo.
    """
    while True:
        yield env.last_action.copy()


def release(env: Env, width: float = PANDA_MAX_WIDTH, calls: int = 4) -> Iterator[np.ndarray]:
    yield from hold(env, calls, width=width)


def lift(env: Env, dz: float, speed: float = 0.10) -> Iterator[np.ndarray]:
    """Move the grasp target straight up by dz, orientation unchanged."""
    pos, _ = env.fk(env.last_action[:7])
    yield from move_to(env, pos + np.array([0.0, 0.0, dz]), speed=speed)


def contact_with(env: Env, body: int, other: int) -> Callable[[Env], bool]:
    """Stop condition: `body` touches `other`."""
    return lambda e: e.touching(body, other)


def pressing(held: int, fixture: int, fmax: float) -> Callable[[Env], bool]:
    """Stop condition: the held object pushes on the fixture with more than fmax newtons in total."""
    def check(env: Env) -> bool:
        pts = p.getContactPoints(held, fixture, physicsClientId=env.client)
        return sum(pt[9] for pt in pts) > fmax
    return check


# Held-object primitives (insertion): plan in the frame of the object in the
# hand, measured after the grasp, because no grasp lands exactly on nominal.

def held_offset(env: Env, body: int) -> tuple[tuple, tuple]:
    """Pose (pos, quat) of a grasped body in the grasp-target frame, measured."""
    ee_p, ee_o = env.link_pose()
    inv_p, inv_o = p.invertTransform(list(ee_p), list(ee_o))
    pos, orn = env.body_pose(body)
    return p.multiplyTransforms(inv_p, inv_o, list(pos), list(orn))


def grasp_pose_for(offset, pos, orn) -> tuple[np.ndarray, np.ndarray]:
    """Grasp-target pose that puts the held body (at `offset` in the hand) at pos/orn."""
    inv_p, inv_o = p.invertTransform(*offset)
    ee_p, ee_o = p.multiplyTransforms(list(pos), list(orn), inv_p, inv_o)
    return np.array(ee_p), np.array(ee_o)


def aligned_orn(body_orn, axis_local, target_orn, symmetric: bool) -> np.ndarray:
    """Target orientation of a held body whose axis_local must point along target_orn's z.

    A body symmetric about that axis (a cylinder) is only tilted onto it, by
    the smallest rotation, so the wrist does not spin for nothing; otherwise
    (the HDMI plug) the full target orientation is wanted.
    """
    if not symmetric:
        return np.asarray(target_orn, float)
    a = frame_axes(body_orn) @ np.asarray(axis_local, float)
    b = frame_axes(target_orn)[:, 2]
    cross = np.cross(a, b)
    if np.linalg.norm(cross) < 1e-9:
        return np.asarray(body_orn, float)
    return rotate_about(body_orn, cross / np.linalg.norm(cross), math.acos(float(np.clip(a @ b, -1.0, 1.0))))


def servo_held(env: Env, body: int, tip_local, path, target_orn,
               until: Callable[[Env], bool] | None = None) -> Iterator[np.ndarray]:
    """Drive the held body's tip through `path` (one point per call), closing the loop on its measured pose.

    Each call commands the last hand pose shifted by the tip's error to the
    next path point, so the arm's lag and the grasp's offset from nominal are
    both corrected: the tip tracks the path within ~0.2 mm, which
    sub-millimetre clearances need. The hand is also turned by the body's
    orientation error, with the lever arm of that turn about the tip
    compensated. Stops early when until(env) turns true (the force limit:
    the arm is position-controlled and stiff, so a jammed peg would
    otherwise be crushed or twisted in the hand).
    """
    width = float(env.last_action[7])
    for target in path:
        cmd_p, cmd_o = env.fk(env.last_action[:7])
        ee_p, _ = env.link_pose()
        tip = point_in_world(env, body, tip_local)
        turn = p.getDifferenceQuaternion(list(env.body_pose(body)[1]), list(target_orn))
        lever = tip - ee_p
        new_p = cmd_p + (np.asarray(target) - tip) + (lever - frame_axes(turn) @ lever)
        new_o = p.multiplyTransforms((0, 0, 0), turn, (0, 0, 0), list(cmd_o))[1]
        yield action(env.ik(new_p, new_o), width)
        if until is not None and until(env):
            return


def line(start, end, step: float) -> list[np.ndarray]:
    """Points from start (excluded) to end (included), at most `step` apart."""
    start, end = np.asarray(start, float), np.asarray(end, float)
    n = max(1, math.ceil(float(np.linalg.norm(end - start)) / step))
    return [start + (end - start) * i / n for i in range(1, n + 1)]


# ----------------------------------------------------------------------------- tasks

BOTTLE_RGBA = (0.15, 0.35, 0.85, 1)


@register
class PutShelf(Task):
    """Put a standing bottle into a shelf compartment placed at random.

    The compartment (board top at z = 0.05, inner width 0.096, side walls and a
    back wall 0.08 high) stands at x in [0.56, 0.62], y in [-0.12, 0.12]; the
    bottle (radius 0.028, height 0.13, 0.2 kg) starts at x in [0.38, 0.45],
    y in [-0.12, 0.12].

    Success (predicate version 2), all at once and for 1 s (dwell_s) in a
    row, relative to the place target (the compartment centre on the board):
      - |dy| < 0.01 (lateral), |dx| < 0.02 (depth), |dz| < 0.01 (standing on the board),
      - tilt under 15 degrees,
      - released: no robot link touches the bottle, and it moves slower than 2 cm/s.
    Version 1 judged one instant and "released" by the two finger links only.
    """
    name = "put_shelf"
    head_camera = dict(eye=(-0.150, 0.558, 0.848), target=(0.478, 0.031, 0.160), fov=25.0)
    horizon = 150
    predicate_text = ("bottle within (x 0.02, y 0.01, z 0.01) of the compartment centre on the board, tilt < 15 deg, "
                      "released (no robot link), < 2 cm/s; for 1 s")
    radius, height, mass = 0.028, 0.13, 0.2
    board_z, depth, inner_half, wall_h = 0.05, 0.07, 0.048, 0.08
    tol, max_tilt, max_speed = np.array([0.02, 0.01, 0.01]), 15.0, 0.02

    def build(self, env, rng):
        xs, ys = rng.uniform(0.56, 0.62), rng.uniform(-0.12, 0.12)
        start = (rng.uniform(0.38, 0.45), rng.uniform(-0.12, 0.12))
        w = self.inner_half
        board = self.add_shelf(env, xs, ys, w + 0.01, [side * (w + 0.005) for side in (-1, 1)])
        bottle = add_cylinder(env, (*start, self.height / 2), self.radius, self.height, BOTTLE_RGBA, self.mass)
        return dict(bottle=bottle, board=board, target=np.array([xs, ys, self.board_z + self.height / 2]))

    def add_shelf(self, env, xs: float, ys: float, half_width: float, walls: list[float]) -> int:
        """The board (half as wide as `half_width` across y), a side wall at each y offset of `walls` and a
        back wall; returns the board's body id."""
        pink = (0.9, 0.45, 0.6, 1)
        bz, d, h = self.board_z, self.depth, self.wall_h
        board = add_box(env, (xs, ys, bz / 2), (d, half_width, bz / 2), pink)
        for offset in walls:
            add_box(env, (xs, ys + offset, bz + h / 2), (d, 0.005, h / 2), pink)
        add_box(env, (xs + d + 0.005, ys, bz + h / 2), (0.005, half_width, h / 2), pink)
        return board

    def predicate(self, env):
        return self.placed_at(env, env.scene["target"])

    def placed_at(self, env, target) -> bool:
        """The predicate's clauses relative to a compartment centre `target` on the board."""
        s = env.scene
        pos, _ = env.body_pose(s["bottle"])
        return bool(np.all(np.abs(pos - target) < self.tol)
                    and tilt_deg(env, s["bottle"]) < self.max_tilt
                    and env.released(s["bottle"])
                    and env.body_speed(s["bottle"]) < self.max_speed)

    def expert(self, env):
        s = env.scene
        b, (tx, ty, _) = s["bottle"], s["target"]
        pos, _ = env.body_pose(b)
        grasp_z = self.height - 0.035
        down = top_down(math.pi / 2)                  # fingers close along x, away from the side walls
        gx, gy = grasp_xy(pos, math.pi / 2, self.grasp_offset)
        yield from move_to(env, (gx, gy, grasp_z + 0.08), down, width=PANDA_MAX_WIDTH)
        yield from move_to(env, (gx, gy, grasp_z), speed=0.08)
        yield from grasp(env, b)
        carry_z = grasp_z + self.board_z + 0.015      # bottle base 15 mm above the board
        yield from lift(env, carry_z - grasp_z)
        front_x = tx - self.depth - self.radius - 0.02   # line up in front of the opening, then slide in
        yield from move_to(env, (min(front_x, pos[0]), ty, carry_z), speed=0.12)
        yield from move_to(env, (tx, ty, carry_z), speed=0.08)
        yield from move_to(env, (tx, ty, grasp_z + self.board_z - 0.01), speed=0.02,
                           until=contact_with(env, b, s["board"]))
        yield from release(env, width=0.075, calls=4)
        yield from lift(env, 0.08)
        yield from hold_still(env)



@register_control
class PutShelfChoice(PutShelf):
    """Positive control (not in the paper): Put Shelf with three identical compartments side by side.

    The target compartment is drawn from the episode's seed *after* the scene,
    so the scene never depends on it, and nothing in the scene marks it: the
    initial observation (every camera, both tactile images, qpos) is bitwise
    the same whichever compartment is the goal. Only a demo of this episode,
    the oracle future, shows where the bottle goes. A policy that ignores the
    future can at best place into one compartment on every episode (about one
    in three); one that reads the future's content can do better. The control
    asks whether the future interface carries content at all; it is never part
    of the seven tasks' averages.

    Shelf: three compartments of Put Shelf's inner width (0.096) sharing 0.01
    walls (centres 0.106 apart), one board and back wall, at x in [0.56, 0.62],
    y in [-0.01, 0.01]; the bottle starts as in Put Shelf. Success is Put
    Shelf's predicate (version 2) relative to the target compartment's centre,
    so a bottle placed in another compartment (0.106 away) fails.
    """
    name = "put_shelf_choice"
    predicate_text = ("Put Shelf's predicate relative to the target compartment (one of three, drawn from the seed, "
                      "shown by nothing in the scene)")
    n_compartments = 3
    pitch = 2 * PutShelf.inner_half + 0.01

    def build(self, env, rng):
        xs, ys = rng.uniform(0.56, 0.62), rng.uniform(-0.01, 0.01)
        start = (rng.uniform(0.38, 0.45), rng.uniform(-0.12, 0.12))
        goal = int(rng.integers(self.n_compartments))    # drawn last: nothing above depends on it
        if env.goal is not None:                         # forced (Env.reset's goal): the scene is drawn unchanged
            goal = env.goal
        k = self.n_compartments
        board = self.add_shelf(env, xs, ys, k * self.pitch / 2 + 0.005,         # the outer walls and k - 1 dividers
                               [(i - k / 2) * self.pitch for i in range(k + 1)])
        bottle = add_cylinder(env, (*start, self.height / 2), self.radius, self.height, BOTTLE_RGBA, self.mass)
        targets = [np.array([xs, ys + (i - (k - 1) / 2) * self.pitch, self.board_z + self.height / 2])
                   for i in range(k)]
        return dict(bottle=bottle, board=board, goal=goal, targets=targets, target=targets[goal])

    def outcome(self, env):
        """The goal and the compartment the bottle stands placed in now (Put Shelf's clauses; None: in none)."""
        s = env.scene
        placed = next((i for i, target in enumerate(s["targets"]) if self.placed_at(env, target)), None)
        return {"goal": s["goal"], "placed": placed}


@register
class PullOutKey(Task):
    """Turn a key in its lock back to the slot's direction, then pull it 3 cm out.

    The lock (a 5 cm cube) stands at x in [0.45, 0.55], y in [-0.10, 0.10]; the
    key sits in it turned by 15-35 degrees either way. The key is an articulated
    body: a revolute joint (turn) and a prismatic joint (pull) with detent
    friction. The lock's free space, enforced exactly (`on_physics_step`): the
    key turns only while seated (out <= 0.5 mm) and slides out only within
    2 degrees of the slot direction; out of its seat, the slot's channel stops
    it turning. Version 1 used velocity motors as the lock: they gave way
    (6-19 N) to a straight pull, so an unturned key came out.

    Success (predicate version 2), all at once and for 1 s (dwell_s) in a row:
      - the key is pulled out at least 0.03 m and within 2 degrees of the slot
        direction (so it was turned back first; it stays upright on its joints),
      - both fingers touch the key (the gripper still holds it).
    """
    name = "pull_out_key"
    # closer than the others, so the bow's 15-35 deg shows (~34 px): the gripper is out of frame above 0.2 m
    head_camera = dict(eye=(0.129, 0.320, 0.480), target=(0.490, 0.017, 0.085), fov=25.0)
    horizon = 150
    predicate_text = ("key pulled >= 3 cm and within 2 deg of the slot direction (the lock lets it out only there), "
                      "both fingers on the key; for 1 s")
    lock_top, bow_half = 0.05, (0.015, 0.003, 0.015)
    unlock_deg, pull_goal, seat_depth = 2.0, 0.03, 0.0005
    turn_limit, pull_limit = 1.2, 0.06                # rad, m: the joints' ranges, held exactly too
    turn_friction, pull_friction = 0.15, 1.0          # N m, N: detent friction
    TURN, PULL = 0, 1

    def urdf(self) -> str:
        t, (bx, by, bz) = self.lock_top, self.bow_half
        lock = box_urdf_link("lock", 0.0, [((0, 0, t / 2), (0.025, 0.025, t / 2)), ((0, 0, t + 0.001), (0.004, 0.015, 0.001))],
                             (0.75, 0.6, 0.2, 1))
        rotor = ('<link name="rotor"><inertial><mass value="0.01"/>'
                 '<inertia ixx="1e-6" iyy="1e-6" izz="1e-6" ixy="0" ixz="0" iyz="0"/></inertial></link>')
        key = box_urdf_link("key", 0.02, [((0, 0, -0.02), (0.008, 0.0015, 0.02)), ((0, 0, 0.005 + bz), (bx, by, bz))],
                            (0.7, 0.7, 0.75, 1))
        joints = (f'<joint name="turn" type="revolute"><parent link="lock"/><child link="rotor"/>'
                  f'<origin xyz="0 0 {t}"/><axis xyz="0 0 1"/><limit lower="{-self.turn_limit}" '
                  f'upper="{self.turn_limit}" effort="10" velocity="5"/></joint>'
                  '<joint name="pull" type="prismatic"><parent link="rotor"/><child link="key"/>'
                  f'<axis xyz="0 0 1"/><limit lower="0" upper="{self.pull_limit}" effort="100" velocity="1"/></joint>')
        return cached_text_file(f'<robot name="key_lock">{lock}{rotor}{key}{joints}</robot>', "ovtf_key_lock", ".urdf")

    def build(self, env, rng):
        xy = (rng.uniform(0.45, 0.55), rng.uniform(-0.10, 0.10))
        theta0 = rng.choice([-1.0, 1.0]) * math.radians(rng.uniform(15.0, 35.0))
        lock = p.loadURDF(self.urdf(), (*xy, 0.0), useFixedBase=True, physicsClientId=env.client)
        p.resetJointState(lock, self.TURN, theta0, physicsClientId=env.client)
        p.changeDynamics(lock, self.PULL, lateralFriction=1.0, physicsClientId=env.client)   # the key link
        for joint, friction in ((self.TURN, self.turn_friction), (self.PULL, self.pull_friction)):   # detents
            p.setJointMotorControl2(lock, joint, p.VELOCITY_CONTROL, targetVelocity=0.0, force=friction,
                                    physicsClientId=env.client)
        return dict(lock=lock, xy=np.array(xy), key_out=False, limits=None)

    def key_state(self, env) -> tuple[float, float]:
        """(turn angle rad, pulled-out distance m) of the key."""
        lock = env.scene["lock"]
        return (p.getJointState(lock, self.TURN, physicsClientId=env.client)[0],
                p.getJointState(lock, self.PULL, physicsClientId=env.client)[0])

    def on_physics_step(self, env):
        """The lock, exactly: a key state outside the lock's free space is put back after every physics step.

        Free space: seated (out <= seat_depth) at any angle within the turn
        limit, or aligned (|theta| <= unlock_deg) anywhere along the pull. A key
        that leaves it came from one of the two: from the seat it is held in
        the seat (the wards catch), from the channel it is turned back to the
        channel's edge. Joint velocity is zeroed where a state is put back, like
        a rigid stop. pybullet's own joint limits and motors are soft under the
        arm's 87 N and were pushed through (turn -214 deg against +-69).
        """
        lock, c, s = env.scene["lock"], env.client, env.scene
        theta0, out0 = self.key_state(env)
        theta, out = theta0, out0
        unlock = math.radians(self.unlock_deg)
        if out > self.seat_depth and abs(theta) > unlock:
            if s["key_out"]:
                theta = float(np.clip(theta, -unlock, unlock))
            else:
                out = self.seat_depth
        theta = float(np.clip(theta, -self.turn_limit, self.turn_limit))
        out = float(np.clip(out, 0.0, self.pull_limit))
        for joint, value, was in ((self.TURN, theta, theta0), (self.PULL, out, out0)):
            if value != was:
                p.resetJointState(lock, joint, value, targetVelocity=0.0, physicsClientId=c)
        s["key_out"] = out > self.seat_depth
        # the same free space as joint limits for the next step, so the solver pushes back on the fingers
        # (the put-back above alone let a hand turned 20 deg off the channel sink 3-4 mm into the key)
        turn = unlock if s["key_out"] else self.turn_limit
        pull = self.pull_limit if s["key_out"] or abs(theta) <= unlock else self.seat_depth
        if s["limits"] != (turn, pull):
            s["limits"] = (turn, pull)
            p.changeDynamics(lock, self.TURN, jointLowerLimit=-turn, jointUpperLimit=turn, physicsClientId=c)
            p.changeDynamics(lock, self.PULL, jointLowerLimit=0.0, jointUpperLimit=pull, physicsClientId=c)

    def predicate(self, env):
        theta, out = self.key_state(env)
        return bool(out >= self.pull_goal and abs(math.degrees(theta)) <= self.unlock_deg
                    and len(env.finger_contacts(env.scene["lock"], link=self.PULL)) == 2)

    def grasp_pose(self, env) -> tuple[np.ndarray, float]:
        """Grasp-target position on the key's bow (12 mm below its top) and the key's angle (the hand's yaw)."""
        theta, _ = self.key_state(env)
        x, y = grasp_xy(env.scene["xy"], theta, self.grasp_offset)
        return np.array([x, y, self.lock_top + 0.005 + 2 * self.bow_half[2] - 0.012]), theta

    def grasp_key(self, env) -> Iterator[np.ndarray]:
        """Approach from above along the key's angle and close on its bow."""
        pos, theta = self.grasp_pose(env)
        yield from move_to(env, pos + (0.0, 0.0, 0.08), top_down(theta), width=PANDA_MAX_WIDTH)
        yield from move_to(env, pos, speed=0.08)
        yield from grasp(env, env.scene["lock"], link=self.PULL)

    def expert(self, env):
        (x, y, grasp_z), yaw = self.grasp_pose(env)
        yield from self.grasp_key(env)
        # turn back, then correct from the key's measured angle (the grip is compliant, so one turn undershoots)
        for _ in range(4):
            theta, _ = self.key_state(env)
            if abs(math.degrees(theta)) < 0.3 * self.unlock_deg:
                break
            yaw -= theta
            yield from move_to(env, (x, y, grasp_z), top_down(yaw), rot_speed=0.5)
            yield from hold(env, 2)
        yield from move_to(env, (x, y, grasp_z + 0.045), speed=0.03)
        yield from hold_still(env)



@register
class LiftBottle(Task):
    """Carry a standing bottle to a marked spot and stand it upright against a wall.

    UniVTAC's Lift Bottle sets a bottle upright against a wall. Here the wall
    (x of its face drawn from [0.57, 0.63]) and the target's lateral position
    (y in [-0.10, 0.10]) are random, and so is the bottle's start
    (x in [0.38, 0.46], y in [-0.12, 0.12]; radius 0.028, height 0.13, 0.2 kg).

    Success (predicate version 2), all at once and for 1 s (dwell_s) in a row:
      - the bottle has been lifted, its base at least 2 cm off the table at some call
        of the episode (version 1 let a bottle dragged along the table pass),
      - the bottle's centre is within 5 mm (xy) of the target, i.e. touching the wall,
      - its axis is within 8.1 degrees of vertical (axis . z > 0.99),
      - its base is within 5 mm of the table,
      - released: no robot link touches it, and it moves slower than 2 cm/s (it stands by itself).
    """
    name = "lift_bottle"
    head_camera = dict(eye=(0.062, 0.640, 0.899), target=(0.481, 0.042, 0.169), fov=25.0)
    horizon = 150
    predicate_text = ("bottle lifted >= 2 cm at some call, then its centre within 5 mm (xy) of the wall target, axis.z > 0.99, "
                      "on the table (5 mm), released (no robot link), < 2 cm/s; for 1 s")
    radius, height, mass = 0.028, 0.13, 0.2
    xy_tol, z_tol, min_cos, max_speed, lift_min = 0.005, 0.005, 0.99, 0.02, 0.02

    def build(self, env, rng):
        face_x = rng.uniform(0.57, 0.63)
        target = np.array([face_x - self.radius, rng.uniform(-0.10, 0.10)])
        start = np.array([rng.uniform(0.38, 0.46), rng.uniform(-0.12, 0.12)])
        wall = add_box(env, (face_x + 0.01, 0.0, 0.06), (0.01, 0.22, 0.06), (0.55, 0.55, 0.6, 1))
        marker = add_marker(env, (*target, 0.0005), self.radius, (0.9, 0.2, 0.2, 1))
        bottle = add_cylinder(env, (*start, self.height / 2), self.radius, self.height, BOTTLE_RGBA, self.mass)
        return dict(bottle=bottle, wall=wall, target=target, marker=marker, lifted=False)

    def track(self, env):
        base_z = env.body_pose(env.scene["bottle"])[0][2] - self.height / 2
        env.scene["lifted"] = env.scene["lifted"] or base_z > self.lift_min

    def predicate(self, env):
        s = env.scene
        pos, _ = env.body_pose(s["bottle"])
        return bool(s["lifted"]
                    and np.linalg.norm(pos[:2] - s["target"]) < self.xy_tol
                    and axis_z(env, s["bottle"])[2] > self.min_cos
                    and abs(pos[2] - self.height / 2) < self.z_tol
                    and env.released(s["bottle"])
                    and env.body_speed(s["bottle"]) < self.max_speed)

    def expert(self, env):
        s = env.scene
        b = s["bottle"]
        pos, _ = env.body_pose(b)
        grasp_z = self.height - 0.035                 # the palm sits ~0.040 m above the grasp target
        down = top_down(0.0)
        gx, gy = grasp_xy(pos, 0.0, self.grasp_offset)
        yield from move_to(env, (gx, gy, grasp_z + 0.08), down, width=PANDA_MAX_WIDTH)
        yield from move_to(env, (gx, gy, grasp_z), down, speed=0.08)
        yield from grasp(env, b)
        yield from lift(env, 0.03)
        tx, ty = s["target"]
        yield from move_to(env, (tx - 0.025, ty, grasp_z + 0.03), speed=0.12)
        yield from move_to(env, (tx - 0.025, ty, grasp_z + 0.004), speed=0.05)
        # slide toward the wall until the bottle touches it: contact, not geometry, ends the approach
        yield from move_to(env, (tx + 0.01, ty, grasp_z + 0.004), speed=0.03, until=contact_with(env, b, s["wall"]))
        yield from move_to(env, env.fk(env.last_action[:7])[0] - (0.0, 0.0, 0.006), speed=0.02,
                           until=contact_with(env, b, env.table))
        yield from release(env, width=PANDA_MAX_WIDTH, calls=4)
        yield from lift(env, 0.08)
        yield from hold_still(env)


# Insertion tasks (UniVTAC Insert HDMI / Hole / Tube). Every fixture is a
# static union of boxes around a rectangular opening, so the clearances are
# exact: 2 mm (hole, tube) and 0.8 mm (HDMI) in total. A fixture's frame is
# the centre of its mouth with +z out of the opening; predicates and the
# expert work in that frame.

def insertion_state(env: Env, body: int, tip_local, axis_local, mouth, hole_orn) -> tuple[float, float, float]:
    """(depth, lateral, cos) of a body's leading point against a hole frame.

    depth: how far the tip is past the mouth along the hole axis (m, > 0 inside);
    lateral: distance of the tip from the hole axis (m);
    cos: cosine between the body's insertion axis and the hole axis (1 = aligned).
    """
    R = frame_axes(hole_orn)
    rel = point_in_world(env, body, tip_local) - np.asarray(mouth)
    depth = -float(rel @ R[:, 2])
    lateral = float(np.linalg.norm(rel - (rel @ R[:, 2]) * R[:, 2]))
    body_axis = frame_axes(env.body_pose(body)[1]) @ np.asarray(axis_local, float)
    return depth, lateral, float(body_axis @ R[:, 2])


def held_slip(env: Env, body: int, top_local, grasp_depth: float) -> float:
    """How far the object slid along its axis in the hand from the nominal grasp (m); inf when not held.

    The grasp target sits grasp_depth below the object's top at the nominal
    grasp; the slip is the change of that distance. Both fingers must touch
    the object, otherwise it is not in the hand at all.
    """
    if len(env.finger_contacts(body)) < 2:
        return math.inf
    top = point_in_world(env, body, top_local)
    ee, _ = env.link_pose()
    axis = frame_axes(env.body_pose(body)[1])[:, 2]
    return abs(float((top - ee) @ axis) - grasp_depth)


class InsertionTask(Task):
    """Pick a standing object, carry it over a hole, align it and push it in.

    Subclasses build a scene dict with: held (body), fixture (body), mouth
    (3,), hole_orn (quaternion, z out of the hole), grasp_yaw (rad). They set
    the predicate's tolerances and the object geometry: tip_local (leading
    point), top_local, axis_local (the insertion axis, in the body frame),
    grasp_depth (grasp target below the top), symmetric (spin about the axis
    does not matter).

    The expert (contact-aware, reading simulator state like UniVTAC's scripted
    experts): top-down approach, force-limited grasp until both fingers touch,
    lift, measure the object's pose in the hand, move the tip over the mouth
    with the axis aligned, servo the tip onto the axis, then push along the
    axis with a force limit. If the tip stops short (a jam), it backs off,
    re-servos and pushes again, at most `retries` times.
    """
    lateral_tol: float                   # predicate (m, m, cosine, m): every subclass sets them
    depth_min: float
    min_cos: float = 0.99
    slip_tol: float
    tip_local = (0.0, 0.0, 0.0)          # object geometry in its body frame
    top_local = (0.0, 0.0, 0.0)
    axis_local = (0.0, 0.0, 1.0)
    grasp_depth = 0.035                  # the palm sits ~0.040 m above the grasp target
    symmetric = True
    insert_depth = 0.045                 # how far the expert pushes the tip past the mouth
    hover = 0.006                        # tip stand-off above the mouth while servoing
    push_speed = 0.03                    # m/s along the axis
    push_force = 25.0                    # N: held-object/fixture contact force that ends a push
    servo_calls = 3                      # corrective calls at the hover point before each push
    retries = 2
    aim_offset = 0.0                     # expert's aim error along the hole frame's x axis, m; tests perturb it

    def tip_state(self, env: Env) -> tuple[float, float, float]:
        """(depth, lateral, cos) of the held object's tip against the hole frame (insertion_state)."""
        s = env.scene
        return insertion_state(env, s["held"], self.tip_local, self.axis_local, s["mouth"], s["hole_orn"])

    def inserted(self, env: Env) -> bool:
        """Tip within lateral_tol of the hole axis, >= depth_min past the mouth, axis cos > min_cos."""
        depth, lateral, cos = self.tip_state(env)
        return bool(lateral < self.lateral_tol and depth >= self.depth_min and cos > self.min_cos)

    def predicate(self, env: Env) -> bool:
        """Inserted, and held by both fingers with less than slip_tol slip from the nominal grasp
        (so it was pushed in by the hand, not dropped in)."""
        return self.inserted(env) and held_slip(env, env.scene["held"], self.top_local, self.grasp_depth) < self.slip_tol

    def expert(self, env: Env) -> Iterator[np.ndarray]:
        s = env.scene
        body, fixture, mouth = s["held"], s["fixture"], np.asarray(s["mouth"])
        R = frame_axes(s["hole_orn"])
        axis = R[:, 2]
        top = point_in_world(env, body, self.top_local)
        down = top_down(s["grasp_yaw"])
        g = np.array([*grasp_xy(top, s["grasp_yaw"], self.grasp_offset), top[2] - self.grasp_depth])
        yield from move_to(env, g + (0.0, 0.0, 0.10), down, speed=0.3, width=PANDA_MAX_WIDTH)
        yield from move_to(env, g, down, speed=0.1)
        yield from grasp(env, body)
        yield from lift(env, 0.12, speed=0.15)

        offset = held_offset(env, body)
        goal = aligned_orn(env.body_pose(body)[1], self.axis_local, s["hole_orn"], self.symmetric)
        aim = mouth + self.aim_offset * R[:, 0]

        def body_pose_with_tip_at(tip_target):
            # the body frame sits at -tip_local from the tip, rotated by goal
            return tip_target - frame_axes(goal) @ np.asarray(self.tip_local), goal

        yield from move_to(env, *grasp_pose_for(offset, *body_pose_with_tip_at(aim + 0.05 * axis)), speed=0.3)
        yield from move_to(env, *grasp_pose_for(offset, *body_pose_with_tip_at(aim + self.hover * axis)), speed=0.1)
        above, inside = aim + self.hover * axis, aim - self.insert_depth * axis
        step = self.push_speed / env.sim.control_hz
        for _ in range(1 + self.retries):
            yield from servo_held(env, body, self.tip_local, [above] * self.servo_calls, goal)
            yield from servo_held(env, body, self.tip_local, line(above, inside, step), goal,
                                  until=pressing(body, fixture, self.push_force))
            yield from hold(env, 2)
            depth, _, _ = self.tip_state(env)
            if depth > self.insert_depth - 0.002:
                break
            yield from servo_held(env, body, self.tip_local, line(aim - depth * axis, above, step), goal)
        yield from hold_still(env)


PEG_RGBA = (0.85, 0.35, 0.15, 1)
FIXTURE_RGBA = (0.45, 0.47, 0.52, 1)


@register
class InsertHDMI(InsertionTask):
    """Pick an HDMI-like plug from a loose holder and plug it into a tight port (UniVTAC Insert HDMI).

    Plug: a 14 x 4.6 x 10 mm tip (HDMI type A) under a 22 x 10 x 35 mm
    housing, 30 g, standing tip-down in a loose holder (4 mm clearance) at
    x in [0.43, 0.47], y in [-0.17, -0.13], yaw in [-20, 20] degrees. Port:
    14.8 x 5.4 mm, 12 mm deep (0.8 mm total clearance: a tight fit), its mouth
    6 cm above the table at (0.55, 0.12) +- 5 mm in x and y (UniVTAC's
    position noise), yaw 0, so the plug must also be turned to the port.

    Success (predicate version 2), all at once and for 1 s (dwell_s) in a row:
      - the plug tip's centre is within 5 mm of the port axis,
      - it is at least 5 mm inside the port (full insertion is 10 mm: within 5 mm of fully home),
      - the plug axis is within 8.1 degrees of vertical (cos > 0.99),
      - both fingers hold it and it slipped less than 1 cm from the nominal grasp (version 1
        had no held clause: a plug let go 6 mm above the port fell in and passed).
    """
    name = "insert_hdmi"
    head_camera = dict(eye=(-0.030, 0.436, 0.757), target=(0.486, 0.003, 0.191), fov=25.0)
    horizon = 150
    predicate_text = "plug tip within 5 mm of the port axis, >= 5 mm deep (of 10), axis cos > 0.99, held, slip < 1 cm; for 1 s"
    tip, housing, mass = (0.014, 0.0046, 0.010), (0.022, 0.010, 0.035), 0.03
    clearance, port_depth, holder_clearance = 0.0008, 0.012, 0.004
    port_z, port_noise = 0.06, 0.005
    lateral_tol, depth_min, min_cos, slip_tol = 0.005, 0.005, 0.99, 0.01
    tip_local = (0.0, 0.0, -0.010)     # body frame at the tip/housing junction
    top_local = (0.0, 0.0, 0.035)
    grasp_depth = 0.015                # the housing is short: the fingertips still end above its bottom
    symmetric = False
    insert_depth = 0.0098              # housing bottom just short of the port face: never crush the stop
    push_speed = 0.02
    push_force = 20.0

    def build(self, env, rng):
        mouth = np.array([0.55 + rng.uniform(-self.port_noise, self.port_noise),
                          0.12 + rng.uniform(-self.port_noise, self.port_noise), self.port_z])
        holder_xy = np.array([rng.uniform(0.43, 0.47), rng.uniform(-0.17, -0.13)])
        yaw = math.radians(rng.uniform(-20.0, 20.0))
        tx, ty, tz = self.tip
        fixture = add_hole(env, mouth, (0, 0, 0, 1), tx + self.clearance, ty + self.clearance, self.port_depth,
                           0.02, 0.004, (0.15, 0.15, 0.17, 1))
        base_h = self.port_z - self.port_depth - 0.004
        add_box(env, (mouth[0], mouth[1], base_h / 2), (0.04, 0.03, base_h / 2), FIXTURE_RGBA)
        holder_depth, holder_floor = 0.012, 0.005
        holder_orn = quat((0.0, 0.0, yaw))
        add_hole(env, (*holder_xy, holder_depth + holder_floor), holder_orn, tx + self.holder_clearance,
                 ty + self.holder_clearance, holder_depth, 0.008, holder_floor, (0.55, 0.42, 0.3, 1))
        hx, hy, hz = self.housing
        boxes = [((0.0, 0.0, -tz / 2), (tx / 2, ty / 2, tz / 2)), ((0.0, 0.0, hz / 2), (hx / 2, hy / 2, hz / 2))]
        # the housing rests on the holder's rim, the tip hangs 2 mm above its floor
        plug = add_compound(env, boxes, (*holder_xy, holder_depth + holder_floor + 0.0005), holder_orn,
                            (0.08, 0.08, 0.09, 1), mass=self.mass)
        return dict(held=plug, fixture=fixture, mouth=mouth, hole_orn=np.array([0.0, 0.0, 0.0, 1.0]),
                    grasp_yaw=yaw)


@register
class InsertHole(InsertionTask):
    """Pick a standing peg and insert it 4 cm deep into a square hole (UniVTAC Insert Hole).

    Peg: cylinder, radius 12 mm, length 12 cm, 0.1 kg, standing at x in
    [0.42, 0.48], y in [-0.18, -0.12]. Hole: 26 mm square (2 mm total
    clearance), 6 cm deep, in a 12 x 12 cm block standing on the table, its
    centre at x 0.55 +- 0.02, y 0.12 +- 0.03 (UniVTAC's noise: +-2 cm x, +-3 cm y).

    Success (predicate version 2), all at once and for 1 s (dwell_s) in a row:
      - the peg's lower end is within 1 cm of the hole axis,
      - it is at least 4 cm below the hole's mouth,
      - the peg axis is within 8.1 degrees of the hole axis (cos > 0.99),
      - both fingers hold it and it slipped less than 4 cm along its axis from the
        nominal grasp (grasp target 35 mm below the top).
    """
    name = "insert_hole"
    head_camera = dict(eye=(-0.097, 0.514, 0.813), target=(0.485, 0.026, 0.175), fov=25.0)
    horizon = 150
    predicate_text = "peg end within 1 cm of the hole axis, >= 4 cm deep, axis cos > 0.99, held, slip < 4 cm; for 1 s"
    radius, length, mass = 0.012, 0.12, 0.1
    clearance, depth_hole, block = 0.002, 0.06, 0.12
    lateral_tol, depth_min, min_cos, slip_tol = 0.01, 0.04, 0.99, 0.04
    tip_local = (0.0, 0.0, -0.06)        # the cylinder's ends (body frame at its centre)
    top_local = (0.0, 0.0, 0.06)
    insert_depth = 0.05

    def build(self, env, rng):
        hole_xy = np.array([0.55 + rng.uniform(-0.02, 0.02), 0.12 + rng.uniform(-0.03, 0.03)])
        peg_xy = np.array([rng.uniform(0.42, 0.48), rng.uniform(-0.18, -0.12)])
        side = 2 * self.radius + self.clearance
        wall = (self.block - side) / 2
        mouth = np.array([*hole_xy, self.depth_hole])
        fixture = add_hole(env, mouth, (0, 0, 0, 1), side, side, self.depth_hole, wall, 0.0, FIXTURE_RGBA)
        peg = add_cylinder(env, (*peg_xy, self.length / 2), self.radius, self.length, PEG_RGBA, self.mass)
        return dict(held=peg, fixture=fixture, mouth=mouth, hole_orn=np.array([0.0, 0.0, 0.0, 1.0]), grasp_yaw=0.0)


@register
class InsertTube(InsertionTask):
    """Pick a standing tube and insert it 3 cm deep into a pitched slot (UniVTAC Insert Tube).

    Tube: cylinder, radius 10 mm, length 12 cm, 0.08 kg, standing at x in
    [0.42, 0.48], y in [-0.18, -0.12]. Slot: 22 mm square (2 mm total
    clearance), 5 cm deep with a floor, its mouth 10 cm above the table at
    x 0.55 +- 0.02, y 0.12 +- 0.02, its axis pitched toward the robot by a
    random 15-30 degrees, so the hand must tilt to insert.

    Success (predicate version 2), all at once and for 1 s (dwell_s) in a row:
      - the tube's lower end is within 5 mm of the slot axis,
      - it is at least 3 cm past the slot's mouth along the axis,
      - the tube axis is within 8.1 degrees of the slot axis (cos > 0.99, "upright" in the slot),
      - both fingers hold it and it slipped less than 3 cm along its axis from the
        nominal grasp (grasp target 35 mm below the top).
    Cameras: cam_high and cam_wrist.
    """
    name = "insert_tube"
    head_camera = dict(eye=(-0.060, 0.480, 0.798), target=(0.498, 0.011, 0.187), fov=25.0)
    cameras = ("cam_high", "cam_wrist")
    horizon = 150
    predicate_text = ("tube end within 5 mm of the pitched slot axis, >= 3 cm deep, axis cos > 0.99, held, "
                      "slip < 3 cm; for 1 s")
    radius, length, mass = 0.010, 0.12, 0.08
    clearance, depth_slot, wall, mouth_z = 0.002, 0.05, 0.03, 0.10
    pitch_range = (15.0, 30.0)           # degrees
    lateral_tol, depth_min, min_cos, slip_tol = 0.005, 0.03, 0.99, 0.03
    tip_local = (0.0, 0.0, -0.06)        # the cylinder's ends (body frame at its centre)
    top_local = (0.0, 0.0, 0.06)
    insert_depth = 0.04

    def build(self, env, rng):
        mouth = np.array([0.55 + rng.uniform(-0.02, 0.02), 0.12 + rng.uniform(-0.02, 0.02), self.mouth_z])
        pitch = math.radians(rng.uniform(*self.pitch_range))
        tube_xy = np.array([rng.uniform(0.42, 0.48), rng.uniform(-0.18, -0.12)])
        hole_orn = quat((0.0, -pitch, 0.0))            # slot axis (-sin pitch, 0, cos pitch): leans toward the robot
        side = 2 * self.radius + self.clearance
        fixture = add_hole(env, mouth, hole_orn, side, side, self.depth_slot, self.wall, 0.01, FIXTURE_RGBA)
        bottom = mouth - frame_axes(hole_orn)[:, 2] * (self.depth_slot + 0.01)
        add_box(env, (bottom[0], bottom[1], bottom[2] / 2), (0.03, 0.03, bottom[2] / 2), FIXTURE_RGBA)
        tube = add_cylinder(env, (*tube_xy, self.length / 2), self.radius, self.length, (0.2, 0.5, 0.85, 1),
                            self.mass)
        return dict(held=tube, fixture=fixture, mouth=mouth, hole_orn=hole_orn, grasp_yaw=0.0)


@register
class LiftCan(Task):
    """Stand a lying can upright (UniVTAC's Lift Can: diameters 4/5/6 cm at random).

    The can (height 0.10, 0.12 kg, diameter drawn from {0.04, 0.05, 0.06}) lies on
    its side at x in [0.42, 0.52], y in [-0.10, 0.10], its axis yawed by
    [-30, 30] degrees. The expert grasps it across the middle, lifts, turns the
    hand 90 degrees about the finger axis, sets it down until table contact and
    lets go.

    Success (predicate version 2), all at once and for 1 s (dwell_s) in a row:
      - the can's axis is within 8.1 degrees of vertical (|axis . z| > 0.99),
      - its lower end is within 5 mm of the table (it stands on the table),
      - released: no robot link touches it, and it moves slower than 2 cm/s (it stands by itself).
    Version 1 judged one instant and "released" by the two finger links only.
    """
    name = "lift_can"
    head_camera = dict(eye=(-0.165, 0.505, 0.836), target=(0.433, 0.004, 0.181), fov=25.0)
    cameras = ("cam_high", "cam_wrist")
    horizon = 150
    predicate_text = "can axis |a.z| > 0.99, lower end within 5 mm of the table, released (no robot link), < 2 cm/s; for 1 s"
    height, mass = 0.10, 0.12
    diameters = (0.04, 0.05, 0.06)
    z_tol, min_cos, max_speed = 0.005, 0.99, 0.02
    max_place_x = 0.45                                # IK reach of the horizontal hand at can height

    def build(self, env, rng):
        radius = float(rng.choice(self.diameters)) / 2
        psi = rng.uniform(-math.pi / 6, math.pi / 6)
        xy = (rng.uniform(0.42, 0.52), rng.uniform(-0.10, 0.10))
        # rolling friction: a frictionless lying cylinder in pybullet drifts into a roll on its own
        can = add_cylinder(env, (*xy, radius), radius, self.height, (0.85, 0.25, 0.2, 1), self.mass,
                           orn=quat((0.0, math.pi / 2, psi)), rolling_friction=0.002)
        return dict(can=can, radius=radius, psi=psi)

    def predicate(self, env):
        can = env.scene["can"]
        pos, _ = env.body_pose(can)
        a = axis_z(env, can)
        return bool(abs(a[2]) > self.min_cos
                    and abs(pos[2] - self.height / 2) < self.z_tol
                    and env.released(can)
                    and env.body_speed(can) < self.max_speed)

    def expert(self, env):
        s = env.scene
        can, r, psi = s["can"], s["radius"], s["psi"]
        pos, _ = env.body_pose(can)
        grasp_z = max(r - 0.008, 0.012)               # fingertips 11 mm below the target stay off the table
        down = top_down(psi)                          # fingers close across the can's axis
        gx, gy = grasp_xy(pos, psi, self.grasp_offset)
        yield from move_to(env, (gx, gy, grasp_z + 0.10), down, width=PANDA_MAX_WIDTH)
        yield from move_to(env, (gx, gy, grasp_z), speed=0.08)
        yield from grasp(env, can)
        yield from lift(env, 0.12 - grasp_z)
        closing = np.array([-math.sin(psi), math.cos(psi), 0.0])
        # hand horizontal, pointing back at the robot (the forward-pointing branch needs joint 6
        # beyond its limit this low); the can's axis turns vertical
        upright = rotate_about(down, closing, math.pi / 2)
        held = np.array([min(gx, self.max_place_x), gy, 0.12])
        yield from move_to(env, held, speed=0.08)
        yield from move_to(env, held, upright, rot_speed=1.0)
        yield from move_to(env, (held[0], held[1], self.height / 2 + 0.006), speed=0.08)
        yield from move_to(env, (held[0], held[1], self.height / 2 - 0.01), speed=0.02,
                           until=contact_with(env, can, env.table))
        yield from release(env, calls=4)
        # straight up until the open fingers clear the can's top: backing off along the hand would
        # extend the arm past its reach at this height (IK then jumps branch and the arm sweeps the can)
        yield from lift(env, 0.08, speed=0.08)
        yield from hold_still(env)


# ----------------------------------------------------------------------------- episodes

@dataclass
class Episode:
    """One expert run as the recorder stores it (frames every frame_every calls)."""
    task: str
    seed: int
    success: bool
    qpos: np.ndarray                      # (T, 8) float32
    images: dict[str, np.ndarray]         # name -> (T, H, W, 3) uint8 (empty when not rendered)
    action: np.ndarray                    # (T, 8) float32: action of policy call frame_every * t
    action_calls: np.ndarray              # (P, 8) float32: action of every policy call
    final_state: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))
    goal: int | None = None               # a positive control's forced goal (None: drawn from the seed)


def run_expert(env: Env, seed: int, render: bool = True, policy: Iterator[np.ndarray] | None = None,
               goal: int | None = None) -> Episode:
    """Reset to `seed` (and `goal`, see Env.reset) and act until success (early stop), the horizon, or the
    expert gives up.

    Frame t is the observation the policy sees at call frame_every * t and
    `action` holds the action commanded at that call (ACT layout), so only
    every frame_every-th observation is rendered. `policy` replaces the
    expert (replay, perturbation tests); it may use env.last_action.
    """
    fe = env.sim.frame_every
    obs = env.reset(seed, render=render, goal=goal)
    actions = env.task.expert(env) if policy is None else policy
    qpos, images, stored, calls = [], {}, [], []
    while not env.success() and env.calls < env.horizon:
        a = next(actions, None)
        if a is None:
            break
        a = np.asarray(a, np.float32)
        if env.calls % fe == 0:
            qpos.append(obs["qpos"])
            stored.append(a)
            for k, v in obs["images"].items():
                images.setdefault(k, []).append(v)
        calls.append(a)
        stored_next = (env.calls + 1) % fe == 0
        obs = env.step(a, render=render and stored_next)
        if render and not stored_next:
            env.track_tactile()
    return Episode(env.task.name, int(seed), env.success(), np.array(qpos, np.float32).reshape(-1, 8),
                   {k: np.stack(v) for k, v in images.items()}, np.array(stored, np.float32).reshape(-1, 8),
                   np.array(calls, np.float32).reshape(-1, 8), env.state_vector(), goal)


def replay(env: Env, seed: int, action_calls: np.ndarray, goal: int | None = None) -> Episode:
    """Run recorded per-call actions from the same reset (verification, render off)."""
    return run_expert(env, seed, render=False, policy=iter(np.asarray(action_calls, np.float32)), goal=goal)


# ----------------------------------------------------------------------------- HDF5 episodes

def episode_seed(episode: int, attempt: int) -> int:
    """Reset seed of an attempt: the episode index first, then fixed offsets (deterministic retries)."""
    return int(episode) + 1_000_000 * int(attempt)


GOAL_VARIANTS = 1000   # a positive control's episode 1000 + 100 g + i: its scene i with the goal forced to g


def goal_variant(scene: int, goal: int) -> int:
    """The episode that demonstrates a positive control's scene `scene` (0-99) with its goal forced to `goal`."""
    if not 0 <= scene < 100:
        raise ValueError(f"scene {scene}: goal variants exist for a control's scenes 0-99")
    return GOAL_VARIANTS + 100 * goal + scene


def variant_scene(episode: int) -> tuple[int, int]:
    """(scene, forced goal) of a goal-variant episode: `goal_variant` inverted."""
    goal, scene = divmod(episode - GOAL_VARIANTS, 100)
    return scene, goal


def episode_reset(task: str, episode: int, attempt: int) -> tuple[int, int | None]:
    """(reset seed, forced goal) of an episode's attempt.

    A positive control's episodes from GOAL_VARIANTS on demonstrate one scene with every goal (train.py's
    afm_every_goal): 1000 + 100 g + i is scene i (episode i's seed) placed into compartment g, so
    1000 + 100 g + i equals demo i bit for bit where g is i's own goal. Every other episode is its own
    seed with the goal drawn from it.
    """
    if task not in CONTROLS or episode < GOAL_VARIANTS:
        return episode_seed(episode, attempt), None
    scene, goal = variant_scene(episode)
    if goal >= CONTROLS[task].n_compartments:
        raise ValueError(f"episode {episode} of {task}: goal variants are {GOAL_VARIANTS} + 100 g + i with "
                         f"g < {CONTROLS[task].n_compartments} compartments and scene i < 100")
    return episode_seed(scene, attempt), goal


def write_episode(path: str, ep: Episode, episode: int, sim: SimConfig, task: Task) -> None:
    """The demo format's file (`storage.write_episode`) with the attributes the oracle and audits check."""
    forced = {} if ep.goal is None else {"goal": int(ep.goal)}
    attrs = dict(task=task.name, episode=int(episode), seed=ep.seed, **forced, success=bool(ep.success),
                 predicate_version=task.predicate_version, physics_hz=sim.physics_hz,
                 control_hz=sim.control_hz, frame_every=sim.frame_every, cameras=json.dumps(list(task.cameras)),
                 sim_config=json.dumps(sim.to_dict()), num_calls=len(ep.action_calls))
    storage.write_episode(path, ep.qpos, ep.images, ep.action, ep.action_calls, attrs)


# ----------------------------------------------------------------------------- recorder

_WORKER_ENVS: dict[str, Env] = {}


def verify(task: str, sim: SimConfig, ep: Episode) -> bool:
    """Replay the recorded per-call actions from the same reset in a fresh simulation.

    Kept only if it succeeds again and ends in the bitwise-same world state
    (pybullet is deterministic after a rebuild).
    """
    with make_env(task, sim) as fresh:
        again = replay(fresh, ep.seed, ep.action_calls, ep.goal)
    return bool(again.success and np.array_equal(again.final_state, ep.final_state))


def record_episode(task: str, episode: int, out_dir: str, sim: SimConfig, max_attempts: int = 5) -> dict:
    """Record one verified demo (retrying from deterministic new seeds); returns its manifest row + stats."""
    env = _WORKER_ENVS.get(task)
    if env is None:
        env = _WORKER_ENVS[task] = make_env(task, sim)
    t0 = time.perf_counter()
    row: dict = {"seed": None, "attempts": 0, "success": False, "verified": False}
    first_try = False
    for attempt in range(max_attempts):
        seed, goal = episode_reset(task, episode, attempt)
        ep = run_expert(env, seed, render=True, goal=goal)
        row["attempts"] = attempt + 1
        if ep.success and verify(task, sim, ep):
            first_try = attempt == 0
            path = storage.episode_path(out_dir, task, episode)
            write_episode(path, ep, episode, sim, env.task)
            forced = {} if goal is None else {"goal": goal}
            row.update(seed=ep.seed, **forced, frames=len(ep.qpos), calls=len(ep.action_calls), success=True,
                       verified=True, sha256=storage.file_sha256(path), file=os.path.basename(path))
            break
    return {"episode": episode, "row": row, "first_try": first_try, "seconds": time.perf_counter() - t0}


def _record_job(args):
    return record_episode(*args)


def read_manifest(out_dir: str, task: str, sim: SimConfig) -> dict:
    """The recorder's manifest of the task (new if none); refuses one recorded with another configuration."""
    path = storage.manifest_path(out_dir, task)
    fresh = {"task": task, "predicate_version": get_task(task).predicate_version, "sim_config": sim.to_dict(),
             "episodes": {}}
    if not os.path.exists(path):
        return fresh
    m = storage.load_manifest(out_dir, task)
    for key in ("task", "predicate_version", "sim_config"):
        if m.get(key) != fresh[key]:
            raise ValueError(f"{path}: recorded with {key}={m.get(key)!r}, this run has {fresh[key]!r}; "
                             "use another --out or delete that folder")
    return m


def is_finished(out_dir: str, task: str, row: dict | None) -> bool:
    """A verified demo whose file hashes to its row and opens with the row's frame and call counts.

    Opening it (HDF5 refuses a truncated file at open) catches a truncated
    file even when someone rewrote the row's sha256 to match it; only the
    shapes are read, not the images.
    """
    if not storage.is_verified(row):
        return False
    path = storage.episode_path(out_dir, task, -1, row)
    if not (os.path.isfile(path) and storage.file_sha256(path) == row.get("sha256")):
        return False
    try:
        shape = storage.read_episode(path, streams=(), arrays=False)
    except ValueError:
        return False
    return shape["frames"] == row.get("frames") and shape["calls"] == row.get("calls")


STALE_TEMP = re.compile(r"(episode_\d+\.hdf5|manifest\.json)\.[^.]+\.tmp")   # storage.atomic_write's temp names


def remove_stale_temp_files(out_dir: str, task: str, log=print) -> None:
    """Delete the temp files a killed recorder left in the task's folder (called under the recorder's lock)."""
    folder = os.path.join(out_dir, task)
    stale = sorted(f for f in os.listdir(folder) if STALE_TEMP.fullmatch(f)) if os.path.isdir(folder) else []
    for name in stale:
        os.remove(os.path.join(folder, name))
    if stale:
        log(f"{folder}: removed {len(stale)} temp file(s) left by an interrupted run ({', '.join(stale[:3])}"
            f"{', ...' if len(stale) > 3 else ''})")


def recorder_lock(out_dir: str, task: str):
    """An exclusive lock on data/<task>/.record.lock for one recorder at a time (the open file; closing it releases)."""
    folder = os.path.join(out_dir, task)
    os.makedirs(folder, exist_ok=True)
    handle = open(os.path.join(folder, ".record.lock"), "w")
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        handle.close()
        raise ValueError(f"{folder}: another recorder is writing this task's demos; wait for it to finish") from None
    return handle


def record(task: str, episodes: list[int], out_dir: str, sim: SimConfig, workers: int = 2) -> dict:
    """Record (or resume) demos of one task with a process pool; shows the running expert success rate."""
    with recorder_lock(out_dir, task):
        return _record(task, episodes, out_dir, sim, workers)


def _record(task: str, episodes: list[int], out_dir: str, sim: SimConfig, workers: int) -> dict:
    manifest = read_manifest(out_dir, task, sim)
    remove_stale_temp_files(out_dir, task)
    todo = [e for e in episodes if not is_finished(out_dir, task, manifest["episodes"].get(str(e)))]
    stats = {"task": task, "done": len(episodes) - len(todo), "recorded": 0, "first_try": 0, "failed": [],
             "seconds": [], "calls": []}
    bar = tqdm(total=len(episodes), initial=stats["done"], desc=task, unit="ep", dynamic_ncols=True)
    jobs = [(task, e, out_dir, sim) for e in todo]
    ctx = mp.get_context("spawn")
    pool = ctx.Pool(workers) if workers > 1 and len(jobs) > 1 else None
    try:
        results = pool.imap_unordered(_record_job, jobs) if pool else map(_record_job, jobs)
        for res in results:
            manifest["episodes"][str(res["episode"])] = res["row"]
            storage.write_manifest(out_dir, manifest)
            stats["recorded"] += 1
            stats["first_try"] += int(res["first_try"])
            stats["seconds"].append(res["seconds"])
            if res["row"]["success"]:
                stats["calls"].append(res["row"]["calls"])
            else:
                stats["failed"].append(res["episode"])
            bar.set_postfix_str(f"expert 1st-try {stats['first_try']}/{stats['recorded']} "
                                f"({100 * stats['first_try'] / stats['recorded']:.0f}%), failed {len(stats['failed'])}")
            bar.update(1)
    finally:
        bar.close()
        if pool:
            pool.close()
            pool.join()
    return stats


# ----------------------------------------------------------------------------- command line

def parse_episodes(text: str) -> list[int]:
    """'0-99', '7' or '0-9,20-29' -> sorted episode indices."""
    out: set[int] = set()
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        try:
            first, last = int(lo), int(hi or lo)
        except ValueError:
            raise ValueError(f"--episodes {text!r}: expected e.g. 0-99, 7 or 0-9,20-29") from None
        if last < first:
            raise ValueError(f"--episodes {text!r}: the range {part} is reversed; write {last}-{first}")
        out.update(range(first, last + 1))
    if not out or min(out) < 0:
        raise ValueError(f"--episodes {text!r}: expected non-negative episode indices")
    return sorted(out)


def write_gif(task: str, episode: int, path: str, sim: SimConfig) -> Episode:
    """Animated GIF of the expert: head camera beside the two tactile views, one frame per stored frame."""
    with make_env(task, sim) as env:
        seed, goal = episode_reset(task, episode, 0)
        ep = run_expert(env, seed, render=True, goal=goal)
    h = ep.images["cam_high"].shape[1]

    def tile(t: int) -> Image.Image:
        views = [Image.fromarray(ep.images["cam_high"][t])]
        views += [Image.fromarray(ep.images[k][t]).resize((h * ep.images[k].shape[2] // ep.images[k].shape[1], h),
                                                          Image.NEAREST) for k in ("tac_left", "tac_right")]
        canvas = Image.new("RGB", (sum(v.width for v in views), h))
        x = 0
        for v in views:
            canvas.paste(v, (x, 0))
            x += v.width
        return canvas.resize((canvas.width * 3, h * 3), Image.NEAREST)

    frames = [tile(t) for t in range(len(ep.qpos))]
    ms = int(1000 * sim.frame_every / sim.control_hz)
    storage.atomic_write(path, lambda tmp: frames[0].save(tmp, format="GIF", save_all=True, append_images=frames[1:],
                                                  duration=ms, loop=0))
    return ep


def sim_from_args(args) -> SimConfig:
    if args.preset:
        if args.preset not in PRESET_SIZES:
            raise ValueError(f"--preset {args.preset!r}: valid presets are {', '.join(PRESET_SIZES)}")
        image_size, tactile_size = PRESET_SIZES[args.preset]
        return SimConfig(image_size=image_size, tactile=tactile_size)
    return SimConfig(image_size=tuple(args.image_size), tactile=tuple(args.tactile_size) if args.tactile_size else None)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="Seven contact-rich pybullet tasks: list, record verified demos, GIFs.")
    ap.add_argument("--list", action="store_true", help="print tasks with cameras, horizon and predicate")
    ap.add_argument("--task", help="task name or 'all'")
    ap.add_argument("--episodes", default="0-99", help="e.g. 0-99, 7, 0-9,20-29")
    ap.add_argument("--out", default="data", help="output folder (data/<task>/episode_<e>.hdf5)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--gif", help="write an animated GIF of the expert for the first episode instead of recording")
    ap.add_argument("--preset", help="take image sizes from train.py's preset (paper, cpu, smoke)")
    ap.add_argument("--image-size", type=int, nargs=2, default=SimConfig.image_size, metavar=("H", "W"))
    ap.add_argument("--tactile-size", type=int, nargs=2, default=None, metavar=("H", "W"))
    args = ap.parse_args(argv)
    try:
        if args.list:
            for t in (*TASKS.values(), *CONTROLS.values()):
                print(f"{t.name:13s} cameras={','.join(t.cameras):18s} horizon={t.horizon:4d}  v{t.predicate_version}: "
                      f"{t.predicate_text}")
            return 0
        if not args.task:
            raise ValueError("--task is required (a task name or 'all'); see --list")
        tasks = list(TASKS) if args.task == "all" else [get_task(args.task).name]
        episodes = parse_episodes(args.episodes)
        if args.workers < 1:
            raise ValueError(f"--workers {args.workers}: need at least 1")
        sim = sim_from_args(args)
        print(f"SimConfig: {json.dumps(sim.to_dict())}")
        if args.gif:
            ep = write_gif(tasks[0], episodes[0], args.gif, sim)
            print(f"{args.gif}: {tasks[0]} episode {episodes[0]}, {len(ep.qpos)} frames, success={ep.success}")
            return 0
        t0 = time.perf_counter()
        for task in tasks:
            st = record(task, episodes, args.out, sim, args.workers)
            n = st["recorded"]
            if n:
                print(f"{task}: recorded {n} (already done {st['done']}), expert first-try success "
                      f"{st['first_try']}/{n} = {100 * st['first_try'] / n:.1f}%, mean calls "
                      f"{np.mean(st['calls']) if st['calls'] else float('nan'):.1f}, "
                      f"{np.mean(st['seconds']):.2f} s/episode per worker, failed: {st['failed'] or 'none'}")
            else:
                print(f"{task}: all {st['done']} episodes already recorded")
        print(f"wall time {time.perf_counter() - t0:.1f} s")
    except (ValueError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
