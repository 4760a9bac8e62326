"""The seven contact-rich tasks (put_shelf, pull_out_key, lift_bottle, insert_hdmi, insert_hole, insert_tube,
lift_can: the paper's order) and the positive control, each a scene with seeded randomisation, a success
predicate and a scripted expert, built on sim_env.py; and the registry every "all" reads.

`python sim_tasks.py ...` is the recorder's command (record_demos.py): list the tasks, record verified
demos, write expert GIFs.
"""
from __future__ import annotations

import math
import sys
from typing import Iterator

import numpy as np
import pybullet as p

from sim_env import (PANDA_MAX_WIDTH, Env, SimConfig, Task, add_box, add_compound, add_cylinder, add_hole,
                     aligned_orn, axis_z, box_urdf_link, cached_text_file, close_lightly, contact_with, frame_axes,
                     grasp, grasp_pose_for, grasp_xy, gravity_rotate, held_offset, hold, hold_still, lift, line,
                     move_to, point_in_world, pressing, quat, release, rotate_about, servo_held,
                     set_pad_spinning_friction, tilt_deg, top_down, with_grip_force)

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


def get_task(name: str) -> Task:
    if name in TASKS:
        return TASKS[name]
    if name in CONTROLS:
        return CONTROLS[name]
    raise ValueError(f"unknown task {name!r}; valid tasks: {', '.join(TASKS)}; controls: {', '.join(CONTROLS)}")


def make_env(task: str, sim: SimConfig | None = None) -> "Env":
    return Env(get_task(task), sim or SimConfig())



# ----------------------------------------------------------------------------- tasks

BOTTLE_RGBA = (0.15, 0.35, 0.85, 1)


class Shelf(Task):
    """The bottle and shelf of Put Shelf and of its positive control: geometry, the compartment and the
    placement clauses, shared by both.

    A compartment: board top at z = 0.05, inner width 0.096, side walls and a back wall 0.08 high. The
    bottle: radius 0.028, height 0.13, 0.2 kg.
    """
    decisive = {"bottle": ("bottle", None), "shelf board": ("board", None)}
    head_camera = dict(eye=(-0.150, 0.558, 0.848), target=(0.478, 0.031, 0.160), fov=25.0)
    radius, height, mass = 0.028, 0.13, 0.2
    board_z, depth, inner_half, wall_h = 0.05, 0.07, 0.048, 0.08
    max_tilt, max_speed = 15.0, 0.02
    tol: np.ndarray                                    # (x, y, z) of the bottle's centre from the target, m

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

    def add_bottle(self, env, xy) -> int:
        return add_cylinder(env, (*xy, self.height / 2), self.radius, self.height, BOTTLE_RGBA, self.mass)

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


@register
class PutShelf(Shelf):
    """Tilt a held bottle with the hand, let it swing upright between the pads, put it into the shelf.

    Version 3 (UniVTAC's episode, its envs/put_bottle_in_shelf.py): the bottle stands at (0.33, U(+-0.03));
    the compartment's centre at (0.48 + U(+-0.05), 0) (UniVTAC: the bottle at (0.5, +-0.03), the shelf's
    place target 0.2 +- 0.05 m further out; ours 0.15 +- 0.05 m, within the Panda's reach with the hand
    pitched). pre_move, unrecorded, grasps the bottle from above U(0.11, 0.12) m over its base, the hand
    pitched U(+-10) degrees about the finger axis (UniVTAC's in-hand variation), fingers along y, closing
    until both pads touch and then pressing. The demo is the rest, UniVTAC's sequence but for the order of
    the carry: lift by U(0.15, 0.20) m; carry the bottle over the compartment (see expert); pitch the
    hand by 60 + U(0, 11.5) degrees about the finger axis, the fingers turning toward the robot (the
    bottle tilts with it); gravity_rotate (loosen until the bottle hangs upright, pivoting between the
    pads); grip again; lower it onto the board; open; lift the hand away.

    Success (predicate version 3), all at once and for 1 s (dwell_s) in a row, relative to the place
    target (the compartment centre on the board): |dx| < 0.02, |dy| < 0.1, |dz| < 0.02 (UniVTAC's; the
    side walls bound |dy| to 0.02), tilt under 15 degrees (UniVTAC's z . up > 0.965), and, as version 2,
    released (no robot link touches it) and slower than 2 cm/s. Version 2 (commit 2866535; the control
    keeps it) recorded the pick from the arm at home and asked |dy| < 0.01, |dz| < 0.01.
    Early stop (UniVTAC: a press over 8 mm): either pad pressed deeper than 3 mm (Env.pad_press), half
    our gel slab's depth range and over 4x the expert's full grip (UniVTAC's 8 mm lies beyond what our
    slab reads).

    Deviation: the pads' torsional friction. The Panda URDF gives the finger links spinningFriction 0.1 m,
    at which no grip that still carries the bottle lets it turn (reports/tasks/README.md); this task sets
    0.006 m on both pads (a torsional friction of a few millimetres of contact patch), with which the full
    grip holds the tilted bottle through a pitch at 0.15 rad/s and a lighter grip lets it swing.
    """
    name = "put_shelf"
    title = "Put Shelf"
    # Sec. IV-A: Put Shelf trains on 0-39 and keeps 40-49 for development (ours adds 100-119)
    splits = {"train": range(0, 40), "dev": (*range(40, 50), *range(100, 120)), "eval": range(50, 100)}
    horizon = 300                        # UniVTAC's step_lim; about 1.6x the expert's 165-200 calls (version 2: 150)
    predicate_version = "3"
    predicate_text = ("bottle within (x 0.02, y 0.1, z 0.02) of the compartment centre on the board, tilt < 15 deg, "
                      "released (no robot link), < 2 cm/s; for 1 s; early stop: a pad pressed > 3 mm")
    tol = np.array([0.02, 0.1, 0.02])
    pad_spinning_friction = 0.006        # m, on both finger pads (the URDF's 0.1 m holds any swing)
    pitch_speed = 0.15                   # rad/s: the full grip holds the tilted bottle through the pitch
    early_press = 0.003                  # m: a pad pressed deeper ends the episode
    settle_calls = 3

    def build(self, env, rng):
        set_pad_spinning_friction(env, self.pad_spinning_friction)
        xs, start = 0.48 + rng.uniform(-0.05, 0.05), (0.33, rng.uniform(-0.03, 0.03))
        w = self.inner_half
        board = self.add_shelf(env, xs, 0.0, w + 0.01, [side * (w + 0.005) for side in (-1, 1)])
        bottle = self.add_bottle(env, start)
        return dict(bottle=bottle, board=board, target=np.array([xs, 0.0, self.board_z + self.height / 2]),
                    held=bottle, fixture=board)

    def pre_move(self, env, rng):
        """UniVTAC's pre_move: grasp from above at the drawn height with the drawn pitch, press, settle; the
        lift and the pitch of the recorded part are drawn here too (the rng is the episode's)."""
        s = env.scene
        height, pitch = rng.uniform(0.11, 0.12), math.radians(rng.uniform(-10.0, 10.0))
        s["lift"], s["tilt"] = rng.uniform(0.15, 0.20), math.pi / 3 + 0.2 * rng.uniform()
        pos, _ = env.body_pose(s["bottle"])
        hand = rotate_about(top_down(0.0), (0.0, 1.0, 0.0), pitch)     # fingers along y, pitched about them
        g = np.array([pos[0], pos[1], height])
        yield from move_to(env, g + (0.0, 0.0, 0.08), hand, speed=0.3, width=PANDA_MAX_WIDTH)
        yield from move_to(env, g, hand, speed=0.1)
        yield from grasp(env, s["bottle"])
        yield from hold(env, self.settle_calls)
        s["start_grasp"], s["start_pitch"] = height, pitch

    def early_stop(self, env):
        return env.pad_press() > self.early_press

    def expert(self, env):
        """UniVTAC's sequence; ours carries the bottle over the compartment before the pitch (with the
        pads' soft contact a held bottle's tilt creeps while the hand translates, so the swing happens where
        the bottle is then only lowered)."""
        yield from self.over_the_shelf(env)
        yield from self.pitch(env)
        yield from gravity_rotate(env, env.scene["bottle"], near_deg=self.max_tilt)
        yield from grasp(env, env.scene["bottle"])        # grip again: both pads touch, so it presses at once
        yield from self.place(env)

    def over_the_shelf(self, env):
        """Lift by the drawn height, then carry the bottle's centre over the target, 2 cm above the walls."""
        s = env.scene
        yield from lift(env, s["lift"], speed=0.15)
        pos, _ = env.body_pose(s["bottle"])
        hand_p, _ = env.fk(env.last_action[:7])
        over = self.board_z + self.wall_h + 0.02 + self.height / 2
        yield from move_to(env, hand_p + (s["target"][0] - pos[0], s["target"][1] - pos[1], over - pos[2]), speed=0.1)

    def pitch(self, env):
        """Pitch the hand by the drawn angle about the finger axis (the bottle tilts with it), then settle."""
        hand_p, hand_o = env.fk(env.last_action[:7])
        yield from move_to(env, hand_p, rotate_about(hand_o, (0.0, 1.0, 0.0), env.scene["tilt"]),
                           rot_speed=self.pitch_speed)
        yield from hold(env, 3)

    def place(self, env):
        """Put the bottle's base over the target, lower it until it touches the board, open, lift away."""
        s = env.scene
        b, (tx, ty, _) = s["bottle"], s["target"]
        base = point_in_world(env, b, (0.0, 0.0, -self.height / 2))
        hand_p, _ = env.fk(env.last_action[:7])
        yield from move_to(env, hand_p + (tx - base[0], ty - base[1], self.board_z + 0.01 - base[2]), speed=0.05)
        yield from move_to(env, env.fk(env.last_action[:7])[0] - (0.0, 0.0, 0.03), speed=0.02,
                           until=contact_with(env, b, s["board"]))
        yield from release(env, width=0.075, calls=4)
        yield from lift(env, 0.06)
        yield from hold_still(env)


