"""torch.profiler over baseline training steps at the cpu preset (batch 32): top ops by self CPU time.
Usage: python prof.py TASK [copies|ops] [LAYOUT]; with `copies`, which ops call aten::copy_ on the 512x512x3x3 conv
weights; with `ops`, the top table and then aten::copy_, aten::bernoulli_ and aten::mm per step, by input shape and
calling ops; LAYOUT (layouts.py: per_layer, as train.py, contiguous or channels_last) the conv weights' order."""
import sys, os
sys.path.insert(0, os.getcwd())
import torch, presets, protocol, speedups, train, act
import layouts
from torch.profiler import profile, ProfilerActivity
task = sys.argv[1]
speedups.keep_freed_memory()   # as train.py's loop (since commit b4e52aa)
preset = presets.PRESETS["cpu"]
demos, _ = train.load_demos("data", task, protocol.split_episodes(task)["train"], preset)
norm = train.norm_stats(demos)
torch.manual_seed(0)
st = train.stage(preset, "act")
model = act.ACTPolicy(train.act_config(preset, task), "act"); model.train()
mode = next((a for a in sys.argv[2:] if a in ("copies", "ops")), "")
copies = mode == "copies"
opt, sch = train.build_optimizer(model, st)
layouts.set_layout(model, opt, preset, next((a for a in sys.argv[2:] if a not in ("copies", "ops")), "per_layer"))
def one(step):
    b = train.make_batch(demos, train.step_items(demos, 0, step, st.effective_batch), model.cfg.streams, norm, 50, None)
    opt.zero_grad(set_to_none=True)
    out = model(b["qpos"], b["images"], b["actions"], b["is_pad"], None, None, current=None)
    model.loss(out, b["actions"], b["is_pad"])["loss"].backward()
    train.optimizer_step(opt, sch, st.clip, measure=False)
for s in range(3): one(s)
with profile(activities=[ProfilerActivity.CPU], record_shapes=bool(mode)) as p:
    for s in range(3, 9): one(s)
from collections import Counter
def callers(ev, depth):
    chain, q = [], ev.cpu_parent
    while q is not None and len(chain) < depth:
        chain.append(q.name); q = q.cpu_parent
    return " <- ".join(chain)
if not copies:
    print(p.key_averages().table(sort_by="self_cpu_time_total", row_limit=30, max_name_column_width=45))
if mode == "ops":
    for op in ("aten::copy_", "aten::bernoulli_", "aten::mm"):
        calls, ms = Counter(), Counter()
        for ev in p.events():
            if ev.name == op:
                key = f"{ev.input_shapes[0] if ev.input_shapes else ''} {callers(ev, 3)}"
                calls[key] += 1; ms[key] += ev.self_cpu_time_total / 1e3
        print(f"== {op}: {sum(ms.values()) / 6:.1f} ms/step")
        for key, v in ms.most_common(14):
            print(f"{calls[key] / 6:5.1f} calls/step {v / 6:8.1f} ms/step  {key}")
if copies:
    calls, ms = Counter(), Counter()
    for ev in p.events():
        if ev.name == "aten::copy_" and ev.input_shapes and ev.input_shapes[0] == [512, 512, 3, 3]:
            calls[callers(ev, 4)] += 1; ms[callers(ev, 4)] += ev.self_cpu_time_total / 1e3
    for k, n in calls.most_common(8):
        print(f"{n / 6:5.1f} calls/step {ms[k] / 6:8.1f} ms/step  {k}")
