"""torch.compile against eager for the baseline's training step (cpu preset, micro 16 x accum 2, contiguous conv weights).
Usage: python compile_step.py TASK eager|compile: the first step's seconds (compilation), then s/step over steps 5-16."""
import sys, os, time
sys.path.insert(0, os.getcwd())
import torch, train, act
train.keep_freed_memory()
task, mode = sys.argv[1], sys.argv[2]
preset = train.PRESETS["cpu"]
demos, _ = train.load_demos("data", task, list(range(8)), preset)
norm = train.norm_stats(demos)
torch.manual_seed(0)
st = train.stage(preset, "act")
model = act.ACTPolicy(train.act_config(preset, task), "act"); model.train()
opt, sch = train.build_optimizer(model, st)
net = torch.compile(model) if mode == "compile" else model


def one(step: int) -> float:
    opt.zero_grad(set_to_none=True)
    items, total = train.step_items(demos, 0, step, 32), 0.0
    for k in range(2):
        b = train.make_batch(demos, items[16 * k:16 * (k + 1)], model.cfg.streams, norm, 50, None)
        out = net(b["qpos"], b["images"], b["actions"], b["is_pad"], None, None, current=None)
        loss = model.loss(out, b["actions"], b["is_pad"])["loss"]
        (loss / 2).backward()
        total += loss.item() / 2
    train.optimizer_step(opt, sch, st.clip, measure=False)
    return total


t = time.time(); print("first step loss", one(0), f"{time.time() - t:.1f} s", flush=True)
for s in range(1, 4):
    one(s)
t = time.time()
for s in range(4, 16):
    loss = one(s)
print(mode, f"{(time.time() - t) / 12:.3f} s/step, loss at step 16 {loss}")
