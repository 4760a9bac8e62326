"""The oracle future provider (paper Sec. III-A): Eq. 1 sampling, Eq. 2 rollout index, demo pairing.

The oracle is not a prediction: it is a successful, replay-verified demonstration
recorded from the same initial state as the episode being played, and the policy
sees only its images. Three pieces, each readable against one paragraph:

- `sample_window(tau_ref, T, cfg)`: Eq. 1, the at-most-N frames from tau_ref to
  T-1 with their phases, padded to a fixed N with a validity mask (training
  batches need one shape).
- `rollout_tau_ref(p, T, cfg)`: Eq. 2, the policy-call index p -> tau_ref.
- `load_reference(data_dir, task, episode, seed, cfg)`: the pairing through
  `data/<task>/manifest.json`; every mismatch is refused with a one-line error,
  and the returned `ReferenceTrajectory` holds ONLY image streams (cameras +
  tac_left + tac_right) -- no actions, qpos, object pose, simulator state,
  success labels or attributes ever leave this module.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass
from types import MappingProxyType
from typing import Callable, Mapping, Sequence

import numpy as np

import storage

TACTILE_STREAMS = ("tac_left", "tac_right")


@dataclass(frozen=True)
class OracleConfig:
    n_future: int         # N: at most this many future frames per stream; the model's afm.AFMConfig.n_future
    frame_every: int = 2  # policy calls per stored demo frame: the 2 of Eq. 2

    def __post_init__(self) -> None:
        # N >= 2 so that the last sample can be T-1 (phase 1) whenever two frames remain.
        if self.n_future < 2:
            raise ValueError(f"OracleConfig.n_future={self.n_future}: need at least 2 (the paper uses 100)")
        if self.frame_every < 1:
            raise ValueError(f"OracleConfig.frame_every={self.frame_every}: need at least 1 (the demos store 2)")


# ---------------------------------------------------------------------------
# Eq. 1 and Eq. 2: pure index arithmetic
# ---------------------------------------------------------------------------

def sample_indices(tau_ref: int, T: int, n_future: int) -> np.ndarray:
    """At most n_future frame indices from tau_ref (inclusive) to T-1, spread uniformly.

    "Uniformly sample" is read as evenly spaced, not random: both ends are always
    included (so phases 0 and 1 are always seen), the same (tau_ref, T) always
    gives the same frames at training and at rollout, and when fewer than N
    frames remain every one of them is used. Returns (K,) int64, K <= n_future,
    sorted and unique.
    """
    if T < 1:
        raise ValueError(f"oracle: trajectory length T={T}; a demo needs at least one frame")
    if not 0 <= tau_ref <= T - 1:
        raise ValueError(f"oracle: tau_ref={tau_ref} outside the demo's frames 0..{T - 1}")
    count = min(n_future, T - tau_ref)
    # Half-up rounding (floor(x + 0.5)) rather than numpy's half-to-even: with a
    # spacing >= 1 it keeps the indices strictly increasing.
    spread = np.floor(np.linspace(tau_ref, T - 1, count) + 0.5).astype(np.int64)
    return np.unique(spread)


def phase(indices: np.ndarray, tau_ref: int, T: int) -> np.ndarray:
    """Eq. 1: phi_i = (tau_i - tau_ref) / max(1, T - 1 - tau_ref), in [0, 1]. Returns (K,) float32."""
    return ((indices - tau_ref) / max(1, T - 1 - tau_ref)).astype(np.float32)


def sample_window(tau_ref: int, T: int, cfg: OracleConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eq. 1 in the fixed-size form a batch needs: (indices (N,) int64, phase (N,) float32, mask (N,) bool).

    Padding repeats the last valid sample (index and phase), so gathering frames
    by `indices` always reads real images; mask False marks the padding, which
    the slot attention gives exactly zero weight.
    """
    idx = sample_indices(tau_ref, T, cfg.n_future)           # (K,)
    phi = phase(idx, tau_ref, T)                             # (K,)
    pad = cfg.n_future - len(idx)
    mask = np.arange(cfg.n_future) < len(idx)                # (N,)
    return np.pad(idx, (0, pad), mode="edge"), np.pad(phi, (0, pad), mode="edge"), mask


