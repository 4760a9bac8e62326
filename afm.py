"""Asymmetric phase-local future memory (AFM) and its modality-isolated twin (IFM).

Paper Sec. III-A (future encoding) and III-B (the memory). The oracle hands the
policy N reference frames per stream (head camera(s), left and right tactile)
with their phases phi_i (Eq. 1); this file turns them into 12 gated slots that
act.py writes into the ACT encoder memory (Eq. 11).

The path is split in two because every weight is frozen at evaluation (and
the future ResNet-18s at the cpu preset's training):
  (a) ``FutureMemory.encode_frames``: per frame, Eq. 3's ResNet-18s (the
      costly part), one feature per stream. evaluate.py runs it once over
      every frame of a demo and gathers the rows of each window by index.
  (b) ``FutureMemory.read_features``: per policy call, the rest of Eq. 3 (the
      MLP fusing two cameras into H), then ``FutureMemory.read``: Eq. 4
      (temporal residual on the sampled sequence), Eq. 5-8 (phase-local slot
      attention) with the route of Eq. 9 (AFM) or Eq. 10 (IFM), then the
      zero-initialised tanh gates.
``FutureMemory.forward`` is (b) after (a); tests pin that they agree.

Streams are named after the paper: H (visual), L (left tactile), R (right
tactile). Slots are ordered s1..s4 visual, s5..s8 left, s9..s12 right; within a
modality slot k reads around anchor c_k (Eq. 5).
"""
from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor, nn

MODALITIES = ("H", "L", "R")

# Readable edges (rows: the slot's modality, columns: the source stream), order H, L, R.
# The two routes differ in exactly these two H entries and in nothing else (paper Sec. III-B).
ROUTES: dict[str, tuple[tuple[bool, ...], ...]] = {
    "afm": ((True, False, False),   # Eq. 9:  H <- H
            (True, True, False),    #         L <- (L, H)
            (True, False, True)),   #         R <- (R, H);  L <-> R blocked
    "ifm": ((True, False, False),   # Eq. 10: H <- H
            (False, True, False),   #         L <- L
            (False, False, True)),  #         R <- R
}


@dataclass
class AFMConfig:
    n_future: int = 100                 # N: at most this many reference frames per stream (Eq. 1)
    slots_per_modality: int = 4         # 4 visual + 4 left + 4 right = 12 slots
    anchors: tuple[float, ...] = (0.125, 0.375, 0.625, 0.875)  # Eq. 5: centres of four equal phase segments
    sigma: float = 0.18                 # width of the Gaussian phase prior (Eq. 6)
    temporal_kernel: int = 5            # Eq. 4 depthwise Conv1d kernel (padding = kernel // 2 = 2)
    route: str = "afm"                  # 'afm' (Eq. 9) or 'ifm' (Eq. 10)
    future_chunk: int = 8               # frames per ResNet call in (a): memory only, same output
    # the slot gates' initial g (each slot is multiplied by tanh g): the paper's 0 hides every slot at the start
    gate_init: float = field(default=0.0, metadata={"why": "a recipe trial: slots visible from the first step (the "
                                                           "paper's gates start at 0)"})

    def __post_init__(self) -> None:
        self.anchors = tuple(float(c) for c in self.anchors)
        if self.route not in ROUTES:
            raise ValueError(f"AFMConfig.route={self.route!r}: use one of {sorted(ROUTES)}")
        for name in ("n_future", "slots_per_modality", "temporal_kernel", "future_chunk"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"AFMConfig.{name}={getattr(self, name)} must be a positive integer")
        if len(self.anchors) != self.slots_per_modality:
            raise ValueError(f"AFMConfig.anchors has {len(self.anchors)} entries but slots_per_modality="
                             f"{self.slots_per_modality}: give one phase anchor per slot")
        if not all(0.0 <= c <= 1.0 for c in self.anchors):
            raise ValueError(f"AFMConfig.anchors={self.anchors} must lie in [0, 1] (phases are in [0, 1], Eq. 1)")
        if self.sigma <= 0:
            raise ValueError(f"AFMConfig.sigma={self.sigma} must be > 0")
        if self.temporal_kernel % 2 == 0:
            raise ValueError(f"AFMConfig.temporal_kernel={self.temporal_kernel} must be odd so that "
                             "padding = kernel // 2 keeps the sequence length")

    @property
    def n_slots(self) -> int:
        return len(MODALITIES) * self.slots_per_modality


