"""A pretrained tactile encoder, as UniVTAC's (beyond the paper): contacts on our own pads -> ResNet-18 weights.

UniVTAC feeds each tactile image through a ResNet-18 pretrained on simulated contacts (its `encoder/`:
prisms twisted in a GelSight grasp; five MSE heads on the pooled 512-D latent that reconstruct the marked
image, the marker-free image and the depth map and regress the markers and the prism's pose in the pad
frame). From scratch its ACT gains little from touch; pretrained it gains most of its tactile lead. The
policy here reads one pooled token per pad (act.TactileEncoder), so what that token can carry is what the
trunk learned to keep: this module teaches it where and how an object presses before any demo is seen.

    python tactile_pretrain.py data  --out data/contacts [--images 64000] [--workers 2]   # the contact set
    python tactile_pretrain.py train --data data/contacts --out runs/tactile/contacts.pth  # the weights
    python tactile_pretrain.py gallery --data data/contacts --out contacts.png              # a row per class
    python train.py --arm act --set act.tactile_weights=runs/tactile/contacts.pth           # use them

1. The data set (`generate`): the left pad of the low-poly Panda (tactile.py's sensor, the cpu preset's
   32x32), one probe at a time placed against the gel at a random in-pad position and angle and press depth,
   half of them slid in the pad plane after contact onset (shear). No episode scene is used, so no
   evaluation episode leaks in. Each image comes with its targets (`CONTACT_CLASSES`, `Sample`); a right-pad
   sample is the left one mirrored (the right sensor draws exactly that). Shards are deterministic from
   (seed, shard), written atomically, pinned by sha256 in `manifest.json`: resumable, and a corrupted shard
   is refused.
2. Pretraining (`pretrain`): the trunk of act.resnet18_trunk (torchvision ResNet-18 up to layer4, trainable
   BatchNorm here), act's ImageNorm in front, global average pool, and UniVTAC's heads on the 512-D feature
   plus the targets the policy's tasks turn on (object class, press depth, in-pad pose, shear). The saved
   file is a torchvision resnet18 state_dict (no fc), the format `act.tactile_weights` reads; its batch-norm
   statistics go into the policy's FrozenBatchNorm2d, as ACT does with ImageNet weights.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import multiprocessing as mp
import os
import sys
import time
from dataclasses import dataclass

from collections import OrderedDict

import numpy as np
import pybullet as p
import torch
import torch.nn.functional as F
import torchvision
from PIL import Image
from torch import Tensor, nn
from tqdm import tqdm

import act
import sim_env
import storage
import tactile


# ----------------------------------------------------------------------------- what is pressed

@dataclass(frozen=True)
class ContactClass:
    """One object class of the data set: the probe bodies, how they meet the pad, which pose targets exist."""
    name: str
    shape: str                     # tactile.PROBE_SHAPES, or "none" (nothing reaches the gel)
    sizes: tuple                   # sphere/cylinder radius (m) or box half extents (x, y, z) (m), one body each
    contact: str                   # "point" (sphere), "line" (axis or edge in the pad plane), "area" (flat face),
                                   # "end" (a face whose end edge crosses the window), "none"
    source: str                    # where the policy's tasks press such a shape (or "primitive")


CONTACT_CLASSES: tuple[ContactClass, ...] = (
    ContactClass("none", "none", (), "none", "the gel before contact and after release"),
    ContactClass("sphere", "sphere", (0.003, 0.005, 0.008, 0.012), "point", "primitive (a fingertip-sized bump)"),
    ContactClass("flat", "box", ((0.025, 0.025, 0.005),), "area", "the key bow's 30 x 30 mm face, broad faces"),
    ContactClass("edge", "box", ((0.04, 0.006, 0.006),), "line", "primitive: a box edge (turned 45 deg)"),
    ContactClass("thin_cylinder", "cylinder", (0.010, 0.012), "line", "Insert Tube's tube (r 10 mm), Insert Hole's "
                 "peg (r 12 mm)"),
    ContactClass("thick_cylinder", "cylinder", (0.020, 0.025, 0.028, 0.030), "line",
                 "Lift Can's cans (r 20/25/30 mm), the bottle of Put Shelf and Lift Bottle (r 28 mm)"),
    ContactClass("box_end", "box", ((0.011, 0.0175, 0.005), (0.015, 0.015, 0.003)), "end",
                 "Insert HDMI's plug housing (22 x 35 mm face), Pull Out Key's bow: the end edge inside the pad"),
)
CLASS_NAMES = tuple(c.name for c in CONTACT_CLASSES)
CYLINDER_LENGTH = 0.12   # the tube's and the peg's length; longer than the 16 mm pad, so only the side shows


@dataclass(frozen=True)
class ContactConfig:
    """How contacts are drawn. Ranges in metres and radians, in the pad frame (u = image right, v = image down,
    n = out of the gel)."""
    images: int = 64_000           # sized so data + pretraining fit about an hour on two cores (UniVTAC: 1k-100k)
    shard: int = 1000              # images per shard file (the unit of work, resume and verification)
    seed: int = 0
    tactile_size: tuple[int, int] = (32, 32)     # the cpu preset's pads (train.py CPU.tactile_size)
    offset: float = 0.006          # point centres and line offsets drawn within +-6 mm of the pad centre (8 mm half)
    area_offset: float = 0.003     # a flat face's centre within +-3 mm: it covers the whole window
    along: float = 0.02            # a line's centre slides +-2 cm along it (the ends stay out of the window)
    press: tuple[float, float] = (0.0001, 0.0012)   # press depth: first touch to past the gel's saturation
                                                    # (tactile.TactileConfig.gel_max / gel_gain)
    gap: tuple[float, float] = (0.0003, 0.003)      # class none: the probe this far in front of the gel
    shear_fraction: float = 0.5    # this share of contacts slides in the pad plane after onset
    shear: float = 0.0015          # slide up to 1.5 mm (tactile.TactileConfig.shear_max: the gel's stick limit)
    right_fraction: float = 0.5    # this share is served as the right pad's image (the left one mirrored)

    def __post_init__(self) -> None:
        object.__setattr__(self, "tactile_size", tuple(self.tactile_size))
        object.__setattr__(self, "press", tuple(self.press))
        object.__setattr__(self, "gap", tuple(self.gap))
        if self.images < 1 or self.shard < 1:
            raise ValueError(f"ContactConfig: images={self.images} and shard={self.shard} must be >= 1")
        if not 0 < self.press[0] < self.press[1] or not 0 < self.gap[0] < self.gap[1]:
            raise ValueError(f"ContactConfig: press {self.press} and gap {self.gap} must be increasing positive ranges")

    @property
    def shards(self) -> int:
        return math.ceil(self.images / self.shard)

    def shard_size(self, k: int) -> int:
        return min(self.shard, self.images - k * self.shard)


# ----------------------------------------------------------------------------- targets

def contact_targets(height: np.ndarray, pad_size: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """What one pad's gel shows, read off its indentation height (H, W) in m: the contact mask (H, W) bool, and
    the centroid (2,) m, the indentation-weighted mean of the pixel centres (u, v) in the pad frame (u right,
    v down, 0 at the window's centre; zero without contact)."""
    H, W = height.shape
    grid_u = (np.arange(W) + 0.5) * pad_size[1] / W - pad_size[1] / 2
    grid_v = (np.arange(H) + 0.5) * pad_size[0] / H - pad_size[0] / 2
    total = height.sum()
    if total <= 0:
        return height > 0, np.zeros(2)
    return height > 0, np.array([height.sum(axis=0) @ grid_u, height.sum(axis=1) @ grid_v]) / total


def in_plane(theta: float) -> tuple[np.ndarray, np.ndarray]:
    """Unit (u, v) direction at angle theta from +u, and its normal (rotated +90 deg)."""
    return np.array([math.cos(theta), math.sin(theta)]), np.array([-math.sin(theta), math.cos(theta)])


def rot_n(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rot_u(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_v(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def extent_along_n(shape: str, size, R: np.ndarray) -> float:
    """How far the body reaches from its centre towards -n (the gel) in orientation R (pad frame)."""
    n = R.T @ np.array([0.0, 0.0, 1.0])                      # the pad normal in the body frame
    if shape == "sphere":
        return float(size)
    if shape == "cylinder":                                  # axis = body z
        return float(size) * math.sqrt(max(0.0, 1 - n[2] ** 2)) + CYLINDER_LENGTH / 2 * abs(n[2])
    return float(np.abs(n) @ np.asarray(size))               # box: half extents projected


@dataclass
class Placement:
    """One drawn contact: where the probe goes (pad frame) and the pose targets it defines."""
    body_index: int                # index into the class's sizes
    position: np.ndarray           # (3,) probe centre, m, pad frame, at the image
    rotation: np.ndarray           # (3, 3) probe orientation, pad frame
    press: float                   # m: how far the probe is pushed past the gel surface (< 0: a gap)
    shear: np.ndarray              # (2,) m: in-plane slide after onset (zero: pressed in place)
    pose_uv: np.ndarray            # (2,) m: the sphere's centre, or the foot of the line from the pad centre
    pose_angle: float              # rad in [0, pi): the line's direction (lines and ends only)


def draw_placement(cls: ContactClass, cfg: ContactConfig, rng: np.random.Generator) -> Placement:
    """A random contact of class `cls`: in-pad position and angle, press depth (or gap), shear."""
    k = int(rng.integers(len(cls.sizes))) if cls.sizes else 0
    theta = float(rng.uniform(0.0, 2 * math.pi if cls.contact == "end" else math.pi))   # an end has two sides
    direction, normal = in_plane(theta)
    if cls.contact in ("point", "none"):
        uv = rng.uniform(-cfg.offset, cfg.offset, size=2)
        R, foot = np.eye(3), uv
    elif cls.contact == "area":
        uv = rng.uniform(-cfg.area_offset, cfg.area_offset, size=2)
        R, foot = rot_n(theta), uv
    else:
        rho = float(rng.uniform(-cfg.offset, cfg.offset))
        foot = rho * normal
        if cls.contact == "end":     # the box's long (y) axis along `normal`, its -y end face on the line at rho
            R = rot_n(theta)
            uv = foot + cls.sizes[k][1] * normal + rng.uniform(-0.3, 0.3) * cls.sizes[k][0] * direction
        else:                        # the cylinder's axis (z) or the box's edge (x, turned 45 deg) along `direction`
            R = rot_n(theta) @ (rot_v(math.pi / 2) if cls.shape == "cylinder" else rot_u(math.pi / 4))
            uv = foot + float(rng.uniform(-cfg.along, cfg.along)) * direction
    shape_size = cls.sizes[k] if cls.sizes else 0.005
    shape = cls.shape if cls.shape != "none" else "sphere"
    depth = -float(rng.uniform(*cfg.gap)) if cls.contact == "none" else float(rng.uniform(*cfg.press))
    n = extent_along_n(shape, shape_size, R) - depth
    shear = np.zeros(2)
    if cls.contact != "none" and rng.random() < cfg.shear_fraction:
        r, a = cfg.shear * math.sqrt(rng.random()), rng.uniform(0.0, 2 * math.pi)
        shear = r * np.array([math.cos(a), math.sin(a)])
    angle = theta % math.pi if cls.contact in ("line", "end") else float("nan")
    return Placement(k, np.array([uv[0], uv[1], n]), R, depth, shear, np.asarray(foot, dtype=float), angle)


# ----------------------------------------------------------------------------- rendering on the real sensor

SAMPLE_FIELDS = ("image", "plain", "height", "markers", "label", "press", "centroid", "pose_uv", "pose_angle",
                 "shear", "side")


class ContactRig:
    """The low-poly Panda's left pad (tactile.py's sensor) and the probes' shapes, made once. Nothing is stepped:
    a contact is a placement, read by the depth camera behind the gel. A probe body exists only while it is
    sensed (TinyRenderer draws every body's triangles, wherever they are)."""

    def __init__(self, rig: tactile.Rig, tactile_cfg: tactile.TactileConfig):
        self.client = p.connect(p.DIRECT)
        self.cfg = tactile_cfg
        self.plain_cfg = dataclasses.replace(tactile_cfg, marker_darkness=0.0)   # the marker-free image
        self.sensor, _ = tactile.attach_panda(self.client, rig(self.client, 0.06), tactile_cfg)
        self.shapes = {cls.name: [self._shapes(cls.shape if cls.shape != "none" else "sphere", size)
                                  for size in cls.sizes or (0.005,)] for cls in CONTACT_CLASSES}

    def _shapes(self, shape: str, size) -> tuple[int, int]:
        """(collision, visual) shape ids of a probe: an exact primitive, a finely tessellated visual."""
        c = self.client
        if shape == "box":
            return (p.createCollisionShape(p.GEOM_BOX, halfExtents=list(size), physicsClientId=c),
                    p.createVisualShape(p.GEOM_BOX, halfExtents=list(size), physicsClientId=c))
        col = (p.createCollisionShape(p.GEOM_SPHERE, radius=size, physicsClientId=c) if shape == "sphere" else
               p.createCollisionShape(p.GEOM_CYLINDER, radius=size, height=CYLINDER_LENGTH, physicsClientId=c))
        return col, tactile.smooth_visual(c, shape, size, CYLINDER_LENGTH)

    def close(self) -> None:
        p.disconnect(self.client)

    def sample(self, cls: ContactClass, pl: Placement, right: bool) -> dict:
        """One image with its targets (SAMPLE_FIELDS), in metres; a right-pad sample is the left one mirrored."""
        col, vis = self.shapes[cls.name][pl.body_index]
        body = p.createMultiBody(0, col, vis, physicsClientId=self.client)
        self.sensor.reset()
        if pl.shear.any():                               # touch first, then slide: the markers follow (onset)
            tactile.place_on_pad(self.sensor, body, tuple(pl.position - np.array([*pl.shear, 0.0])), pl.rotation)
            self.sensor.sense()
        tactile.place_on_pad(self.sensor, body, tuple(pl.position), pl.rotation)
        height, slide = self.sensor.sense()
        p.removeBody(body, physicsClientId=self.client)
        _, centroid = contact_targets(height, self.cfg.pad_size)
        out = dict(image=tactile.synthesize(height, slide, self.cfg),
                   plain=tactile.synthesize(height, slide, self.plain_cfg),
                   height=height, markers=tactile.marker_positions(height, slide, self.cfg),
                   label=CLASS_NAMES.index(cls.name), press=max(pl.press, 0.0) if height.any() else 0.0,
                   centroid=centroid, pose_uv=pl.pose_uv.copy(), pose_angle=pl.pose_angle,
                   shear=slide[:, 2].copy(), side=int(right))
        return mirror(out) if right else out


def mirror(s: dict) -> dict:
    """A left-pad sample as the right pad shows it: the right sensor draws its image in the left's layout
    mirrored (tactile.TactileSensor.render), so u flips and an in-plane angle theta becomes pi - theta."""
    flip_u = np.array([-1.0, 1.0])
    return s | dict(image=np.ascontiguousarray(s["image"][:, ::-1]), plain=np.ascontiguousarray(s["plain"][:, ::-1]),
                    height=np.ascontiguousarray(s["height"][:, ::-1]), markers=s["markers"] * flip_u,
                    centroid=s["centroid"] * flip_u, pose_uv=s["pose_uv"] * flip_u, shear=s["shear"] * flip_u,
                    pose_angle=(math.pi - s["pose_angle"]) % math.pi)


def shard_rng(cfg: ContactConfig, k: int) -> np.random.Generator:
    """Shard k's own stream: its content depends on (seed, k) alone, not on which worker made it or when."""
    return np.random.default_rng([cfg.seed, k])


def make_shard(rig: ContactRig, cfg: ContactConfig, k: int) -> dict[str, np.ndarray]:
    """Shard k's samples, stacked: field -> (n, ...)."""
    rng = shard_rng(cfg, k)
    rows = []
    for _ in range(cfg.shard_size(k)):
        cls = CONTACT_CLASSES[int(rng.integers(len(CONTACT_CLASSES)))]
        rows.append(rig.sample(cls, draw_placement(cls, cfg, rng), bool(rng.random() < cfg.right_fraction)))
    dtypes = dict(image=np.uint8, plain=np.uint8, height=np.float32, label=np.int64, side=np.int64)
    return {f: np.stack([np.asarray(r[f]) for r in rows]).astype(dtypes.get(f, np.float32)) for f in SAMPLE_FIELDS}


# ----------------------------------------------------------------------------- the data set on disk

def shard_path(out: str, k: int) -> str:
    return os.path.join(out, f"shard_{k:04d}.hdf5")


def dataset_header(cfg: ContactConfig, tactile_cfg: tactile.TactileConfig) -> dict:
    """What fixes the data set's content: its manifest refuses to mix shards of another header."""
    return {"contacts": json.loads(json.dumps(dataclasses.asdict(cfg))),
            "tactile": json.loads(json.dumps(dataclasses.asdict(tactile_cfg))),
            "classes": list(CLASS_NAMES), "fields": list(SAMPLE_FIELDS)}


def manifest_path(out: str) -> str:
    return os.path.join(out, "manifest.json")


def read_manifest(out: str, header: dict | None = None) -> dict:
    """The data set's manifest ({header, shards: {k: {file, images, sha256}}}); an empty one for a new folder.
    With `header`, one made with other settings is refused."""
    path = manifest_path(out)
    if not os.path.isfile(path):
        if header is None:
            raise FileNotFoundError(f"{path}: no contact data set there; make it with "
                                    f"`python tactile_pretrain.py data --out {out}`")
        return {"header": header, "shards": {}}
    try:
        with open(path) as f:
            manifest = json.load(f)
        manifest["shards"], manifest["header"]
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise ValueError(f"{path}: not a contact data set manifest ({err}); delete the folder and make it again")
    if header is not None and manifest["header"] != header:
        raise ValueError(f"{path}: made with other settings than asked for (see its 'header'); give another --out "
                         "or the same settings")
    return manifest


_RIG: ContactRig | None = None   # each worker process's rig, built once by `_start_worker`


def _start_worker(tactile_cfg: tactile.TactileConfig) -> None:
    global _RIG
    _RIG = ContactRig(sim_env.panda_rig, tactile_cfg)


def _shard_job(job: tuple[ContactConfig, str, int]) -> tuple[int, dict]:
    """Make and write shard k; -> (k, its manifest row)."""
    cfg, out, k = job
    arrays = make_shard(_RIG, cfg, k)
    path = shard_path(out, k)
    storage.write_arrays(path, arrays, {"shard": k, "seed": cfg.seed})
    return k, {"file": os.path.basename(path), "images": len(arrays["label"]), "sha256": storage.file_sha256(path)}


def generate(out: str, cfg: ContactConfig = ContactConfig(), workers: int = 2, log=print) -> dict:
    """Make (or resume) the contact data set in `out`: every shard not yet in the manifest, `workers` processes.
    Returns the manifest. The manifest is rewritten after each shard, so an interruption loses at most the
    shards under way."""
    tactile_cfg = tactile.TactileConfig(size=cfg.tactile_size)
    manifest = read_manifest(out, dataset_header(cfg, tactile_cfg))
    os.makedirs(out, exist_ok=True)
    todo = [k for k in range(cfg.shards) if str(k) not in manifest["shards"]]
    log(f"contact data set {out}: {cfg.images} images in {cfg.shards} shards, {cfg.shards - len(todo)} done, "
        f"{len(todo)} to make with {workers} worker(s)")
    if not todo:
        return manifest
    t0 = time.perf_counter()
    jobs = [(cfg, out, k) for k in todo]
    pool = mp.get_context("spawn").Pool(workers, _start_worker, (tactile_cfg,)) if workers > 1 else None
    if pool is None:
        _start_worker(tactile_cfg)
    bar = tqdm(total=len(todo), desc="contact shards", unit="shard", dynamic_ncols=True)
    try:
        for k, row in (pool.imap_unordered(_shard_job, jobs) if pool else map(_shard_job, jobs)):
            manifest["shards"][str(k)] = row
            storage.atomic_write_bytes(manifest_path(out), json.dumps(manifest, indent=1, sort_keys=True).encode())
            bar.update(1)
    finally:
        bar.close()
        if pool:
            pool.close()
            pool.join()
        elif _RIG is not None:
            _RIG.close()
    log(f"made {sum(cfg.shard_size(k) for k in todo)} images in {time.perf_counter() - t0:.0f} s")
    return manifest


def load_dataset(out: str, shards: list[int] | None = None) -> dict[str, np.ndarray]:
    """The data set's samples (field -> (n, ...)), every shard checked against the manifest's sha256 first."""
    manifest = read_manifest(out)
    ks = sorted(int(k) for k in manifest["shards"]) if shards is None else shards
    expected = manifest["header"]["contacts"]
    total = math.ceil(expected["images"] / expected["shard"])
    if shards is None and len(ks) < total:
        raise ValueError(f"{manifest_path(out)}: {len(ks)} of {total} shards made; finish it with "
                         f"`python tactile_pretrain.py data --out {out}` (it resumes)")
    parts = []
    for k in ks:
        row = manifest["shards"].get(str(k))
        path = os.path.join(out, row["file"]) if row else shard_path(out, k)
        if row is None or not os.path.isfile(path) or storage.file_sha256(path) != row["sha256"]:
            raise ValueError(f"{path}: missing or corrupted contact shard (sha256 differs from {manifest_path(out)}); "
                             f"delete it, remove shard {k} from the manifest, and rerun `python tactile_pretrain.py "
                             f"data --out {out}` to make it again")
        parts.append(storage.read_arrays(path))
    return {f: np.concatenate([a[f] for a in parts]) for f in manifest["header"]["fields"]}


# ----------------------------------------------------------------------------- pretraining

@dataclass(frozen=True)
class PretrainConfig:
    """UniVTAC's encoder/train.py recipe: Adam lr 1e-3, batch 64, 5 epochs, an 80/20 split, no augmentation;
    its loss weights (marked image 1, marker-free image 1, depth 0.5, markers 0.5, pose 0.5), our pose group
    also holding the class, press depth, centroid and shear."""
    epochs: int = 5
    batch: int = 64
    lr: float = 1e-3
    held_out: float = 0.2          # the last fifth of the shards: never trained on, only measured
    seed: int = 0
    w_image: float = 1.0           # reconstruct the marked image (the input)
    w_plain: float = 1.0           # ... the marker-free image
    w_depth: float = 0.5           # ... the gel's indentation map
    w_markers: float = 0.5         # the 63 markers' current positions (UniVTAC's code reads their rest positions)
    w_pose: float = 0.5            # class, press depth, centroid, in-pad pose, shear
    log_every: int = 100           # steps
    ckpt_every: int = 500          # steps; resume.pt beside the weights file


# the regression targets of the pose head, each with its scale (to ~unit range) and where it is defined
POSE_TARGETS = {                   # name: (columns, scale, defined on)
    "press": (1, 1.2e-3, "all"),
    "centroid": (2, 8e-3, "contact"),
    "pose_uv": (2, 8e-3, "located"),
    "pose_angle": (2, 1.0, "oriented"),    # (cos 2 theta, sin 2 theta): a line's direction is defined mod pi
    "shear": (2, 1.5e-3, "contact"),
}


class ContactModel(nn.Module):
    """act.py's tactile trunk with trainable batch norm, pooled to the 512-D feature the policy's pad token is
    projected from, and the pretraining heads on that feature alone (so the token, not a spatial map, must
    keep where and how the object presses)."""

    def __init__(self, size: tuple[int, int], markers: int):
        super().__init__()
        net = torchvision.models.resnet18(weights=None)                  # BatchNorm2d: trains here
        self.norm = act.ImageNorm()
        self.backbone = nn.Sequential(OrderedDict(list(net.named_children())[:-2]))   # act.resnet18_trunk's keys
        H, W = size
        self.grid = (max(1, H // 8), max(1, W // 8))
        h, w = self.grid
        def up(i: int, o: int) -> list[nn.Module]:
            return [nn.ConvTranspose2d(i, o, 4, stride=2, padding=1), nn.BatchNorm2d(o), nn.ReLU()]
        self.decoder = nn.Sequential(nn.Linear(512, 128 * h * w), nn.Unflatten(1, (128, h, w)),
                                     *up(128, 64), *up(64, 32), *up(32, 16), nn.Conv2d(16, 7, 3, padding=1))
        self.size = size
        self.markers = nn.Sequential(nn.Linear(512, 256), nn.GELU(), nn.Linear(256, 2 * markers))
        n_pose = len(CONTACT_CLASSES) + sum(c for c, _, _ in POSE_TARGETS.values())
        self.pose = nn.Sequential(nn.Linear(512, 256), nn.GELU(), nn.Linear(256, n_pose))

    def features(self, img: Tensor) -> Tensor:            # (B, 3, H, W) in [0, 1] -> (B, 512)
        return self.backbone(self.norm(img)).mean(dim=(-2, -1))

    def forward(self, img: Tensor) -> dict[str, Tensor]:
        f = self.features(img)
        maps = F.interpolate(self.decoder(f), size=self.size, mode="bilinear", align_corners=False)  # (B, 7, H, W)
        out = {"image": torch.sigmoid(maps[:, :3]), "plain": torch.sigmoid(maps[:, 3:6]), "depth": maps[:, 6],
               "markers": self.markers(f).view(len(f), -1, 2)}
        pose = self.pose(f)
        out["logits"], k = pose[:, :len(CONTACT_CLASSES)], len(CONTACT_CLASSES)
        for name, (cols, _, _) in POSE_TARGETS.items():
            out[name], k = pose[:, k:k + cols], k + cols
        return out


def batch_targets(data: dict[str, np.ndarray], idx: np.ndarray, tactile_cfg: tactile.TactileConfig) -> dict:
    """Tensors of one batch: the input, each target scaled to about unit range, and where each is defined."""
    contact_of = np.array([c.contact for c in CONTACT_CLASSES])[data["label"][idx]]
    angle = data["pose_angle"][idx]
    half_pad = np.array(tactile_cfg.pad_size[::-1]) / 2                  # (u, v) half extents
    t = {"input": act.image_tensor(data["image"][idx]), "image": act.image_tensor(data["image"][idx]),
         "plain": act.image_tensor(data["plain"][idx]),
         "depth": torch.from_numpy(data["height"][idx] / tactile_cfg.gel_max).float(),
         "markers": torch.from_numpy(data["markers"][idx] / half_pad).float(),
         "label": torch.from_numpy(data["label"][idx]),
         "pose_angle": torch.from_numpy(np.stack([np.cos(2 * angle), np.sin(2 * angle)], 1)).float().nan_to_num(0.0)}
    for name, (_, scale, _) in POSE_TARGETS.items():
        if name != "pose_angle":
            t[name] = torch.from_numpy(data[name][idx].reshape(len(idx), -1) / scale).float()
    touched = torch.from_numpy(data["height"][idx].reshape(len(idx), -1).max(1) > 0)
    t["defined"] = {"all": torch.ones(len(idx), dtype=torch.bool), "contact": touched,
                    "located": torch.from_numpy(np.isin(contact_of, ("point", "line", "end"))) & touched,
                    "oriented": torch.from_numpy(np.isin(contact_of, ("line", "end"))) & touched}
    return t


def masked_mse(pred: Tensor, target: Tensor, defined: Tensor) -> Tensor:
    """Mean squared error over the samples where the target is defined (0 when none is)."""
    err = (pred - target).pow(2).flatten(1).mean(1)
    return (err * defined).sum() / defined.sum().clamp(min=1)


def losses(out: dict[str, Tensor], t: dict, cfg: PretrainConfig) -> dict[str, Tensor]:
    """UniVTAC's MSE heads plus ours; 'total' is their weighted sum."""
    parts = {"image": F.mse_loss(out["image"], t["image"]), "plain": F.mse_loss(out["plain"], t["plain"]),
             "depth": F.mse_loss(out["depth"], t["depth"]), "markers": F.mse_loss(out["markers"], t["markers"]),
             "class": F.cross_entropy(out["logits"], t["label"])}
    for name, (_, _, where) in POSE_TARGETS.items():
        parts[name] = masked_mse(out[name], t[name], t["defined"][where])
    pose = parts["class"] + sum(parts[n] for n in POSE_TARGETS)
    parts["total"] = (cfg.w_image * parts["image"] + cfg.w_plain * parts["plain"] + cfg.w_depth * parts["depth"]
                      + cfg.w_markers * parts["markers"] + cfg.w_pose * pose)
    return parts


def _angle_deg(pred: np.ndarray, true: np.ndarray) -> np.ndarray:
    """|pred - true| of directions mod 180 deg, from (cos 2t, sin 2t) pairs (n, 2)."""
    d = np.degrees(0.5 * (np.arctan2(pred[:, 1], pred[:, 0]) - np.arctan2(true[:, 1], true[:, 0]))) % 180.0
    return np.minimum(d, 180.0 - d)


def _r2(pred: np.ndarray, true: np.ndarray) -> float:
    """Coefficient of determination over all columns (1 - SSE / SST), nan with fewer than two samples."""
    if len(true) < 2:
        return float("nan")
    sst = ((true - true.mean(0)) ** 2).sum()
    return float(1.0 - ((pred - true) ** 2).sum() / sst) if sst > 0 else float("nan")


@torch.no_grad()
def evaluate(model: ContactModel, data: dict[str, np.ndarray], tactile_cfg: tactile.TactileConfig,
             cfg: PretrainConfig, batch: int = 512) -> dict[str, float]:
    """Held-out figures per target in physical units: class accuracy; press, centroid, in-pad position, shear
    and marker errors in mm with R^2; the line direction's error in degrees; the depth map's error and the
    contact mask's IoU (pressed more than 5 % of the gel's range); the mean loss."""
    model.eval()
    preds: dict[str, list] = {}
    truth: dict[str, list] = {}
    loss = 0.0
    n = len(data["label"])
    for start in range(0, n, batch):
        idx = np.arange(start, min(n, start + batch))
        t = batch_targets(data, idx, tactile_cfg)
        out = model(t["input"])
        loss += float(losses(out, t, cfg)["total"]) * len(idx)
        for name in ("logits", "depth", "markers", *POSE_TARGETS):
            preds.setdefault(name, []).append(out[name].numpy())
        for name in ("label", "depth", "markers", *POSE_TARGETS):
            truth.setdefault(name, []).append(t[name].numpy())
        for name, mask in t["defined"].items():
            truth.setdefault("defined_" + name, []).append(mask.numpy())
    P = {k: np.concatenate(v) for k, v in preds.items()}
    T = {k: np.concatenate(v) for k, v in truth.items()}
    fig = {"loss": loss / n, "class_accuracy": float((P["logits"].argmax(1) == T["label"]).mean())}
    for name, (_, scale, where) in POSE_TARGETS.items():
        m = T["defined_" + where]
        p_, t_ = P[name][m], T[name][m]
        if name == "pose_angle":
            fig["pose_angle_error_deg"] = float(_angle_deg(p_, t_).mean()) if m.any() else float("nan")
            continue
        err = np.linalg.norm((p_ - t_) * scale * 1e3, axis=1)
        fig[f"{name}_error_mm"], fig[f"{name}_r2"] = float(err.mean()) if m.any() else float("nan"), _r2(p_, t_)
    half_pad = np.array(tactile_cfg.pad_size[::-1]) / 2
    fig["markers_error_mm"] = float(np.linalg.norm((P["markers"] - T["markers"]) * half_pad * 1e3, axis=-1).mean())
    fig["depth_error_um"] = float(np.abs(P["depth"] - T["depth"]).mean() * tactile_cfg.gel_max * 1e6)
    pm, tm = P["depth"] > 0.05, T["depth"] > 0.05
    fig["mask_iou"] = float((pm & tm).sum() / max(1, (pm | tm).sum()))
    fig["images"] = n
    return fig


def split_shards(manifest: dict, cfg: PretrainConfig) -> tuple[list[int], list[int]]:
    """(training shards, held-out shards): the last `held_out` share of the shards is held out."""
    ks = sorted(int(k) for k in manifest["shards"])
    held = max(1, round(len(ks) * cfg.held_out))
    if held >= len(ks):
        raise ValueError(f"{len(ks)} shard(s): too few to hold out {cfg.held_out:.0%} and train on the rest; "
                         "make more images (`tactile_pretrain.py data --images N`)")
    return ks[:-held], ks[-held:]


def pretrain(data_dir: str, out: str, cfg: PretrainConfig = PretrainConfig(), resume: bool = False,
             report: str | None = None, log=print) -> dict:
    """Train ContactModel on the data set's training shards; write the trunk's weights to `out` (a torchvision
    resnet18 state_dict without fc, the format of act.tactile_weights) and return the held-out figures of
    each epoch. Resumable from `out`.resume.pt to the bit."""
    manifest = read_manifest(data_dir)
    header = manifest["header"]
    tactile_cfg = tactile.TactileConfig(**header["tactile"])
    train_k, held_k = split_shards(manifest, cfg)
    train_set, held_set = load_dataset(data_dir, train_k), load_dataset(data_dir, held_k)
    n = len(train_set["label"])
    per_epoch = math.ceil(n / cfg.batch)
    total = cfg.epochs * per_epoch
    torch.manual_seed(cfg.seed)
    model = ContactModel(tactile_cfg.size, train_set["markers"].shape[1])
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    resume_path, log_path = out + ".resume.pt", out + ".log.jsonl"
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)    # runs/tactile/ on a fresh clone
    start, history = 0, []
    if resume and os.path.isfile(resume_path):
        state = torch.load(resume_path, map_location="cpu", weights_only=False)
        if state["config"] != dataclasses.asdict(cfg) or state["data"] != manifest["shards"]:
            raise ValueError(f"{resume_path}: made with other settings or another data set; delete it or "
                             "drop --resume")
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        start, history = state["step"], state["history"]
        storage.trim_log(log_path, start)      # rows logged after that checkpoint are logged again
    elif os.path.exists(log_path):
        os.remove(log_path)
    log(f"pretraining on {n} contact images ({len(train_k)} shards; {len(held_set['label'])} held out), "
        f"{cfg.epochs} epochs x {per_epoch} steps of {cfg.batch}, from step {start}, "
        f"{torch.get_num_threads()} torch threads")
    t0 = time.perf_counter()
    for step in range(start, total):
        epoch, i = divmod(step, per_epoch)
        idx = np.sort(np.random.default_rng([cfg.seed, epoch]).permutation(n)[i * cfg.batch:(i + 1) * cfg.batch])
        model.train()
        t = batch_targets(train_set, idx, tactile_cfg)
        parts = losses(model(t["input"]), t, cfg)
        optimizer.zero_grad(set_to_none=True)
        parts["total"].backward()
        optimizer.step()
        done = step + 1
        if done % cfg.log_every == 0 or done == total:
            row = {"step": done, **{k: round(v.item(), 6) for k, v in parts.items()},
                   "sec_per_step": round((time.perf_counter() - t0) / (done - start), 4)}
            storage.append_jsonl(log_path, row)
            log(f"step {done}/{total} loss {row['total']:.4f} ({row['sec_per_step']:.3f} s/step)")
        if done % per_epoch == 0:
            fig = {"epoch": done // per_epoch, "step": done, **evaluate(model, held_set, tactile_cfg, cfg)}
            history.append(fig)
            log("held out: " + ", ".join(f"{k} {v:.4g}" for k, v in fig.items() if isinstance(v, float)))
        if done % cfg.ckpt_every == 0 or done % per_epoch == 0 or done == total:
            state = {"model": model.state_dict(), "optimizer": optimizer.state_dict(), "step": done,
                     "history": history, "config": dataclasses.asdict(cfg), "data": manifest["shards"]}
            storage.save_checkpoint(state, resume_path)
    storage.save_checkpoint(model.backbone.state_dict(), out)
    result = {"weights": out, "sha256": storage.file_sha256(out), "config": dataclasses.asdict(cfg),
              "data": {"folder": data_dir, "header": header, "train_shards": len(train_k),
                       "held_out_shards": len(held_k), "train_images": n,
                       "held_out_images": len(held_set["label"])},
              "epochs": history}
    if report:
        storage.atomic_write_bytes(report, json.dumps(result, indent=1).encode())
    log(f"wrote {out} (sha256 {result['sha256'][:16]})")
    return result


def write_gallery(data_dir: str, path: str, per_class: int = 8, scale: int = 3) -> None:
    """A PNG of the data set: a row per class (CONTACT_CLASSES order), its first `per_class` images of shard 0
    (nearest-upscaled)."""
    data = load_dataset(data_dir, [0])
    rows = []
    for k in range(len(CONTACT_CLASSES)):
        picks = np.flatnonzero(data["label"] == k)[:per_class]
        tiles = [np.kron(data["image"][i], np.ones((scale, scale, 1), np.uint8)) for i in picks]
        tiles += [np.full_like(tiles[0], 255)] * (per_class - len(tiles))
        rows.append(np.concatenate(tiles, axis=1))
    image = Image.fromarray(np.concatenate(rows, axis=0))
    storage.atomic_write(path, lambda tmp: image.save(tmp, format="PNG", optimize=True))


# ----------------------------------------------------------------------------- command line

def parse_args(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    sub = ap.add_subparsers(dest="command", required=True)
    d = sub.add_parser("data", help="make (or resume) the contact data set")
    d.add_argument("--out", default="data/contacts")
    d.add_argument("--images", type=int, default=ContactConfig.images)
    d.add_argument("--shard", type=int, default=ContactConfig.shard, help="images per shard file")
    d.add_argument("--seed", type=int, default=ContactConfig.seed)
    d.add_argument("--tactile-size", type=int, nargs=2, default=ContactConfig.tactile_size, metavar=("H", "W"))
    d.add_argument("--workers", type=int, default=max(1, min(2, os.cpu_count() or 1)))
    t = sub.add_parser("train", help="pretrain the ResNet-18 on the data set; write its weights")
    t.add_argument("--data", default="data/contacts")
    t.add_argument("--out", default="runs/tactile/contacts.pth", help="the weights file (act.tactile_weights)")
    t.add_argument("--epochs", type=int, default=PretrainConfig.epochs)
    t.add_argument("--seed", type=int, default=PretrainConfig.seed)
    t.add_argument("--resume", action="store_true", help="continue from OUT.resume.pt")
    t.add_argument("--report", default=None, help="also write the held-out figures (JSON) here")
    g = sub.add_parser("gallery", help="a PNG of the data set: a row of images per class")
    g.add_argument("--data", default="data/contacts")
    g.add_argument("--out", default="contacts.png")
    return ap.parse_args(argv)


def main(argv=None) -> int:
    """The command; a bad flag or file is one line on stderr naming it and what to do, exit status 2."""
    args = parse_args(argv)
    try:
        if args.command == "data":
            if args.workers < 1 or args.seed < 0:
                raise ValueError(f"--workers {args.workers} must be >= 1 and --seed {args.seed} >= 0")
            generate(args.out, ContactConfig(images=args.images, shard=args.shard, seed=args.seed,
                                             tactile_size=tuple(args.tactile_size)), args.workers)
        elif args.command == "gallery":
            write_gallery(args.data, args.out)
            print(f"wrote {args.out}: rows {', '.join(CLASS_NAMES)}")
        else:
            if args.epochs < 1 or args.seed < 0:
                raise ValueError(f"--epochs {args.epochs} must be >= 1 and --seed {args.seed} >= 0")
            pretrain(args.data, args.out, PretrainConfig(epochs=args.epochs, seed=args.seed), args.resume,
                     args.report)
    except (ValueError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
