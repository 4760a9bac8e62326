"""Lift Bottle and Lift Can v3's swing: does the object turn between the pads, and does it need the light
grip? A measurement of the tasks' own expert motion, not of a policy.

For each scene seed it closes the fingers (the expert's light grip, sim_env.close_lightly, or grasp()'s full
20 N) and runs the expert's gripper_rotate (sim_tasks.SwingUp: the grasp point swung 70 deg about the
object's base, the hand's orientation fixed; with the light grip under sim_env.with_grip_force, as the
expert). It prints how far the object turned in the hand (the rotation of its pose in the hand frame), its
tilt from vertical after the swing, how high its base hangs, and on how many seeds the tilt is over 8.1 deg
(Lift Bottle's fallback pitch runs; Lift Can's gravity_rotate runs over 18.2 deg, |axis . z| <= 0.95).

    PYTHONPATH=. python reports/tasks/scripts/swing_up.py            # the tables in ../README.md
"""
from __future__ import annotations

import math

import numpy as np

from sim_env import SimConfig, close_lightly, grasp, held_offset, rotation_error, tilt_deg, with_grip_force
from sim_tasks import make_env

SEEDS = range(100, 120)                     # development scene seeds; no policy is involved


def run(env, move) -> None:
    for a in move:
        env.step(a, render=False)


def swing(env, seed: int, light: bool) -> tuple[float, float, float]:
    """(in-hand turn deg, tilt deg, base height mm) after the swing."""
    env.reset(seed, render=False)
    task, b = env.task, env.scene["held"]
    run(env, close_lightly(env, b, task.grip_n) if light else grasp(env, b))
    _, before = held_offset(env, b)
    run(env, with_grip_force(env, b, task.grip_n, task.gripper_rotate(env)) if light else task.gripper_rotate(env))
    _, after = held_offset(env, b)
    turn = math.degrees(float(np.linalg.norm(rotation_error(before, after))))
    return turn, tilt_deg(env, b), 1e3 * float(task.base(env)[2])


def main() -> None:
    print(f"| seeds {SEEDS.start}-{SEEDS.stop - 1} | grip | turn in the hand (deg) | tilt after the swing (deg) | "
          f"base height (mm) | tilt over 8.1 deg |")
    print("|---|---|---|---|---|---|")
    for task in ("lift_bottle", "lift_can"):
        env = make_env(task, SimConfig())
        for light in (True, False):
            turn, tilt, base = (np.array(c) for c in zip(*(swing(env, s, light) for s in SEEDS)))
            grip = f"light ({env.task.grip_n:g} N servoed)" if light else "full (20 N)"
            print(f"| {env.task.title} | {grip} | {turn.min():.0f}-{turn.max():.0f} (median {np.median(turn):.0f}) | "
                  f"{tilt.min():.1f}-{tilt.max():.1f} (median {np.median(tilt):.1f}) | "
                  f"{base.min():.0f}-{base.max():.0f} | {int((tilt > 8.1).sum())}/{len(SEEDS)} |")
        env.close()


if __name__ == "__main__":
    main()
