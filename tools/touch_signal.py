"""What a task's tactile images tell that qpos does not, per pad: `python -m tools.touch_signal --task T`.

    python -m tools.touch_signal --task insert_hdmi [--episodes 0-49] [--data data] [--threshold 2]

Touch can only change a policy's actions if its images carry something the
other inputs lack. For every stored frame of the demos this measures, per pad,
the mean absolute difference (grey levels) from the sensor's no-contact image
(tactile.no_contact_image, the touch-blind input), and calls a frame a contact
frame where it exceeds --threshold. It prints:
  contact      the share of frames in contact and their mean difference from no contact;
  spread       how much the contact images differ between demos: each demo's mid-contact image against
               their mean, relative to their mean difference from no contact (0 = every demo
               presses the same image, so touch is one bit);
  in contact   how much a pad's image changes while in contact (each contact frame against its demo's
               mid-contact image, same scale): slip, pressing or rim contacts during the hold;
  width        the best threshold on the gripper width (qpos[7]) as a predictor of contact: its
               accuracy over all frames (1.000 = the bit is already in the proprio).
Reads only the demos; no checkpoint, no simulator.
"""
from __future__ import annotations

import argparse
import sys

import numpy as np

import oracle
import record_demos
import sim_env
import storage
import tactile

SIDES = dict(zip(oracle.TACTILE_STREAMS, ("left", "right")))


def difference(images: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """(T, H, W, 3) uint8 against (H, W, 3) -> (T,) mean absolute difference in grey levels."""
    return np.abs(images.astype(np.float32) - reference.astype(np.float32)).mean(axis=(1, 2, 3))


def best_threshold_accuracy(width: np.ndarray, contact: np.ndarray) -> tuple[float, float]:
    """Accuracy of `width < t` as a predictor of `contact`, maximised over t. -> (accuracy, t)."""
    cuts = np.unique(width)
    cuts = np.concatenate([cuts, [np.inf]])
    acc = [float(np.mean((width < t) == contact)) for t in cuts]
    k = int(np.argmax(acc))
    return acc[k], float(cuts[k])


def pad_signal(demos: list[dict], stream: str, blank: np.ndarray, threshold: float) -> dict:
    """The figures of one pad over the demos (each demo: 'images' stream -> (T, H, W, 3), 'qpos' (T, 8))."""
    diffs = [difference(d["images"][stream], blank) for d in demos]
    contact = np.concatenate([x > threshold for x in diffs])
    mids, holds = [], []
    for d, x in zip(demos, diffs):
        on = np.flatnonzero(x > threshold)
        if len(on):
            mid = d["images"][stream][on[len(on) // 2]]
            mids.append(mid)
            holds.append(difference(d["images"][stream][on], mid).mean())
    out = {"contact_share": float(contact.mean()), "demos_in_contact": len(mids), "demos": len(demos),
           "contact_diff": float(np.concatenate(diffs)[contact].mean()) if contact.any() else 0.0}
    if mids:
        mean = np.mean(np.stack(mids).astype(np.float32), axis=0)
        scale = float(difference(np.stack(mids), blank).mean())
        out["spread"] = float(np.mean([difference(m[None], mean)[0] for m in mids])) / scale
        out["in_contact"] = float(np.mean(holds)) / scale
    width = np.concatenate([d["qpos"][:, 7] for d in demos])
    out["width_accuracy"], out["width_cut"] = best_threshold_accuracy(width, contact)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", required=True)
    ap.add_argument("--data", default="data")
    ap.add_argument("--episodes", default="0-49", help="demos (default: the training split)")
    ap.add_argument("--threshold", type=float, default=2.0, help="grey levels from no contact that count as contact")
    args = ap.parse_args(argv)
    try:
        manifest = storage.load_manifest(args.data, args.task)
        episodes = record_demos.parse_episodes(args.episodes)
        rows = [manifest["episodes"].get(str(e)) for e in episodes]
        if any(r is None for r in rows):
            raise ValueError(f"{storage.manifest_path(args.data, args.task)} lacks some of episodes {args.episodes}; "
                             f"record them with {storage.record_hint(args.task, args.episodes)}")
        demos = [storage.read_episode(storage.episode_path(args.data, args.task, e, r), streams=list(SIDES))
                 for e, r in zip(episodes, rows)]
        cfg = sim_env.SimConfig.from_dict(manifest["sim_config"]).tactile_config()
    except (FileNotFoundError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(f"{args.task}, demos {args.episodes}, {sum(len(d['qpos']) for d in demos)} frames; "
          f"contact = more than {args.threshold:g} grey levels from the no-contact image")
    for stream, side in SIDES.items():
        s = pad_signal(demos, stream, tactile.no_contact_image(cfg, side), args.threshold)
        line = (f"  {stream}: contact {s['contact_share']:.1%} of frames ({s['demos_in_contact']}/{s['demos']} demos), "
                f"{s['contact_diff']:.1f} grey levels")
        if "spread" in s:
            line += f"; spread between demos {s['spread']:.1%}; in contact {s['in_contact']:.1%}"
        print(line + f"; gripper width < {s['width_cut']:.4f} predicts contact on {s['width_accuracy']:.1%} of frames")
    return 0


if __name__ == "__main__":
    sys.exit(main())