@register_control
class PutShelfChoice(Shelf):
    """Positive control (not in the paper): Put Shelf version 2 with three identical compartments side by side.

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
    y in [-0.01, 0.01]; the bottle starts at x in [0.38, 0.45], y in
    [-0.12, 0.12], as in Put Shelf version 2, whose episode the control keeps
    (the pick recorded from the arm at home; the pads' torsional friction the
    URDF's). Success is Put Shelf's version 2 predicate, all at once and for 1 s
    in a row, relative to the target compartment's centre on the board:
    |dy| < 0.01, |dx| < 0.02, |dz| < 0.01, tilt under 15 degrees, released (no
    robot link touches the bottle) and slower than 2 cm/s; so a bottle placed in
    another compartment (0.106 away) fails.
    """
    name = "put_shelf_choice"
    title = "Put Shelf Choice (control)"
    horizon = 150
    predicate_text = ("Put Shelf's version 2 predicate relative to the target compartment (one of three, drawn from "
                      "the seed, shown by nothing in the scene)")
    tol = np.array([0.02, 0.01, 0.01])
    n_compartments = 3
    pitch = 2 * Shelf.inner_half + 0.01

    def build(self, env, rng):
        xs, ys = rng.uniform(0.56, 0.62), rng.uniform(-0.01, 0.01)
        start = (rng.uniform(0.38, 0.45), rng.uniform(-0.12, 0.12))
        goal = int(rng.integers(self.n_compartments))    # drawn last: nothing above depends on it
        if env.goal is not None:                         # forced (Env.reset's goal): the scene is drawn unchanged
            goal = env.goal
        k = self.n_compartments
        board = self.add_shelf(env, xs, ys, k * self.pitch / 2 + 0.005,         # the outer walls and k - 1 dividers
                               [(i - k / 2) * self.pitch for i in range(k + 1)])
        bottle = self.add_bottle(env, start)
        targets = [np.array([xs, ys + (i - (k - 1) / 2) * self.pitch, self.board_z + self.height / 2])
                   for i in range(k)]
        return dict(bottle=bottle, board=board, goal=goal, targets=targets, target=targets[goal])

    def outcome(self, env):
        """The goal and the compartment the bottle stands placed in now (the predicate's clauses; None: in none)."""
        s = env.scene
        placed = next((i for i, target in enumerate(s["targets"]) if self.placed_at(env, target)), None)
        return {"goal": s["goal"], "placed": placed}

    def expert(self, env):
        """Version 2's: pick the standing bottle from the arm at home, carry it in front of the compartment's
        opening, slide it in, lower it onto the board, release, lift away."""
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


