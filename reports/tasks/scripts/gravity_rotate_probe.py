"""Can pybullet do Put Shelf's gravity_rotate (UniVTAC's controlled-slip regrasp)? A measurement, not a task.

UniVTAC's Put Shelf (envs/put_bottle_in_shelf.py) grasps the standing bottle from above 11-12 cm over its
base with a pitch noise of +-10 deg, lifts it 15-20 cm, pitches the hand by -(60..71.5) deg about the finger
axis, and then loosens the grip in 0.1 mm steps while the bottle does not turn (re-tightening while it turns
and the press is under 0.1 mm) until the bottle hangs upright, pivoting between the pads. This script runs
that sequence on our Put Shelf scene (the v2 bottle: radius 28 mm, 13 cm, 0.2 kg) for a few scene seeds and
prints, per finger-pad torsional friction (pybullet's spinningFriction of links 9 and 10) and regulator step:
the bottle's tilt after the pitch (did the full grip hold it?), its tilt when the regulator stops, the calls
it took, and whether the bottle was dropped.

    PYTHONPATH=. python reports/tasks/scripts/gravity_rotate_probe.py            # the table in ../README.md

The table in ../README.md was measured at commit 2156ba1, on Put Shelf version 2's scene (the bottle
standing at the arm's reach, nothing in hand at reset); version 3's reset already grasps the bottle, so
the script reproduces that table only at that commit (`git worktree add /tmp/probe 2156ba1`).

The bottle pivots about the line through its two pad contacts only when the pads' torsional friction
(spinningFriction x normal force) is below gravity's torque; the Panda URDF's 0.1 m holds any swing until
the grip is too weak to carry the bottle at all.
"""
from __future__ import annotations

import math
import sys

import numpy as np
import pybullet as p

from sim_env import (PANDA_FINGER_JOINTS, PANDA_MAX_WIDTH, Env, SimConfig, action, grasp, hold, lift, move_to,
                     rotate_about, tilt_deg, top_down)
from sim_tasks import TASKS

SEEDS = range(100, 108)                     # development scene seeds; no policy is involved
SETTINGS = [  # (pad spinningFriction m (None: the URDF's), regulator step m, press floor m, regulator)
    (None, 1e-4, 1e-4, "univtac"), (0.012, 1e-4, 1e-4, "univtac"), (0.012, 5e-5, 5e-5, "univtac"),
    (0.005, 1e-4, 1e-4, "univtac"), (0.025, 1e-4, 4e-5, "scheduled"),
]


def univtac_step(width: float, dtheta: float, pressed: float, step: float, floor: float) -> float:
    """UniVTAC's rule per call: loosen while the bottle does not turn (and presses above the floor),
    tighten while it turns and the press is under the floor."""
    turning = abs(dtheta) > 0.05
    if not turning and pressed > floor:
        return width + step
    if turning and pressed < floor:
        return width - step
    return width


def scheduled_step(width: float, dtheta: float, pressed: float, step: float, floor: float) -> float:
    """A finer schedule: loosen by `step` while the press is above 0.1 mm and by a fifth of it below, while
    the bottle turns less than 0.01 rad a call; tighten by a fifth only when it turns fast (> 0.08 rad a
    call) and the press is under the floor."""
    if dtheta < 0.01:
        return width + (step if pressed > 1e-4 else step / 5)
    if dtheta > 0.08 and pressed < floor:
        return width - step / 5
    return width


REGULATORS = {"univtac": (univtac_step, 4e-4), "scheduled": (scheduled_step, 2e-3)}   # rule, start (m inside)


def press(env: Env) -> float:
    """The smaller of the two pads' deepest gel indentation (m), as the sensor sees it."""
    return min(float(s.penetration()[0].max()) for s in env._tactile())


def probe(env: Env, seed: int, spin: float | None, step: float, floor: float, regulator: str,
          max_calls: int = 120) -> dict:
    env.reset(seed, render=False)
    rng = np.random.default_rng(seed)
    if spin is not None:
        for link in PANDA_FINGER_JOINTS:
            p.changeDynamics(env.robot, link, spinningFriction=spin, physicsClientId=env.client)
    bottle = env.scene["bottle"]
    pos, _ = env.body_pose(bottle)
    hand = rotate_about(top_down(0.0), (0, 1, 0), math.radians(rng.uniform(-10, 10)))   # fingers along y
    g = np.array([pos[0], pos[1], 0.11 + rng.uniform(0, 0.01)])
    moves = [move_to(env, g + (0, 0, 0.08), hand, speed=0.3, width=PANDA_MAX_WIDTH), move_to(env, g, speed=0.1),
             grasp(env, bottle), lift(env, 0.15 + rng.uniform(0, 0.05), speed=0.15)]
    for move in moves:
        for a in move:
            env.step(a, render=False)
    cur_p, cur_o = env.fk(env.last_action[:7])
    pitch = math.pi / 3 + 0.2 * rng.uniform()
    for move in (move_to(env, cur_p, rotate_about(cur_o, (0, 1, 0), -pitch), speed=0.1, rot_speed=0.6),
                 hold(env, 3)):
        for a in move:
            env.step(a, render=False)
    after_pitch = tilt_deg(env, bottle)
    rule, inside = REGULATORS[regulator]
    width = float(env.qpos()[7]) - inside        # inside the measured width: the grip still presses
    prev, calls = math.radians(after_pitch), 0
    while calls < max_calls and len(env.finger_contacts(bottle)) == 2:
        theta = math.radians(tilt_deg(env, bottle))
        if theta < 0.05 or theta > prev + 0.01:    # UniVTAC's stop: upright, or swinging back past it
            break
        width, prev = rule(width, prev - theta, press(env), step, floor), theta
        env.step(action(env.last_action[:7], width), render=False)
        calls += 1
    return dict(after_pitch=after_pitch, final=tilt_deg(env, bottle), calls=calls,
                dropped=len(env.finger_contacts(bottle)) < 2)


def main() -> None:
    env = Env(TASKS["put_shelf"], SimConfig())
    print("| pad spinningFriction | regulator, step / floor (mm) | tilt after pitch (deg) | tilt at stop or when a pad let go (deg) | calls | dropped | held and under 15 deg |")
    print("|---|---|---|---|---|---|---|")
    for spin, step, floor, regulator in SETTINGS:
        rows = [probe(env, s, spin, step, floor, regulator) for s in SEEDS]
        held = [r for r in rows if not r["dropped"]]
        print(f"| {'URDF 0.1' if spin is None else spin} | {regulator}, {step * 1e3:.2f} / {floor * 1e3:.2f} | "
              f"{np.median([r['after_pitch'] for r in rows]):.1f} median | {np.median([r['final'] for r in rows]):.1f} median | "
              f"{np.median([r['calls'] for r in rows]):.0f} median | {sum(r['dropped'] for r in rows)}/{len(rows)} | "
              f"{sum(r['final'] < 15 for r in held)}/{len(rows)} |")
        sys.stdout.flush()
    env.close()


if __name__ == "__main__":
    main()
