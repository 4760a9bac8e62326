"""torch.profiler over AFM-family training steps 11-30 (ifm, Put Shelf, cpu preset, from a 1-step baseline: the step's
cost does not depend on the weights), then the one-time encodings of the training frames, timed and compared.
Usage: python prof_afm.py [ARM]."""
import sys, os, dataclasses, tempfile, time
sys.path.insert(0, os.getcwd())
import torch, presets, protocol, speedups, train
from torch.profiler import profile, ProfilerActivity, schedule
arm, task = (sys.argv[1:] or ["ifm"])[0], "put_shelf"
speedups.keep_freed_memory()                                   # as train.py's main
preset = dataclasses.replace(presets.PRESETS["cpu"], ckpt_every=10000)
root = tempfile.TemporaryDirectory()                        # its checkpoints are ~1 GB: removed at exit
runs, episodes = root.name, protocol.split_episodes(task)["train"]
train.train("act", task, preset, "data", runs, steps=1, episodes=episodes, log=lambda *_: None)
prof = profile(activities=[ProfilerActivity.CPU], schedule=schedule(wait=10, warmup=2, active=20, repeat=1))
step = train.optimizer_step
train.optimizer_step = lambda *a, **k: (step(*a, **k), prof.step())[0]
prof.start()
train.train(arm, task, preset, "data", runs, steps=33, episodes=episodes, log=lambda *_: None)
prof.stop()
print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=15, max_name_column_width=40))

demos, sha = train.load_demos("data", task, episodes, preset)
st = train.stage(preset, arm)
model, _ = train.build_policy(st, task, preset, train.run_paths(runs, preset, task, st), sha, train.norm_stats(demos))
t = time.time(); future = train.encode_demos(model, demos); t_future = time.time() - t
t = time.time(); tokens, grids = train.encode_current_demos(model, demos); t_current = time.time() - t
cams = grids[0][0] * grids[0][1]                            # one camera: H is the mean of its tokens, L, R the next two
cam, left, right = model.future.encoders.stream_names     # encode_demos' features are keyed by stream
diff = max(max((f[cam] - c[:, :cams].mean(1)).abs().max().item(), (f[left] - c[:, cams]).abs().max().item(),
               (f[right] - c[:, cams + 1]).abs().max().item()) for f, c in zip(future, tokens))
print(f"{sum(d.T for d in demos)} frames: future encoders {t_future:.1f} s, current {t_current:.1f} s; "
      f"largest |future - the same from the current tokens| {diff:.3g}")
