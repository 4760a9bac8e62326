"""The ACT policy: the UniVTAC-ACT* baseline and its AFM-family integration (paper Sec. III-C, IV-C/D).

One class, four arms:
  'act'         the baseline: CVAE on (latent 32, KL weight 10; z = 0 at inference),
                memory [latent, proprio, current tokens], loss = masked L1 + kl_weight * KL.
  'afm', 'ifm'  CVAE off (z = 0 always), 12 gated future slots from afm.py with the route
                of Eq. 9 / Eq. 10, memory of Eq. 11, loss = masked L1 only (Eq. 12).
  'zero-train'  as 'afm', but literal (B, 12, D) zeros replace the encoded future before
                the future modules; it never reads future data.
plus the evaluation switch ``forced_zero=True`` (AFM Forced-Zero): every slot zeroed.

The AFM family starts from a trained baseline: ``ACTPolicy.from_baseline``.

Three known quirks of the public ACT code, and what this file does:
  1. ACT reads the FIRST decoder layer's output (hs[0]), so 6 of its 7 decoder layers never
     touch the loss. We read the LAST layer: the paper's model is a 7-layer decoder
     (TransformerDecoder.forward; test_decoder_reads_last_layer).
  2. ACT's masked L1 divides by all entries, padded ones included. That is literally the
     paper's Eq. 12, mean(|a_hat - a| * 1_not-pad), so we keep it: with a fixed chunk the
     denominator is the constant B * chunk * action_dim, and chunks running past the episode
     end simply weigh less (ACTPolicy.loss; test_l1_divides_by_all_entries).
  3. ACT's temporal ensembling gives the OLDEST prediction the largest weight. The paper
     says exp(-0.01 * age); we read age as policy calls since the chunk was predicted, so
     the NEWEST prediction weighs most. ACTConfig.temporal_agg_weigh_newest=False restores
     ACT's ordering (ChunkAggregator; test_aggregator_hand_worked).

Weights start random here (no downloads): ACTConfig.camera_weights / tactile_weights take a
local torchvision resnet18 state_dict file (tactile_pretrain.py makes a tactile one from contacts).
"""
from __future__ import annotations

import argparse
import math
import os
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np
import torch
import torchvision
from torch import Tensor, nn
from torchvision.ops import FrozenBatchNorm2d

from afm import AFMConfig, FutureMemory

ARMS = ("act", "afm", "ifm", "zero-train")
ROUTE_OF_ARM = {"afm": "afm", "ifm": "ifm", "zero-train": "afm"}   # AFM Zero-Train keeps the AFM route
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def why(default, reason: str):
    """A config field with its default and the reason printed when a run departs from the paper's value."""
    return field(default=default, metadata={"why": reason})


