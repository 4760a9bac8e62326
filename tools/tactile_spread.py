"""How much a tactile encoder's features differ between demos at equal phase, per pad: future_spread's measure
on the pad trunks alone, for a random, a pretrained (`--weights`) or a trained baseline's (`--checkpoint`)
ResNet-18.

    python -m tools.tactile_spread --task insert_hdmi --weights runs/tactile/contacts.pth [--episodes 0-49]
    python -m tools.tactile_spread --task insert_hdmi --checkpoint runs/tpre/cpu/insert_hdmi/act/final.pt

A pad's token can only tell the policy where and how an object presses if its features differ where the
images do. The feature is the trunk's pooled 512-D output (what act.TactileEncoder projects to its token),
at K equal phases of each whole demo; the figure is the mean distance between two demos' features at the
same phase relative to the features' mean norm (tools.future_spread.spread). Beside it, for scale, the same
measure on the images minus the pad's no-contact image (tactile.no_contact_image): how much the pressed
images themselves differ between demos. With neither flag the trunk has random weights (the scratch
baseline's start).
"""
from __future__ import annotations

import argparse
import itertools
import json
import sys

import numpy as np
import torch

import act
import oracle
import sim_env
import storage
import tactile
from tools.future_spread import spread, verified_demos


@torch.no_grad()
def pad_features(trunk: torch.nn.Module, frames: np.ndarray) -> np.ndarray:
    """(T, H, W, 3) uint8 -> (T, 512): ImageNorm, the trunk, global average pool (act.TactileEncoder's path
    before its projection)."""
    return trunk(act.ImageNorm()(act.image_tensor(frames))).mean(dim=(-2, -1)).numpy()


def trunks(args: argparse.Namespace) -> tuple[dict[str, torch.nn.Module], str]:
    """stream -> the trunk to measure, and what it is."""
    if args.checkpoint:
        policy = act.ACTPolicy.from_checkpoint(storage.load_checkpoint(args.checkpoint, "act", args.task)).eval()
        return {n: enc.backbone for n, enc in policy.current_tacs.items()}, f"baseline {args.checkpoint}"
    torch.manual_seed(args.seed)
    trunk = act.resnet18_trunk(args.weights).eval()
    label = f"pretrained {args.weights}" if args.weights else f"random weights (torch seed {args.seed})"
    return {n: trunk for n in oracle.TACTILE_STREAMS}, label


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", required=True)
    ap.add_argument("--weights", default=None, help="a resnet18 state_dict (act.tactile_weights), e.g. pretrained")
    ap.add_argument("--checkpoint", default=None, help="a baseline final.pt: its trained pad encoders")
    ap.add_argument("--seed", type=int, default=0, help="torch seed of the random trunk (neither flag)")
    ap.add_argument("--data", default="data")
    ap.add_argument("--episodes", default="0-49", help="demos to compare (default: training demos)")
    ap.add_argument("--phases", type=int, default=9, help="equal phases from 0 to 1 at which demos are compared")
    args = ap.parse_args(argv)
    try:
        if args.weights and args.checkpoint:
            raise ValueError("--weights and --checkpoint: give one (or neither, for random weights)")
        if args.phases < 2:
            raise ValueError(f"--phases {args.phases}: need at least 2")
        nets, label = trunks(args)
        manifest, episodes = verified_demos(args.data, args.task, args.episodes)
        phases = np.linspace(0.0, 1.0, args.phases)
        feats = {n: [] for n in nets}
        pixels = {n: [] for n in nets}
        sim = storage.read_episode(storage.episode_path(args.data, args.task, episodes[0],
                                                        manifest["episodes"][str(episodes[0])]), arrays=False)
        tac_cfg = sim_env.SimConfig.from_dict(json.loads(sim["attrs"]["sim_config"])).tactile_config()
        blank = {n: tactile.no_contact_image(tac_cfg, side)
                 for n, side in zip(oracle.TACTILE_STREAMS, ("left", "right"))}
        for e in episodes:
            images = storage.read_episode(storage.episode_path(args.data, args.task, e, manifest["episodes"][str(e)]),
                                          streams=list(nets), arrays=False)["images"]
            for n, net in nets.items():
                idx = np.floor(phases * (len(images[n]) - 1) + 0.5).astype(int)
                feats[n].append(pad_features(net, images[n][idx]))
                pixels[n].append(images[n][idx].reshape(len(idx), -1).astype(np.float32))
    except (ValueError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    pairs = list(itertools.combinations(range(len(episodes)), 2))
    print(f"tactile_spread: {args.task}, {label}, {len(episodes)} demos ({args.episodes}), {args.phases} phases 0..1")
    print(f"{'pad':<10}{'features (mean; per phase)':<58}images pressed (mean over contact phases)")
    for n in nets:
        rel = spread(feats[n], pairs)
        with np.errstate(invalid="ignore", divide="ignore"):   # no contact at a phase: 0 / 0, left out
            img = spread([x - blank[n].reshape(1, -1).astype(np.float32) for x in pixels[n]], pairs)
        print(f"{n:<10}{rel.mean():<7.3f}" + " ".join(f"{v:.3f}" for v in rel) + f"   {np.nanmean(img):.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
