"""Interleaved A/B timing of baseline training steps in one process (host noise hits both alike).
usage: ab.py TASK ROUNDS STEPS_PER_ROUND 'A:--set k=v ...' 'B:...'; a variant 'oldclip' uses clip_grad_norm_(inf)."""
import sys, os, time, statistics, shlex
sys.path.insert(0, os.getcwd())
import numpy as np, torch, train, act
task, rounds, per = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
variants = []
for spec in sys.argv[4:]:
    name, _, sets = spec.partition(":")
    toks = shlex.split(sets)
    oldclip = "oldclip" in toks
    assigns = [toks[i + 1] for i, t in enumerate(toks) if t == "--set"]
    variants.append((name, train.override(train.PRESETS["cpu"], assigns), oldclip))
base = variants[0][1]
demos, _ = train.load_demos("data", task, train.split_episodes(task)["train"], base)
norm = train.norm_stats(demos)
state = []
for name, preset, oldclip in variants:
    torch.manual_seed(0)
    st = train.stage(preset, "act")
    model = act.ACTPolicy(train.act_config(preset, task), "act"); model.train()
    opt, sch = train.build_optimizer(model, st)
    state.append((name, preset, oldclip, st, model, opt, sch, []))
step = 0
def one(preset, oldclip, st, model, opt, sch):
    global step
    items = train.step_items(demos, 0, step, st.effective_batch); step += 1
    b = train.make_batch(demos, items, model.cfg.streams, norm, model.cfg.chunk_size, None)
    opt.zero_grad(set_to_none=True)
    out = model(b["qpos"], b["images"], b["actions"], b["is_pad"], None, None, current=None)
    model.loss(out, b["actions"], b["is_pad"])["loss"].backward()
    if oldclip:
        torch.nn.utils.clip_grad_norm_([p for g in opt.param_groups for p in g["params"]], float("inf")).item()
        opt.step(); sch.step()
    else:
        train.optimizer_step(opt, sch, st.clip, measure=False)
for r in range(rounds + 1):
    for name, preset, oldclip, st, model, opt, sch, times in state:
        t0 = time.perf_counter()
        for _ in range(per):
            one(preset, oldclip, st, model, opt, sch)
        if r:                                   # round 0 is warm-up
            times.append((time.perf_counter() - t0) / per)
print(f"{task}: {rounds} rounds x {per} steps per variant, interleaved, {torch.get_num_threads()} threads")
ref = statistics.median(state[0][7])
for name, preset, oldclip, st, model, opt, sch, times in state:
    med = statistics.median(times)
    print(f"  {name:<10} batch {st.effective_batch:>3}  median {med:.3f} s/step  (min {min(times):.3f}, max {max(times):.3f})"
          f"  {med / ref:.3f}x {state[0][0]}", flush=True)