@register
class PullOutKey(Task):
    """Turn a held key in its lock back to the slot's direction, past it and back, then pull it 3 cm out.

    The lock (a 5 cm cube) stands at (0.5, 0.0) +- 5 mm, yawed U(+-45) degrees
    (UniVTAC's); the key sits in it turned by U(-90, -45) degrees (UniVTAC's
    key_rotation). Version 3 (UniVTAC's episode): pre_move, unrecorded, grasps
    the key's bow from above U(10, 15) mm below its top (UniVTAC's grasp height
    noise) while it is still in the lock. The demo is the rest: turn it past the
    slot direction by U(0.09, 0.16) rad (UniVTAC's over_rotate), come back to
    it (closing the loop on the key's angle), pull. Version 2 started with the
    arm at home and the key turned 15-35 degrees either way. The key is an articulated
    body: a revolute joint (turn) and a prismatic joint (pull) with detent
    friction. The lock's free space, enforced exactly (`on_physics_step`): the
    key turns only while seated (out <= 0.5 mm) and slides out only within
    2 degrees of the slot direction; out of its seat, the slot's channel stops
    it turning. Version 1 used velocity motors as the lock: they gave way
    (6-19 N) to a straight pull, so an unturned key came out.

    Success (predicate version 3, the same clauses as version 2), all at once and for 1 s in a row:
      - the key is pulled out at least 0.03 m and within 2 degrees of the slot
        direction (so it was turned back first; it stays upright on its joints),
      - both fingers touch the key (the gripper still holds it).
    Early stop (UniVTAC's, for a key lost from the hand): the grasp point more
    than 3 cm from where it held the bow.
    """
    name = "pull_out_key"
    title = "Pull Out Key"
    # closer than the others, so the bow's 15-35 deg shows (~34 px): the gripper is out of frame above 0.2 m
    head_camera = dict(eye=(0.129, 0.320, 0.480), target=(0.490, 0.017, 0.085), fov=25.0)
    horizon = 130                                     # about 2x the expert's 52-67 calls (version 2: 150)
    predicate_version = "3"
    predicate_text = ("key pulled >= 3 cm and within 2 deg of the slot direction (the lock lets it out only there), "
                      "both fingers on the key; for 1 s; early stop: the hand 3 cm off the bow")
    lock_top, bow_half = 0.05, (0.015, 0.003, 0.015)
    unlock_deg, pull_goal, seat_depth = 2.0, 0.03, 0.0005
    turn_limit, pull_limit = 1.75, 0.06               # rad, m: the joints' ranges, held exactly too
    turn_range_deg, lock_yaw_deg = (45.0, 90.0), 45.0 # the key starts turned -U(45, 90); the lock yawed U(+-45)
    grasp_depth_range = (0.010, 0.015)                # grasp target below the bow's top (m)
    over_rotate = (0.09, 0.16)                        # rad past the slot direction, then back
    lost_dist = 0.03
    turn_friction, pull_friction = 0.15, 1.0          # N m, N: detent friction
    TURN, PULL = 0, 1
    decisive = {"key": ("lock", PULL), "lock": ("lock", -1)}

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
        xy = (0.5 + rng.uniform(-0.005, 0.005), rng.uniform(-0.005, 0.005))
        yaw = math.radians(rng.uniform(-self.lock_yaw_deg, self.lock_yaw_deg))
        theta0 = -math.radians(rng.uniform(*self.turn_range_deg))
        lock = p.loadURDF(self.urdf(), (*xy, 0.0), quat((0.0, 0.0, yaw)).tolist(), useFixedBase=True,
                          physicsClientId=env.client)
        p.resetJointState(lock, self.TURN, theta0, physicsClientId=env.client)
        p.changeDynamics(lock, self.PULL, lateralFriction=1.0, physicsClientId=env.client)   # the key link
        for joint, friction in ((self.TURN, self.turn_friction), (self.PULL, self.pull_friction)):   # detents
            p.setJointMotorControl2(lock, joint, p.VELOCITY_CONTROL, targetVelocity=0.0, force=friction,
                                    physicsClientId=env.client)
        return dict(lock=lock, xy=np.array(xy), yaw=yaw, key_out=False, limits=None, held=lock, held_link=self.PULL)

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
        """Grasp-target position on the key's bow (the episode's grasp depth below its top) and the key's angle
        in the world (the hand's yaw)."""
        s = env.scene
        theta = s["yaw"] + self.key_state(env)[0]
        x, y = grasp_xy(s["xy"], theta, self.grasp_offset)
        return np.array([x, y, self.lock_top + 0.005 + 2 * self.bow_half[2] - s["grasp_depth"]]), theta

    def grasp_key(self, env) -> Iterator[np.ndarray]:
        """Approach from above along the key's angle and close on its bow."""
        pos, theta = self.grasp_pose(env)
        yield from move_to(env, pos + (0.0, 0.0, 0.08), top_down(theta), width=PANDA_MAX_WIDTH)
        yield from move_to(env, pos, speed=0.08)
        yield from grasp(env, env.scene["lock"], link=self.PULL)

    def pre_move(self, env, rng):
        """Grasp the key's bow at the drawn depth, still in the lock; draw the expert's over-rotation."""
        s = env.scene
        s["grasp_depth"] = float(rng.uniform(*self.grasp_depth_range))
        s["over_rotate"] = float(rng.uniform(*self.over_rotate))
        yield from self.grasp_key(env)
        yield from hold(env, 3)
        s["grip_point"] = env.link_pose()[0] - self.key_position(env)

    def early_stop(self, env):
        """The key left the hand: the grasp point moved lost_dist from where it held the bow."""
        s = env.scene
        offset = env.link_pose()[0] - self.key_position(env)
        return bool(np.linalg.norm(offset - s["grip_point"]) > self.lost_dist)

    def key_position(self, env) -> np.ndarray:
        """World position of the key link's frame."""
        return np.array(p.getLinkState(env.scene["lock"], self.PULL, physicsClientId=env.client)[0])

    def expert(self, env):
        s = env.scene
        (x, y, grasp_z), yaw = self.grasp_pose(env)
        theta, _ = self.key_state(env)
        # past the slot direction by over_rotate, then back to it, correcting from the key's measured angle
        # (the grip is compliant, so a turn undershoots)
        yaw += -theta + math.copysign(s["over_rotate"], -theta)
        yield from move_to(env, (x, y, grasp_z), top_down(yaw), rot_speed=0.5)
        yield from hold(env, 2)
        for _ in range(5):
            theta, _ = self.key_state(env)
            if abs(math.degrees(theta)) < 0.3 * self.unlock_deg:
                break
            yaw -= theta
            yield from move_to(env, (x, y, grasp_z), top_down(yaw), rot_speed=0.5)
            yield from hold(env, 2)
        # the hand now leads the key by the grip's twist, which would turn it off the slot direction once it
        # leaves its seat: loosen, line the hand up with the key, grip again (a regrasp), then pull
        yield from hold(env, 2, width=float(env.qpos()[7]) + 0.004)
        _, key_yaw = self.grasp_pose(env)
        yield from move_to(env, (x, y, grasp_z), top_down(key_yaw), rot_speed=0.5)
        yield from grasp(env, s["lock"], link=self.PULL)
        yield from move_to(env, (x, y, grasp_z + 0.045), speed=0.03)
        yield from hold_still(env)



