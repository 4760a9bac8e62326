"""The paper's training protocol (Sec. III-C, IV-D): `python train.py --arm ifm`.

Two stages, both here so a reader sees the whole protocol in one file:

1. the baseline UniVTAC-ACT* (`--arm act`): ACT with its CVAE, trained on the
   task's training split with UniVTAC's ACT config (the paper uses UniVTAC's
   released checkpoints; there are none for pybullet, so we train our own);
2. the AFM family (`--arm afm|ifm|zero-train`): initialised from that baseline
   checkpoint, current encoders and state projection frozen, trained with the
   masked action L1 of Eq. 12 for a fixed optimiser budget.

The numbers come from presets.py (`paper`, `cpu` the default, `smoke`); every
field where a preset differs from `paper` is printed with its reason when a
run starts.

Several processes: `torchrun --nproc_per_node 2 train.py ...` (DDP: gloo on
CPU, NCCL on GPU); the effective batch of the preset is kept by dividing the
gradient accumulation by the number of processes.
"""
from __future__ import annotations

import argparse
import contextlib
import functools
import dataclasses
import math
import os
import sys
import time
from dataclasses import dataclass, field
from typing import Iterator

import numpy as np
import torch
import torch.distributed as dist

import act
import afm
import oracle
import presets
import protocol
import record_demos
import sim_tasks
import storage
from speedups import conv_weights_in_run_layout, keep_freed_memory

ARMS = act.ARMS                        # act = UniVTAC-ACT*, then the AFM family




# ----------------------------------------------------------------------------- demos

@dataclass
class Demo:
    """One verified demo in memory: the current-observation streams and every policy call's action."""
    episode: int
    qpos: np.ndarray                 # (T, 8) float32
    images: dict[str, np.ndarray]    # name -> (T, H, W, 3) uint8 (cameras and tac_left / tac_right)
    action_calls: np.ndarray         # (P, 8) float32, P policy calls; frame t was observed at call frame_every*t
    frame_every: int                 # policy calls per stored frame (2: the factor of Eq. 2)

    @property
    def T(self) -> int:
        return len(self.qpos)


def load_demos(data_dir: str, task: str, episodes, preset: presets.Preset) -> tuple[list[Demo], str]:
    """Load the given episodes' verified demos; returns (demos, their `demos_digest`).

    The data's recorded SimConfig must match the preset's image sizes: demos,
    training and evaluation read one task configuration.
    """
    manifest = storage.load_manifest(data_dir, task)
    mpath = storage.manifest_path(data_dir, task)
    sim = manifest.get("sim_config", {})
    want = {"image_size": list(preset.image_size), "tactile_size": list(preset.tactile_size)}
    got = {"image_size": list(sim.get("image_size", [])), "tactile_size": list(_tactile_size(sim))}
    if got != want:
        raise ValueError(f"{mpath}: demos were recorded with {got}, preset {preset.name!r} needs {want}; "
                         f"record with `python sim_tasks.py --task {task} --preset {preset.name} --out DIR` "
                         "and pass --data DIR")
    loaded = []
    for e in episodes:
        entry = manifest["episodes"].get(str(e))
        if not storage.is_verified(entry):
            raise ValueError(f"{mpath}: episode {e} has no verified demo; "
                             + storage.record_hint(task, str(e), preset.name))
        path = storage.episode_path(data_dir, task, e, entry)
        if not os.path.isfile(path) or storage.file_sha256(path) != entry.get("sha256"):
            raise ValueError(f"{path}: missing or differs from {mpath} (sha256); delete it and "
                             + storage.record_hint(task, str(e), preset.name))
        f = storage.read_episode(path)
        loaded.append(Demo(e, f["qpos"].astype(np.float32), f["images"], f["action_calls"].astype(np.float32),
                           int(f["attrs"]["frame_every"])))
    return loaded, storage.demos_digest(manifest, episodes)


def _tactile_size(sim: dict) -> list:
    t = sim.get("tactile")
    return list(t["size"]) if isinstance(t, dict) else list(t or [])


def norm_stats(demos: list[Demo]) -> dict[str, np.ndarray]:
    """Mean/std of qpos and actions over the TRAINING split only (stored in every checkpoint).

    The std floor of 1e-2 is ACT's: it keeps a near-constant dimension (a
    gripper that never moves in a task) from blowing up after normalisation.
    """
    qpos = np.concatenate([d.qpos for d in demos])
    actions = np.concatenate([d.action_calls for d in demos])
    return {"qpos_mean": qpos.mean(0), "qpos_std": np.maximum(qpos.std(0), 1e-2),
            "action_mean": actions.mean(0), "action_std": np.maximum(actions.std(0), 1e-2)}


