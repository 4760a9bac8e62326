"""How much the future features differ between demos at equal phase, per stream (H, L, R).

    python -m tools.future_spread --task put_shelf_choice [--arm afm] [--episodes 50-99] [--phases 9]

A future can only tell the policy something if the features its slots read
differ between episodes. For each demo this encodes every stored frame with
the checkpoint's own future encoders (Eq. 3; the two-camera fusion included),
takes the frames at K equal phases of the whole demo (tau_ref = 0, Eq. 1), and
prints per stream the mean distance between two demos' features at the same
phase relative to the features' mean norm. For a positive control (a task
whose goal the scene does not show) it also prints the distance between demos
of different goals over that between demos of the same goal: above 1 means the
future's features carry the goal.
"""
from __future__ import annotations

import argparse
import itertools
import os
import sys

import numpy as np
import torch

import act
import afm
import record_demos
import sim_tasks
import storage


@torch.no_grad()
def stream_features(policy: act.ACTPolicy, images: dict[str, np.ndarray], phases: np.ndarray) -> dict[str, np.ndarray]:
    """One demo's H, L, R features at the given phases of the whole demo: stream -> (K, D)."""
    frames = {n: act.image_tensor(np.array(images[n]))[None] for n in policy.future.encoders.stream_names}
    streams = policy.future.encoders.streams(policy.future.encode_frames(frames))        # 'H','L','R': (1, T, D)
    T = next(iter(frames.values())).shape[1]
    idx = np.floor(phases * (T - 1) + 0.5).astype(int)
    return {m: x[0, idx].numpy() for m, x in streams.items()}


def spread(features: list[np.ndarray], pairs: list[tuple[int, int]]) -> np.ndarray:
    """(K,) mean over `pairs` of the per-phase feature distance, relative to the mean feature norm."""
    X = np.stack(features)                                                # (demos, K, D)
    dist = np.mean([np.linalg.norm(X[a] - X[b], axis=-1) for a, b in pairs], axis=0)
    return dist / np.linalg.norm(X, axis=-1).mean(axis=0)


def verified_demos(data: str, task: str, episodes: str) -> tuple[dict, list[int]]:
    """The task's manifest and the episodes of `episodes` (e.g. '0-49'), refused unless each is a verified demo."""
    manifest = storage.load_manifest(data, task)
    chosen = record_demos.parse_episodes(episodes)
    missing = [e for e in chosen if not storage.is_verified(manifest["episodes"].get(str(e)))]
    if missing:
        raise ValueError(f"{storage.manifest_path(data, task)}: no verified demo for episodes {missing[:5]}; "
                         "record them first")
    return manifest, chosen


def goals_of(task: str, rows: list[dict]) -> list[int] | None:
    """The hidden goal of each demo (its manifest row: the reset seed, and a goal variant's forced goal) for a
    task whose records carry one (a positive control), else None."""
    with sim_tasks.make_env(task) as env:
        env.reset(rows[0]["seed"], render=False, goal=rows[0].get("goal"))
        if (env.task.outcome(env) or {}).get("goal") is None:
            return None
        goals = []
        for row in rows:
            env.reset(row["seed"], render=False, goal=row.get("goal"))
            goals.append(env.task.outcome(env)["goal"])
    return goals


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", required=True)
    ap.add_argument("--arm", default="afm", choices=("afm", "ifm", "zero-train"))
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--seed", type=int, default=0, help="AFM-stage seed of the checkpoint")
    ap.add_argument("--data", default="data")
    ap.add_argument("--runs", default="runs")
    ap.add_argument("--episodes", default="50-99", help="demos to compare (default: the evaluation oracles)")
    ap.add_argument("--phases", type=int, default=9, help="equal phases from 0 to 1 at which demos are compared")
    args = ap.parse_args(argv)
    try:
        if args.phases < 2:
            raise ValueError(f"--phases {args.phases}: need at least 2")
        path = os.path.join(storage.run_dir(args.runs, args.preset, args.task, args.arm, args.seed), "final.pt")
        policy = act.ACTPolicy.from_checkpoint(storage.load_checkpoint(path, args.arm, args.task, args.preset)).eval()
        manifest, episodes = verified_demos(args.data, args.task, args.episodes)
        phases = np.linspace(0.0, 1.0, args.phases)
        rows = [stream_features(policy, storage.read_episode(
            storage.episode_path(args.data, args.task, e, manifest["episodes"][str(e)]), arrays=False)["images"],
            phases) for e in episodes]
    except (ValueError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    pairs = list(itertools.combinations(range(len(rows)), 2))
    goals = goals_of(args.task, [manifest["episodes"][str(e)] for e in episodes])
    if goals and len(set(goals)) in (1, len(goals)):        # no pair of different goals, or none of the same one
        goals = None
    print(f"future_spread: {args.task}, {path}, {len(rows)} demos ({args.episodes}), {args.phases} phases 0..1")
    print(f"{'stream':<8}{'relative distance between demos at equal phase (mean; per phase)':<70}"
          + ("  different / same goal" if goals else ""))
    for m in afm.MODALITIES:
        rel = spread([r[m] for r in rows], pairs)
        line = f"{m:<8}{rel.mean():<8.3f}" + " ".join(f"{v:.3f}" for v in rel)
        if goals:
            same = [(a, b) for a, b in pairs if goals[a] == goals[b]]
            other = [(a, b) for a, b in pairs if goals[a] != goals[b]]
            between, within = spread([r[m] for r in rows], other), spread([r[m] for r in rows], same)
            ratio = np.where(within > 0, between / np.where(within > 0, within, 1), np.nan)   # nan: no spread
            late = ratio[len(ratio) // 2:]
            line = (f"{line:<78}  {np.nanmean(ratio):.2f} (late phases "
                    f"{np.nanmean(late) if np.isfinite(late).any() else float('nan'):.2f})")
        print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