class SwingUp(Task):
    """A lying cylinder stood up by UniVTAC's gripper_rotate, the skill Lift Bottle and Lift Can share.

    pre_move, unrecorded, brings the open hand down from above over the point `grasp_from_base` along the
    axis from the base (the end that stays down), the fingers across the axis, pitched by the drawn
    `pitch_deg` about the finger axis (UniVTAC's in-hand variation). The demo starts with the light grip
    (sim_env.close_lightly) and gripper_rotate: the grasp point swung swing_deg about the object's lateral
    axis through its base in swing_moves moves, the hand's orientation fixed, so the object turns between
    the pads as its top end rises (sim_env.with_grip_force keeps the grip light through the swing).

    Deviations (both tasks): the pads' torsional friction (pybullet's spinningFriction; the Panda URDF's
    0.1 m lets nothing turn in the hand, reports/tasks/README.md) is 0.006 m, as on Put Shelf; the light
    grip is a force servo (the weaker pad's normal force held at grip_n), where UniVTAC closes to a 0.2 mm
    press and holds that width, its gel giving the compliance our rigid pads lack. With that grip the
    object swings to hang from the pads, its base off the table, so ours grips again and lowers it until
    it touches the table before opening (UniVTAC's base stays down).
    """
    cameras = ("cam_high",)
    # from the robot's left, over the swing (version 2's Lift Can camera, behind the shoulder, sees the hand
    # over the can instead of the can: 3 px at the first frame)
    head_camera = dict(eye=(0.062, 0.640, 0.899), target=(0.481, 0.042, 0.169), fov=25.0)
    height: float
    grasp_from_base: float               # m along the axis from the base to the grasp point
    grasp_below_axis = 0.0               # m: the grasp point under the axis, but no lower than min_grasp_z
    min_grasp_z = 0.02                   # m: lower, the pitched fingertips meet the table before the object
    pitch_deg: tuple[float, float]       # the hand's drawn pitch about the finger axis
    open_margin = 0.006                  # m: each open pad's distance from the object at the first frame
    pad_spinning_friction = 0.006        # m, on both finger pads
    grip_n, swing_deg, swing_moves, swing_speed = 4.0, 70.0, 4, 0.05
    min_cos, max_speed = 0.99, 0.02

    def lay(self, env, base, yaw: float, radius: float, mass: float, rgba) -> int:
        """The lying cylinder, its base centre at `base`, its axis (base -> top) yawed `yaw` from -x. Its
        scene's 'fixture' is the table: whether it touches it (stands, or hangs from the pads) is the contact
        state tools.touch_signal probes."""
        set_pad_spinning_friction(env, self.pad_spinning_friction)
        axis = np.array([-math.cos(yaw), -math.sin(yaw), 0.0])          # toward the robot
        # the local z axis along `axis`; rolling friction: a lying cylinder drifts into a roll otherwise
        return add_cylinder(env, np.asarray(base) + axis * self.height / 2, radius, self.height, rgba, mass,
                            orn=quat((0.0, -math.pi / 2, yaw)), rolling_friction=0.002)

    def base(self, env) -> np.ndarray:
        return point_in_world(env, env.scene["held"], (0.0, 0.0, -self.height / 2))

    def pre_move(self, env, rng):
        """UniVTAC's pre_move: the open hand over the grasp point at the drawn pitch, fingers across the axis."""
        s = env.scene
        pitch = math.radians(rng.uniform(*self.pitch_deg))
        base, top = self.base(env), point_in_world(env, s["held"], (0.0, 0.0, self.height / 2))
        g = base + (top - base) * self.grasp_from_base / self.height
        g[2] = max(g[2] - self.grasp_below_axis, self.min_grasp_z)
        lateral = np.array([-math.sin(s["yaw"]), math.cos(s["yaw"]), 0.0])
        hand = rotate_about(top_down(s["yaw"]), lateral, pitch)        # fingers along `lateral`, pitched about it
        width = min(2 * s["radius"] + 2 * self.open_margin, PANDA_MAX_WIDTH)
        # over the grasp point first, then pitched there: in one move with the pitch the IK can jump branch
        # and the arm sweep the object off the table
        yield from move_to(env, g + (0.0, 0.0, 0.08), top_down(s["yaw"]), speed=0.3, width=width)
        yield from move_to(env, g + (0.0, 0.0, 0.08), hand, rot_speed=1.0)
        yield from move_to(env, g, hand, speed=0.1)
        yield from hold(env, 3)
        s["start_pitch"], s["lateral"] = pitch, lateral

    def lowest_end(self, env) -> float:
        """Height (m) of the lower of the object's two end centres."""
        held = env.scene["held"]
        return min(point_in_world(env, held, (0.0, 0.0, side * self.height / 2))[2] for side in (-1, 1))

    def upright(self, env) -> bool:
        return abs(axis_z(env, env.scene["held"])[2]) > self.min_cos

    def stands_alone(self, env) -> bool:
        """Released (no robot link touches it) and slower than max_speed: it stands by itself."""
        held = env.scene["held"]
        return env.released(held) and env.body_speed(held) < self.max_speed

    def swing(self, env):
        """The light grip, then gripper_rotate under it."""
        held = env.scene["held"]
        yield from close_lightly(env, held, self.grip_n)
        yield from with_grip_force(env, held, self.grip_n, self.gripper_rotate(env))

    def gripper_rotate(self, env):
        """UniVTAC's gripper_rotate: swing the grasp point about the lateral axis through the base by
        swing_deg in swing_moves moves, the hand's orientation fixed."""
        s = env.scene
        pivot = self.base(env)
        ee, eo = env.fk(env.last_action[:7])
        for i in range(1, self.swing_moves + 1):
            turn = rotate_about((0.0, 0.0, 0.0, 1.0), s["lateral"], math.radians(self.swing_deg) * i / self.swing_moves)
            yield from move_to(env, pivot + frame_axes(turn) @ (ee - pivot), eo, speed=self.swing_speed)

    def set_down(self, env, width: float):
        """Lower the hanging object until it touches the table, open to `width`, lift the hand away."""
        held = env.scene["held"]
        ee, _ = env.fk(env.last_action[:7])
        yield from move_to(env, ee - (0.0, 0.0, self.lowest_end(env) + 0.005), speed=0.02,
                           until=contact_with(env, held, env.table))
        yield from release(env, width=width, calls=4)
        yield from lift(env, 0.05)
        yield from hold_still(env)