@dataclass
class ACTConfig:
    chunk_size: int = 50                # action queries; the decoder emits a (B, 50, 8) normalised chunk
    action_dim: int = 8                 # 7 joint targets + gripper width
    state_dim: int = 8                  # qpos: 7 joints + gripper width
    hidden_dim: int = why(512, "transformer cost on CPU (encoder layers, heads, chunk kept)")
    n_heads: int = 8                    # head dim = hidden / heads = 64 (the sqrt(64) of Eq. 6)
    enc_layers: int = 4
    dec_layers: int = why(7, "the public ACT code reads the first decoder layer's output, so its baseline computes "
                             "one; cheaper on CPU, not the cpu preset (lost on development episodes: "
                             "reports/recipe/ablation/)")
    dim_feedforward: int = why(3200, "transformer cost on CPU")
    dropout: float = 0.1
    latent_dim: int = 32                # CVAE latent (baseline only)
    kl_weight: float = 10.0             # baseline only; the AFM family has no KL term (Eq. 12)
    temporal_agg_decay: float = 0.01    # rollout ensemble weight exp(-0.01 * age)
    temporal_agg_weigh_newest: bool = True   # quirk 3: True = paper reading; False = ACT code (oldest weighs most)
    cameras: tuple[str, ...] = ("cam_high",)            # ('cam_high', 'cam_wrist') for insert_tube, lift_can
    # first = L, second = R in the AFM family
    tactile: tuple[str, ...] = why(("tac_left", "tac_right"),
                                   "vision-only ACT (UniVTAC's Table I ablation): no tactile stream is read")
    camera_weights: str | None = None   # torchvision resnet18 state_dict read when a baseline is built; None = random
    # a resnet18 state_dict read when a baseline is built (UniVTAC pretrains on contacts: tactile_pretrain.py
    # makes ours); None = random
    tactile_weights: str | None = why(None, "the paper's baseline uses UniVTAC's pretrained tactile encoder, whose "
                                            "weights we do not have: these come from our own contacts "
                                            "(tactile_pretrain.py; reports/tactile_pretrain/)")
    # ResNet-18 normalisation: ACT's FrozenBatchNorm2d, or "group" (GroupNorm)
    backbone_norm: str = why("frozen_bn", "from random weights frozen batch norm normalises nothing; GroupNorm "
                                          "does (Diffusion Policy), not the cpu preset (reports/recipe/ablation/)")
    # camera trunk output stride: 32 = ResNet-18 (2x2 tokens at 64x64), 16 = 4x4
    camera_stride: int = why(32, "64x64 images give ResNet-18 a 2x2 grid; stride 16 (layer4 unstrided) gives 4x4, "
                                 "not the cpu preset (reports/recipe/ablation/)")
    # 32 = ResNet-18, pooled: ONE token per pad (UniVTAC); 16 = a token per cell
    tactile_stride: int = why(32, "a probe of what touch can give: a token per cell of each pad's grid, not one "
                                  "pooled token (baseline only)")

    def __post_init__(self) -> None:
        self.cameras, self.tactile = tuple(self.cameras), tuple(self.tactile)   # JSON round trips give lists
        for name in ("chunk_size", "action_dim", "state_dim", "hidden_dim", "n_heads", "enc_layers",
                     "dec_layers", "dim_feedforward", "latent_dim"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"ACTConfig.{name}={getattr(self, name)} must be a positive integer")
        if self.hidden_dim % self.n_heads:
            raise ValueError(f"ACTConfig.hidden_dim={self.hidden_dim} must be divisible by n_heads={self.n_heads} "
                             "(head dim = hidden / heads, 512 / 8 = 64 in the paper)")
        if self.hidden_dim % 4:
            raise ValueError(f"ACTConfig.hidden_dim={self.hidden_dim} must be a multiple of 4 "
                             "(the 2-D sine embedding splits it into sin/cos halves for y and x)")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"ACTConfig.dropout={self.dropout} must be in [0, 1)")
        if self.kl_weight < 0 or self.temporal_agg_decay < 0:
            raise ValueError("ACTConfig.kl_weight and temporal_agg_decay must be >= 0")
        if not self.cameras:
            raise ValueError("ACTConfig.cameras is empty: give at least one camera, e.g. ('cam_high',)")
        if self.backbone_norm not in BACKBONE_NORMS:
            raise ValueError(f"ACTConfig.backbone_norm={self.backbone_norm!r}: use one of {', '.join(BACKBONE_NORMS)}")
        if self.camera_stride not in (16, 32):
            raise ValueError(f"ACTConfig.camera_stride={self.camera_stride}: use 32 (ResNet-18 as it is) or 16 "
                             "(layer4 without its stride: 4x the camera tokens)")
        if self.tactile_stride not in (16, 32):
            raise ValueError(f"ACTConfig.tactile_stride={self.tactile_stride}: use 32 (one pooled token per pad) or "
                             "16 (layer4 without its stride, unpooled: a token per cell, 2x2 at 32x32)")
        names = self.cameras + self.tactile
        if len(set(names)) != len(names):
            raise ValueError(f"ACTConfig stream names must be distinct, got cameras={self.cameras} "
                             f"tactile={self.tactile}")

    @property
    def streams(self) -> tuple[str, ...]:
        return self.cameras + self.tactile


# ---------------------------------------------------------------------------- the input contract

def image_tensor(x: np.ndarray) -> torch.Tensor:
    """(..., H, W, 3) uint8 -> (..., 3, H, W) float32 in [0, 1]."""
    return torch.from_numpy(np.ascontiguousarray(x)).movedim(-1, -3).float().div_(255.0)


def preprocess(qpos: np.ndarray, images: dict[str, np.ndarray], stats: dict) -> tuple[torch.Tensor, dict]:
    """The policy's input contract, the one preprocessing of training and evaluation: qpos (B, 8) normalised
    with the training split's statistics (stored in every checkpoint), images name -> (B, H, W, 3) uint8 to
    (B, 3, H, W) float in [0, 1] (ImageNorm then applies the ImageNet statistics inside the model)."""
    q = torch.from_numpy((qpos - stats["qpos_mean"]) / stats["qpos_std"]).float()
    return q, {n: image_tensor(v) for n, v in images.items()}


# ---------------------------------------------------------------------------- encoders

