"""Can pybullet do Lift Bottle's gripper_rotate (UniVTAC's in-hand pivot)? A measurement, not a task.

UniVTAC's Lift Bottle (envs/lift_bottle.py) starts with the fingers open around a lying bottle, grasped
from above near its neck with a pitch noise of U(-15, 0) deg; the recorded part closes the grip and swings
the grasp point 70 deg about the bottle's y axis through its base in 4 moves, the hand's orientation held
fixed, so the bottle must turn in the hand while its base stays on the table. This script stages that on
our bottle (radius 28 mm, 13 cm, 0.2 kg) lying with its base 8 cm before the Lift Bottle wall (UniVTAC's
offset) and prints, per finger-pad torsional friction (pybullet's spinningFriction of links 9 and 10), the
bottle's tilt from vertical and its base height after the swing (upright on the table: 0 deg, 0 m).

    PYTHONPATH=. python reports/tasks/scripts/gripper_rotate_probe.py            # the figures in ../README.md

The table in ../README.md was measured at commit 2156ba1, when Lift Bottle was version 2 (the script stages
its own lying bottle and only reuses the task's wall). Its grip is grasp()'s full 20 N; the light,
force-servoed grip with which Lift Bottle version 3 swings the bottle upright is measured by
`swing_up.py`.
"""
from __future__ import annotations

import math

import numpy as np
import pybullet as p

from sim_env import (PANDA_FINGER_JOINTS, PANDA_MAX_WIDTH, Env, SimConfig, add_cylinder, frame_axes, grasp, hold,
                     move_to, rotate_about, top_down)
from sim_tasks import BOTTLE_RGBA, TASKS

SEEDS = range(100, 105)                     # development scene seeds; no policy is involved
SPINS = (0.1, 0.012, 0.005)                 # 0.1 m: the Panda URDF's (set explicitly: version 3 lowers it)
RADIUS, HEIGHT, MASS, WALL_X = 0.028, 0.13, 0.2, 0.60


def run(env: Env, *moves) -> None:
    """Step the env through each move (a generator of actions) in turn."""
    for move in moves:
        for act in move:
            env.step(act, render=False)


def probe(env: Env, seed: int, spin: float) -> tuple[float, float]:
    env.reset(seed, render=False)
    c, s, rng = env.client, env.scene, np.random.default_rng(seed)
    p.resetBasePositionAndOrientation(s["bottle"], [0, 1, 0.1], [0, 0, 0, 1], physicsClientId=c)   # out of the way
    p.resetBasePositionAndOrientation(s["wall"], [WALL_X + 0.01, 0, 0.06], [0, 0, 0, 1], physicsClientId=c)
    for link in PANDA_FINGER_JOINTS:
        p.changeDynamics(env.robot, link, spinningFriction=spin, physicsClientId=c)
    base = np.array([WALL_X - 0.08 + rng.uniform(-0.01, 0.01), rng.uniform(-0.05, 0.05), RADIUS])
    lying = p.getQuaternionFromEuler([0, -math.pi / 2, 0])        # axis along world -x: the neck toward the robot
    bottle = add_cylinder(env, base - (HEIGHT / 2, 0, 0), RADIUS, HEIGHT, BOTTLE_RGBA, MASS, orn=lying)
    for _ in range(30):
        p.stepSimulation(physicsClientId=c)
    g = base - (0.11, 0, 0)                                       # 11 cm from the base, at the axis' height
    hand = rotate_about(top_down(0.0), (0, 1, 0), math.radians(rng.uniform(-15, 0)))
    run(env, move_to(env, g + (0, 0, 0.10), hand, speed=0.3, width=PANDA_MAX_WIDTH), move_to(env, g, speed=0.1),
        grasp(env, bottle))
    ee, eo = env.fk(env.last_action[:7])
    for i in range(1, 5):                                         # gripper_rotate: 70 deg in 4 moves
        a = math.radians(70) * i / 4
        Ry = np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
        run(env, move_to(env, base + Ry @ (ee - base), eo, speed=0.1))
    run(env, hold(env, 3))
    pos, orn = env.body_pose(bottle)
    up = abs(frame_axes(orn)[2, 2])
    return math.degrees(math.acos(min(1.0, up))), pos[2] - up * HEIGHT / 2


def main() -> None:
    env = Env(TASKS["lift_bottle"], SimConfig())
    print("| pad spinningFriction | tilt from vertical after the swing (deg), per seed | base height (mm), per seed |")
    print("|---|---|---|")
    for spin in SPINS:
        rows = [probe(env, seed, spin) for seed in SEEDS]
        print(f"| {'URDF 0.1' if spin == 0.1 else spin} | {' '.join(f'{t:.0f}' for t, _ in rows)} | "
              f"{' '.join(f'{z * 1e3:.0f}' for _, z in rows)} |")
    env.close()


if __name__ == "__main__":
    main()
