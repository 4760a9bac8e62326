"""Which ops call aten::copy_ on the 512x512x3x3 convolution weights in a Lift Can baseline step (cpu preset, batch 32)."""
import sys, os
sys.path.insert(0, os.getcwd())
import torch, train, act
from torch.profiler import profile, ProfilerActivity
train.keep_freed_memory()
task = "lift_can"; preset = train.PRESETS["cpu"]
demos, _ = train.load_demos("data", task, train.split_episodes(task)["train"], preset)
norm = train.norm_stats(demos)
torch.manual_seed(0)
st = train.stage(preset, "act")
model = act.ACTPolicy(train.act_config(preset, task), "act"); model.train()
opt, sch = train.build_optimizer(model, st)
def one(step):
    b = train.make_batch(demos, train.step_items(demos, 0, step, st.effective_batch), model.cfg.streams, norm, 50, None)
    opt.zero_grad(set_to_none=True)
    out = model(b["qpos"], b["images"], b["actions"], b["is_pad"], None, None, current=None)
    model.loss(out, b["actions"], b["is_pad"])["loss"].backward()
    train.optimizer_step(opt, sch, st.clip, measure=False)
for s in range(2): one(s)
with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as p:
    for s in range(2, 4): one(s)
ka = p.key_averages(group_by_input_shape=True)
rows = sorted([e for e in ka if e.key == "aten::copy_"], key=lambda e: -e.self_cpu_time_total)[:12]
for e in rows:
    print(f"{e.self_cpu_time_total/2e3:8.1f} ms/step {e.count//2:5d} calls/step  {str(e.input_shapes)[:150]}")
# who calls copy_: parent ops

from collections import Counter
c = Counter(); t = Counter()
for ev in p.events():
    if ev.name == "aten::copy_" and ev.input_shapes and ev.input_shapes[0] == [512, 512, 3, 3]:
        chain = []; q = ev.cpu_parent
        while q is not None and len(chain) < 4:
            chain.append(q.name); q = q.cpu_parent
        c[" <- ".join(chain)] += 1; t[" <- ".join(chain)] += ev.self_cpu_time_total
for k, n in c.most_common(8):
    print(f"PARENT {n//2:4d}/step {t[k]/2e3:8.1f} ms/step  {k}")