@register
class LiftBottle(SwingUp):
    """Stand a lying bottle up against a wall by swinging it about its base while it turns between the pads.

    Version 3 (UniVTAC's episode, its envs/lift_bottle.py): a fixed wall (face at x = 0.60); the bottle
    (radius 0.028, height 0.13, 0.2 kg) lies on its side, base toward the wall, its base centre at
    (wall - 0.08 + U(+-0.01), U(+-0.05)) and its axis yawed U(+-10) degrees (UniVTAC's offsets from its
    wall's origin; our wall centre is 1 cm behind its face). SwingUp's pre_move: the grasp point 11 cm from
    the base (near the neck; UniVTAC's 13 cm on its longer bottle), the pitch U(-15, 0) degrees, each open
    pad 6 mm off the bottle (UniVTAC leaves its gripper open). The demo is the rest, UniVTAC's sequence:
    SwingUp's swing; then, if the bottle is still tilted, the hand pitched 30 degrees about the grasp point,
    and if its base is over 1 cm short of the target, the bottle moved toward the wall by (target x - base x
    + 0.02) (UniVTAC's mid-check and fallback, after our second grip); SwingUp's set-down.

    Success (predicate version 3), all at once and for 1 s (dwell_s) in a row, on the base centre against
    the target (wall - 0.08, 0) on the table: dx > -0.02, |dy| < 0.1, |dz| < 0.002 (UniVTAC's 1 mm, plus
    our contact's settling), axis . z > 0.99 (UniVTAC's), and, as version 2, released (no robot link) and
    slower than 2 cm/s. Early stop (UniVTAC's): the bottle still lying (its axis within 8.1 degrees of
    horizontal; UniVTAC tests the axis against -x, which its own yaw noise can miss) after 60 % of the
    horizon (UniVTAC's 300 of 500 actions). Version 2 (commit decd6bd) carried a standing bottle from a free
    start to a random spot at a random wall.
    """
    name = "lift_bottle"
    title = "Lift Bottle"
    decisive = {"bottle": ("bottle", None), "wall": ("wall", None)}
    horizon = 150                        # about 1.7x the expert's 83-90 calls
    predicate_version = "3"
    predicate_text = ("bottle base within dx > -0.02, |dy| < 0.1, |dz| < 0.002 of the target 8 cm before the wall, "
                      "axis.z > 0.99, released (no robot link), < 2 cm/s; for 1 s; early stop: still lying at 60 % of the horizon")
    radius, height, mass = 0.028, 0.13, 0.2
    wall_face, target_back = 0.60, 0.08
    grasp_from_base, pitch_deg = 0.11, (-15.0, 0.0)
    min_dx, max_dy, z_tol = -0.02, 0.1, 0.002
    lying_sin, lying_after = math.sin(math.radians(8.1)), 0.6

    def build(self, env, rng):
        wall_x = self.wall_face + 0.01
        target = np.array([wall_x - self.target_back, 0.0, 0.0])
        base = np.array([target[0] + rng.uniform(-0.01, 0.01), rng.uniform(-0.05, 0.05), self.radius])
        yaw = rng.uniform(-math.pi / 18, math.pi / 18)
        wall = add_box(env, (wall_x, 0.0, 0.06), (0.01, 0.22, 0.06), (0.55, 0.55, 0.6, 1))
        bottle = self.lay(env, base, yaw, self.radius, self.mass, BOTTLE_RGBA)
        return dict(bottle=bottle, wall=wall, target=target, held=bottle, fixture=env.table, yaw=yaw,
                    radius=self.radius)

    def early_stop(self, env):
        return (env.calls >= self.lying_after * self.horizon
                and abs(axis_z(env, env.scene["bottle"])[2]) < self.lying_sin)

    def predicate(self, env):
        d = self.base(env) - env.scene["target"]
        return bool(d[0] > self.min_dx and abs(d[1]) < self.max_dy and abs(d[2]) < self.z_tol
                    and axis_z(env, env.scene["bottle"])[2] > self.min_cos and self.stands_alone(env))

    def expert(self, env):
        yield from self.swing(env)
        yield from grasp(env, env.scene["bottle"])   # grip again: the bottle hangs from the pads
        yield from self.finish(env)

    def finish(self, env):
        """From the second grip on: straighten, set down."""
        yield from self.straighten(env)
        yield from self.set_down(env, width=2 * self.radius + 0.02)

    def straighten(self, env):
        """UniVTAC's mid-check and fallback: if the bottle is still tilted, pitch the hand 30 degrees about the
        grasp point; if its base is over 1 cm short of the target, move it toward the wall by (target x -
        base x + 0.02)."""
        s = env.scene
        if axis_z(env, s["bottle"])[2] <= self.min_cos:
            ee, eo = env.fk(env.last_action[:7])
            yield from move_to(env, ee, rotate_about(eo, s["lateral"], math.pi / 6), rot_speed=0.5)
        ee, _ = env.fk(env.last_action[:7])
        dx = s["target"][0] - self.base(env)[0]
        if dx > 0.01:
            yield from move_to(env, ee + (dx + 0.02, 0.0, 0.0), speed=0.05)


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
    """Carry a grasped object to its hole, align it and push it in.

    Subclasses build a scene dict with: held (body), fixture (body), mouth
    (3,), hole_orn (quaternion, z out of the hole), grasp_yaw (rad). They set
    the predicate's tolerances and the object geometry: tip_local (leading
    point), top_local, axis_local (the insertion axis, in the body frame),
    grasp_depth (grasp target below the top), symmetric (spin about the axis
    does not matter).

    The expert (contact-aware, reading simulator state like UniVTAC's scripted
    experts) has three parts. `pick`: top-down approach, force-limited grasp
    until both fingers touch, lift. `carry`: measure the object's pose in the
    hand and move its tip, axis aligned, to a point before the mouth. `insert`:
    servo the tip onto the axis, then push along it with a force limit; if the
    tip stops short (a jam), back off, re-servo and push again, at most
    `retries` times. Version 3 (UniVTAC's episodes) runs pick and carry in
    `pre_move`, unrecorded, to a start drawn per episode (`start_*`), and
    records `insert` alone (after a tilt onto the axis where the start is
    upright). Version 2 recorded all three from the arm at home (commit 2866535).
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
    # version 3 (UniVTAC's pre_move): the in-hand pose and the first frame's tip, drawn per episode
    start_pitch_deg = 0.0                # grasp pitched about the finger axis by U(+-this): an in-hand tilt
    start_standoff = 0.0                 # the tip this far before the mouth along the hole axis (m)
    start_offset = 0.0                   # ... and U(+-this) off the axis along each of the hole frame's x, y (m)
    start_offset_min = 0.0               # ... at least this far off along each (a signed offset, Insert Tube)
    start_aligned = True                 # the start's axis along the hole's (False: upright, the tip straight above)
    blind_first_push = False             # the recorded push starts straight on from the offset start (insert)
    jam_force = 8.0                      # N: the force limit of that blind push (a jam is felt early, before a slip)
    start_grasp_depth = None             # (lo, hi): the grasp target U(lo, hi) below the top (None: grasp_depth)
    early_slip = None                    # early stop: the object slid this far along its axis in the hand (m)
    settle_calls = 3                     # calls held still at the start, as UniVTAC's 20 unrecorded steps

    def tip_state(self, env: Env) -> tuple[float, float, float]:
        """(depth, lateral, cos) of the held object's tip against the hole frame (insertion_state)."""
        s = env.scene
        return insertion_state(env, s["held"], self.tip_local, self.axis_local, s["mouth"], s["hole_orn"])

    def inserted(self, env: Env) -> bool:
        """Tip within lateral_tol of the hole axis, >= depth_min past the mouth, axis cos > min_cos."""
        depth, lateral, cos = self.tip_state(env)
        return bool(lateral < self.lateral_tol and depth >= self.depth_min and cos > self.min_cos)

    def slip(self, env: Env) -> float:
        """In-hand slip along the axis (held_slip) from the grasp at the first frame (measured at the end of
        pre_move, UniVTAC's origin_inhand_pose)."""
        return held_slip(env, env.scene["held"], self.top_local, env.scene["start_depth"])

    def grasp_depth_now(self, env: Env) -> float:
        """How far the grasp target sits below the object's top, along its axis (m), touching or not."""
        top = point_in_world(env, env.scene["held"], self.top_local)
        return float((top - env.link_pose()[0]) @ frame_axes(env.body_pose(env.scene["held"])[1])[:, 2])

    def early_stop(self, env: Env) -> bool:
        """UniVTAC's early stop on in-hand slip: the object slid more than early_slip along its axis since the
        first frame (by pose alone, so a dropped object stops the episode too)."""
        return (self.early_slip is not None
                and abs(self.grasp_depth_now(env) - env.scene["start_depth"]) > self.early_slip)

    def predicate(self, env: Env) -> bool:
        """Inserted, and held by both fingers with less than slip_tol slip from the grasp (so it was pushed
        in by the hand, not dropped in)."""
        return self.inserted(env) and self.slip(env) < self.slip_tol

    def goal_orn(self, env: Env) -> np.ndarray:
        """The held body's orientation with its axis along the hole's (aligned_orn)."""
        return aligned_orn(env.body_pose(env.scene["held"])[1], self.axis_local, env.scene["hole_orn"],
                           self.symmetric)

    def pick(self, env: Env, hand, depth: float) -> Iterator[np.ndarray]:
        """Approach from 10 cm straight above with the hand oriented `hand`, grasp `depth` below the top, lift."""
        s = env.scene
        body = s["held"]
        top = point_in_world(env, body, self.top_local)
        g = np.array([*grasp_xy(top, s["grasp_yaw"], self.grasp_offset), top[2] - depth])
        yield from move_to(env, g + (0.0, 0.0, 0.10), hand, speed=0.3, width=PANDA_MAX_WIDTH)
        yield from move_to(env, g, hand, speed=0.1)
        yield from grasp(env, body)
        yield from lift(env, 0.12, speed=0.15)

    def carry(self, env: Env, tip_targets, goal) -> Iterator[np.ndarray]:
        """Move the held body, oriented `goal`, so its tip passes through `tip_targets` (in-hand pose measured)."""
        offset = held_offset(env, env.scene["held"])
        for tip, speed in tip_targets:
            body_pos = np.asarray(tip) - frame_axes(goal) @ np.asarray(self.tip_local)
            yield from move_to(env, *grasp_pose_for(offset, body_pos, goal), speed=speed)

    def insert(self, env: Env, goal) -> Iterator[np.ndarray]:
        """Servo the tip onto the axis above the mouth, push in with a force limit, back off and retry on a jam.

        blind_first_push (Insert Tube v3, UniVTAC's try_forward): the first push goes straight on along the
        axis from where the tip starts, off the axis by the drawn offset; on a jam the tip backs off the same
        way and the retries aim from the true pose, as UniVTAC's re-aim does.
        """
        s = env.scene
        body, fixture, mouth = s["held"], s["fixture"], np.asarray(s["mouth"])
        R = frame_axes(s["hole_orn"])
        axis = R[:, 2]
        aim = mouth + self.aim_offset * R[:, 0]
        above, inside = aim + self.hover * axis, aim - self.insert_depth * axis
        step = self.push_speed / env.sim.control_hz
        tip = point_in_world(env, body, self.tip_local)
        approach = line(tip, above, step)
        for attempt in range(1 + self.retries):
            blind = attempt == 0 and self.blind_first_push
            if blind:
                path = line(tip, tip - (self.start_standoff + self.insert_depth) * axis, step)
            else:
                yield from servo_held(env, body, self.tip_local, approach + [above] * self.servo_calls, goal)
                approach, path = [], line(above, inside, step)
            force = self.jam_force if blind else self.push_force
            yield from servo_held(env, body, self.tip_local, path, goal, until=pressing(body, fixture, force))
            yield from hold(env, 2)
            depth, _, _ = self.tip_state(env)
            if depth > self.insert_depth - 0.002:
                break
            back = line(point_in_world(env, body, self.tip_local), tip, step) if blind else line(aim - depth * axis, above, step)
            yield from servo_held(env, body, self.tip_local, back, goal)
        yield from hold_still(env)

    def pre_move(self, env: Env, rng: np.random.Generator) -> Iterator[np.ndarray]:
        """Version 3: pick with the drawn in-hand pitch and grasp depth, carry the tip to the drawn start (on
        the hole axis, or straight above the mouth and upright when not start_aligned), settle; note the grasp
        depth there (the slip's reference) and the orientation the insertion keeps."""
        s = env.scene
        pitch = math.radians(rng.uniform(-self.start_pitch_deg, self.start_pitch_deg))
        if self.start_offset_min:            # each U(min, max) in size with a random sign (Insert Tube)
            dx, dy = rng.uniform(self.start_offset_min, self.start_offset, size=2) * rng.choice((-1.0, 1.0), size=2)
        else:
            dx, dy = rng.uniform(-self.start_offset, self.start_offset, size=2)
        depth = self.grasp_depth if self.start_grasp_depth is None else float(rng.uniform(*self.start_grasp_depth))
        frame = s["hole_orn"] if self.start_aligned else np.array([0.0, 0.0, 0.0, 1.0])
        R = frame_axes(frame)
        start = np.asarray(s["mouth"]) + self.start_standoff * R[:, 2] + dx * R[:, 0] + dy * R[:, 1]
        down = top_down(s["grasp_yaw"])
        yield from self.pick(env, rotate_about(down, frame_axes(down)[:, 1], pitch), depth)   # about the finger axis
        s["goal_orn"] = goal = self.goal_orn(env)
        start_orn = goal if self.start_aligned else aligned_orn(env.body_pose(s["held"])[1], self.axis_local,
                                                                frame, self.symmetric)
        yield from self.carry(env, [(start + 0.04 * R[:, 2], 0.3), (start, 0.1)], start_orn)
        yield from servo_held(env, s["held"], self.tip_local, [start] * self.servo_calls, start_orn)
        yield from hold(env, self.settle_calls)
        s["start_depth"] = self.grasp_depth_now(env)
        s["start_pitch"], s["start_offset"], s["start_grasp"] = pitch, (float(dx), float(dy)), depth

    def expert(self, env: Env) -> Iterator[np.ndarray]:
        """The recorded part: from an upright start, first tilt onto the hole's axis (the tip 5 cm out along
        it); then insert."""
        s = env.scene
        if not self.start_aligned:
            R = frame_axes(s["hole_orn"])
            aim = np.asarray(s["mouth"]) + self.aim_offset * R[:, 0]
            yield from self.carry(env, [(aim + 0.05 * R[:, 2], 0.1)], s["goal_orn"])
        yield from self.insert(env, s["goal_orn"])


