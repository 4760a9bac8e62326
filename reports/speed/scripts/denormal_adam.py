"""Fused AdamW on a baseline resume.pt's state: how many first moments are denormal, and one optimizer step's
time as saved against with those moments zeroed (synthetic gradients, most of them exactly zero like dead units).
Usage (repository root): python reports/speed/scripts/denormal_adam.py RUNS/cpu/TASK/act/resume.pt TASK"""
import copy, sys, os, time
sys.path.insert(0, os.getcwd())
import torch, presets, train, act

path, task = sys.argv[1], sys.argv[2]
saved = torch.load(path, weights_only=False, map_location="cpu")
preset = presets.PRESETS["cpu"]
model = act.ACTPolicy(train.act_config(preset, task), "act")
model.load_state_dict(saved["model"])
opt, _ = train.build_optimizer(model, train.stage(preset, "act"))
tiny = torch.finfo(torch.float32).tiny


def denormal(t: torch.Tensor) -> int:
    return ((t.abs() > 0) & (t.abs() < tiny)).sum().item()


def step_ms(zero_denormal_moments: bool) -> float:
    opt.load_state_dict(copy.deepcopy(saved["optimizer"]))      # a copy: load_state_dict may alias the tensors
    if zero_denormal_moments:
        for v in opt.state.values():
            v["exp_avg"].masked_fill_(v["exp_avg"].abs() < tiny, 0.0)
    g = torch.Generator().manual_seed(0)
    for p in model.parameters():
        p.grad = torch.randn(p.shape, generator=g) * 1e-3
        p.grad[p.grad.abs() < 2e-3] = 0
    times = []
    for _ in range(5):
        t = time.perf_counter(); opt.step(); times.append(time.perf_counter() - t)
    return sorted(times)[2] * 1e3


state = saved["optimizer"]["state"].values()
print(f"denormal: weights {sum(denormal(t) for t in saved['model'].values() if t.is_floating_point())}, "
      f"exp_avg {sum(denormal(v['exp_avg']) for v in state)}, exp_avg_sq {sum(denormal(v['exp_avg_sq']) for v in state)}"
      f" of {sum(v['exp_avg'].numel() for v in state)}")
for zero in (False, True, False, True):
    print(f"{'moments zeroed' if zero else 'as saved':>15}: median AdamW step {step_ms(zero):.1f} ms")
