"""The task audit a skeptical reviewer would run: shortcut policies, pixel sizes, calls after the release.

Each shortcut is a generator policy for `sim_env.run_expert(env, seed,
policy=...)`, built from the experts' own primitives; a valid task makes
every one of them fail. The tests use them on a few seeds; the command line
counts them over more seeds, measures how many pixels of each camera the objects
that decide success cover, and how many calls of each recorded demo follow
its release (the numbers in the README and the issue notes):

    python -m tools.audit --seeds 0-9                       # shortcuts, unaimed pushes, the noisy expert
    python -m tools.audit --pixels --seeds 0-19 --size 64 64
    python -m tools.audit --demos data                      # calls after the release in recorded demos
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys

import numpy as np
import pybullet as p

import record_demos
import sim_env
import sim_tasks as st
import storage


def held_key(env):
    """The version 3 start holds the key already; otherwise grasp it at its starting angle."""
    if len(env.finger_contacts(env.scene["lock"], link=env.task.PULL)) < 2:
        yield from env.task.grasp_key(env)


def key_pulled_without_turning(env):
    """Grasp the key at its starting angle and pull straight out, never turning it back."""
    pos, _ = env.task.grasp_pose(env)
    yield from held_key(env)
    yield from sim_env.move_to(env, pos + (0.0, 0.0, 0.045), speed=0.03)
    yield from sim_env.hold_still(env)


def key_jiggled_out(env):
    """Grasp, then pull while twisting the wrist back and forth by +-10 degrees around the start angle."""
    pos, theta = env.task.grasp_pose(env)
    yield from held_key(env)
    for i in range(30):
        yaw = theta + math.radians(10.0) * (1 if i % 2 else -1)
        yield from sim_env.move_to(env, pos + (0.0, 0.0, 0.0015 * (i + 1)), sim_env.top_down(yaw), rot_speed=2.0)
    yield from sim_env.hold_still(env)


def swung_in_a_full_grip(env):
    """Lift Bottle / Lift Can v3 without the controlled slip: the expert's swing and what follows its second
    grip, but the object held in the full 20 N grip from the start (it can only turn with the hand)."""
    task, held = env.task, env.scene["held"]
    yield from sim_env.grasp(env, held)
    yield from task.gripper_rotate(env)
    yield from task.finish(env)


def lifted_by_the_top(env):
    """Lift Bottle / Lift Can v3 without the swing: the light grip, then straight up, so the object hangs
    from the pads; then what follows the expert's second grip. The same slip, reached without
    gripper_rotate."""
    task, held = env.task, env.scene["held"]
    yield from sim_env.close_lightly(env, held, task.grip_n)
    yield from sim_env.with_grip_force(env, held, task.grip_n, sim_env.lift(env, 0.10, speed=task.swing_speed))
    yield from sim_env.grasp(env, held)
    yield from task.finish(env)


def bottle_placed_tilted(env):
    """Put Shelf v3 without the swing: carry, pitch, then place the bottle as it hangs tilted with the hand."""
    yield from env.task.over_the_shelf(env)
    yield from env.task.pitch(env)
    yield from env.task.place(env)


def bottle_placed_unpitched(env):
    """Put Shelf v3 with neither the pitch nor the swing: carry the upright bottle over the board and place it.
    Our open compartment admits this route (UniVTAC's shelf mesh, which may not, is not available)."""
    yield from env.task.over_the_shelf(env)
    yield from env.task.place(env)


def plug_dropped_from_the_hover_point(env):
    """Insert HDMI without pushing: the expert up to its hover point over the port, then the gripper opens."""
    for a in env.task.expert(env):
        yield a
        depth, lateral, _ = env.task.tip_state(env)
        if -0.008 < depth < -0.004 and lateral < 0.001:     # hovering over the mouth, aligned
            break
    yield from sim_env.release(env, width=sim_env.PANDA_MAX_WIDTH, calls=4)
    yield from sim_env.lift(env, 0.05)
    yield from sim_env.hold_still(env)


def push_along(env, start, end, orn):
    """Servo the held object's tip from start to end at the expert's push speed and force limit, orientation
    `orn`, then hold still."""
    task, s = env.task, env.scene
    path = sim_env.line(start, end, task.push_speed / env.sim.control_hz)
    yield from sim_env.servo_held(env, s["held"], task.tip_local, path, orn,
                                  until=sim_env.pressing(s["held"], s["fixture"], task.push_force))
    yield from sim_env.hold_still(env)


def pushed_straight_on(env):
    """An insertion from its version-3 start with no aim: push straight on along the hole's axis from wherever
    the tip starts (Insert HDMI: 1 cm over the mouth, up to 5 mm off; Insert Tube: the expert's first, blind
    push alone, at full force and with no re-aim after a jam)."""
    task, s = env.task, env.scene
    tip = sim_env.point_in_world(env, s["held"], task.tip_local)
    axis = sim_env.frame_axes(s["hole_orn"])[:, 2]
    yield from push_along(env, tip, tip - (task.start_standoff + task.insert_depth) * axis, s["goal_orn"])


def peg_pushed_down_upright(env):
    """Insert Hole from its version-3 start without tilting: push the upright peg straight down into the mouth."""
    task, s = env.task, env.scene
    tip = sim_env.point_in_world(env, s["held"], task.tip_local)
    yield from push_along(env, tip, np.asarray(s["mouth"]) - (0.0, 0.0, task.insert_depth), env.body_pose(s["held"])[1])


def peg_tilted_toward_the_robot(env):
    """Insert Hole's expert as if every hole leaned toward the robot: right on the episodes that draw that
    lean (about half), wrong on the others; a policy blind to the drawn lean."""
    task, s = env.task, env.scene
    assumed = sim_env.quat((0.0, -math.radians(task.tilt_deg), 0.0))
    axis = sim_env.frame_axes(assumed)[:, 2]
    goal = sim_env.aligned_orn(env.body_pose(s["held"])[1], task.axis_local, assumed, task.symmetric)
    mouth = np.asarray(s["mouth"])
    yield from task.carry(env, [(mouth + 0.05 * axis, 0.1)], goal)
    above = mouth + task.hover * axis
    yield from sim_env.servo_held(env, s["held"], task.tip_local, [above] * task.servo_calls, goal)
    yield from push_along(env, above, mouth - task.insert_depth * axis, goal)


def noisy_expert(env, std: float = 0.02, seed: int = 0):
    """The expert with Gaussian noise (rad) on every commanded arm joint target."""
    rng = np.random.default_rng(seed)
    for a in env.task.expert(env):
        a = a.copy()
        a[:7] += rng.normal(0.0, std, 7).astype(np.float32)
        yield a


RELEASE_WIDTH = 0.07   # m: the experts let go at 0.075-0.08; a grasp's squeeze never commands this wide


def calls_after_release(action_calls) -> int | None:
    """How many policy calls follow the release: the first call, after the gripper began to close, whose
    commanded width is at least RELEASE_WIDTH. None when it never opens again (the insertions and the key)."""
    width = np.asarray(action_calls)[:, 7]
    closing = np.flatnonzero(width < RELEASE_WIDTH)
    if not len(closing):
        return None
    opened = np.flatnonzero(width[closing[0]:] >= RELEASE_WIDTH)
    return None if not len(opened) else len(width) - (closing[0] + opened[0]) - 1


SHORTCUTS = {
    "put_shelf": {"place tilted, without the swing": bottle_placed_tilted},
    "pull_out_key": {"pull without turning": key_pulled_without_turning, "pull while jiggling": key_jiggled_out},
    "lift_bottle": {"swing in a full grip (no slip)": swung_in_a_full_grip},
    "lift_can": {"swing in a full grip (no slip)": swung_in_a_full_grip},
    "insert_hdmi": {"drop the plug at the hover point": plug_dropped_from_the_hover_point},
    "insert_hole": {"push down without tilting": peg_pushed_down_upright},
}

# Policies that ignore what the episode's draw changed (a version 3 start's offset). They are no loophole:
# when they succeed the object is really in, because the draw left less to correct than the contact
# funnels. Their rate is what a policy blind to the draw reaches by chance, the floor to read a touch or
# vision gain against.
UNAIMED = {
    "insert_hdmi": {"push without aiming": pushed_straight_on},
    "insert_hole": {"always lean toward the robot": peg_tilted_toward_the_robot},
    "insert_tube": {"push straight on, no re-aim": pushed_straight_on},
}


# Routes the scene admits besides the expert's: no loophole of the predicate (the object really is where it
# should be), but a policy could succeed without the demos' contact skill. Counted and reported, not failed.
OTHER_ROUTES = {
    "put_shelf": {"place without pitching": bottle_placed_unpitched},
    "lift_bottle": {"lift by the top end, no swing": lifted_by_the_top},
    "lift_can": {"lift by the top end, no swing": lifted_by_the_top},
}


def decisive_pixels(env, camera: str = "cam_high") -> dict[str, int]:
    """Pixels of `camera` (at env.sim.image_size) that show each decisive object, from the segmentation mask."""
    h, w = env.sim.image_size
    view, proj = env.camera_view(camera)
    seg = np.asarray(p.getCameraImage(w, h, view, proj, renderer=p.ER_TINY_RENDERER,
                                      flags=p.ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX,
                                      physicsClientId=env.client)[4]).reshape(h, w)
    body, link = seg & ((1 << 24) - 1), (seg >> 24) - 1
    out = {}
    for name, (key, want_link) in env.task.decisive.items():
        mask = (body == env.scene[key]) & (seg >= 0)
        out[name] = int((mask & (link == want_link)).sum() if want_link is not None else mask.sum())
    return out


def demo_release_calls(data_dir: str, task: str) -> list[int | None]:
    """calls_after_release of every verified demo in data_dir/task (the manifest's rows)."""
    with open(storage.manifest_path(data_dir, task)) as f:
        rows = json.load(f)["episodes"]
    return [calls_after_release(storage.read_episode(os.path.join(data_dir, task, r["file"]))["action_calls"])
            for r in rows.values() if r.get("success") and r.get("verified")]


def persists(env, calls: int = 20) -> bool:
    """After an episode stopped on success: does the predicate still hold after `calls` more calls of holding still?"""
    for _ in range(calls):
        env.step(env.last_action, render=False)
    return env.predicate()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="Count shortcut policies' successes (they should all fail).")
    ap.add_argument("--seeds", default="0-9")
    ap.add_argument("--tasks", default="all", help="comma-separated tasks to audit (default all)")
    ap.add_argument("--noisy", default="put_shelf,insert_hdmi,insert_hole", help="tasks for the noisy-expert persistence check")
    ap.add_argument("--noise", type=float, default=0.008, help="noisy expert: std of the joint-target noise, rad")
    ap.add_argument("--pixels", action="store_true", help="each camera's pixels of the decisive objects at reset")
    ap.add_argument("--size", type=int, nargs=2, default=(64, 64), metavar=("H", "W"), help="image size for --pixels")
    ap.add_argument("--demos", help="data folder: calls after the release in its recorded demos")
    args = ap.parse_args(argv)
    seeds = record_demos.parse_episodes(args.seeds)
    tasks = list(st.TASKS) if args.tasks == "all" else args.tasks.split(",")
    try:
        for task in tasks:
            st.get_task(task)
    except ValueError as e:
        print(f"tools.audit: --tasks: {e}", file=sys.stderr)
        return 2
    if args.pixels:
        for task in tasks:
            with st.make_env(task, sim_env.SimConfig(image_size=tuple(args.size))) as env:
                counts = {cam: [] for cam in env.task.cameras}
                for s in seeds:
                    env.reset(s, render=False)
                    for cam in counts:
                        counts[cam].append(decisive_pixels(env, cam))
            for cam, rows in counts.items():
                print(f"{task:13s} {cam:9s} " + ", ".join(f"{k} {min(c[k] for c in rows)}/{int(np.median([c[k] for c in rows]))}"
                                                          for k in rows[0]) + f"  (min/median px at {args.size[0]}x{args.size[1]})")
        return 0
    if args.demos:
        for task in tasks:
            after = [a for a in demo_release_calls(args.demos, task) if a is not None]
            print(f"{task:13s} " + (f"{len(after)} demos: {min(after)}-{max(after)} calls after the release "
                                    f"(mean {np.mean(after):.1f})" if after else "no release (held to the end)"))
        return 0
    for kind, table in (("", SHORTCUTS), (" (unaimed: a chance floor)", UNAIMED),
                        (" (another route the scene admits)", OTHER_ROUTES)):
        for task, policies in ((t, table[t]) for t in tasks if t in table):
            with st.make_env(task) as env:
                for name, policy in policies.items():
                    wins = [s for s in seeds if sim_env.run_expert(env, s, render=False, policy=policy(env)).success]
                    print(f"{task:13s} {name:34s} {len(wins)}/{len(seeds)} succeed{kind}  {wins or ''}", flush=True)
    for task in (t for t in args.noisy.split(",") if t in tasks):
        with st.make_env(task) as env:
            won = kept = 0
            for s in seeds:
                if sim_env.run_expert(env, s, render=False, policy=noisy_expert(env, args.noise, s)).success:
                    won += 1
                    kept += persists(env)
            print(f"{task:13s} noisy expert (std {args.noise} rad)       {won}/{len(seeds)} succeed, "
                  f"{kept} of them still true 2 s later", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
