"""The tactile sensor's command: `python -m tools.tactile_images --bench | --calibrate | --gallery out.png`.

--bench times the sensor (numpy synthesis alone, and both fingers' depth render plus synthesis during a real
grasp); --calibrate prints the depth-vs-physics agreement tables; --gallery writes the labelled gallery of
real contacts. The robot is sim_env.panda_rig, the one the tasks use.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np
import pybullet as p

import sim_env
from tactile import (RIG_ARM_POSE, TactileConfig, attach_panda, calibration_tables, gel_response, grip, make_probe,
                     synthesize, write_gallery)


def benchmark(cfg: TactileConfig = TactileConfig(), frames: int = 300) -> tuple[float, float]:
    """(synthesis frames/s, full sensor pairs/s) at cfg.size.

    Synthesis: `synthesize` on a sphere imprint with a slide. Full sensor: both fingers' depth render plus
    synthesis during a real grasp (20 N on a 0.2 kg cylinder standing on a table, then lifted by the arm),
    physics stepping excluded from the timing.
    """
    H, W = cfg.size
    v, u = np.meshgrid(np.arange(H) - H / 2, np.arange(W) - W / 2, indexing="ij")
    r2 = (u * cfg.pad_size[1] / W) ** 2 + (v * cfg.pad_size[0] / H) ** 2
    height = gel_response(np.clip(0.0005 - r2 / 0.02, 0.0, None), cfg)
    slide = np.array([[1.0, 0.0, 0.001], [0.0, 1.0, 0.0]])
    synthesize(height, slide, cfg)
    t0 = time.perf_counter()
    for _ in range(10 * frames):
        synthesize(height, slide, cfg)
    synth_fps = 10 * frames / (time.perf_counter() - t0)

    client = p.connect(p.DIRECT)
    try:
        p.setGravity(0, 0, -9.81, physicsClientId=client)
        robot = sim_env.panda_rig(client, 0.06)
        left, right = attach_panda(client, robot, cfg)
        center = (left.pad_frame()[0] + right.pad_frame()[0]) / 2
        table = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.3, 0.3, 0.02], physicsClientId=client)
        p.createMultiBody(0, table, p.createVisualShape(p.GEOM_BOX, halfExtents=[0.3, 0.3, 0.02], physicsClientId=client),
                          (center + [0, 0, -0.06]).tolist(), physicsClientId=client)
        can = make_probe(client, "cylinder", 0.02, length=0.08, mass=0.2)
        p.resetBasePositionAndOrientation(can, (center + [0, 0, -0.0]).tolist(), (0, 0, 0, 1), physicsClientId=client)
        grip(client, robot, 20.0, steps=240)
        touching, elapsed = 0, 0.0
        for k in range(frames):
            p.setJointMotorControl2(robot, 1, p.POSITION_CONTROL, RIG_ARM_POSE[1] - 0.0005 * k, force=87,
                                    physicsClientId=client)
            for _ in range(4):
                p.stepSimulation(physicsClientId=client)
            t0 = time.perf_counter()
            left.render(), right.render()
            elapsed += time.perf_counter() - t0
            touching += int(left.sense()[0].max() > 0 and right.sense()[0].max() > 0)
        if touching < frames:
            raise RuntimeError(f"benchmark grasp lost contact in {frames - touching} of {frames} frames")
        return synth_fps, frames / elapsed
    finally:
        p.disconnect(client)




def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--bench", action="store_true", help="print synthesis frames/s and full sensor pairs/s")
    ap.add_argument("--calibrate", action="store_true", help="print depth-vs-physics penetration tables")
    ap.add_argument("--gallery", metavar="PNG", help="write the labelled gallery of real contacts")
    ap.add_argument("--size", type=int, nargs=2, metavar=("H", "W"), help="image size (default: TactileConfig.size)")
    args = ap.parse_args(argv)
    if not (args.bench or args.calibrate or args.gallery):
        print("error: nothing to do: pass --bench, --calibrate and/or --gallery out.png", file=sys.stderr)
        return 2
    cfg = TactileConfig(size=tuple(args.size)) if args.size else TactileConfig()
    print(f"TactileConfig: {cfg}")
    if args.calibrate:
        placed, pressed = calibration_tables(sim_env.panda_rig, cfg=cfg)
        print("placement sweep (10 mm sphere put into the left pad; mm)\n  depth   u     v    physics  depth-read  error")
        for d, u, v, phys, read in placed:
            print(f"  {d:5.2f} {u:5.1f} {v:5.1f}   {phys:6.3f}   {read:6.3f}    {read - phys:+6.3f}")
        print("force sweep (finger motors close on a fixed 10 mm sphere)\n  force N  contact N  physics mm  depth-read mm  gel/gel_max")
        for f, fn, phys, read, sat in pressed:
            print(f"  {f:6.1f}   {fn:7.2f}    {phys:7.3f}     {read:7.3f}        {sat:5.2f}")
    if args.bench:
        synth_fps, pairs = benchmark(cfg)
        print(f"synthesis (numpy) {cfg.size[0]}x{cfg.size[1]}: {synth_fps:.0f} frames/s (target >= 1000)")
        print(f"full sensor, both fingers, real grasp: {pairs:.0f} pairs/s (target >= 200)")
    if args.gallery:
        write_gallery(args.gallery, sim_env.panda_rig, cfg)
        print(f"wrote {args.gallery} ({os.path.getsize(args.gallery) / 1024:.0f} kB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
