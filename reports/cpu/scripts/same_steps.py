"""Loss and gradient norm of the first N baseline steps at Lift Can's cpu preset, every step logged.
Usage: python same_steps.py KEEP N [channels_last]. KEEP = 1 sets train.keep_freed_memory first, 0 leaves glibc's
defaults; channels_last stores the baseline's convolution weights in channels-last order (an experiment, not in
train.py: the images already reach the ResNets channels-last, so torch copies every weight per call)."""
import sys, os, json, dataclasses, tempfile
sys.path.insert(0, os.getcwd())
import torch
import train
if sys.argv[1] == "1":
    assert train.keep_freed_memory()
if sys.argv[3:] == ["channels_last"]:
    build = train.build_policy
    train.build_policy = lambda *a, **k: (lambda m, n: (m.to(memory_format=torch.channels_last), n))(*build(*a, **k))
preset = dataclasses.replace(train.PRESETS["cpu"], diag_every=1, ckpt_every=1000)
runs = tempfile.mkdtemp()
train.train("act", "lift_can", preset, "data", runs, steps=int(sys.argv[2]), log=lambda *_: None)
for r in map(json.loads, open(f"{runs}/cpu/lift_can/act/log.jsonl")):
    print(r["step"], repr(r["loss"]), repr(r["grad_norm"]), f"{r['sec_per_step']:.3f}")
