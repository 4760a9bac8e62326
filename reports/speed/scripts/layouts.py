"""The baseline's convolution-weight layouts compared. Usage: python layouts.py LAYOUT [STEPS]: tools.bench train's Lift Can
baseline row (steps 4-STEPS timed, default 20) with LAYOUT = per_layer (train.py's: channels-last except where a conv's
input is 1x1, train.conv_weights_in_run_layout), contiguous (train.py before it) or channels_last (every conv weight).
same_steps.py and prof.py take the same names."""
import sys, os
sys.path.insert(0, os.getcwd())
import torch
import presets
import speedups
import train
from tools import bench

LAYOUTS = ("per_layer", "contiguous", "channels_last")


def check(layout: str) -> str:
    if layout not in LAYOUTS:
        raise SystemExit(f"layout {layout!r}: use one of {', '.join(LAYOUTS)}")
    return layout


def set_layout(model, optimizer, preset, layout: str) -> None:
    """Give a fresh baseline's conv weights `layout` (before its first step: AdamW's moments then follow)."""
    if check(layout) == "per_layer":
        train.conv_weights_in_run_layout(model, optimizer, preset)
    elif layout == "channels_last":
        model.to(memory_format=torch.channels_last)


def apply(layout: str) -> None:
    """Make train.train lay the baseline's conv weights out as `layout`."""
    if check(layout) != "per_layer":
        train.conv_weights_in_run_layout = lambda model, optimizer, preset: set_layout(model, optimizer, preset, layout)


if __name__ == "__main__":
    apply(sys.argv[1])
    speedups.keep_freed_memory()                  # as train.py's main
    bench.bench_train(presets.PRESETS["cpu"], "lift_can", ("act",), int(sys.argv[2]) if sys.argv[2:] else 20)
