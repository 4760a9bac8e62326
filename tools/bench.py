"""Speed of training and of rollouts, each measured on the real code path; every row names its machine.

    python -m tools.bench train --task put_shelf [--arm all] [--preset cpu] [--steps 20] [--set FIELD=VALUE]
    python -m tools.bench evaluate --task put_shelf [--conditions act] [--episodes 100-115] [--workers 2] [--envs 8]

`train` runs `train.train` on 2 demos recorded into a temporary folder and times steps BENCH_WARMUP+1 to
--steps; `evaluate` runs the real `evaluate.evaluate` into a temporary results folder with 1 and --workers
workers and 1 and --envs episodes each (worker start-up included). Nothing is kept. Measured figures go
to reports/speed/, never into code.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import tempfile
import time
from typing import Sequence

import torch

import evaluate
import presets
import protocol
import record_demos
import storage
import train
from speedups import machine

BENCH_WARMUP = 3   # first steps of a benchmark excluded (allocator, oneDNN primitive creation)


def bench_train(preset: presets.Preset, task: str, arms: tuple[str, ...], steps: int, log=print) -> dict[str, dict]:
    """Training speed of each arm at `preset`, timed from step BENCH_WARMUP to `steps`.
    -> arm -> {'sec_per_step', 'samples_per_s', 'batch'}."""
    if steps <= BENCH_WARMUP:
        raise ValueError(f"--steps {steps}: a benchmark times the steps after the first {BENCH_WARMUP}; "
                         f"use at least {BENCH_WARMUP + 1}")
    timed = dataclasses.replace(preset, diag_every=1, ckpt_every=steps)
    out = {}
    with tempfile.TemporaryDirectory(prefix="bench_") as root:
        data, runs = os.path.join(root, "data"), os.path.join(root, "runs")
        record_demos.record(task, [0, 1], data, presets.sim_config(preset), workers=1)
        for arm in ("act",) + tuple(a for a in arms if a != "act"):    # the AFM family starts from a baseline
            train.train(arm, task, timed, data, runs, steps=steps, episodes=[0, 1], log=lambda *_: None)
            with open(os.path.join(storage.run_dir(runs, preset.name, task, arm), "log.jsonl")) as f:
                at = {r["step"]: r["sec_per_step"] * r["step"] for r in map(json.loads, f)}   # seconds since start
            sec = (at[steps] - at[BENCH_WARMUP]) / (steps - BENCH_WARMUP)
            micro, accum = train.batch_layout(train.stage(preset, arm), 1)
            out[arm] = {"sec_per_step": sec, "samples_per_s": micro * accum / sec, "batch": micro * accum}
    log(f"tools.bench train: preset {preset.name}, task {task}, steps {BENCH_WARMUP + 1}-{steps} timed, "
        f"{torch.get_num_threads()} torch threads, on {machine()}")
    log(f"{'arm':<12}{'batch':>6}{'s/step':>10}{'samples/s':>12}")
    for arm in arms:
        r = out[arm]
        log(f"{arm:<12}{r['batch']:>6}{r['sec_per_step']:>10.3f}{r['samples_per_s']:>12.1f}")
    return {a: out[a] for a in arms}


def bench_evaluate(tasks: Sequence[str], conditions: Sequence[str], episodes: Sequence[int],
                   cfg: evaluate.EvalConfig, log=print) -> list[dict]:
    """Rollout speed of each condition with 1 and `cfg.workers` workers, one episode per worker and `cfg.envs`
    in lockstep. -> rows."""
    rows = []
    settings = dict.fromkeys([(1, 1), (1, cfg.envs), (cfg.workers, 1), (cfg.workers, cfg.envs)])
    for condition in conditions:
        for workers, envs in settings:
            with tempfile.TemporaryDirectory(prefix="bench_") as results:
                t0 = time.perf_counter()
                ran = evaluate.evaluate(tasks, [condition], episodes,
                                        dataclasses.replace(cfg, results=results, workers=workers, envs=envs,
                                                            gif=None), log=lambda *_: None)
                wall = time.perf_counter() - t0
            calls = sum(r.steps for r in ran)
            rows.append({"condition": condition, "workers": workers, "envs": envs, "rollouts": len(ran),
                         "success": sum(r.success for r in ran), "calls": calls, "seconds": wall,
                         "calls_per_s": calls / wall, "rollouts_per_hour": 3600 * len(ran) / wall})
    log(f"tools.bench evaluate: preset {cfg.preset}, tasks {','.join(tasks)}, episodes {evaluate.compact(episodes)}"
        + (f", --max-calls {cfg.max_calls}" if cfg.max_calls else "") + f", on {machine()}")
    log(f"{'condition':<13}{'workers':>8}{'envs':>6}{'rollouts':>10}{'success':>9}{'calls':>7}{'seconds':>9}"
        f"{'calls/s':>9}{'rollouts/h':>12}")
    for r in rows:
        log(f"{r['condition']:<13}{r['workers']:>8}{r['envs']:>6}{r['rollouts']:>10}{r['success']:>9}{r['calls']:>7}"
            f"{r['seconds']:>9.1f}{r['calls_per_s']:>9.1f}{r['rollouts_per_hour']:>12.0f}")
    return rows


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    sub = ap.add_subparsers(dest="what", required=True)
    tr = sub.add_parser("train", help="s/step and samples/s of each arm on 2 fresh demos")
    tr.add_argument("--arm", default="all", choices=(*train.ARMS, "all"))
    tr.add_argument("--steps", type=int, default=20)
    tr.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="as train.py --set")
    ev = sub.add_parser("evaluate", help="policy calls/s and rollouts/h per condition and setting")
    ev.add_argument("--conditions", default=",".join(protocol.CONDITIONS))
    ev.add_argument("--episodes", default=None, help="default: the first 8 of --split")
    ev.add_argument("--split", default="eval", choices=("train", "dev", "eval"))
    ev.add_argument("--data", default=evaluate.EvalConfig.data)
    ev.add_argument("--runs", default=evaluate.EvalConfig.runs)
    ev.add_argument("--workers", type=int, default=max(1, min(2, os.cpu_count() or 1)))
    ev.add_argument("--envs", type=int, default=evaluate.EvalConfig.envs)
    ev.add_argument("--max-calls", type=int, default=None)
    for p in (tr, ev):
        p.add_argument("--task", default="put_shelf", choices=(*protocol.TASK_NAMES, *protocol.CONTROL_NAMES))
        p.add_argument("--preset", default="cpu", choices=sorted(presets.PRESETS))
    return ap.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        if args.what == "train":
            preset = presets.override(presets.PRESETS[args.preset], args.set)
            preset.validate()
            bench_train(preset, args.task, train.ARMS if args.arm == "all" else (args.arm,), args.steps)
            return 0
        for flag, value in (("--workers", args.workers), ("--envs", args.envs), ("--max-calls", args.max_calls)):
            if value is not None and value < 1:
                raise ValueError(f"{flag} {value}: must be at least 1")
        cfg = evaluate.EvalConfig(preset=args.preset, data=args.data, runs=args.runs, workers=args.workers,
                                  envs=args.envs, max_calls=args.max_calls)
        episodes = (record_demos.parse_episodes(args.episodes) if args.episodes
                    else protocol.split_episodes(args.task)[args.split][:8])
        bench_evaluate([args.task], evaluate.parse_conditions(args.conditions), episodes, cfg)
    except (ValueError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
