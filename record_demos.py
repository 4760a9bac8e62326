"""The demo recorder (read it beside ACT's record_sim_episodes.py): episode -> reset seed, the expert run in a
fresh simulation, replay verification (a demo counts only if its actions succeed again from the same reset,
bitwise), HDF5 files and the manifest (storage.py's formats), a process pool with the running expert
success rate, expert GIFs, and the command line `python sim_tasks.py` runs.
"""
from __future__ import annotations

import argparse
import fcntl
import json
import multiprocessing as mp
import os
import re
import sys
import time

import numpy as np
from PIL import Image
from tqdm import tqdm

import storage
from sim_env import PRESET_SIZES, Env, Episode, SimConfig, Task, replay, run_expert
from sim_tasks import CONTROLS, TASKS, get_task, make_env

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


def goal_variants(task: str, episodes) -> list[int]:
    """afm_every_goal: each of a control's scenes `episodes` with every goal (episode_reset)."""
    if task not in CONTROLS:
        raise ValueError(f"--set afm_every_goal=true: --task {task} has one goal per scene; only a positive "
                         f"control ({', '.join(CONTROLS)}) has goals to vary")
    goals = range(CONTROLS[task].n_compartments)
    return [goal_variant(int(e), g) for g in goals for e in episodes]


def variants_digest(data_dir: str, task: str, scenes: list[int], variants: list[int]) -> str:
    """afm_every_goal: the `demos_digest` of the scenes the baseline trained on, once every goal variant is
    checked to be its scene (a variant recorded on a retry starts from another seed: another scene)."""
    manifest = storage.load_manifest(data_dir, task)
    rows = manifest["episodes"]
    moved = [v for v in variants if rows[str(v)]["seed"] != rows[str(variant_scene(v)[0])]["seed"]]
    if moved:
        raise ValueError(f"{storage.manifest_path(data_dir, task)}: goal variant(s) {moved} were recorded from "
                         "another seed than their scene (an expert retry); delete them and record again, or "
                         "leave afm_every_goal off")
    return storage.demos_digest(manifest, scenes)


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


def ensure(task: str, episodes, out_dir: str, sim: SimConfig, workers: int, log=print) -> None:
    """Record whichever of `episodes` have no verified demo yet (the recorder skips finished ones)."""
    try:
        have = storage.verified_episodes(storage.load_manifest(out_dir, task))
    except FileNotFoundError:
        have = set()
    missing = sorted(set(episodes) - have)
    if missing:
        log(f"{len(missing)} demos of {task} are missing in {out_dir}: recording them with the scripted expert")
        record(task, missing, out_dir, sim, workers=workers)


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