def group_norm(channels: int) -> nn.GroupNorm:
    """GroupNorm with 16 channels per group, as Diffusion Policy's from-scratch ResNet-18."""
    return nn.GroupNorm(channels // 16, channels)


BACKBONE_NORMS = {"frozen_bn": FrozenBatchNorm2d, "group": group_norm}


def resnet18_trunk(weights: str | None, norm: str = "frozen_bn", stride: int = 32) -> nn.Sequential:
    """torchvision ResNet-18 up to layer4 (512 channels, stride 32) with frozen batch norm (ACT/DETR).

    FrozenBatchNorm2d keeps its statistics and affine as buffers: they never
    train and never update, in the baseline as in the AFM family. With random
    weights it is the identity, which keeps feature scales moderate here
    (reports/recipe/README.md). Unlike DETR we train the
    stem and layer1 in the baseline too: random low-level filters are no prior
    worth keeping. norm="group" swaps in GroupNorm, which normalises whatever
    the weights (frozen batch norm from random weights normalises nothing);
    a weights file then loads without its batch-norm statistics. stride=16
    takes the stride out of layer4's first block (DETR's DC5 dilates instead,
    which torchvision's BasicBlock does not support): at 64x64 a camera gives
    a 4x4 token grid instead of 2x2, with the same parameters.
    """
    net = torchvision.models.resnet18(weights=None, norm_layer=BACKBONE_NORMS[norm])
    if stride == 16:
        net.layer4[0].conv1.stride = net.layer4[0].downsample[0].stride = (1, 1)
    if weights is not None:
        net.load_state_dict(backbone_state(weights, norm), strict=False)   # fc stays random: it is dropped below
    return nn.Sequential(OrderedDict(list(net.named_children())[:-2]))   # drop avgpool, fc


def backbone_state(weights: str, norm: str = "frozen_bn") -> dict[str, Tensor]:
    """The trunk's tensors from a torchvision resnet18 state_dict file (its fc, and for GroupNorm its batch-norm
    statistics, left out), refused with the reason when the file is missing, unreadable or not a resnet18's.
    Called when a baseline is built, and by train.py before any demo is recorded or step trained."""
    if not os.path.isfile(weights):
        raise FileNotFoundError(f"backbone weights file {weights!r} not found: give a torchvision resnet18 "
                                "state_dict (.pth) or None for random weights")
    try:
        state = torch.load(weights, map_location="cpu", weights_only=True)
    except Exception as err:   # torch raises pickle, zip and runtime errors alike for a foreign file
        raise ValueError(f"{weights!r} is not a torch state_dict file ({str(err).splitlines()[0]})") from None
    if not isinstance(state, dict):
        raise ValueError(f"{weights!r} holds a {type(state).__name__}, not a resnet18 state_dict")
    stats = ("running_mean", "running_var", "num_batches_tracked") if norm == "group" else ("num_batches_tracked",)
    state = {k: v for k, v in state.items() if not k.startswith("fc.") and not k.endswith(stats)}
    ref = {k: v.shape for k, v in torchvision.models.resnet18(weights=None, norm_layer=BACKBONE_NORMS[norm])
           .state_dict().items() if not k.startswith("fc.") and not k.endswith(stats)}
    missing = [k for k in ref if k not in state]
    unexpected = [k for k in state if k not in ref]
    shapes = [k for k in ref if k in state and tuple(state[k].shape) != tuple(ref[k])]
    if missing or unexpected or shapes:
        raise ValueError(f"{weights!r} is not a resnet18 state_dict (missing {missing[:3]}, unexpected "
                         f"{unexpected[:3]}, other shapes {shapes[:3]})")
    return state


def check_weights_files(cfg: "ACTConfig") -> None:
    """Refuse a missing or foreign camera_weights / tactile_weights file now, before anything is built."""
    for path in (cfg.camera_weights, cfg.tactile_weights):
        if path is not None:
            backbone_state(path, cfg.backbone_norm)


class ImageNorm(nn.Module):
    """[0, 1] RGB -> ImageNet-normalised, inside the model so every caller feeds the same thing."""

    def __init__(self):
        super().__init__()
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, x: Tensor) -> Tensor:
        return (x - self.mean) / self.std


class CameraEncoder(nn.Module):
    """ResNet-18 -> 1x1 conv to hidden: spatial tokens (ACT's image path)."""

    def __init__(self, hidden_dim: int, weights: str | None = None, norm: str = "frozen_bn", stride: int = 32):
        super().__init__()
        self.norm = ImageNorm()
        self.backbone = resnet18_trunk(weights, norm, stride)
        self.proj = nn.Conv2d(512, hidden_dim, kernel_size=1)

    def forward(self, img: Tensor) -> Tensor:             # (B, 3, H, W) -> (B, D, H/stride, W/stride)
        return self.proj(self.backbone(self.norm(img)))


class TactileEncoder(nn.Module):
    """ResNet-18 -> global average pool -> linear: ONE token per sensor (as UniVTAC).

    With stride 16 (a baseline probe beyond the paper) layer4 keeps its resolution and nothing is pooled: each
    cell of the pad's feature grid becomes a token, so where on the gel an object presses reaches the encoder
    as which token, not only as what the pool keeps of it.
    """

    def __init__(self, hidden_dim: int, weights: str | None = None, norm: str = "frozen_bn", stride: int = 32):
        super().__init__()
        self.pooled = stride == 32
        self.norm = ImageNorm()
        self.backbone = resnet18_trunk(weights, norm, stride)
        self.proj = nn.Linear(512, hidden_dim)

    def tokens(self, img: Tensor) -> tuple[Tensor, tuple[int, int]]:
        """-> the pad's tokens (B, h'*w', D) and their grid (h', w'): (B, 1, D) and (1, 1) pooled."""
        f = self.backbone(self.norm(img))                 # (B, 512, h', w')
        if self.pooled:
            return self.proj(f.mean(dim=(-2, -1)))[:, None], (1, 1)
        return self.proj(f.flatten(2).transpose(1, 2)), tuple(f.shape[-2:])

    def forward(self, img: Tensor) -> Tensor:             # (B, 3, h, w) -> (B, D) pooled, else (B, h'*w', D)
        tokens, _ = self.tokens(img)
        return tokens[:, 0] if self.pooled else tokens


