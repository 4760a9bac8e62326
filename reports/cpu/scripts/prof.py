"""torch.profiler over baseline training steps at the cpu preset (batch 32): top ops by self CPU time."""
import sys, os
sys.path.insert(0, os.getcwd())
import torch, train, act
from torch.profiler import profile, ProfilerActivity
task = sys.argv[1]
train.keep_freed_memory()   # as train.py's loop (since commit b4e52aa)
preset = train.PRESETS["cpu"]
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
for s in range(3): one(s)
with profile(activities=[ProfilerActivity.CPU]) as p:
    for s in range(3, 9): one(s)
print(p.key_averages().table(sort_by="self_cpu_time_total", row_limit=30, max_name_column_width=45))