# ----------------------------------------------------------------------------- batches

def step_items(demos: list[Demo], seed: int, step: int, count: int) -> list[tuple[int, int]]:
    """The `count` (demo, frame) samples of optimizer step `step`, uniform over all training frames.

    Drawn from a generator keyed by (seed, step) alone, so a resumed run and a
    run split over several processes (each takes its own slice) see exactly
    the samples an uninterrupted single-process run sees.
    """
    lengths = np.array([d.T for d in demos])
    flat = np.random.default_rng([seed, step]).integers(0, lengths.sum(), size=count)
    demo_idx = np.searchsorted(np.cumsum(lengths), flat, side="right")
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    return [(int(i), int(f - starts[i])) for i, f in zip(demo_idx, flat)]


def shift_offsets(seed: int, step: int, count: int, cameras: tuple[str, ...], pad: int) -> dict[str, np.ndarray]:
    """Random-shift crop corners of step `step`'s `count` samples: camera -> (count, 2) (y, x) in [0, 2 pad].

    Keyed by (seed, step) alone, like `step_items`, so resumed and multi-process
    runs crop exactly as an uninterrupted single-process run does.
    """
    rng = np.random.default_rng([seed, step, 1])     # [seed, step] is step_items' stream
    return {n: rng.integers(0, 2 * pad + 1, size=(count, 2)) for n in cameras}


def random_shift(images: torch.Tensor, corners: np.ndarray, pad: int) -> torch.Tensor:
    """DrQ's random shift: (B, 3, H, W) replicate-padded by `pad`, cropped back to (H, W) at each sample's corner."""
    H, W = images.shape[-2:]
    padded = torch.nn.functional.pad(images, (pad, pad, pad, pad), mode="replicate")    # (B, 3, H+2p, W+2p)
    return torch.stack([padded[b, :, y:y + H, x:x + W] for b, (y, x) in enumerate(corners.tolist())])


def make_batch(demos: list[Demo], items: list[tuple[int, int]], streams: tuple[str, ...], stats: dict,
               chunk: int, ocfg: oracle.OracleConfig | None, encoded: list[dict] | None = None,
               current: tuple[list[torch.Tensor], tuple] | None = None,
               shift: tuple[dict[str, np.ndarray], int] | None = None) -> dict:
    """Current observation at frame t, the chunk of policy-call actions from call 2t, and (AFM/IFM) the oracle.

    Actions past the demo's last call are padding (is_pad True): masked out of
    the L1 (Eq. 12). `ocfg=None` builds no future at all (baseline and
    Zero-Train never read future frames). With `encoded` (frozen future
    encoders, see `encode_demos`) the future comes as gathered features
    ('future_features') instead of images; with `current` (the AFM family's
    frozen current encoders, see `encode_current_demos`) the current
    observation's tokens ('current') replace its images. With `shift`
    (corners from `shift_offsets`, pad) the named camera images are randomly
    shifted: training augmentation only; evaluation calls `act.preprocess` alone.
    """
    actions, is_pad, windows = [], [], []
    for i, t in items:
        d = demos[i]
        start = t * d.frame_every
        a = (d.action_calls[start:start + chunk] - stats["action_mean"]) / stats["action_std"]
        actions.append(np.pad(a, ((0, chunk - len(a)), (0, 0))))
        is_pad.append(np.arange(chunk) >= len(a))
        if ocfg is not None:
            windows.append(oracle.sample_window(t, d.T, ocfg))        # Eq. 1 with tau_ref = t
    qpos, images = act.preprocess(np.stack([demos[i].qpos[t] for i, t in items]),
                              {n: np.stack([demos[i].images[n][t] for i, t in items])
                               for n in (streams if current is None else ())}, stats)
    if shift is not None:
        corners, pad = shift
        images |= {n: random_shift(images[n], c, pad) for n, c in corners.items()}
    batch = {"qpos": qpos, "images": images,
             "actions": torch.from_numpy(np.stack(actions)).float(),
             "is_pad": torch.from_numpy(np.stack(is_pad))}
    if current is not None:
        tokens, grids = current
        batch["current"] = (torch.stack([tokens[i][t] for i, t in items]), grids)
    if ocfg is None:
        return batch
    future = {"phase": torch.from_numpy(np.stack([w[1] for w in windows])),
              "mask": torch.from_numpy(np.stack([w[2] for w in windows]))}
    if encoded is None:
        batch["future"] = future | {n: act.image_tensor(np.stack([demos[i].images[n][w[0]] for (i, _), w in
                                                               zip(items, windows)])) for n in streams}
    else:
        batch["future_features"] = future | {n: torch.stack([encoded[i][n][w[0]] for (i, _), w in
                                                              zip(items, windows)]) for n in encoded[0]}
    return batch