class FutureEncoders(nn.Module):
    """Eq. 3: one trainable ResNet-18 per future stream, giving H, L, R in R^{N x D}.

    Each is a deep copy of the corresponding *current* encoder (camera: ResNet-18
    + 1x1 conv to D; tactile: ResNet-18 + pool + linear to D), so a future frame
    starts out encoded exactly as the policy already encodes the present. Camera
    features are spatially mean-pooled (after the 1x1 conv, which commutes with
    the mean). With several cameras each is encoded separately and a two-layer
    MLP fuses them into one D-dim H stream. `features` (the ResNet-18s) and
    `streams` (the fusion) are separate so that frozen ResNet-18s can be
    encoded once per frame while the fusion still trains.
    """

    def __init__(self, cameras: nn.ModuleDict, tactile: nn.ModuleDict, hidden_dim: int, future_chunk: int):
        super().__init__()
        if len(tactile) != 2:
            raise ValueError(f"the AFM family needs exactly two tactile streams (left, right); got {list(tactile)}")
        self.cams = copy.deepcopy(cameras)
        self.tacs = copy.deepcopy(tactile)
        for p in self.parameters():          # the current encoders may already be frozen: the copies train
            p.requires_grad_(True)
        self.fuse = (nn.Sequential(nn.Linear(len(cameras) * hidden_dim, hidden_dim), nn.ReLU(),
                                   nn.Linear(hidden_dim, hidden_dim))
                     if len(cameras) > 1 else None)
        self.future_chunk = future_chunk

    @property
    def stream_names(self) -> tuple[str, ...]:
        return tuple(self.cams) + tuple(self.tacs)

    def backbones(self) -> list[nn.Module]:
        """The ResNet-18s (what `train_future_encoders=False` freezes); the fusion MLP is not among them."""
        return [self.cams, self.tacs]

    def _encode(self, encoder: nn.Module, frames: Tensor, pool: bool) -> Tensor:
        """(M, 3, H, W) -> (M, D), future_chunk frames per call (memory only: frozen BN, no batch coupling)."""
        feats = []
        for i in range(0, frames.shape[0], self.future_chunk):
            f = encoder(frames[i:i + self.future_chunk])
            feats.append(f.mean(dim=(-2, -1)) if pool else f)
        return torch.cat(feats)

    @staticmethod
    def _rows(B: int, N: int, mask: Tensor | None, device: torch.device) -> Tensor:
        """Indices of the valid frames among the B * N (all of them without a mask)."""
        return torch.arange(B * N, device=device) if mask is None else mask.reshape(-1).nonzero().squeeze(1)

    def features(self, images: dict[str, Tensor], mask: Tensor | None = None) -> dict[str, Tensor]:
        """The ResNet-18s of Eq. 3. images: name -> (B, N, 3, H, W) in [0, 1]; mask (B, N), True = valid.
        -> name -> (B, N, D), cameras mean-pooled.

        Only valid frames are encoded; masked rows are returned as zeros (they are
        never read: Eq. 4 treats them as padding and Eq. 7 gives them weight 0).
        """
        first = images[self.stream_names[0]]
        B, N = first.shape[:2]
        rows = self._rows(B, N, mask, first.device)
        out = {}
        for encoders, pool in ((self.cams, True), (self.tacs, False)):       # cameras mean-pooled, pads already (D,)
            for name, enc in encoders.items():
                feats = self._encode(enc, images[name].flatten(0, 1)[rows], pool)       # (M, D)
                out[name] = feats.new_zeros(B * N, feats.shape[-1]).index_copy(0, rows, feats).view(B, N, -1)
        return out

    def streams(self, features: dict[str, Tensor], mask: Tensor | None = None) -> dict[str, Tensor]:
        """features (name -> (B, N, D)) -> 'H','L','R': (B, N, D). H is the camera's feature, or with several
        cameras the fusion MLP of their concatenation on the valid rows (masked rows stay zero)."""
        cams = [features[n] for n in self.cams]
        H = cams[0]
        if self.fuse is not None:
            B, N, D = H.shape
            rows = self._rows(B, N, mask, H.device)
            fused = self.fuse(torch.cat(cams, dim=-1).flatten(0, 1)[rows])               # (M, D)
            H = fused.new_zeros(B * N, D).index_copy(0, rows, fused).view(B, N, D)
        L, R = (features[n] for n in self.tacs)
        return dict(zip(MODALITIES, (H, L, R)))

    def forward(self, images: dict[str, Tensor], mask: Tensor | None = None) -> dict[str, Tensor]:
        """images: name -> (B, N, 3, H, W) in [0, 1]; mask (B, N), True = valid. -> 'H','L','R': (B, N, D)."""
        return self.streams(self.features(images, mask), mask)


