"""Benchmark: act.py's baseline training step against the original ACT code, same config, same inputs.

    python tools/bench_original_act.py ACT_REPO [--steps 12] [--batch 8] [--size 96x128]

ACT_REPO is a clone of https://github.com/tonyzhaozh/act (the speed issue's reference; not a
dependency of this project, so this is a script beside the suite, not a test). Both models get the
paper's dimensions (hidden 512, ffn 3200, 8 heads, 4 encoder / 7 decoder layers, chunk 50, latent
32, KL weight 10), three camera streams of the same random images, the same qpos and action
chunk (14-dim, ACT's hard-coded state size), and each its own training step:

- ACT: `detr_vae.build` (one ResNet-18 shared by the three cameras, layer1 and the stem frozen by
  DETR's backbone, the loss read from the first decoder layer), the loss of ACT's `policy.py`
  (ImageNet normalisation, masked L1 + KL), and `detr/main.py`'s AdamW groups (lr 1e-5 for the
  rest, lr_backbone 1e-5 for the backbone, weight decay 1e-4); no clipping, as imitate_episodes.py.
- act.py: `ACTPolicy(arm="act")` with one ResNet-18 per stream (the paper's per-stream encoders),
  the last decoder layer read, and train.py's own step (`build_optimizer`, `optimizer_step`).

ACT's pretrained ResNet download is switched off (random weights, as every backbone here), and
ACT's `import IPython` (a debugging hook) is given a stand-in module when IPython is absent.
Prints s/step for each (the first 2 steps are warm-up and not timed) and the ratio act.py / ACT.
Run it alone on the machine: a second heavy process makes both numbers meaningless.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
import types

import torch
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import act      # noqa: E402
import presets
import train    # noqa: E402

STATE_DIM = 14   # ACT's detr_vae.build hard-codes a 14-dim state and action
CAMERAS = ("cam0", "cam1", "cam2")


def original_act(repo: str, cfg: act.ACTConfig):
    """ACT's DETRVAE, its loss and its optimizer, built from the clone at `repo`."""
    for path in (repo, os.path.join(repo, "detr")):
        if not os.path.isdir(path):
            raise FileNotFoundError(f"{path} not found: pass a clone of https://github.com/tonyzhaozh/act")
        sys.path.insert(0, path)
    try:
        import IPython  # noqa: F401
    except ImportError:
        sys.modules["IPython"] = types.SimpleNamespace(embed=lambda *a, **k: None)
    import detr.models.backbone as act_backbone
    import detr.models.detr_vae as detr_vae
    from policy import kl_divergence
    act_backbone.is_main_process = lambda: False        # pretrained=False: no download
    args = argparse.Namespace(
        hidden_dim=cfg.hidden_dim, dim_feedforward=cfg.dim_feedforward, enc_layers=cfg.enc_layers,
        dec_layers=cfg.dec_layers, nheads=cfg.n_heads, num_queries=cfg.chunk_size, dropout=cfg.dropout,
        camera_names=list(CAMERAS), backbone="resnet18", dilation=False, position_embedding="sine",
        lr_backbone=1e-5, lr=1e-5, weight_decay=1e-4, pre_norm=False, masks=False)
    model = detr_vae.build(args)
    groups = [{"params": [p for n, p in model.named_parameters() if "backbone" not in n and p.requires_grad]},
              {"params": [p for n, p in model.named_parameters() if "backbone" in n and p.requires_grad],
               "lr": args.lr_backbone}]
    optimizer = torch.optim.AdamW(groups, lr=args.lr, weight_decay=args.weight_decay)
    mean = torch.tensor(act.IMAGENET_MEAN)[:, None, None]
    std = torch.tensor(act.IMAGENET_STD)[:, None, None]

    def step(qpos, images, actions, is_pad):
        image = (torch.stack([images[c] for c in CAMERAS], dim=1) - mean) / std      # (B, 3 cams, 3, H, W)
        a_hat, _, (mu, logvar) = model(qpos, image, None, actions, is_pad)
        total_kld, _, _ = kl_divergence(mu, logvar)
        l1 = (F.l1_loss(actions, a_hat, reduction="none") * ~is_pad.unsqueeze(-1)).mean()
        loss = l1 + total_kld[0] * cfg.kl_weight
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        return loss.item()
    return model, step


def this_act(cfg: act.ACTConfig):
    """act.py's baseline and train.py's step for it."""
    model = act.ACTPolicy(cfg, "act")
    st = train.stage(presets.PAPER, "act")
    optimizer, scheduler = train.build_optimizer(model, st)

    def step(qpos, images, actions, is_pad):
        optimizer.zero_grad(set_to_none=True)
        losses = model.loss(model(qpos, images, actions, is_pad), actions, is_pad)
        losses["loss"].backward()
        train.optimizer_step(optimizer, scheduler, st.clip)
        return losses["loss"].item()
    return model, step


def paper_config() -> act.ACTConfig:
    """The paper preset's model, with ACT's 14-dim state/action and three camera streams, no tactile."""
    base = presets.PAPER.act
    return act.ACTConfig(**{**{f: getattr(base, f) for f in base.__dataclass_fields__},
                            "action_dim": STATE_DIM, "state_dim": STATE_DIM, "cameras": CAMERAS, "tactile": ()})


def timed(step, inputs, steps: int) -> float:
    for _ in range(2):
        step(*inputs)
    t0 = time.perf_counter()
    for _ in range(steps):
        step(*inputs)
    return (time.perf_counter() - t0) / steps


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("act_repo", help="a clone of https://github.com/tonyzhaozh/act")
    ap.add_argument("--steps", type=int, default=12, help="timed steps per model (after 2 warm-up)")
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--size", default="96x128", help="camera image HxW")
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    a = ap.parse_args(argv)
    try:
        h, w = (int(v) for v in a.size.split("x"))
    except ValueError:
        print(f"error: --size {a.size!r}: give HxW, e.g. 96x128", file=sys.stderr)
        return 2
    torch.set_num_threads(a.threads)
    cfg = paper_config()
    g = torch.Generator().manual_seed(0)
    images = {c: torch.rand(a.batch, 3, h, w, generator=g) for c in CAMERAS}
    qpos = torch.randn(a.batch, STATE_DIM, generator=g)
    actions = torch.randn(a.batch, cfg.chunk_size, STATE_DIM, generator=g)
    is_pad = torch.zeros(a.batch, cfg.chunk_size, dtype=torch.bool)
    is_pad[:, -10:] = True
    inputs = (qpos, images, actions, is_pad)
    torch.manual_seed(0)
    try:
        ref_model, ref_step = original_act(a.act_repo, cfg)
    except FileNotFoundError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    torch.manual_seed(0)
    our_model, our_step = this_act(cfg)
    print(f"batch {a.batch}, 3 cameras {h}x{w}, {torch.get_num_threads()} threads; trainable parameters: "
          f"ACT {act.count_parameters(ref_model)[1] / 1e6:.1f}M, act.py {act.count_parameters(our_model)[1] / 1e6:.1f}M")
    ref = timed(ref_step, inputs, a.steps)
    ours = timed(our_step, inputs, a.steps)
    ref2 = timed(ref_step, inputs, a.steps)          # again, so drift of the machine shows
    print(f"original ACT: {ref:.3f} s/step (again after act.py: {ref2:.3f})")
    print(f"act.py:       {ours:.3f} s/step")
    print(f"act.py / ACT: {ours / ((ref + ref2) / 2):.2f}x the time per step (< 1 = act.py faster)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
