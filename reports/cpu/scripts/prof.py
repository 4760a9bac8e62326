"""torch.profiler over baseline training steps at the cpu preset (batch 32): top ops by self CPU time.
Usage: python prof.py TASK [copies] [LAYOUT]; with `copies`, which ops call aten::copy_ on the 512x512x3x3 conv weights;
LAYOUT (layouts.py: per_layer, as train.py, contiguous or channels_last) the conv weights' order."""
import sys, os
sys.path.insert(0, os.getcwd())
import torch, train, act
import layouts
from torch.profiler import profile, ProfilerActivity
task = sys.argv[1]
train.keep_freed_memory()   # as train.py's loop (since commit b4e52aa)
preset = train.PRESETS["cpu"]
demos, _ = train.load_demos("data", task, train.split_episodes(task)["train"], preset)
norm = train.norm_stats(demos)
torch.manual_seed(0)
st = train.stage(preset, "act")
model = act.ACTPolicy(train.act_config(preset, task), "act"); model.train()
copies = "copies" in sys.argv[2:]
opt, sch = train.build_optimizer(model, st)
layouts.set_layout(model, opt, preset, next((a for a in sys.argv[2:] if a != "copies"), "per_layer"))
def one(step):
    b = train.make_batch(demos, train.step_items(demos, 0, step, st.effective_batch), model.cfg.streams, norm, 50, None)
    opt.zero_grad(set_to_none=True)
    out = model(b["qpos"], b["images"], b["actions"], b["is_pad"], None, None, current=None)
    model.loss(out, b["actions"], b["is_pad"])["loss"].backward()
    train.optimizer_step(opt, sch, st.clip, measure=False)
for s in range(3): one(s)
with profile(activities=[ProfilerActivity.CPU], record_shapes=copies) as p:
    for s in range(3, 9): one(s)
if not copies:
    print(p.key_averages().table(sort_by="self_cpu_time_total", row_limit=30, max_name_column_width=45))
else:
    from collections import Counter
    calls, ms = Counter(), Counter()
    for ev in p.events():
        if ev.name == "aten::copy_" and ev.input_shapes and ev.input_shapes[0] == [512, 512, 3, 3]:
            chain, q = [], ev.cpu_parent
            while q is not None and len(chain) < 4:
                chain.append(q.name); q = q.cpu_parent
            calls[" <- ".join(chain)] += 1; ms[" <- ".join(chain)] += ev.self_cpu_time_total / 1e3
    for k, n in calls.most_common(8):
        print(f"{n / 6:5.1f} calls/step {ms[k] / 6:8.1f} ms/step  {k}")