@torch.no_grad()
def encode_demos(model: act.ACTPolicy, demos: list[Demo]) -> list[dict[str, torch.Tensor]]:
    """Eq. 3's ResNet-18s once over every training frame, for frozen future encoders: per demo
    {stream name: (T, D)}.

    Exact, not an approximation: a frozen ResNet-18 (frozen batch norm, no
    dropout) maps a frame to the same features at every step. The two-camera
    fusion MLP is not frozen (`build_policy`), so it runs on these features at
    every step (`act.ACTPolicy.future_slots`).
    """
    names = model.future.encoders.stream_names
    return [{n: x[0] for n, x in model.future.encode_frames({n: act.image_tensor(d.images[n])[None] for n in names}).items()}
            for d in demos]


@torch.no_grad()
def encode_current_demos(model: act.ACTPolicy, demos: list[Demo]) -> tuple[list[torch.Tensor], tuple]:
    """M_current once over every training frame, for the AFM family: per demo (T, M, D), and the camera grids.

    Exact: the current encoders are frozen there (frozen batch norm, no dropout),
    so a frame maps to the same tokens at every step. Exact because the AFM
    family trains without augmentation (`augment_shift` is the baseline's only).
    """
    dev = next(model.parameters()).device
    out = [model.encode_current({n: act.image_tensor(d.images[n]).to(dev) for n in model.cfg.streams}) for d in demos]
    return [tokens.cpu() for tokens, _ in out], out[0][1]


# ----------------------------------------------------------------------------- the two stages

@dataclass(frozen=True)
class Stage:
    """Everything that differs between the baseline stage (Sec. III-C, UniVTAC's ACT config) and the AFM
    family's (Sec. IV-D), in one place: `train` reads these and never asks which arm it is training."""
    arm: str
    steps: int
    micro_batch: int                 # samples per forward pass (gradient accumulation fills the effective batch)
    effective_batch: int             # samples per optimizer step, over all processes
    lr: float
    weight_decay: float
    gate_lr: float | None            # AFM family: the gates' own lr without weight decay; None: one group
    min_lr: float | None             # AFM family: cosine to this floor; None: constant lr (the baseline)
    clip: float | None               # global grad-norm clip; None: not clipped (the baseline)
    from_baseline: bool              # initialised from the baseline checkpoint, current encoders frozen
    frozen_future_encoders: bool     # future ResNet-18s frozen: their features computed once per demo frame
    reads_future: bool               # afm, ifm gather oracle windows; act and zero-train never read one
    augment_shift: int               # random camera shift (px); the baseline's only (AFM: frozen, cached)


def stage(preset: presets.Preset, arm: str, steps: int | None = None) -> Stage:
    """The stage `arm` trains in under `preset` (`steps` overrides the preset's budget)."""
    if arm == "act":
        return Stage(arm, steps or preset.act_steps, preset.act_batch, preset.act_batch, preset.act_lr,
                     preset.act_wd, gate_lr=None, min_lr=None, clip=None, from_baseline=False,
                     frozen_future_encoders=False, reads_future=False, augment_shift=preset.augment_shift)
    return Stage(arm, steps or preset.afm_steps, preset.micro_batch, preset.effective_batch, preset.lr,
                 preset.weight_decay, preset.gate_lr, preset.min_lr, preset.clip, from_baseline=True,
                 frozen_future_encoders=not preset.train_future_encoders, reads_future=arm in ("afm", "ifm"),
                 augment_shift=0)


def cameras_of(task: str) -> tuple[str, ...]:
    """The task's camera contract (Sec. III-A: head + wrist for Insert Tube and Lift Can, head elsewhere)."""
    return tuple(sim_tasks.get_task(task).cameras)


def act_config(preset: presets.Preset, task: str) -> act.ACTConfig:
    return dataclasses.replace(preset.act, cameras=cameras_of(task))