PEG_RGBA = (0.85, 0.35, 0.15, 1)
FIXTURE_RGBA = (0.45, 0.47, 0.52, 1)


@register
class InsertHDMI(InsertionTask):
    """Plug a held HDMI-like plug into a tight port (UniVTAC Insert HDMI).

    Plug: a 14 x 4.6 x 10 mm tip (HDMI type A) under a 22 x 10 x 35 mm
    housing, 30 g, standing tip-down in a loose holder (4 mm clearance) at
    x in [0.43, 0.47], y in [-0.17, -0.13], yaw in [-20, 20] degrees. Port:
    14.8 x 5.4 mm, 12 mm deep (0.8 mm total clearance: a tight fit), its mouth
    6 cm above the table at (0.55, 0.12) +- 5 mm in x and y (UniVTAC's
    position noise), yaw 0.

    Version 3 (UniVTAC's episode): pre_move, unrecorded, grasps the plug 6 mm
    below its top with the hand pitched U(+-10 deg) about the finger axis (the
    in-hand tilt), lifts it, turns it to the port and brings its tip 1 cm above
    the mouth, U(+-5 mm) off the axis in x and y. The demo is the rest: servo
    onto the axis, push in. Version 2 recorded the pick from the holder too.

    Success (predicate version 3), all at once and for 1 s (dwell_s) in a row:
      - the plug tip's centre is within 5 mm of the port axis,
      - it is at least 5 mm inside the port (full insertion is 10 mm: within 5 mm of fully home),
      - the plug axis is within 8.1 degrees of vertical (cos > 0.99),
      - both fingers hold it and it slipped less than 1 cm along its axis from where it sat in the hand
        at the first frame (version 2: from the nominal grasp; UniVTAC asks the hand to stay above the
        port instead). No early stop (UniVTAC has none for this task).
    """
    name = "insert_hdmi"
    title = "Insert HDMI"
    decisive = {"plug": ("held", None), "port": ("fixture", None)}
    # version 3: close beside the port, level with it (UniVTAC also moves this task's head camera down to the
    # port), so the plug's few millimetres off the axis show at 64x64
    head_camera = dict(eye=(0.78, 0.34, 0.16), target=(0.55, 0.12, 0.075), fov=24.0)
    horizon = 45                       # about 2x the expert's 21-22 calls (version 2: 150, the pick included)
    predicate_version = "3"
    predicate_text = ("plug tip within 5 mm of the port axis, >= 5 mm deep (of 10), axis cos > 0.99, held, slip < 1 cm "
                      "from the first frame; for 1 s")
    tip, housing, mass = (0.014, 0.0046, 0.010), (0.022, 0.010, 0.035), 0.03
    clearance, port_depth, holder_clearance = 0.0008, 0.012, 0.004
    port_z, port_noise = 0.06, 0.005
    lateral_tol, depth_min, min_cos, slip_tol = 0.005, 0.005, 0.99, 0.01
    tip_local = (0.0, 0.0, -0.010)     # body frame at the tip/housing junction
    top_local = (0.0, 0.0, 0.035)
    grasp_depth = 0.006                # the housing top edge crosses the pads, as a plug's outline crosses a GelSight Mini
    symmetric = False
    insert_depth = 0.0098              # housing bottom just short of the port face: never crush the stop
    push_speed = 0.02
    push_force = 20.0
    start_pitch_deg, start_standoff, start_offset = 10.0, 0.010, 0.005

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
    """Insert a held peg 4 cm deep into a tilted square hole (UniVTAC Insert Hole).

    Peg: cylinder, radius 12 mm, length 12 cm, 0.1 kg, standing at x in
    [0.42, 0.48], y in [-0.18, -0.12]. Hole: 26 mm square (2 mm total
    clearance), 6 cm deep with a floor, in a 12 x 12 cm block on a post, its
    mouth 10 cm above the table at x 0.55 +- 0.02, y 0.12 +- 0.03 (UniVTAC's
    noise: +-2 cm x, +-3 cm y), its axis tilted 30 degrees about y, toward the
    robot or away from it (UniVTAC's choice of the slot's yaw, 0 or pi).

    Version 3 (UniVTAC's episode): pre_move, unrecorded, grasps the standing
    peg top-down U(9.5, 10) cm above its lower end (UniVTAC's grasp height),
    lifts it and holds it upright, its lower end 5 cm straight above the mouth.
    The demo is the rest: tilt onto the hole's axis, servo, push in. Version 2
    recorded the pick too, into an upright hole on the table.

    Success (predicate version 3), all at once and for 1 s (dwell_s) in a row:
      - the peg's lower end is within 1 cm of the hole axis,
      - it is at least 4 cm below the hole's mouth along the axis,
      - the peg axis is within 8.1 degrees of the hole axis (cos > 0.99),
      - both fingers hold it and it slipped less than 4 cm along its axis in the hand since the first frame.
    Early stop (UniVTAC's): more than 4 cm of that slip ends the episode as a failure.
    """
    name = "insert_hole"
    title = "Insert Hole"
    decisive = {"peg": ("held", None), "hole block": ("fixture", None)}
    head_camera = dict(eye=(-0.097, 0.514, 0.813), target=(0.485, 0.026, 0.175), fov=25.0)
    horizon = 100                        # about 2x the expert's 46-51 calls (version 2: 150, the pick included)
    predicate_version = "3"
    predicate_text = ("peg end within 1 cm of the tilted hole's axis, >= 4 cm deep, axis cos > 0.99, held, slip < 4 cm "
                      "from the first frame; for 1 s; early stop: slip > 4 cm")
    radius, length, mass = 0.012, 0.12, 0.1
    clearance, depth_hole, block, mouth_z, floor = 0.002, 0.06, 0.12, 0.10, 0.01
    tilt_deg = 30.0
    lateral_tol, depth_min, min_cos, slip_tol = 0.01, 0.04, 0.99, 0.04
    tip_local = (0.0, 0.0, -0.06)        # the cylinder's ends (body frame at its centre)
    top_local = (0.0, 0.0, 0.06)
    insert_depth = 0.05
    start_aligned, start_standoff = False, 0.05
    start_grasp_depth = (0.020, 0.025)   # below the 12 cm peg's top: 9.5-10 cm above its lower end
    early_slip = 0.04

    def build(self, env, rng):
        hole_xy = np.array([0.55 + rng.uniform(-0.02, 0.02), 0.12 + rng.uniform(-0.03, 0.03)])
        peg_xy = np.array([rng.uniform(0.42, 0.48), rng.uniform(-0.18, -0.12)])
        lean = 1.0 if rng.integers(2) else -1.0      # +1: the axis leans toward the robot (-x)
        hole_orn = quat((0.0, -lean * math.radians(self.tilt_deg), 0.0))
        side = 2 * self.radius + self.clearance
        wall = (self.block - side) / 2
        mouth = np.array([*hole_xy, self.mouth_z])
        fixture = add_hole(env, mouth, hole_orn, side, side, self.depth_hole, wall, self.floor, FIXTURE_RGBA)
        bottom = mouth - frame_axes(hole_orn)[:, 2] * (self.depth_hole + self.floor)
        add_box(env, (bottom[0], bottom[1], bottom[2] / 2), (0.03, 0.03, bottom[2] / 2), FIXTURE_RGBA)
        peg = add_cylinder(env, (*peg_xy, self.length / 2), self.radius, self.length, PEG_RGBA, self.mass)
        return dict(held=peg, fixture=fixture, mouth=mouth, hole_orn=hole_orn, grasp_yaw=0.0, lean=lean)


