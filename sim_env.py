"""The simulator the seven tasks run in (the paper ran Isaac Sim; see README): read it beside ACT's
sim_env.py and scripted_policy.py.

The low-poly Franka Panda, SimConfig, the Task interface, Env (reset, step, cameras, tactile pads, exact
IK), scene building blocks (boxes, cylinders, box-union holes), the scripted experts' primitives (Cartesian
moves, force-limited grasps, servoing a held object's tip), and running an expert or replaying actions.
The tasks themselves are in sim_tasks.py, the demo recorder in record_demos.py.

Rates: physics 240 Hz, policy 10 Hz (24 physics steps per policy
call), one stored demo frame every 2 policy calls, so frame t is the
observation of policy call 2t and Eq. 2 (tau_ref = floor(p / 2)) aligns exactly.
An action is 7 arm joint position targets (rad) + the gripper opening width (m).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import re
import tempfile
from dataclasses import dataclass, field
from typing import Any, Callable, Iterator

import numpy as np
import pybullet as p
import pybullet_data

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

    Rendering cost is set by triangle count, and the collision meshes have
    far fewer triangles than the stock visual meshes (frames/s of each:
    reports/speed/README.md). The file is derived at run time from the installed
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
    lowpoly: bool = True                  # collision meshes as visuals: faster rendering, same kinematics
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


# ----------------------------------------------------------------------------- the task interface

class Task:
    """One task: scene, seeded randomisation, predicate, horizon, cameras, expert.

    Subclasses set the class attributes (name, head_camera, ...) and implement build / predicate / expert.
    build() may only draw random numbers from the rng it is given (seeded by
    the episode), so the same seed always rebuilds the same scene; it returns
    a dict of whatever the predicate and the expert need (body ids, targets).
    """
    name: str = ""
    title: str = ""                       # its row name in Table 1 and every table
    # Sec. IV-A: demos 0-49 train, 50-99 evaluate; ours: 100-119 are the development episodes on which
    # recipes and settings are chosen, so that 50-99 are never looked at before the final run
    splits: dict[str, range | tuple[int, ...]] = {"train": range(0, 50), "dev": range(100, 120),
                                                  "eval": range(50, 100)}
    # display name -> (scene key, link or None for the whole body) of each body whose pose the predicate
    # judges: tools/audit.py checks that each is visible to the head camera at the training image size
    decisive: dict[str, tuple[str, int | None]] = {}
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

    def pre_move(self, env: "Env", rng: np.random.Generator) -> Iterator[np.ndarray]:
        """UniVTAC's pre_move (task version 3): scripted moves run inside Env.reset after the scene settles,
        recorded by no one, so an episode's first frame is where they end (the object in hand near its
        target). Yields one (8,) action per policy call; may read simulator state and draw from `rng` (the
        episode's, after build). Version 2 tasks have none: their demos start with the arm at home."""
        return iter(())

    def early_stop(self, env: "Env") -> bool:
        """A failure that ends the episode at once (UniVTAC's check_early_stop: a crushing press, a slip out
        of the hand); checked after every call. Default: never."""
        return False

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
        went; a version 3 task: that its early stop ended the episode); otherwise None."""
        return {"early_stop": True} if env.failed else None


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
        self.failed = False               # the task's early stop fired (latched until the next reset)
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
        rng = np.random.default_rng(self.seed)
        self.scene = self.task.build(self, rng)
        self.num_world_bodies = p.getNumBodies(physicsClientId=c)
        self.tactile_sensors = ()
        self.calls = self.streak = 0
        self.failed = False
        self.last_action = np.array(list(PANDA_HOME) + [PANDA_MAX_WIDTH], np.float32)
        for _ in range(self.sim.settle_calls):
            self._apply(self.last_action)
        for a in self.task.pre_move(self, rng):
            self.last_action = np.asarray(a, np.float32)
            self._apply(self.last_action)
            if render:                    # the markers' shear counts from the contact's onset, here in pre_move
                self.track_tactile()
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
        self.failed = self.failed or bool(self.task.early_stop(self))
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

    def finished(self, horizon: int | None = None) -> bool:
        """The episode is over: success, an early-stop failure, or `horizon` calls (default the task's) used."""
        return self.success() or self.failed or self.calls >= (self.horizon if horizon is None else horizon)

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

    def pad_press(self) -> float:
        """The deepest press into either finger pad (m), UniVTAC's press depth: pybullet's contact
        penetration of any body into the finger links at the last collision pass, the overlap the gel image
        is rendered from (the gel surface is the collision surface, tactile.panda_pad), read without
        rendering."""
        depths = [-pt[8] for link in PANDA_FINGER_JOINTS
                  for pt in p.getContactPoints(self.robot, linkIndexA=link, physicsClientId=self.client)]
        return max([0.0, *depths])

    def camera_view(self, name: str) -> tuple[list, list]:
        """(view, projection) matrices of a camera: cam_high is fixed, cam_wrist rides on the hand."""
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
        return view, p.computeProjectionMatrixFOV(fov, w / h, 0.02, 3.0)

    def render_camera(self, name: str) -> np.ndarray:
        """(H, W, 3) uint8 from TinyRenderer."""
        h, w = self.sim.image_size
        view, proj = self.camera_view(name)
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


def set_pad_spinning_friction(env: Env, value: float) -> None:
    """Both finger pads' torsional friction (pybullet's spinningFriction, m). The Panda URDF's 0.1 m lets
    nothing turn between the pads; the in-hand pivot tasks lower it (reports/tasks/README.md)."""
    for link in PANDA_FINGER_JOINTS:
        p.changeDynamics(env.robot, link, spinningFriction=value, physicsClientId=env.client)


def grip_force(env: Env, body: int) -> float:
    """The weaker finger's total normal force on `body` (N): what the grip can carry by friction."""
    return min(sum(pt[9] for pt in p.getContactPoints(env.robot, body, link, -1, physicsClientId=env.client))
               for link in PANDA_FINGER_JOINTS)


def force_step(env: Env, body: int, width: float, target: float, gain: float, lo: float, hi: float) -> float:
    """One call of a grip-force servo: the commanded width moves by gain x (the weaker pad's normal force
    minus `target` N), clipped to [lo, hi] m."""
    return width + float(np.clip(gain * (grip_force(env, body) - target), lo, hi))


def close_lightly(env: Env, body: int, force: float, close_step: float = 0.002, gain: float = 2e-5,
                  settle_calls: int = 3) -> Iterator[np.ndarray]:
    """UniVTAC's adaptive close to a light press: close `close_step` m a call until both pads touch `body`,
    then servo the weaker pad's normal force to `force` N from 0.3 mm inside the measured width (grasp()
    instead presses with the fingers' full 20 N)."""
    width = float(env.last_action[7])
    while width > 0.0 and len(env.finger_contacts(body)) < 2:
        width = max(0.0, width - close_step)
        yield action(env.last_action[:7], width)
    width = float(env.qpos()[7]) - 3e-4
    for _ in range(settle_calls):
        width = force_step(env, body, width, force, gain, -5e-5, 5e-5)
        yield action(env.last_action[:7], width)


def with_grip_force(env: Env, body: int, force: float, moves: Iterator[np.ndarray], gain: float = 2e-5,
                    regrip_step: float = 5e-4) -> Iterator[np.ndarray]:
    """The arm motion of `moves` with the grip's normal force servoed to `force` N instead of their width:
    a light grip that carries `body` but lets it turn between the pads (the slip UniVTAC's gel gives at a
    fixed width); a pad that loses contact closes by `regrip_step` m a call."""
    width = float(env.last_action[7])
    for a in moves:
        if len(env.finger_contacts(body)) < 2:
            width -= regrip_step
        else:
            width = force_step(env, body, width, force, gain, -5e-5, 5e-5)
        yield action(a[:7], width)


def gravity_rotate(env: Env, body: int, hold_force: float = 1.2, gain: float = 2e-5, max_calls: int = 100,
                   still_calls: int = 8, near_deg: float = 12.0) -> Iterator[np.ndarray]:
    """UniVTAC's gravity_rotate: loosen the grip until the held body swings its z axis up under gravity,
    pivoting between the pads (controlled slip), then stop.

    UniVTAC loosens 0.1 mm a step while the object does not turn and tightens while it turns with the
    press under 0.1 mm; its gel makes the press, and so the grip, fall gradually with the width. Our pads
    are pybullet's soft contact on rigid fingers, where 0.1 mm of width moves the grip from holding the
    bottle to dropping it (reports/tasks/README.md), so the regulator servos the weaker pad's normal force
    (the simulator's, which an expert may read) to `hold_force`, about 1.5x the force whose friction just
    carries the bottle: light enough for the pads' torsional friction to let it turn. Each call the
    commanded width moves by gain x (force error), clipped to [-0.02, +0.1] mm, from 0.5 mm inside the
    measured width; while the body does not turn, the force asked for falls by 0.02 N a call (after 5
    calls, to 0.75 x hold_force at the least). Stops as UniVTAC's does (the axis within 0.05 rad of up, or
    swinging back past it), or once it has not turned for `still_calls` calls within `near_deg` of up, or
    after `max_calls`.
    """
    def tilt() -> float:
        return math.acos(float(np.clip(axis_z(env, body)[2], -1.0, 1.0)))

    width = float(env.qpos()[7]) - 5e-4
    prev, still = tilt(), 0
    for _ in range(max_calls):
        theta = tilt()
        if theta < 0.05 or theta > prev + 0.005 or len(env.finger_contacts(body)) < 2:
            return
        still = still + 1 if prev - theta < 0.005 else 0
        if still >= still_calls and theta < math.radians(near_deg):
            return
        target = max(0.75 * hold_force, hold_force - 0.02 * max(0, still - 5))   # stuck: ask for a lighter grip
        width = force_step(env, body, width, target, gain, -2e-5, 1e-4)
        prev = theta
        yield action(env.last_action[:7], width)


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

def held_offset(env: Env, body: int, link: int | None = None) -> tuple[tuple, tuple]:
    """Pose (pos, quat) of a grasped body (or of its `link`) in the grasp-target frame, measured."""
    ee_p, ee_o = env.link_pose()
    inv_p, inv_o = p.invertTransform(list(ee_p), list(ee_o))
    if link is None:
        pos, orn = env.body_pose(body)
    else:
        pos, orn = p.getLinkState(body, link, physicsClientId=env.client)[4:6]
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
    while not env.finished():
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