def afm_config(preset: presets.Preset, arm: str) -> afm.AFMConfig:
    return dataclasses.replace(preset.afm, route=act.ROUTE_OF_ARM[arm])


def lr_lambdas(st: Stage, groups: list[dict]) -> list:
    """Per-group lr multipliers. Baseline: constant (UniVTAC's ACT). AFM family: cosine from each
    group's base lr (1e-5, gates 1e-3) down to min_lr = 1e-6 at the last step (Sec. IV-D)."""
    if st.min_lr is None:
        return [lambda step: 1.0 for _ in groups]

    def cosine(base: float):
        floor = min(st.min_lr, base) / base
        return lambda step: floor + (1 - floor) * 0.5 * (1 + math.cos(math.pi * min(step, st.steps) / st.steps))
    return [cosine(g["lr"]) for g in groups]


def build_optimizer(model: act.ACTPolicy, st: Stage):
    if st.gate_lr is None:
        groups = [{"name": "default", "params": [p for p in model.parameters() if p.requires_grad],
                   "lr": st.lr, "weight_decay": st.weight_decay}]
    else:
        groups = act.param_groups(model, st.lr, st.weight_decay, st.gate_lr)
    optimizer = torch.optim.AdamW(groups, fused=True)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lr_lambdas(st, groups))
    return optimizer, scheduler


# ----------------------------------------------------------------------------- checkpoints

def baseline_path(runs: str, preset: presets.Preset, task: str) -> str:
    """The baseline checkpoint every AFM-family run of `preset` starts from, whatever its own seed: the
    seed-0 baseline of `baseline_preset` (default: of `preset` itself)."""
    return os.path.join(storage.run_dir(runs, preset.baseline_preset or preset.name, task, "act"), "final.pt")


def checkpoint_meta(arm: str, task: str, preset: presets.Preset, step: int, model: act.ACTPolicy, norm: dict,
                    demos_sha: str, episodes, baseline_sha: str | None, seed: int = 0) -> dict:
    """What every checkpoint carries so evaluate.py can refuse a mismatched one (and, for the AFM
    family, the sha256 of the baseline checkpoint it was initialised from; for a baseline built from
    weights files, theirs)."""
    return {"arm": arm, "task": task, "preset": preset.name, "preset_config": dataclasses.asdict(preset),
            "act_config": dataclasses.asdict(model.cfg),
            "afm_config": dataclasses.asdict(model.afm_cfg) if model.afm_cfg else None,
            "step": step, "norm": {k: v.tolist() for k, v in norm.items()},
            "data": {"demos_sha256": demos_sha, "train_episodes": [int(e) for e in episodes]},
            "baseline_sha256": baseline_sha, "seed": seed, "code_version": storage.code_version(),
            "weights_sha256": {path: storage.file_sha256(path) for path in (model.cfg.camera_weights,
                                                                           model.cfg.tactile_weights)
                               if path and arm == "act"}}


# ----------------------------------------------------------------------------- the loop