@register
class InsertTube(InsertionTask):
    """Insert a held tube 3 cm deep into a pitched slot after an offset first try (UniVTAC Insert Tube).

    Tube: cylinder, radius 10 mm, length 12 cm, 0.08 kg, standing at x in
    [0.42, 0.48], y in [-0.18, -0.12]. Slot: 22 mm square (2 mm total
    clearance), 5 cm deep with a floor, its mouth 10 cm above the table at
    x 0.55 +- 0.005, y 0.12 +- 0.01 (UniVTAC's noise), its axis pitched 30
    degrees toward the robot (UniVTAC's -pi/6).

    Version 3 (UniVTAC's episode): pre_move, unrecorded, grasps the standing
    tube top-down U(9.5, 10) cm above its lower end, lifts it, tilts it onto
    the slot's axis and brings its tip 2 mm short of the mouth, off the axis by
    U(1, 4) mm with a random sign along each of the slot frame's x and y. The
    demo is the rest: push straight on (a jam, for most offsets: the clearance
    is 1 mm a side), back off, re-aim from the true pose, push in. Version 2
    recorded the pick too, into a slot pitched 15-30 degrees.

    Success (predicate version 3), all at once and for 1 s (dwell_s) in a row:
      - the tube's lower end is within 5 mm of the slot axis,
      - it is at least 3 cm past the slot's mouth along the axis,
      - the tube axis is within 8.1 degrees of the slot axis (cos > 0.99, "upright" in the slot),
      - both fingers hold it and it slipped less than 3 cm along its axis in the hand since the first frame.
    Early stop (UniVTAC's): more than 3 cm of that slip ends the episode as a failure.
    Cameras: cam_high and cam_wrist.
    """
    name = "insert_tube"
    title = "Insert Tube"
    decisive = {"tube": ("held", None), "slot": ("fixture", None)}
    head_camera = dict(eye=(-0.060, 0.480, 0.798), target=(0.498, 0.011, 0.187), fov=25.0)
    cameras = ("cam_high", "cam_wrist")
    horizon = 100                        # about 2x the expert's longest episodes (a jam and a re-aim)
    predicate_version = "3"
    predicate_text = ("tube end within 5 mm of the 30 deg slot's axis, >= 3 cm deep, axis cos > 0.99, held, "
                      "slip < 3 cm from the first frame; for 1 s; early stop: slip > 3 cm")
    radius, length, mass = 0.010, 0.12, 0.08
    clearance, depth_slot, wall, mouth_z = 0.002, 0.05, 0.03, 0.10
    mouth_noise = (0.005, 0.01)          # m, x and y
    pitch_deg = 30.0
    lateral_tol, depth_min, min_cos, slip_tol = 0.005, 0.03, 0.99, 0.03
    tip_local = (0.0, 0.0, -0.06)        # the cylinder's ends (body frame at its centre)
    top_local = (0.0, 0.0, 0.06)
    insert_depth = 0.04
    start_standoff, start_offset_min, start_offset = 0.002, 0.001, 0.004
    start_grasp_depth = (0.020, 0.025)   # below the 12 cm tube's top: 9.5-10 cm above its lower end
    blind_first_push = True
    early_slip = 0.03

    def build(self, env, rng):
        nx, ny = self.mouth_noise
        mouth = np.array([0.55 + rng.uniform(-nx, nx), 0.12 + rng.uniform(-ny, ny), self.mouth_z])
        tube_xy = np.array([rng.uniform(0.42, 0.48), rng.uniform(-0.18, -0.12)])
        hole_orn = quat((0.0, -math.radians(self.pitch_deg), 0.0))   # slot axis (-sin, 0, cos): leans toward the robot
        side = 2 * self.radius + self.clearance
        fixture = add_hole(env, mouth, hole_orn, side, side, self.depth_slot, self.wall, 0.01, FIXTURE_RGBA)
        bottom = mouth - frame_axes(hole_orn)[:, 2] * (self.depth_slot + 0.01)
        add_box(env, (bottom[0], bottom[1], bottom[2] / 2), (0.03, 0.03, bottom[2] / 2), FIXTURE_RGBA)
        tube = add_cylinder(env, (*tube_xy, self.length / 2), self.radius, self.length, (0.2, 0.5, 0.85, 1),
                            self.mass)
        return dict(held=tube, fixture=fixture, mouth=mouth, hole_orn=hole_orn, grasp_yaw=0.0)


