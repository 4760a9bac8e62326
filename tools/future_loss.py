"""Does a trained AFM/IFM use its future's content? Its action loss with the right future and with another's.

    python -m tools.future_loss --task put_shelf_choice [--arm afm] [--episodes 0-49] [--against zero-train]

The training log compares an arm's loss with Zero-Train's on the same batches;
this asks the sharper question on fixed samples: for every stored frame t of
every demo (tau_ref = t, Eq. 1), the Eq. 12 action L1 of the checkpoint in
eval mode (a) with its own demo's future, as in training, and (b) with the
future of a donor demo at the same frame index (clamped to the donor's
length), as the `visual-mismatch` provider hands one at rollout (every stream
swapped, here). For a positive control there are two donors, the next demo
with the same goal and the next with another: a policy that reads the goal
loses accuracy with the second more than with the first; for other tasks the
donor is the next demo in the list. `--against` adds another checkpoint
(Zero-Train, say) on the same samples. Printed per quarter of the demo's
phase and overall (a sampled frame's phase is its rank among the demo's
sampled frames, k / (n - 1): t / (T - 1) exactly when --every divides
T - 1): content use shows as (b) above (a).
"""
from __future__ import annotations

import argparse
import os
import sys

import numpy as np
import torch

import act
import oracle
import presets
import record_demos
import storage
import train
from tools.future_spread import goals_of

QUARTERS = 4


def donors(goals: list[int] | None, n: int, same_goal: bool = False) -> list[int]:
    """Each demo's donor: the next one (cyclically) with another goal (`same_goal`: with the same goal) when
    goals are known, else the next one."""
    out = []
    for i in range(n):
        order = [(i + k) % n for k in range(1, n)]
        match = [j for j in order if goals is not None and (goals[j] == goals[i]) == same_goal]
        out.append(match[0] if match else order[0])
    return out


@torch.no_grad()
def cached_inputs(policy: act.ACTPolicy, demos: list[train.Demo]) -> tuple:
    """The frozen encoders' outputs per demo frame, as the AFM stage caches them (exact: frozen weights)."""
    reads = policy.arm in ("afm", "ifm")
    return (oracle.OracleConfig(n_future=policy.afm_cfg.n_future) if reads else None,
            train.encode_demos(policy, demos) if reads else None, train.encode_current_demos(policy, demos))


@torch.no_grad()
def sample_losses(policy: act.ACTPolicy, demos: list[train.Demo], norm: dict, cached: tuple,
                  donor: list[int] | None, every: int = 1, batch: int = 32) -> list[np.ndarray]:
    """Per demo, Eq. 12 L1 of every `every`-th frame (from frame 0); `donor` (index per demo) swaps in that
    demo's future. `cached`: `cached_inputs(policy, demos)`."""
    ocfg, encoded, current = cached
    reads = ocfg is not None
    out = []
    for i, d in enumerate(demos):
        losses = []
        frames = list(range(0, d.T, every))
        for lo in range(0, len(frames), batch):
            items = [(i, t) for t in frames[lo:lo + batch]]
            b = train.make_batch(demos, items, policy.cfg.streams, norm, policy.cfg.chunk_size, ocfg, encoded, current)
            if reads and donor is not None:
                j = donor[i]
                swap = [(j, min(t, demos[j].T - 1)) for _, t in items]
                b["future_features"] = train.make_batch(demos, swap, policy.cfg.streams, norm, policy.cfg.chunk_size,
                                                        ocfg, encoded, current)["future_features"]
            o = policy(b["qpos"], b["images"], future_features=b.get("future_features"), current=b.get("current"))
            valid = (~b["is_pad"]).unsqueeze(-1).float()                                # (B, chunk, 1)
            losses.append(((o["a_hat"] - b["actions"]).abs() * valid).mean(dim=(1, 2)).numpy())  # (B,)
        out.append(np.concatenate(losses))
    return out


def by_quarter(losses: list[np.ndarray]) -> list[float]:
    """Mean loss per quarter of the phase, then over all frames; the k-th of a demo's n sampled frames has
    phase k / (n - 1) (t / (T - 1) when `every` divides T - 1, within every / T of it otherwise)."""
    phase = np.concatenate([np.linspace(0.0, 1.0, len(x)) for x in losses])
    flat = np.concatenate(losses)
    q = np.minimum((phase * QUARTERS).astype(int), QUARTERS - 1)
    return [float(flat[q == k].mean()) for k in range(QUARTERS)] + [float(flat.mean())]


def load(runs: str, preset: str, task: str, arm: str, seed: int) -> tuple[act.ACTPolicy, dict, str]:
    path = os.path.join(storage.run_dir(runs, preset, task, arm, seed), "final.pt")
    ckpt = storage.load_checkpoint(path, arm, task, preset)
    return act.ACTPolicy.from_checkpoint(ckpt).eval(), {k: np.asarray(v, np.float32) for k, v in ckpt["norm"].items()}, path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", required=True)
    ap.add_argument("--arm", default="afm", choices=("afm", "ifm"))
    ap.add_argument("--against", default="zero-train", choices=("zero-train", "none"),
                    help="another arm's checkpoint evaluated on the same samples")
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--seed", type=int, default=0, help="AFM-stage seed of the checkpoints")
    ap.add_argument("--data", default="data")
    ap.add_argument("--runs", default="runs")
    ap.add_argument("--episodes", default="0-49", help="demos (default: the training split of a 0-49 task)")
    ap.add_argument("--every", type=int, default=1, help="every k-th frame of each demo (a faster estimate)")
    args = ap.parse_args(argv)
    try:
        policy, norm, path = load(args.runs, args.preset, args.task, args.arm, args.seed)
        preset = presets.PRESETS[args.preset]
        episodes = record_demos.parse_episodes(args.episodes)
        demos, _ = train.load_demos(args.data, args.task, episodes, preset)
        manifest = storage.load_manifest(args.data, args.task)
        goals = goals_of(args.task, [manifest["episodes"][str(e)] for e in episodes])
        cached = cached_inputs(policy, demos)
        rows = {f"{args.arm}, own future": sample_losses(policy, demos, norm, cached, None, args.every)}
        for same, name in ((True, "same goal"), (False, "another goal")) if goals else ((False, "next demo"),):
            rows[f"{args.arm}, donor: {name}"] = sample_losses(policy, demos, norm, cached,
                                                               donors(goals, len(demos), same), args.every)
        if args.every < 1:
            raise ValueError(f"--every {args.every}: must be >= 1")
        if args.against != "none":
            other, other_norm, _ = load(args.runs, args.preset, args.task, args.against, args.seed)
            rows[args.against] = sample_losses(other, demos, other_norm, cached_inputs(other, demos), None,
                                            args.every)
    except (ValueError, FileNotFoundError, KeyError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(f"future_loss: {args.task}, {path}, {len(demos)} demos ({args.episodes}), "
          f"{sum(len(range(0, d.T, args.every)) for d in demos)} frames")
    print(f"{'Eq. 12 L1 (eval mode)':<28}" + "".join(f"phase q{k + 1:<6}" for k in range(QUARTERS)) + "all")
    for name, losses in rows.items():
        print(f"{name:<28}" + "".join(f"{v:<13.5f}" for v in by_quarter(losses)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