class TemporalResidual(nn.Module):
    """Eq. 4: X' = X + tanh(g_m) * DWConv1d(LN(X)), kernel 5, padding 2, one group per channel.

    g_m starts at 0, so the filter is the identity until training opens it.
    Masked (padding) frames enter the convolution as zeros, i.e. exactly like
    the convolution's own zero padding, so junk behind the last valid frame
    cannot leak into it.
    """

    def __init__(self, dim: int, kernel: int = 5):
        super().__init__()
        self.norm = nn.LayerNorm(dim)
        self.conv = nn.Conv1d(dim, dim, kernel, padding=kernel // 2, groups=dim)
        self.gate = nn.Parameter(torch.zeros(()))          # g_m

    def forward(self, x: Tensor, mask: Tensor) -> Tensor:  # x (B, N, D), mask (B, N)
        y = self.norm(x) * mask.unsqueeze(-1).to(x.dtype)   # (B, N, D)
        y = self.conv(y.transpose(1, 2)).transpose(1, 2)    # (B, N, D)
        return x + torch.tanh(self.gate) * y


class SlotReader(nn.Module):
    """Eq. 5-8 with the route of Eq. 9 or 10: 12 learned slots read the future streams.

    One module serves both routes; its parameters do not depend on the route,
    only the boolean readable-edge mask does. Every slot does ONE softmax over
    the concatenation of all positions it may read (a tactile slot under AFM:
    its own stream and the visual one, jointly), with the Gaussian phase prior
    added to the content score: a soft preference for frames near its anchor,
    not a hard window.
    """

    def __init__(self, dim: int, n_heads: int, anchors: tuple[float, ...], sigma: float, route: str):
        super().__init__()
        n_slots = len(MODALITIES) * len(anchors)
        self.n_heads, self.head_dim, self.sigma = n_heads, dim // n_heads, sigma
        self.slots = nn.Parameter(torch.randn(n_slots, dim))                  # 12 learned D-dim slots
        self.q, self.k, self.v, self.o = (nn.Linear(dim, dim) for _ in range(4))
        self.norm = nn.LayerNorm(dim)
        self.register_buffer("anchors", torch.tensor(anchors).repeat(len(MODALITIES)), persistent=False)  # (12,) c_k
        self.register_buffer("slot_modality", torch.arange(len(MODALITIES)).repeat_interleave(len(anchors)),
                             persistent=False)                                  # (12,) 0=H, 1=L, 2=R
        self.register_buffer("edges", torch.tensor(ROUTES[route]), persistent=False)  # (3, 3) bool
        self.route = route

    def readable(self, n: int) -> Tensor:
        """(12, 3n) bool: may slot k read position i of the concatenated [H; L; R] sequence."""
        source_modality = torch.arange(len(MODALITIES), device=self.edges.device).repeat_interleave(n)
        return self.edges[self.slot_modality][:, source_modality]

    def score_terms(self, q: Tensor, k: Tensor, phase: Tensor, mask: Tensor, M: int
                    ) -> tuple[Tensor, Tensor, Tensor]:
        """Eq. 6's two terms and where they count: content (B, h, S, 3N), prior (B, S, 3N), allowed (B, S, 3N)."""
        content = q @ k.transpose(-1, -2) / math.sqrt(self.head_dim)           # (B, h, S, 3N)  Eq. 6, first term
        phi = phase.repeat(1, M)                                                # (B, 3N): same frames in every stream
        prior = -(phi[:, None, :] - self.anchors[None, :, None]) ** 2 / (2 * self.sigma ** 2)  # (B, S, 3N) Eq. 6
        allowed = self.readable(phase.shape[1])[None] & mask.repeat(1, M)[:, None, :]  # route (Eq. 9/10) & valid
        return content, prior, allowed

    def queries_keys(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """x (B, 3N, D) = [H; L; R] -> the slots' queries (h, S, dh) and the sources' keys (B, h, 3N, dh)."""
        B, P, _ = x.shape
        S, h, dh = self.slots.shape[0], self.n_heads, self.head_dim
        return (self.q(self.slots).view(S, h, dh).transpose(0, 1),
                self.k(x).view(B, P, h, dh).transpose(1, 2))

    @torch.no_grad()
    def score_parts(self, sources: Tensor, phase: Tensor, mask: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Eq. 6's content and prior terms of `forward` again, for the diagnostics (the forward keeps none)."""
        B, M, N, D = sources.shape
        return self.score_terms(*self.queries_keys(sources.reshape(B, M * N, D)), phase, mask, M)

    def forward(self, sources: Tensor, phase: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
        """sources (B, 3, N, D) as H, L, R; phase, mask (B, N). -> slots (B, 12, D), attention (B, h, 12, 3N)."""
        B, M, N, D = sources.shape
        S, h, dh = self.slots.shape[0], self.n_heads, self.head_dim
        x = sources.reshape(B, M * N, D)                                        # (B, 3N, D) = [H; L; R]
        q, k = self.queries_keys(x)                                             # (h, S, dh), (B, h, 3N, dh)
        v = self.v(x).view(B, M * N, h, dh).transpose(1, 2)                     # (B, h, 3N, dh)
        content, prior, allowed = self.score_terms(q, k, phase, mask, M)
        score = (content + prior[:, None]).masked_fill(~allowed[:, None], float("-inf"))
        attn = score.softmax(dim=-1)                                            # (B, h, S, 3N) Eq. 7, one joint softmax
        read = (attn @ v).transpose(1, 2).reshape(B, S, D)                      # concat over heads
        return self.norm(self.o(read)), attn                                    # Eq. 8


class FutureMemory(nn.Module):
    """The whole future path: (a) encode_frames (Eq. 3's ResNet-18s), (b) read_features (Eq. 3's camera
    fusion, then read: Eq. 4-10 + gates). (a) alone is what frozen future encoders let one compute once."""

    def __init__(self, cfg: AFMConfig, hidden_dim: int, n_heads: int, cameras: nn.ModuleDict,
                 tactile: nn.ModuleDict):
        super().__init__()
        self.cfg = cfg
        self.encoders = FutureEncoders(cameras, tactile, hidden_dim, cfg.future_chunk)
        self.temporal = nn.ModuleDict({m: TemporalResidual(hidden_dim, cfg.temporal_kernel) for m in MODALITIES})
        self.reader = SlotReader(hidden_dim, n_heads, cfg.anchors, cfg.sigma, cfg.route)
        self.slot_gate = nn.Parameter(torch.full((cfg.n_slots,), cfg.gate_init))   # paper: 0, tanh(0) hides every slot

    def gate_parameters(self) -> list[nn.Parameter]:
        """The 12 slot gates and the three temporal g_m (their own lr, no weight decay: paper Sec. IV-D)."""
        return [self.slot_gate] + [self.temporal[m].gate for m in MODALITIES]

    def encode_frames(self, images: dict[str, Tensor], mask: Tensor | None = None) -> dict[str, Tensor]:
        """(a) Eq. 3's ResNet-18s. images: name -> (B, N, 3, H, W) in [0, 1]. -> name -> (B, N, D) features."""
        return self.encoders.features(images, mask)

    def sources(self, streams: dict[str, Tensor], phase: Tensor, mask: Tensor) -> Tensor:
        """Eq. 4 per stream: the slot reader's input (B, 3, N, D) as H, L, R."""
        n = phase.shape[1]
        if n > self.cfg.n_future:
            raise ValueError(f"got {n} future frames per stream but AFMConfig.n_future={self.cfg.n_future}")
        if not bool(mask.any(dim=1).all()):
            raise ValueError("a future mask row has no valid frame; the oracle always gives at least tau_ref (Eq. 1)")
        return torch.stack([self.temporal[m](streams[m], mask) for m in MODALITIES], dim=1)  # (B, 3, N, D)

    def slots(self, streams: dict[str, Tensor], phase: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
        """(b) before the gates: Eq. 4 per stream, then Eq. 5-10. -> (B, 12, D), attention (B, h, 12, 3N)."""
        return self.reader(self.sources(streams, phase, mask), phase, mask)

    def read(self, streams: dict[str, Tensor], phase: Tensor, mask: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
        """(b) Eq. 4-10 and the tanh gates. -> gated slots (B, 12, D) and detached diagnostics inputs."""
        sources = self.sources(streams, phase, mask)
        s, attn = self.reader(sources, phase, mask)
        gated = s * torch.tanh(self.slot_gate)[:, None]                          # (B, 12, D)
        return gated, {"slots": s.detach(), "attn": attn.detach(), "sources": sources.detach(),
                       "phase": phase.detach(), "mask": mask.detach()}

    def read_features(self, features: dict[str, Tensor], phase: Tensor, mask: Tensor
                      ) -> tuple[Tensor, dict[str, Tensor]]:
        """(b) on (a)'s features (name -> (B, N, D)): H, L, R (Eq. 3's fusion), then `read`."""
        return self.read(self.encoders.streams(features, mask), phase, mask)

    def forward(self, future: dict[str, Tensor]) -> tuple[Tensor, dict[str, Tensor]]:
        """(b) after (a): future holds name -> (B, N, 3, H, W), 'phase' (B, N), 'mask' (B, N) bool."""
        features = self.encode_frames({n: future[n] for n in self.encoders.stream_names}, future["mask"])
        return self.read_features(features, future["phase"], future["mask"])

    def zero_input(self, batch: int, device: torch.device) -> tuple[dict[str, Tensor], Tensor, Tensor]:
        """AFM Zero-Train: literal (B, 12, D) zeros in place of the encoded future, before Eq. 4.

        Read as slots_per_modality zero tokens per stream (H, L, R), sitting at the
        anchor phases, all valid. The future encoders are never run and no future
        data is read; the rest of the future path (Eq. 4-10, gates) runs on them.
        """
        k, d = self.cfg.slots_per_modality, self.reader.slots.shape[1]
        zeros = torch.zeros(batch, self.cfg.n_slots, d, device=device)          # (B, 12, D)
        streams = dict(zip(MODALITIES, zeros.split(k, dim=1)))                  # 3 x (B, 4, D)
        phase = self.reader.anchors[:k].to(device).expand(batch, k)
        mask = torch.ones(batch, k, dtype=torch.bool, device=device)
        return streams, phase, mask

    @torch.no_grad()
    def diagnostics(self, info: dict[str, Tensor] | None) -> dict[str, float]:
        """Logged every 100 steps: gate values, detached slot decorrelation, attention entropy per modality.

        slot_abs_cos: mean |cosine similarity| over the 132 ordered off-diagonal pairs
        of the 12 pre-gate slots (0 = fully decorrelated). attn_entropy/<m>: mean
        entropy in nats of the attention of modality m's slots (over batch, heads, slots).
        """
        out = {f"gate/s{j + 1}": v for j, v in enumerate(torch.tanh(self.slot_gate).tolist())}
        out.update({f"gate/temporal_{m}": torch.tanh(self.temporal[m].gate).item() for m in MODALITIES})
        if info is None:
            return out
        s = F.normalize(info["slots"], dim=-1)                                   # (B, 12, D)
        cos = (s @ s.transpose(1, 2)).abs()                                      # (B, 12, 12)
        n = cos.shape[-1]
        out["slot_abs_cos"] = ((cos.sum((1, 2)) - cos.diagonal(dim1=1, dim2=2).sum(-1)) / (n * (n - 1))).mean().item()
        a = info["attn"]
        entropy = -(a * a.clamp_min(1e-30).log()).sum(-1)                       # (B, h, 12)
        for i, m in enumerate(MODALITIES):
            out[f"attn_entropy/{m}"] = entropy[:, :, self.reader.slot_modality == i].mean().item()
        content, prior, allowed = self.reader.score_parts(info["sources"], info["phase"], info["mask"])
        return out | content_share(content, prior, allowed, self.reader.slot_modality)


def masked_std(x: Tensor, allowed: Tensor) -> Tensor:
    """Population std of x over its last axis, counting only the `allowed` positions (same shape, bool)."""
    w = allowed.to(x.dtype)
    n = w.sum(-1).clamp_min(1)
    mean = (x * w).sum(-1) / n
    return (((x - mean[..., None]) ** 2 * w).sum(-1) / n).sqrt()


@torch.no_grad()
def content_share(content: Tensor, prior: Tensor, allowed: Tensor, slot_modality: Tensor) -> dict[str, float]:
    """How much of Eq. 6's slot-attention logit varies with the frames' content, per slot modality.

    Over the positions a slot may read (route and mask), the content term q.k/sqrt(d) and the phase prior
    -(phi - c)^2 / (2 sigma^2) each vary by some std; the softmax follows whichever varies more. Logged:
    content_std/<m> and prior_std/<m> (means over batch, heads and the modality's slots) and
    content_share/<m> = content_std / (content_std + prior_std): 0 when the attention is the phase prior
    alone, 1 when the prior is flat. content (B, h, S, P); prior, allowed (B, S, P); slot_modality (S,).
    """
    c_std = masked_std(content, allowed[:, None].expand_as(content))             # (B, h, S)
    p_std = masked_std(prior, allowed)                                            # (B, S)
    out = {}
    for i, m in enumerate(MODALITIES):
        sel = slot_modality == i
        c, p = c_std[:, :, sel].mean().item(), p_std[:, sel].mean().item()
        out |= {f"content_std/{m}": c, f"prior_std/{m}": p, f"content_share/{m}": c / max(c + p, 1e-12)}
    return out