@register
class LiftCan(SwingUp):
    """Stand a lying can upright by swinging it up about one end, letting it swing upright between the pads
    if it still leans.

    Version 3 (UniVTAC's episode, its envs/lift_can.py): a can of diameter 4, 5 or 6 cm (drawn; height
    0.10, 0.12 kg: UniVTAC's height is not in its sources) lies on its side along x, its base end at
    (0.52 + U(+-0.02), U(+-0.05)) (UniVTAC: the can at (0.7 +- 0.02, +-0.05), out of our arm's reach with
    the hand pitched). SwingUp's pre_move: the grasp point 8.5 cm from the base, 1.5 cm from the top end
    (UniVTAC's 6.5 cm from its origin), 8 mm under the axis (UniVTAC's), the pitch U(-30, -10) degrees, the
    gripper open. The demo is the rest, UniVTAC's sequence: SwingUp's swing; if the can still leans
    (|axis . z| <= 0.95), sim_env.gravity_rotate until it hangs upright; then our second grip and
    SwingUp's set-down, the gripper opened fully.

    Success (predicate version 3), all at once and for 1 s (dwell_s) in a row: the can's lower end within
    1 cm of the table (UniVTAC's can z < 0.01), |axis . z| > 0.99 (UniVTAC's), and, as version 2,
    released (no robot link) and slower than 2 cm/s. Early stops (UniVTAC's): a pad pressed deeper than
    3 mm (Env.pad_press; UniVTAC's 8 mm lies beyond what our gel slab reads, as on Put Shelf), or the
    grasp point slid more than 5 cm along the can's axis since the pads first both touched it, with the
    can upright and in both pads. Version 2 (commit decd6bd) grasped the can across its middle from a free start and
    turned it with the hand.
    """
    name = "lift_can"
    title = "Lift Can"
    decisive = {"can": ("can", None)}
    cameras = ("cam_high", "cam_wrist")
    horizon = 270                        # about 1.7x the expert's longest (161 calls, gravity_rotate included)
    predicate_version = "3"
    predicate_text = ("can's lower end within 1 cm of the table, |axis.z| > 0.99, released (no robot link), < 2 cm/s; "
                      "for 1 s; early stop: a pad pressed > 3 mm, or a 5 cm slip along the upright can")
    height, mass = 0.10, 0.12
    diameters = (0.04, 0.05, 0.06)
    grasp_from_base, grasp_below_axis, pitch_deg = 0.085, 0.008, (-30.0, -10.0)
    grip_n = 2.0
    z_tol, lean_cos = 0.01, 0.95
    hang_deg = 20.0                      # gravity_rotate stops once the can is still this near upright: held 8 mm
                                         # under its axis, it hangs 13-19 degrees off vertical
    early_press, early_slip = 0.003, 0.05

    def build(self, env, rng):
        radius = float(rng.choice(self.diameters)) / 2
        base = np.array([0.52 + rng.uniform(-0.02, 0.02), rng.uniform(-0.05, 0.05), radius])
        can = self.lay(env, base, 0.0, radius, self.mass, (0.85, 0.25, 0.2, 1))
        return dict(can=can, held=can, fixture=env.table, radius=radius, yaw=0.0, grip_at=None)

    def grip_along(self, env) -> float:
        """The hand's grasp point along the can's axis from its base (m)."""
        ee, _ = env.link_pose()
        return float((ee - self.base(env)) @ axis_z(env, env.scene["can"]))

    def track(self, env):
        s = env.scene
        if s["grip_at"] is None and len(env.finger_contacts(s["can"])) == 2:
            s["grip_at"] = self.grip_along(env)

    def early_stop(self, env):
        s = env.scene
        slipped = (s["grip_at"] is not None and self.upright(env) and len(env.finger_contacts(s["can"])) == 2
                   and abs(self.grip_along(env) - s["grip_at"]) > self.early_slip)
        return slipped or env.pad_press() > self.early_press

    def predicate(self, env):
        return bool(self.lowest_end(env) < self.z_tol and self.upright(env) and self.stands_alone(env))

    def expert(self, env):
        can = env.scene["can"]
        yield from self.swing(env)
        if abs(axis_z(env, can)[2]) <= self.lean_cos:
            yield from gravity_rotate(env, can, near_deg=self.hang_deg)
        yield from grasp(env, can)                     # grip again: the can hangs from the pads
        yield from self.finish(env)

    def finish(self, env):
        """From the second grip on: set down, the gripper opened fully (UniVTAC's)."""
        yield from self.set_down(env, width=PANDA_MAX_WIDTH)


if __name__ == "__main__":
    import record_demos      # the recorder imports this module anew (as sim_tasks) and reads its registry
    sys.exit(record_demos.main())
