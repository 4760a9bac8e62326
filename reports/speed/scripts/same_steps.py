"""Loss and gradient norm of the first N baseline steps at Lift Can's cpu preset, every step logged.
Usage: python same_steps.py KEEP N [LAYOUT]. KEEP = 1 sets speedups.keep_freed_memory first, 0 leaves glibc's
defaults; LAYOUT (layouts.py: per_layer, train.py's and the default, contiguous or channels_last) the baseline's
convolution weights' order."""
import sys, os, json, dataclasses, tempfile
sys.path.insert(0, os.getcwd())
import presets
import speedups
import train
if sys.argv[1] == "1":
    assert speedups.keep_freed_memory()
if sys.argv[3:]:
    import layouts
    layouts.apply(sys.argv[3])
preset = dataclasses.replace(presets.PRESETS["cpu"], diag_every=1, ckpt_every=1000)
with tempfile.TemporaryDirectory() as runs:                 # its checkpoints are ~1 GB: not kept
    train.train("act", "lift_can", preset, "data", runs, steps=int(sys.argv[2]), log=lambda *_: None)
    for r in map(json.loads, open(f"{runs}/cpu/lift_can/act/log.jsonl")):
        print(r["step"], repr(r["loss"]), repr(r["grad_norm"]), f"{r['sec_per_step']:.3f}")