@dataclass
class Dist:
    """Process layout: one process unless launched by torchrun (then DDP)."""
    rank: int = 0
    world: int = 1
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_dist() -> Dist:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world == 1:
        return Dist(device=torch.device("cuda" if torch.cuda.is_available() else "cpu"))
    cuda = torch.cuda.is_available()
    dist.init_process_group("nccl" if cuda else "gloo")
    rank = dist.get_rank()
    if cuda:
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
    else:  # share the cores between the processes instead of oversubscribing them
        torch.set_num_threads(max(1, (os.cpu_count() or 1) // world))
    return Dist(rank, world, torch.device(f"cuda:{torch.cuda.current_device()}") if cuda else torch.device("cpu"))


def to_device(batch, device: torch.device):
    if isinstance(batch, dict):
        return {k: to_device(v, device) for k, v in batch.items()}
    if isinstance(batch, tuple):
        return tuple(to_device(v, device) for v in batch)
    return batch.to(device, non_blocking=True) if isinstance(batch, torch.Tensor) else batch


def batch_layout(st: Stage, world: int) -> tuple[int, int]:
    """(micro batch, accumulation per process) keeping the stage's effective batch for any process count."""
    micro = min(st.micro_batch, max(1, st.effective_batch // world))
    if st.effective_batch % (micro * world):
        raise ValueError(f"effective batch {st.effective_batch} of --arm {st.arm} cannot be split into "
                         f"{world} process(es) x micro batch {micro}; use another --nproc_per_node")
    return micro, st.effective_batch // (micro * world)


@dataclass
class Run:
    """Where one (preset, task, arm) run lives, and the baseline checkpoint an AFM-family run starts from."""
    out_dir: str
    final: str
    resume: str
    log: str
    baseline: str
    baseline_sha: str | None         # sha256 of the baseline checkpoint (AFM family), recorded in every checkpoint


def run_paths(runs: str, preset: presets.Preset, task: str, st: Stage, seed: int = 0) -> Run:
    out_dir = storage.run_dir(runs, preset.name, task, storage.arm_folder(st.arm, vision_only=not preset.act.tactile), seed)
    base = baseline_path(runs, preset, task)
    sha = storage.file_sha256(base) if st.from_baseline and os.path.isfile(base) else None
    return Run(out_dir, os.path.join(out_dir, "final.pt"), os.path.join(out_dir, "resume.pt"),
               os.path.join(out_dir, "log.jsonl"), base, sha)


def already_trained(run: Run, st: Stage, task: str, preset: presets.Preset, episodes: list[int]) -> bool:
    """--resume skips a run whose final.pt reached the requested step from the current baseline and demos."""
    if not os.path.isfile(run.final):
        return False
    trained = storage.load_checkpoint(run.final, st.arm, task, preset.name)
    return (trained["step"] == st.steps and trained.get("baseline_sha256") == run.baseline_sha
            and trained["data"]["train_episodes"] == episodes)


def build_policy(st: Stage, task: str, preset: presets.Preset, run: Run, demos_sha: str, norm: dict
                 ) -> tuple[act.ACTPolicy, dict]:
    """A fresh baseline, or an AFM-family policy initialised from the baseline checkpoint (whose
    normalisation statistics it keeps); returns (policy, normalisation). demos_sha: the demos the baseline
    must have been trained on."""
    if not st.from_baseline:
        return act.ACTPolicy(act_config(preset, task), st.arm), norm
    base = storage.load_checkpoint(run.baseline, "act", task, preset.baseline_preset or preset.name)
    if base["data"]["demos_sha256"] != demos_sha:
        raise ValueError(f"{run.baseline}: baseline was trained on other demos (demos_sha256 differs); "
                         f"retrain it with `python train.py --arm act --task {task} --preset "
                         f"{preset.baseline_preset or preset.name}`")
    model = act.ACTPolicy.from_baseline(act.ACTPolicy.from_checkpoint(base), st.arm, afm_config(preset, st.arm))
    if st.frozen_future_encoders:
        for backbone in model.future.encoders.backbones():      # the ResNet-18s; the camera fusion MLP trains
            backbone.requires_grad_(False)
    return model, {k: np.asarray(v, np.float32) for k, v in base["norm"].items()}


def restore(run: Run, st: Stage, task: str, preset: presets.Preset, model: act.ACTPolicy, optimizer, scheduler,
            log, episodes: list[int]) -> int:
    """With --resume, load resume.pt (model, optimizer, schedule) and return its step; else 0."""
    if not os.path.isfile(run.resume):
        log(f"--resume: no {run.resume} yet, starting from step 0")
        return 0
    state = storage.load_checkpoint(run.resume, st.arm, task, preset.name)
    if state.get("baseline_sha256") != run.baseline_sha:
        raise ValueError(f"{run.resume}: started from another baseline checkpoint than {run.baseline}; "
                         "delete it (or run without --resume) to train from the current baseline")
    if state["data"]["train_episodes"] != episodes:
        raise ValueError(f"{run.resume}: trained on other episodes than this run's; delete it (or pass --runs "
                         "another folder) to train on these")
    model.load_state_dict(state["model"])
    try:
        optimizer.load_state_dict(state["optimizer"])
    except ValueError as e:      # e.g. a two-camera AFM run made when the fusion MLP was still frozen
        raise ValueError(f"{run.resume}: its optimizer state is for other trainable parameters ({e}); delete it "
                         "(or run without --resume) to train from step 0") from None
    scheduler.load_state_dict(state["scheduler"])
    log(f"resuming {run.resume} at step {state['step']}")
    return state["step"]


def train(arm: str, task: str, preset: presets.Preset, data_dir: str, runs: str, seed: int = 0, steps: int | None = None,
          resume: bool = False, episodes=None, log=None) -> str:
    """Train one arm on one task (on `episodes`, default its training split); returns the final checkpoint path."""
    log = log or functools.partial(print, flush=True)
    st = stage(preset, arm, steps)
    if arm == "act" and preset.baseline_preset:
        raise ValueError(f"--preset {preset.name} re-runs only the AFM stage from the {preset.baseline_preset} "
                         f"baseline; train that with `python train.py --arm act --task {task} --preset "
                         f"{preset.baseline_preset}`")
    run = run_paths(runs, preset, task, st, seed)
    os.makedirs(run.out_dir, exist_ok=True)
    scenes = [int(e) for e in (protocol.split_episodes(task)["train"] if episodes is None else episodes)]
    episodes = record_demos.goal_variants(task, scenes) if preset.afm_every_goal and st.from_baseline else scenes
    if resume and already_trained(run, st, task, preset, episodes):
        log(f"[{arm} {task}] {run.final} is already trained to step {st.steps}: nothing to resume")
        return run.final
    demos, demos_sha = load_demos(data_dir, task, episodes, preset)
    baseline_demos = demos_sha if episodes == scenes else record_demos.variants_digest(data_dir, task, scenes, episodes)
    torch.manual_seed(seed)
    model, norm = build_policy(st, task, preset, run, baseline_demos, norm_stats(demos))
    dd = init_dist() if not dist.is_initialized() else Dist(dist.get_rank(), dist.get_world_size())
    model.to(dd.device)
    optimizer, scheduler = build_optimizer(model, st)
    start = restore(run, st, task, preset, model, optimizer, scheduler, log, episodes) if resume else 0
    if not st.from_baseline and dd.device.type == "cpu":
        conv_weights_in_run_layout(model, optimizer, preset)
    meta = functools.partial(checkpoint_meta, arm, task, preset, model=model, norm=norm, demos_sha=demos_sha,
                             episodes=episodes, baseline_sha=run.baseline_sha, seed=seed)
    fit(st, preset, model, optimizer, scheduler, demos, norm, seed, start, dd, run, meta, log, task)
    if dd.main:
        storage.save_checkpoint(meta(step=st.steps) | {"model": model.state_dict()}, run.final)
        log(f"[{arm} {task}] wrote {run.final}")
    if dd.world > 1:
        dist.barrier()
    return run.final


@dataclass
class Feed:
    """What the loop reads at every step, prepared once: the stage's batch layout over the processes, the
    oracle's sampler (AFM, IFM) and the frozen encoders' outputs cached per demo frame (exact: frozen weights)."""
    micro: int                                   # samples per forward pass
    accum: int                                   # forward passes per optimizer step in this process
    ocfg: oracle.OracleConfig | None             # Eq. 1's sampler; None where no future is read
    encoded: list[dict] | None                   # frozen future ResNet-18 features (`encode_demos`)
    current: tuple | None                        # frozen current-encoder tokens (`encode_current_demos`)


def prepare_feed(st: Stage, model: act.ACTPolicy, demos: list[Demo], dd: Dist) -> Feed:
    micro, accum = batch_layout(st, dd.world)
    return Feed(micro, accum,
                oracle.OracleConfig(n_future=model.afm_cfg.n_future) if st.reads_future else None,
                encode_demos(model, demos) if st.reads_future and st.frozen_future_encoders else None,
                encode_current_demos(model, demos) if st.from_baseline else None)


def step_batches(st: Stage, model: act.ACTPolicy, demos: list[Demo], norm: dict, feed: Feed, seed: int,
                 step: int, dd: Dist) -> Iterator[dict]:
    """This process's micro-batches of optimizer step `step`: the step's (demo, frame) samples and camera
    shifts are keyed by (seed, step) alone and each process takes its slice, so a resumed run and a DDP run
    see exactly the samples of an uninterrupted single-process run."""
    items = step_items(demos, seed, step, feed.micro * feed.accum * dd.world)
    first = dd.rank * feed.micro * feed.accum
    corners = shift_offsets(seed, step, len(items), model.cfg.cameras, st.augment_shift) if st.augment_shift else {}
    for k in range(feed.accum):
        part = slice(first + k * feed.micro, first + (k + 1) * feed.micro)
        shift = ({n: c[part] for n, c in corners.items()}, st.augment_shift) if st.augment_shift else None
        yield to_device(make_batch(demos, items[part], model.cfg.streams, norm, model.cfg.chunk_size, feed.ocfg,
                                   feed.encoded, feed.current, shift), dd.device)


def fit(st: Stage, preset: presets.Preset, model: act.ACTPolicy, optimizer, scheduler, demos: list[Demo], norm: dict,
        seed: int, start: int, dd: Dist, run: Run, meta, log, task: str) -> None:
    """Optimizer steps `start`..st.steps: samples keyed by (seed, step), diagnostics every diag_every steps,
    resume.pt every ckpt_every steps."""
    net = model
    if dd.world > 1:
        # Zero-Train has future modules but never reads a future: its future encoders (the fusion MLP too) get
        # no gradient
        net = torch.nn.parallel.DistributedDataParallel(
            model, find_unused_parameters=st.from_baseline and not st.reads_future)
    feed = prepare_feed(st, model, demos, dd)
    if dd.main:
        storage.trim_log(run.log, start)
    model.train()
    t0 = time.time()
    for step in range(start, st.steps):
        # noise: dropout and CVAE samples keyed by (seed, step, rank), so a resumed run continues exactly
        torch.manual_seed(int(np.random.SeedSequence([seed, step, dd.rank]).generate_state(1)[0]))
        # forward / backward over this process's micro-batches (gradient accumulation; DDP syncs on the last)
        optimizer.zero_grad(set_to_none=True)
        total = 0.0
        for k, batch in enumerate(step_batches(st, model, demos, norm, feed, seed, step, dd)):
            with (net.no_sync() if dd.world > 1 and k < feed.accum - 1 else contextlib.nullcontext()):
                out = net(batch["qpos"], batch["images"], batch["actions"], batch["is_pad"], batch.get("future"),
                          batch.get("future_features"), current=batch.get("current"))
                losses = model.loss(out, batch["actions"], batch["is_pad"])
                (losses["loss"] / feed.accum).backward()
            total += losses["loss"].item() / feed.accum
        # clip and step (the lr logged is the one this step used)
        lrs = {g["name"]: g["lr"] for g in optimizer.param_groups}
        done = step + 1
        logged = dd.main and (done % preset.diag_every == 0 or done == st.steps or done == start + 1)
        grad_norm = optimizer_step(optimizer, scheduler, st.clip, measure=logged)
        # log: loss, grad norm, lr, s/step and the model's diagnostics (gates, attention, content share)
        if logged:
            record = {"step": done, "loss": total, "grad_norm": grad_norm,
                      "lr": lrs,
                      "sec_per_step": (time.time() - t0) / (done - start), **model.diagnostics(out)}
            storage.append_jsonl(run.log, record)
            log(f"[{st.arm} {task}] step {done}/{st.steps} loss {total:.4f} grad {grad_norm:.3f} "
                f"{record['sec_per_step']:.2f}s/step")
        # checkpoint: model, optimizer and schedule, so --resume continues this run exactly
        if dd.main and (done % preset.ckpt_every == 0 or done == st.steps):
            storage.save_checkpoint(meta(step=done) | {"model": model.state_dict(), "optimizer": optimizer.state_dict(),
                                               "scheduler": scheduler.state_dict()}, run.resume)


def optimizer_step(optimizer, scheduler, clip: float | None, measure: bool = True) -> float | None:
    """Clip the global gradient norm (1.0 in the AFM family; the baseline is not clipped), step, advance
    the schedule. Returns the norm before clipping (logged as grad_norm).

    Unclipped (the baseline), the norm is only a log entry: it is computed when `measure` (a logged step)
    and skipped otherwise (returns None), which saves a pass over every gradient; clip_grad_norm_ with an
    infinite bound would also multiply each gradient by 1.0, a second pass that changes no bit. The norm is
    summed over contiguous copies: the logged figure of contiguous weights, to the last bit, whatever layout
    conv_weights_in_run_layout gave them (a channels-last sum moves its 7th digit).
    """
    params = [p for g in optimizer.param_groups for p in g["params"]]
    if clip:
        grad_norm = torch.nn.utils.clip_grad_norm_(params, clip).item()
    else:
        grad_norm = torch.nn.utils.get_total_norm([p.grad.contiguous() for p in params if p.grad is not None]
                                                  ).item() if measure else None
    optimizer.step()
    scheduler.step()
    return grad_norm


# ----------------------------------------------------------------------------- the command

def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--arm", required=True, choices=(*ARMS, "all"),
                    help="act = UniVTAC-ACT* baseline; afm, ifm, zero-train; all = the four, baseline first")
    ap.add_argument("--task", default="put_shelf", choices=(*protocol.TASK_NAMES, *protocol.CONTROL_NAMES, "all"),
                    help="a task, a positive control (never part of 'all'), or all seven tasks")
    ap.add_argument("--preset", default="cpu", choices=sorted(presets.PRESETS))
    ap.add_argument("--data", default="data", help="demo folder (data/<task>/episode_<e>.hdf5 + manifest.json)")
    ap.add_argument("--runs", default="runs", help="checkpoints and logs go to RUNS/<preset>/<task>/<arm>/")
    ap.add_argument("--episodes", default=None, help="training episodes, e.g. 0-39 (default: the task's split)")
    ap.add_argument("--steps", type=int, default=None, help="optimizer steps (default: the preset's)")
    ap.add_argument("--seed", type=int, default=0,
                    help="the stage's seed (its samples, dropout and CVAE noise); other than 0 the run is "
                         "RUNS/<preset>/<task>/<arm>-seed<k>; the AFM family always starts from the seed-0 baseline")
    ap.add_argument("--resume", action="store_true", help="continue from RUNS/.../resume.pt")
    ap.add_argument("--workers", type=int, default=max(1, min(2, os.cpu_count() or 1)),
                    help="recorder processes if demos must be recorded first")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                    help="override a preset field for a recipe trial, e.g. --set act.backbone_norm=group "
                         "(printed with the deviations, stored in the checkpoint; give such runs their own --runs)")
    return ap.parse_args(argv)


def run_task(args: argparse.Namespace, preset: presets.Preset, task: str, arms: tuple[str, ...]) -> None:
    """Demos if missing, the baseline if an AFM-family arm needs it and it is missing, then each arm."""
    torchrun = int(os.environ.get("WORLD_SIZE", "1")) > 1
    if args.episodes:
        episodes = needed = record_demos.parse_episodes(args.episodes)
    else:   # the training split, the development and evaluation oracles, so evaluate.py finds its demos too
        splits = protocol.split_episodes(task)
        episodes = splits["train"]
        needed = sorted(set(episodes) | set(splits["dev"]) | set(splits["eval"]))
    if preset.afm_every_goal:
        needed = sorted(set(needed) | set(record_demos.goal_variants(task, episodes)))
    if not torchrun:
        record_demos.ensure(task, needed, args.data, presets.sim_config(preset), args.workers)
    base = baseline_path(args.runs, preset, task)
    if preset.baseline_preset:
        arms = tuple(a for a in arms if a != "act")
    if "act" not in arms and not os.path.isfile(base):
        if torchrun or preset.baseline_preset:
            raise FileNotFoundError(f"{base}: no baseline checkpoint; train it first (python train.py --arm act "
                                    f"--task {task} --preset {preset.baseline_preset or preset.name})")
        print(f"no baseline checkpoint at {base}: training UniVTAC-ACT* (--arm act, seed 0) first")
        train("act", task, preset, args.data, args.runs, 0, resume=args.resume, episodes=episodes)
    for arm in arms:
        train(arm, task, preset, args.data, args.runs, args.seed, args.steps, args.resume, episodes)


def main(argv=None) -> int:
    """The command; a bad flag or file is one line on stderr naming it and what to do, exit status 2."""
    try:
        run(parse_args(argv))
    except (ValueError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


def run(args: argparse.Namespace) -> None:
    preset = presets.override(presets.PRESETS[args.preset], args.set)
    preset.validate()
    act.check_weights_files(preset.act)      # a missing weights file is refused before any demo is recorded
    keep_freed_memory()
    if args.steps is not None and args.steps < 1:
        raise ValueError(f"--steps {args.steps}: must be >= 1")
    if args.seed < 0:
        raise ValueError(f"--seed {args.seed}: must be >= 0")
    if args.workers < 1:
        raise ValueError(f"--workers {args.workers}: need at least 1 recorder process")
    if int(os.environ.get("RANK", "0")) == 0:
        print(f"preset {preset.name}: deviations from the paper (field: paper -> here):")
        for name, (paper, here) in presets.deviations(preset).items():
            why = presets.reason(name)
            print(f"  {name}: {paper} -> {here}" + (f"  ({why})" if why else ""))
    arms = ARMS if args.arm == "all" else (args.arm,)
    for task in protocol.parse_tasks(args.task):
        run_task(args, preset, task, arms)


if __name__ == "__main__":
    sys.exit(main())
