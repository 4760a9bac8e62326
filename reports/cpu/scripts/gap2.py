"""Fresh-process variants of the two-camera baseline step: 50 vs 2 demos, flush-to-zero set before any thread starts."""
import sys
flush, ndemos = sys.argv[1] == "ftz", int(sys.argv[2])
import torch
torch.set_flush_denormal(flush)   # before the first parallel region: OpenMP threads inherit MXCSR
import dataclasses, json, os, shutil, functools
sys.path.insert(0, os.getcwd())
import train, act
task, steps = "lift_can", 40
preset = dataclasses.replace(train.PRESETS["cpu"], diag_every=1, ckpt_every=10**9)
demos, sha = train.load_demos("data", task, train.split_episodes(task)["train"], preset)
norm = train.norm_stats(demos)
demos = demos[:ndemos]
root = f"/tmp/gap/{sys.argv[1]}_{ndemos}"; shutil.rmtree(root, ignore_errors=True)
st = train.stage(preset, "act", steps)
run = train.run_paths(root, preset, task, st); os.makedirs(run.out_dir, exist_ok=True)
torch.manual_seed(0)
model = act.ACTPolicy(train.act_config(preset, task), "act")
opt, sch = train.build_optimizer(model, st)
meta = functools.partial(train.checkpoint_meta, "act", task, preset, model=model, norm=norm, demos_sha=sha,
                         episodes=[], baseline_sha=None)
train.fit(st, preset, model, opt, sch, demos, norm, 0, 0, train.Dist(0, 1), run, meta, lambda *a: None, task)
at = {r["step"]: r["sec_per_step"] * r["step"] for r in map(json.loads, open(run.log))}
print(f"{sys.argv[1]:<6} {ndemos:>2} demos {(at[steps] - at[3]) / (steps - 3):.3f} s/step (steps 4-{steps})", flush=True)
shutil.rmtree(root, ignore_errors=True)