def sine_pos_2d(h: int, w: int, dim: int, device: torch.device | None = None) -> Tensor:
    """DETR's normalised 2-D sine embedding (ACT: PositionEmbeddingSine(dim/2, normalize=True)). -> (h*w, dim)."""
    half = dim // 2
    y = torch.arange(1, h + 1, dtype=torch.float32, device=device) / (h + 1e-6) * 2 * math.pi
    x = torch.arange(1, w + 1, dtype=torch.float32, device=device) / (w + 1e-6) * 2 * math.pi
    dim_t = 10000 ** (2 * (torch.arange(half, device=device) // 2) / half)

    def embed(t: Tensor) -> Tensor:                        # (n,) -> (n, half), interleaved sin/cos
        a = t[:, None] / dim_t
        return torch.stack((a[:, 0::2].sin(), a[:, 1::2].cos()), dim=-1).flatten(1)

    pos = torch.cat([embed(y)[:, None].expand(h, w, half), embed(x)[None].expand(h, w, half)], dim=-1)
    return pos.flatten(0, 1)                               # row-major, like features.flatten(2)


def sine_pos_1d(n: int, dim: int) -> Tensor:
    """The fixed sinusoid table of ACT's CVAE encoder. -> (n, dim)."""
    i = torch.arange(dim)
    angle = torch.arange(n, dtype=torch.float32)[:, None] / 10000 ** (2 * (i // 2) / dim)
    return torch.where(i % 2 == 0, angle.sin(), angle.cos())


# ---------------------------------------------------------------------------- transformer (DETR / ACT, post-norm)

class EncoderLayer(nn.Module):
    """Post-norm encoder layer; positions are added to queries and keys at every layer (DETR)."""

    def __init__(self, d: int, heads: int, ff: int, dropout: float):
        super().__init__()
        self.attn = nn.MultiheadAttention(d, heads, dropout=dropout, batch_first=True)
        self.ff = nn.Sequential(nn.Linear(d, ff), nn.ReLU(), nn.Dropout(dropout), nn.Linear(ff, d))
        self.norm1, self.norm2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: Tensor, pos: Tensor, pad: Tensor | None = None) -> Tensor:   # (B, S, D)
        qk = x + pos
        x = self.norm1(x + self.drop(self.attn(qk, qk, x, key_padding_mask=pad, need_weights=False)[0]))
        return self.norm2(x + self.drop(self.ff(x)))


class DecoderLayer(nn.Module):
    def __init__(self, d: int, heads: int, ff: int, dropout: float):
        super().__init__()
        self.self_attn = nn.MultiheadAttention(d, heads, dropout=dropout, batch_first=True)
        self.cross_attn = nn.MultiheadAttention(d, heads, dropout=dropout, batch_first=True)
        self.ff = nn.Sequential(nn.Linear(d, ff), nn.ReLU(), nn.Dropout(dropout), nn.Linear(ff, d))
        self.norm1, self.norm2, self.norm3 = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)
        self.drop = nn.Dropout(dropout)

    def forward(self, tgt: Tensor, memory: Tensor, query_pos: Tensor, mem_pos: Tensor) -> Tensor:
        q = tgt + query_pos
        tgt = self.norm1(tgt + self.drop(self.self_attn(q, q, tgt, need_weights=False)[0]))
        read = self.cross_attn(tgt + query_pos, memory + mem_pos, memory, need_weights=False)[0]
        tgt = self.norm2(tgt + self.drop(read))
        return self.norm3(tgt + self.drop(self.ff(tgt)))


class TransformerEncoder(nn.Module):
    def __init__(self, n_layers: int, d: int, heads: int, ff: int, dropout: float):
        super().__init__()
        self.layers = nn.ModuleList(EncoderLayer(d, heads, ff, dropout) for _ in range(n_layers))

    def forward(self, x: Tensor, pos: Tensor, pad: Tensor | None = None) -> Tensor:
        for layer in self.layers:
            x = layer(x, pos, pad)
        return x


class TransformerDecoder(nn.Module):
    def __init__(self, n_layers: int, d: int, heads: int, ff: int, dropout: float):
        super().__init__()
        self.layers = nn.ModuleList(DecoderLayer(d, heads, ff, dropout) for _ in range(n_layers))
        self.norm = nn.LayerNorm(d)

    def forward(self, tgt: Tensor, memory: Tensor, query_pos: Tensor, mem_pos: Tensor) -> Tensor:
        for layer in self.layers:
            tgt = layer(tgt, memory, query_pos, mem_pos)
        return self.norm(tgt)   # quirk 1: the LAST layer's output (ACT returns the first layer's)


class CVAEEncoder(nn.Module):
    """ACT's action encoder over [CLS, qpos, a_1..a_k] with a padding mask -> (mu, logvar). Baseline only."""

    def __init__(self, cfg: ACTConfig):
        super().__init__()
        d = cfg.hidden_dim
        self.cls = nn.Embedding(1, d)
        self.qpos_proj = nn.Linear(cfg.state_dim, d)
        self.action_proj = nn.Linear(cfg.action_dim, d)
        self.encoder = TransformerEncoder(cfg.enc_layers, d, cfg.n_heads, cfg.dim_feedforward, cfg.dropout)
        self.latent_proj = nn.Linear(d, 2 * cfg.latent_dim)
        self.register_buffer("pos", sine_pos_1d(2 + cfg.chunk_size, d)[None], persistent=False)

    def forward(self, qpos: Tensor, actions: Tensor, is_pad: Tensor) -> tuple[Tensor, Tensor]:
        B = qpos.shape[0]
        x = torch.cat([self.cls.weight.expand(B, 1, -1), self.qpos_proj(qpos)[:, None],
                       self.action_proj(actions)], dim=1)                      # (B, 2 + k, D)
        pad = torch.cat([is_pad.new_zeros(B, 2), is_pad], dim=1)               # (B, 2 + k)
        mu, logvar = self.latent_proj(self.encoder(x, self.pos, pad)[:, 0]).chunk(2, dim=-1)
        return mu, logvar


def kl_divergence(mu: Tensor, logvar: Tensor) -> Tensor:
    """KL(N(mu, sigma) || N(0, 1)) summed over latent dims, averaged over the batch (ACT)."""
    return (-0.5 * (1 + logvar - mu.pow(2) - logvar.exp())).sum(dim=1).mean()


# ---------------------------------------------------------------------------- the policy

class ACTPolicy(nn.Module):
    """ACT with per-stream ResNet-18 encoders; the AFM family adds the future memory of afm.py.

    Inputs (the contract `preprocess` fixes): qpos (B, 8) normalised; images name -> (B, 3, H, W) in [0, 1];
    actions (B, chunk, 8) normalised; is_pad (B, chunk) bool; future name -> (B, N, 3, H, W)
    plus 'phase' (B, N) and 'mask' (B, N) bool. Output 'a_hat' (B, chunk, 8) normalised.

    The ACT encoder's memory (Eq. 11; `memory`), one token a column, D wide:

        baseline   [ z0       | q | M_current                                    ]
        AFM family [ z0 + s1  | q | s2 ... s12 | M_current                       ]
                     latent     qpos  11 slots   camera tokens (2x2 per camera at 64x64), one token per pad
        position   latent's     qpos's  0 ... 0   2-D sine per camera cell, one learned per pad

    z0 = latent_out_proj(z): the baseline's CVAE sample in training, z = 0 at inference and always in the AFM
    family (no CVAE); s1..s12 = tanh(gate) times the slot reader's outputs (afm.py: 4 visual slots read H,
    4 left read L and H, 4 right read R and H under AFM, Eq. 9; each only its own stream under IFM, Eq. 10).
    The decoder's 50 queries cross-attend this memory.
    """

    def __init__(self, cfg: ACTConfig, arm: str = "act", afm_cfg: AFMConfig | None = None,
                 read_weights: bool = True):
        super().__init__()
        if arm not in ARMS:
            raise ValueError(f"unknown arm {arm!r}: use one of {', '.join(ARMS)}")
        self.cfg, self.arm = cfg, arm
        d = cfg.hidden_dim
        # a new baseline reads cfg's weights files; the AFM family gets its encoders from the baseline, and a
        # policy rebuilt from a checkpoint (read_weights=False) from the checkpoint, so neither needs the files
        build_weights = arm == "act" and read_weights
        self.current_cams = nn.ModuleDict(
            {n: CameraEncoder(d, cfg.camera_weights if build_weights else None, cfg.backbone_norm, cfg.camera_stride)
             for n in cfg.cameras})
        self.current_tacs = nn.ModuleDict(
            {n: TactileEncoder(d, cfg.tactile_weights if build_weights else None, cfg.backbone_norm,
                               cfg.tactile_stride) for n in cfg.tactile})
        self.state_proj = nn.Linear(cfg.state_dim, d)
        self.latent_out_proj = nn.Linear(cfg.latent_dim, d)     # z = 0 gives z0 = its bias (Eq. 11)
        self.latent_proprio_pos = nn.Embedding(2, d)             # learned positions of the latent and proprio tokens
        self.tactile_pos = nn.Embedding(len(cfg.tactile), d) if cfg.tactile else None   # one per sensor token
        self.encoder = TransformerEncoder(cfg.enc_layers, d, cfg.n_heads, cfg.dim_feedforward, cfg.dropout)
        self.decoder = TransformerDecoder(cfg.dec_layers, d, cfg.n_heads, cfg.dim_feedforward, cfg.dropout)
        self.query_embed = nn.Embedding(cfg.chunk_size, d)
        self.action_head = nn.Linear(d, cfg.action_dim)
        if arm != "act" and cfg.tactile_stride != 32:
            raise ValueError(f"arm {arm!r} with ACTConfig.tactile_stride={cfg.tactile_stride}: the future memory "
                             "reads one token per pad and frame (Eq. 3); a tactile grid is a baseline-only probe")
        if arm == "act":
            self.cvae = CVAEEncoder(cfg)
            self.afm_cfg = None
            return
        self.afm_cfg = afm_cfg if afm_cfg is not None else AFMConfig(route=ROUTE_OF_ARM[arm])
        if self.afm_cfg.route != ROUTE_OF_ARM[arm]:
            raise ValueError(f"arm {arm!r} needs AFMConfig(route={ROUTE_OF_ARM[arm]!r}), "
                             f"got route={self.afm_cfg.route!r}")
        # deep copies first (trainable), then freeze the current encoders and the state projection
        self.future = FutureMemory(self.afm_cfg, d, cfg.n_heads, self.current_cams, self.current_tacs)
        for module in self.frozen_modules():
            module.requires_grad_(False)

    def frozen_modules(self) -> list[nn.Module]:
        """Frozen in the AFM family (paper Sec. III-C): current encoders and the state projection."""
        return [] if self.arm == "act" else [self.current_cams, self.current_tacs, self.state_proj]

    @classmethod
    def from_checkpoint(cls, ckpt: dict) -> "ACTPolicy":
        """Rebuild the policy a checkpoint (storage.load_checkpoint) was trained as and load its weights; every
        weight comes from the checkpoint, so no weights file is read."""
        afm_cfg = AFMConfig(**ckpt["afm_config"]) if ckpt["afm_config"] else None
        model = cls(ACTConfig(**ckpt["act_config"]), ckpt["arm"], afm_cfg, read_weights=False)
        model.load_state_dict(ckpt["model"])
        return model

    @classmethod
    def from_baseline(cls, baseline: "ACTPolicy", arm: str, afm_cfg: AFMConfig | None = None) -> "ACTPolicy":
        """An AFM-family policy initialised from a trained baseline (paper Sec. IV-D).

        Every shared weight is copied (new storage); the future encoders become
        copies of the baseline's trained current encoders; the CVAE is dropped.
        """
        if baseline.arm != "act":
            raise ValueError(f"from_baseline needs an 'act' policy, got arm {baseline.arm!r}")
        policy = cls(baseline.cfg, arm, afm_cfg)      # AFM-family arms never read the weights files
        shared = {k: v for k, v in baseline.state_dict().items() if not k.startswith("cvae.")}
        missing, unexpected = policy.load_state_dict(shared, strict=False)
        assert not unexpected and all(k.startswith("future.") for k in missing), (missing, unexpected)
        for src, dst in ((policy.current_cams, policy.future.encoders.cams),
                         (policy.current_tacs, policy.future.encoders.tacs)):
            dst.load_state_dict(src.state_dict())
        return policy

    # -- memory ----------------------------------------------------------------
    def encode_current(self, images: dict[str, Tensor]) -> tuple[Tensor, tuple[tuple[int, int], ...]]:
        """-> M_current (B, M, D) = [camera tokens..., tactile tokens] and each stream's token grid (h, w): the
        cameras', then the pads' ((1, 1) for a pooled pad)."""
        tokens, grids = [], []
        for name, enc in self.current_cams.items():
            f = enc(images[name])                                               # (B, D, h, w)
            tokens.append(f.flatten(2).transpose(1, 2))                         # (B, h*w, D)
            grids.append(tuple(f.shape[-2:]))
        for name, enc in self.current_tacs.items():
            t, grid = enc.tokens(images[name])                                  # (B, h*w, D); pooled: h = w = 1
            tokens.append(t)
            grids.append(grid)
        return torch.cat(tokens, dim=1), tuple(grids)

    def current_pos(self, grids: tuple[tuple[int, int], ...], device: torch.device) -> Tensor:
        """Positions of M_current (M, D): a 2-D sine grid per camera, a learned position per pad (plus the sine
        grid of its cells where the pad gives a token per cell)."""
        d, n_cams = self.cfg.hidden_dim, len(self.cfg.cameras)
        pos = [sine_pos_2d(h, w, d, device) for h, w in grids[:n_cams]]
        if self.current_tacs:
            tac = self.tactile_pos.weight                                       # (T, D)
            if self.cfg.tactile_stride != 32:
                tac = torch.cat([p + sine_pos_2d(h, w, d, device) for p, (h, w) in zip(tac, grids[n_cams:])])
            pos.append(tac)
        return torch.cat(pos, dim=0)

    def current_memory(self, qpos: Tensor, images: dict[str, Tensor],
                       current: tuple[Tensor, tuple] | None = None) -> tuple[Tensor, Tensor, Tensor]:
        """-> proprio token q (B, D), M_current (B, M, D), its pos (M, D). `current` = encode_current's output
        computed beforehand: the AFM family's frozen encoders map a frame to the same tokens at every step
        (the positions are still computed here: the tactile ones train)."""
        tokens, grids = self.encode_current(images) if current is None else current
        return self.state_proj(qpos), tokens, self.current_pos(grids, qpos.device)

    def memory(self, qpos: Tensor, images: dict[str, Tensor], latent: Tensor,
               slots: Tensor | None, current: tuple[Tensor, tuple] | None = None) -> tuple[Tensor, Tensor]:
        """ACT encoder input and positions. -> (B, S, D), (S, D).

        Baseline: [latent, q, M_current]. AFM family, Eq. 11: [z0 + s1, q, s2, ..., s12, M_current].
        The slots add no position embedding of their own (the paper gives none):
        s1 rides on the latent position, s2..s12 carry position 0, and each slot's
        identity is in its content (own query, own anchor, own route).
        """
        q, current, current_pos = self.current_memory(qpos, images, current)
        lp = self.latent_proprio_pos.weight                                       # (2, D)
        if slots is None:
            return (torch.cat([latent[:, None], q[:, None], current], dim=1),
                    torch.cat([lp, current_pos], dim=0))
        mem = torch.cat([(latent + slots[:, 0])[:, None], q[:, None], slots[:, 1:], current], dim=1)  # Eq. 11
        pos = torch.cat([lp, lp.new_zeros(slots.shape[1] - 1, lp.shape[1]), current_pos], dim=0)
        return mem, pos

    def future_slots(self, batch: int, device: torch.device, future: dict[str, Tensor] | None,
                     future_features: dict[str, Tensor] | None,
                     forced_zero: bool) -> tuple[Tensor, dict[str, Tensor] | None]:
        """The 12 gated slots for this call, by arm and evaluation switch. -> (B, 12, D), diagnostics info."""
        given = future is not None or future_features is not None
        if forced_zero or self.arm == "zero-train":
            if given:
                why = "forced_zero zeroes every slot" if forced_zero else "arm 'zero-train' never reads future data"
                raise ValueError(f"{why}: pass future=None and future_features=None")
            if forced_zero:                                                      # AFM Forced-Zero
                return torch.zeros(batch, self.afm_cfg.n_slots, self.cfg.hidden_dim, device=device), None
            return self.future.read(*self.future.zero_input(batch, device))      # AFM Zero-Train
        if future is not None and future_features is not None:
            raise ValueError("pass either future (images) or future_features (encoded by encode_frames), not both")
        if future_features is not None:                                          # (b) on cached (a)
            return self.future.read_features({n: future_features[n] for n in self.future.encoders.stream_names},
                                             future_features["phase"], future_features["mask"])
        if future is None:
            raise ValueError(f"arm {self.arm!r} reads oracle futures: pass future (or forced_zero=True)")
        missing = [n for n in self.cfg.streams + ("phase", "mask") if n not in future]
        if missing:
            raise ValueError(f"future is missing {missing}; it needs {list(self.cfg.streams)} + 'phase', 'mask'")
        B_N = tuple(future["mask"].shape)
        if future["mask"].dtype != torch.bool or tuple(future["phase"].shape) != B_N or any(
                tuple(future[n].shape[:2]) != B_N or future[n].ndim != 5 for n in self.cfg.streams):
            raise ValueError(f"future streams must be (B, N, 3, H, W) with 'phase' (B, N) float and 'mask' (B, N) "
                             f"bool; got mask {future['mask'].dtype} {B_N}")
        return self.future(future)

    def _check(self, qpos: Tensor, images: dict[str, Tensor], current: tuple[Tensor, tuple] | None) -> None:
        if qpos.ndim != 2 or qpos.shape[1] != self.cfg.state_dim:
            raise ValueError(f"qpos must be (B, {self.cfg.state_dim}), got {tuple(qpos.shape)}")
        if current is not None:
            tokens, grids = current
            expect = sum(h * w for h, w in grids)
            if tokens.ndim != 3 or tokens.shape[0] != qpos.shape[0] or tokens.shape[1] != expect:
                raise ValueError(f"current must be encode_current's (tokens (B, {expect}, D), grids {grids}); "
                                 f"got tokens {tuple(tokens.shape)}")
            return
        for name in self.cfg.streams:
            if name not in images:
                raise ValueError(f"images is missing {name!r}; the policy reads {list(self.cfg.streams)}")
            img = images[name]
            if not img.is_floating_point() or img.ndim != 4 or img.shape[1] != 3:
                raise ValueError(f"images[{name!r}] must be float (B, 3, H, W) in [0, 1], got {img.dtype} "
                                 f"{tuple(img.shape)} (uint8 HWC frames: permute and divide by 255)")

    # -- forward / loss --------------------------------------------------------
    def forward(self, qpos: Tensor, images: dict[str, Tensor], actions: Tensor | None = None,
                is_pad: Tensor | None = None, future: dict[str, Tensor] | None = None,
                future_features: dict[str, Tensor] | None = None, forced_zero: bool = False,
                current: tuple[Tensor, tuple] | None = None) -> dict:
        """-> {'a_hat': (B, chunk, A), 'mu', 'logvar': (B, latent) or None, 'future_info': dict or None}.

        Baseline: with actions the CVAE posterior gives z (training), without them z = 0.
        AFM family: z = 0 always; actions are accepted and ignored, so one training loop serves every arm;
        `current` (encode_current's tokens and grids) may replace `images` where the current encoders are
        frozen: in the AFM family's training and at evaluation (the baseline's training needs the images).
        """
        self._check(qpos, images, current)
        if current is not None and self.arm == "act" and actions is not None:
            raise ValueError("arm 'act' trains its current encoders: pass images, not precomputed current tokens")
        B, dev = qpos.shape[0], qpos.device
        mu = logvar = info = slots = None
        if self.arm == "act":
            if future is not None or future_features is not None or forced_zero:
                raise ValueError("arm 'act' (UniVTAC-ACT*) reads no future: pass future=None, forced_zero=False")
            if actions is not None:
                is_pad = is_pad if is_pad is not None else torch.zeros(actions.shape[:2], dtype=torch.bool, device=dev)
                mu, logvar = self.cvae(qpos, actions, is_pad)
                z = mu + (0.5 * logvar).exp() * torch.randn_like(mu)             # reparameterisation
            else:
                z = torch.zeros(B, self.cfg.latent_dim, device=dev)
        else:
            z = torch.zeros(B, self.cfg.latent_dim, device=dev)                  # CVAE disabled: z = 0 always
            slots, info = self.future_slots(B, dev, future, future_features, forced_zero)
        mem, pos = self.memory(qpos, images, self.latent_out_proj(z), slots, current)
        mem = self.encoder(mem, pos)
        tgt = torch.zeros(B, self.cfg.chunk_size, self.cfg.hidden_dim, device=dev)   # DETR: zero targets
        hs = self.decoder(tgt, mem, self.query_embed.weight[None], pos)          # (B, chunk, D)
        return {"a_hat": self.action_head(hs), "mu": mu, "logvar": logvar, "future_info": info}

    def loss(self, out: dict, actions: Tensor, is_pad: Tensor) -> dict[str, Tensor]:
        """Eq. 12: mean(|a_hat - a| * 1_not-pad) over ALL entries (quirk 2); the baseline adds kl_weight * KL."""
        valid = (~is_pad).unsqueeze(-1).to(actions.dtype)                        # (B, chunk, 1)
        l1 = ((out["a_hat"] - actions).abs() * valid).mean()
        if self.arm != "act":
            return {"loss": l1, "l1": l1}
        if out["mu"] is None:
            raise ValueError("the baseline loss needs the CVAE posterior: call forward with actions and is_pad")
        kl = kl_divergence(out["mu"], out["logvar"])
        return {"loss": l1 + self.cfg.kl_weight * kl, "l1": l1, "kl": kl}

    def diagnostics(self, out: dict) -> dict[str, float]:
        """Gate tanh values, slot decorrelation and attention entropy (AFM family; {} for the baseline)."""
        return {} if self.arm == "act" else self.future.diagnostics(out["future_info"])


def param_groups(model: ACTPolicy, lr: float, weight_decay: float, gate_lr: float) -> list[dict]:
    """AdamW groups (paper Sec. IV-D): gates (12 slot gates + three g_m) at gate_lr without weight
    decay; every other trainable parameter at lr / weight_decay. Frozen parameters are left out."""
    gate_ids = {id(p) for p in model.future.gate_parameters()} if model.arm != "act" else set()
    trainable = [p for p in model.parameters() if p.requires_grad]
    groups = [{"name": "default", "params": [p for p in trainable if id(p) not in gate_ids],
               "lr": lr, "weight_decay": weight_decay}]
    if gate_ids:
        groups.append({"name": "gates", "params": [p for p in trainable if id(p) in gate_ids],
                       "lr": gate_lr, "weight_decay": 0.0})
    return groups


class ChunkAggregator:
    """Temporal ensembling over overlapping chunks at rollout: weight exp(-decay * age).

    Called once per policy call with that call's chunk (chunk, A); returns the
    action to execute now: the weighted mean over every stored chunk that covers
    this call, age = calls since that chunk was predicted. weigh_newest=True (the
    paper's reading) gives the newest prediction the largest weight;
    weigh_newest=False reproduces ACT's code, where the oldest weighs most
    (after normalisation, ACT's exp(-k * i) with i = 0 for the oldest equals exp(+k * age)).
    """

    def __init__(self, chunk_size: int, decay: float = 0.01, weigh_newest: bool = True):
        self.chunk_size, self.decay, self.weigh_newest = chunk_size, decay, weigh_newest
        self.reset()

    @classmethod
    def from_config(cls, cfg: ACTConfig) -> "ChunkAggregator":
        return cls(cfg.chunk_size, cfg.temporal_agg_decay, cfg.temporal_agg_weigh_newest)

    def reset(self) -> None:
        """Forget every chunk (call at env reset)."""
        self.t = 0
        self.chunks: list[tuple[int, Tensor]] = []           # (call at which it was predicted, (chunk, A))

    def weights(self, ages: Tensor) -> Tensor:
        sign = -1.0 if self.weigh_newest else 1.0
        w = torch.exp(sign * self.decay * ages)
        return w / w.sum()

    def __call__(self, chunk: Tensor) -> Tensor:
        chunk = torch.as_tensor(chunk)
        if chunk.ndim != 2 or chunk.shape[0] != self.chunk_size:
            raise ValueError(f"ChunkAggregator expects one ({self.chunk_size}, action_dim) chunk per call, "
                             f"got {tuple(chunk.shape)}")
        self.chunks = [(t0, c) for t0, c in self.chunks if self.t - t0 < self.chunk_size] + [(self.t, chunk)]
        ages = torch.tensor([self.t - t0 for t0, _ in self.chunks], dtype=chunk.dtype)       # oldest first
        preds = torch.stack([c[self.t - t0] for t0, c in self.chunks])                     # (n, A)
        self.t += 1
        return (self.weights(ages)[:, None] * preds).sum(dim=0)


def count_parameters(model: nn.Module) -> tuple[int, int]:
    """-> (total, trainable)."""
    params = list(model.parameters())
    return sum(p.numel() for p in params), sum(p.numel() for p in params if p.requires_grad)


def main() -> None:
    parser = argparse.ArgumentParser(description="ACT / AFM policy utilities")
    parser.add_argument("--params", action="store_true",
                        help="print total and trainable parameter counts at the paper's sizes")
    args = parser.parse_args()
    if not args.params:
        parser.print_help()
        return
    torch.set_num_threads(1)
    print(f"{'model (paper sizes)':<34}{'total':>14}{'trainable':>14}")
    for cameras in (("cam_high",), ("cam_high", "cam_wrist")):
        baseline = ACTPolicy(ACTConfig(cameras=cameras))
        for arm in ARMS:
            model = baseline if arm == "act" else ACTPolicy.from_baseline(baseline, arm)
            total, trainable = count_parameters(model)
            print(f"{arm + ', ' + str(len(cameras)) + ' camera(s)':<34}{total:>14,}{trainable:>14,}")


if __name__ == "__main__":
    main()