def rollout_tau_ref(p: int, T: int, cfg: OracleConfig) -> int:
    """Eq. 2: tau_ref = min(floor(p / 2), T - 1); demos store one frame every 2 policy calls."""
    if p < 0:
        raise ValueError(f"oracle: policy-call index p={p} must be >= 0")
    if T < 1:
        raise ValueError(f"oracle: trajectory length T={T}; a demo needs at least one frame")
    return min(p // cfg.frame_every, T - 1)


# ---------------------------------------------------------------------------
# The reference trajectory: images only
# ---------------------------------------------------------------------------

@dataclass(frozen=True)
class ReferenceTrajectory:
    """The paired demo's image streams and nothing else.

    `frames[name]` is (T, H, W, 3) uint8, read-only, for every camera stream and
    tac_left / tac_right. evaluate.py may encode all frames once and gather the
    embeddings by `indices_at(p)`; `window(p)` gathers the images themselves.
    """
    frames: Mapping[str, np.ndarray]
    cfg: OracleConfig

    @property
    def streams(self) -> tuple[str, ...]:
        return tuple(self.frames)

    @property
    def n_frames(self) -> int:
        """T, the demo's stored frame count (Eq. 1 and 2 need it)."""
        return len(next(iter(self.frames.values())))

    def indices_at(self, p: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Eq. 2 then Eq. 1 for policy call p: (indices (N,) int64, phase (N,) float32, mask (N,) bool)."""
        T = self.n_frames
        return sample_window(rollout_tau_ref(p, T, self.cfg), T, self.cfg)

    def window(self, p: int) -> dict[str, np.ndarray]:
        """The oracle input at policy call p: {stream: (N,H,W,3) uint8, 'phase': (N,), 'mask': (N,)}."""
        idx, phi, mask = self.indices_at(p)
        out = {name: frames[idx] for name, frames in self.frames.items()}
        out["phase"], out["mask"] = phi, mask
        return out


# ---------------------------------------------------------------------------
# Pairing an evaluation episode with its verified demo
# ---------------------------------------------------------------------------

def demo_entry(manifest: dict, path: str, task: str, episode: int, seed: int) -> dict:
    """The manifest row of `episode`, refused unless it is a verified success recorded from `seed`."""
    entry = manifest["episodes"].get(str(episode))
    redo = storage.record_hint(task, str(episode), sim_config=manifest.get("sim_config"))
    if entry is None:
        raise ValueError(f"{path}: no demo for episode {episode}; " + redo)
    if entry.get("seed") != seed:
        raise ValueError(f"{path}: episode {episode} was recorded from reset seed {entry.get('seed')}, "
                         f"not {seed}; evaluate with the manifest's mapping or re-record the demo")
    if not storage.is_verified(entry):
        raise ValueError(f"{path}: the demo of episode {episode} is not a replay-verified success "
                         f"(success={entry.get('success')}, verified={entry.get('verified')}); " + redo)
    return entry


def read_streams(path: str, task: str, episode: int, seed: int, cameras: Sequence[str] | None,
                 cfg: OracleConfig) -> dict[str, np.ndarray]:
    """Read the image streams of one demo file after checking it is the demo the manifest names.

    The file's attributes are checked here (task, episode, seed, success,
    frame_every for Eq. 2) and then dropped: only image arrays are returned.
    """
    episode_file = storage.read_episode(path, arrays=False)
    expected = {"task": task, "episode": episode, "seed": seed, "success": True, "frame_every": cfg.frame_every}
    for key, want in expected.items():
        got = episode_file["attrs"].get(key)
        if got is None or got != want:
            raise ValueError(f"{path}: attribute {key}={got!r}, but its manifest row needs {want!r}; "
                             "re-record the demo")
    if cameras is None:
        cameras = json.loads(episode_file["attrs"].get("cameras", "[]"))
    if not cameras:
        raise ValueError(f"{path}: no camera list (attribute 'cameras'); pass cameras= or re-record it")
    streams = {}
    for name in (*cameras, *TACTILE_STREAMS):
        frames = episode_file["images"].get(name)
        if frames is None:
            raise ValueError(f"{path}: missing observations/images/{name}; re-record the demo")
        if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[-1] != 3 or len(frames) == 0:
            raise ValueError(f"{path}: observations/images/{name} is {frames.dtype} {frames.shape}, "
                             "expected (T,H,W,3) uint8; re-record the demo")
        frames.flags.writeable = False
        streams[name] = frames
    lengths = {name: len(x) for name, x in streams.items()}
    if len(set(lengths.values())) != 1:
        raise ValueError(f"{path}: image streams have different frame counts {lengths}; re-record the demo")
    return streams


def load_reference(data_dir: str, task: str, episode: int, seed: int, cfg: OracleConfig,
                   cameras: Sequence[str] | None = None) -> ReferenceTrajectory:
    """The oracle for evaluation episode `episode` reset from `seed`: its own verified demo.

    The demo must be listed in the manifest with the same seed, be a verified
    success, hash to the manifest's sha256 and hold every image stream
    (`cameras`, default the file's camera list, plus tac_left/tac_right) with
    the manifest's frame count. Anything else is refused with a one-line error.
    """
    manifest = storage.load_manifest(data_dir, task)
    mpath = storage.manifest_path(data_dir, task)
    entry = demo_entry(manifest, mpath, task, episode, seed)
    path = storage.episode_path(data_dir, task, episode, entry)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: demo of episode {episode} listed in {mpath} is missing; "
                                + storage.record_hint(task, str(episode), sim_config=manifest.get("sim_config")))
    if storage.file_sha256(path) != entry.get("sha256"):
        raise ValueError(f"{path}: sha256 differs from {mpath} (file changed or truncated); "
                         "delete it and re-record the demo")
    streams = read_streams(path, task, episode, seed, cameras, cfg)
    T = len(next(iter(streams.values())))
    if entry.get("frames") != T:
        raise ValueError(f"{path}: {T} frames but {mpath} says {entry.get('frames')}; re-record the demo")
    return ReferenceTrajectory(frames=MappingProxyType(streams), cfg=cfg)


# ---------------------------------------------------------------------------
# Providers beyond the paper: the oracle with one effect put back
# ---------------------------------------------------------------------------
# Each returns a ReferenceTrajectory (images only), like the oracle, so every
# provider goes through the same Eq. 1-2 gathering and the same evaluator.

def derangement(episodes: Sequence[int]) -> dict[int, int]:
    """The fixed donor of each episode: the next one in sorted order (the last takes the first). Never the
    episode itself when there are two or more; the same list always gives the same pairs."""
    order = sorted(episodes)
    if len(order) < 2:
        raise ValueError(f"a mismatched future needs at least 2 evaluation episodes, got {order}")
    return {e: order[(i + 1) % len(order)] for i, e in enumerate(order)}


def phase_aligned(frames: np.ndarray, T: int) -> np.ndarray:
    """A donor stream resampled to T frames at the same phase of its own demo (first to first, last to
    last), so a mismatched stream still runs from start to success alongside the paired one."""
    idx = np.floor(np.linspace(0, len(frames) - 1, T) + 0.5).astype(np.int64)
    out = frames[idx]
    out.flags.writeable = False
    return out


def mixed_reference(own: ReferenceTrajectory, donor: ReferenceTrajectory, from_donor: Sequence[str]
                    ) -> ReferenceTrajectory:
    """`own` with the streams `from_donor` replaced by the donor demo's, phase-aligned to own's length."""
    T = own.n_frames
    frames = {n: phase_aligned(donor.frames[n], T) if n in from_donor else x for n, x in own.frames.items()}
    return ReferenceTrajectory(frames=MappingProxyType(frames), cfg=own.cfg)


def visual_mismatch(own: ReferenceTrajectory, donor: ReferenceTrajectory) -> ReferenceTrajectory:
    """Effect 1: camera futures of another episode's verified demo (not executable from this initial state),
    tactile futures of the paired demo."""
    return mixed_reference(own, donor, [n for n in own.streams if n not in TACTILE_STREAMS])


def tactile_mismatch(own: ReferenceTrajectory, donor: ReferenceTrajectory) -> ReferenceTrajectory:
    """Effect 3: the paired camera futures with another episode's tactile futures."""
    return mixed_reference(own, donor, TACTILE_STREAMS)


def tactile_shift(own: ReferenceTrajectory, k: int) -> ReferenceTrajectory:
    """Effect 3, timing: the paired demo with its tactile streams delayed by k stored frames relative to
    vision (frame t shows the contact of frame t - k; the first k repeat frame 0)."""
    if k < 0:
        raise ValueError(f"tactile shift k={k}: must be >= 0 stored frames")
    idx = np.maximum(np.arange(own.n_frames) - k, 0)
    frames = {n: x[idx] if n in TACTILE_STREAMS else x for n, x in own.frames.items()}
    for x in frames.values():
        x.flags.writeable = False
    return ReferenceTrajectory(frames=MappingProxyType(frames), cfg=own.cfg)


def nearest_demo(first: np.ndarray, library: Mapping[int, np.ndarray]) -> int:
    """Retrieval: the library episode whose first head-camera feature is nearest (L2) to `first`, (D,).
    `library` maps training episode -> (D,) feature of its demo's first frame; ties go to the lower episode."""
    if not library:
        raise ValueError("retrieval needs a non-empty library of training demos")
    episodes = sorted(library)
    distances = [float(np.sum((library[e] - first) ** 2)) for e in episodes]
    return episodes[int(np.argmin(distances))]


@dataclass(frozen=True)
class Provider:
    """How one provider plans and builds a rollout's future (evaluate.plan_future, evaluate.provide).

    plan: "own" (the episode's paired demo), "donor" (another episode's demo too, by a fixed derangement of
    the episode's split), "shift" (the paired demo and a shift in stored frames) or "library" (a training
    demo chosen at the rollout: `build` then gets that demo as `own`).
    """
    plan: str
    build: Callable[[ReferenceTrajectory, ReferenceTrajectory | None, int], ReferenceTrajectory]
    swaps: str = ""          # "camera" or "tactile": the streams taken from the donor (the record names it)


# The oracle (the paper's) first, then the providers beyond the paper; adding one is one entry here.
PROVIDERS: Mapping[str, Provider] = MappingProxyType({
    "oracle": Provider("own", lambda own, donor, k: own),
    "visual-mismatch": Provider("donor", lambda own, donor, k: visual_mismatch(own, donor), swaps="camera"),
    "tactile-mismatch": Provider("donor", lambda own, donor, k: tactile_mismatch(own, donor), swaps="tactile"),
    "tactile-shift": Provider("shift", lambda own, donor, k: tactile_shift(own, k)),
    "retrieval": Provider("library", lambda own, donor, k: own),
})
