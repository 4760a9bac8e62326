"""GelSight-style tactile images synthesised from pybullet depth.

The paper's policies read a left and a right tactile RGB image per frame
(UniVTAC: GelSight Mini, an in-sensor depth camera whose height map Taxim
renders to RGB, with a 9x7 marker grid). pybullet has no gel, so each finger
pad gets a virtual one:

  depth camera inside the finger, behind the pad, looking out through it
  (back faces are culled, so the finger itself is invisible)
  -> penetration of OTHER bodies past the pad surface (segmentation mask)
  -> gel indentation (calibrated gain, saturating)                 `gel_response`
  -> elastomer smoothing at several scales (Taxim)                 `synthesize`
  -> normals -> three coloured lights over a non-uniform background
  -> 9x7 markers moved by shear (object motion since contact onset) and
     spread outward by pressure.

The sensor only reads the simulation (link and body poses, one camera image),
so a demo replays bitwise identically whether or not it is rendered.

`python -m tools.tactile_images --bench | --calibrate | --gallery out.png`
prints the speed, the depth-vs-physics agreement table, or writes the labelled
gallery; the calibration and the gallery take the robot rig from their caller,
since this module never imports sim_env (which imports it).
"""
from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Callable

import numpy as np
import pybullet as p
from PIL import Image, ImageDraw

import storage


@dataclass(frozen=True)
class TactileConfig:
    size: tuple[int, int] = (32, 32)              # (H, W); GelSight Mini/UniVTAC is 240x320, 32x32 keeps CPU rollouts fast
    pad_size: tuple[float, float] = (0.016, 0.016)  # (along the finger, across) sensing window on the pad, m
    cam_distance: float = 0.015     # camera this far behind the gel surface: inside the Panda finger (17 mm thick there)
    depth_range: float = 0.006      # near plane this far behind the surface; deeper penetration would be clipped away
    gel_gain: float = 2.0           # gel indentation per metre of pybullet penetration (calibrated, see --calibrate)
    gel_max: float = 0.0015         # indentation at which the gel saturates (tanh): the expert grip stays below it
    blur_sigmas: tuple[float, ...] = (0.0003, 0.0008, 0.002) # elastomer smoothing scales, m (Taxim's multi-scale blur)
    blur_weights: tuple[float, ...] = (0.45, 0.4, 0.15)     # sum to 1: shape kept, sharp edges softened, a skirt around
    relief: float = 2.5             # slope gain before normals: the gel's sub-mm relief shown with GelSight-like contrast
    light_azimuths: tuple[float, float, float] = (90.0, 210.0, 330.0)  # deg in the image plane (0 = +col, 90 = up)
    light_elevation: float = 35.0   # deg above the gel plane
    light_colors: tuple[tuple[float, float, float], ...] = ((210.0, 30.0, 30.0), (30.0, 200.0, 40.0), (30.0, 50.0, 220.0))
    press_tint: float = 45.0        # brightening at gel_max: the pressed gel moves towards the LEDs
    background_seed: int = 0        # the non-uniform background (LED falloff + smooth texture) is drawn from it
    marker_grid: tuple[int, int] = (7, 9)   # (rows, cols) = 63 markers as on the GelSight Mini
    marker_radius: float = 0.00035  # m
    marker_darkness: float = 0.75   # fraction of light a marker absorbs
    shear_max: float = 0.0015       # gel stick limit: beyond this in-plane travel the gel slips, markers stop
    spread: float = 0.008           # outward marker push per unit slope of the smoothed indentation, m

    def __post_init__(self):
        # JSON round trips (HDF5 sim_config attrs) give lists; tuples keep the config hashable for the table cache
        for name in ("size", "pad_size", "blur_sigmas", "blur_weights", "light_azimuths", "marker_grid"):
            object.__setattr__(self, name, tuple(getattr(self, name)))
        object.__setattr__(self, "light_colors", tuple(tuple(c) for c in self.light_colors))
        if len(self.size) != 2 or min(self.size) < 4:
            raise ValueError(f"TactileConfig.size {self.size} must be (H, W) with both >= 4 pixels")
        if not 0 < self.depth_range < self.cam_distance:
            raise ValueError(f"TactileConfig.depth_range {self.depth_range} must be in (0, cam_distance={self.cam_distance})")


# ----------------------------------------------------------------------------------------------------------------
# Pure numpy synthesis: height map (+ in-plane slide) -> RGB with markers
# ----------------------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class _Tables:
    blur_rows: tuple[np.ndarray, ...]   # (H, H) per scale, Gaussian blur along rows (v)
    blur_cols: tuple[np.ndarray, ...]   # (W, W) per scale, transposed, along columns (u)
    d_rows: np.ndarray                  # (H, H) central difference along v, 1/m
    d_cols: np.ndarray                  # (W, W) central difference along u (transposed), 1/m
    background: np.ndarray              # (H, W, 3) float32
    lights: np.ndarray                  # (3, 3) rows = unit light directions (u, v, towards camera)
    colors: np.ndarray                  # (3, 3) rows = light RGB
    markers_uv: np.ndarray              # (M, 2) rest positions, m, pad coordinates (u right, v down)
    markers_ij: np.ndarray              # (M, 2) int rest pixel (row, col)
    grid_u: np.ndarray                  # (W,) pixel centre u, m
    grid_v: np.ndarray                  # (H,) pixel centre v, m


def _gauss_matrix(n: int, sigma_px: float) -> np.ndarray:
    """(n, n) Gaussian blur with renormalised rows, so the image border does not darken."""
    x = np.arange(n)
    g = np.exp(-0.5 * ((x[:, None] - x[None, :]) / max(sigma_px, 1e-6)) ** 2)
    return g / g.sum(axis=1, keepdims=True)


def _diff_matrix(n: int, pitch: float) -> np.ndarray:
    """(n, n) central difference (one-sided at the borders), in 1/m."""
    d = np.zeros((n, n))
    for i in range(n):
        lo, hi = max(i - 1, 0), min(i + 1, n - 1)
        d[i, hi] += 1.0 / ((hi - lo) * pitch)
        d[i, lo] -= 1.0 / ((hi - lo) * pitch)
    return d


def _background(cfg: TactileConfig, colors: np.ndarray, lights: np.ndarray) -> np.ndarray:
    """GelSight-like non-uniform background: each LED brightens its own side, plus a faint smooth texture."""
    H, W = cfg.size
    v, u = np.meshgrid(np.linspace(-1, 1, H), np.linspace(-1, 1, W), indexing="ij")
    bg = np.full((H, W, 3), 95.0)
    for l, c in zip(lights, colors):
        side = 0.5 * (1.0 + 0.8 * (u * l[0] + v * l[1]) / np.hypot(l[0], l[1]))   # 0.1 .. 0.9 towards the LED
        bg += 0.35 * c * side[..., None]
    bg *= (1.0 - 0.18 * (u ** 2 + v ** 2))[..., None]                            # vignetting
    rng = np.random.default_rng(cfg.background_seed)
    noise = rng.normal(size=(H, W, 3))
    noise = np.einsum("ij,jkc->ikc", _gauss_matrix(H, H / 10), noise)
    noise = np.einsum("kl,ilc->ikc", _gauss_matrix(W, W / 10), noise)
    return (bg + 6.0 * noise / max(noise.std(), 1e-9)).astype(np.float32)


@functools.lru_cache(maxsize=8)
def _tables(cfg: TactileConfig) -> _Tables:
    H, W = cfg.size
    pv, pu = cfg.pad_size[0] / H, cfg.pad_size[1] / W                        # pixel pitch, m
    if len(cfg.blur_sigmas) != len(cfg.blur_weights) or abs(sum(cfg.blur_weights) - 1.0) > 1e-6:
        raise ValueError(f"TactileConfig.blur_weights {cfg.blur_weights} must match blur_sigmas and sum to 1")
    el = np.radians(cfg.light_elevation)
    az = np.radians(np.asarray(cfg.light_azimuths))
    # image 'up' is -v, so azimuth 90 deg points to row 0
    lights = np.stack([np.cos(el) * np.cos(az), -np.cos(el) * np.sin(az), np.full(3, np.sin(el))], axis=1)
    colors = np.asarray(cfg.light_colors, dtype=np.float64)
    rows, cols = cfg.marker_grid
    mu = (np.arange(cols) + 0.5) / cols * cfg.pad_size[1] - cfg.pad_size[1] / 2
    mv = (np.arange(rows) + 0.5) / rows * cfg.pad_size[0] - cfg.pad_size[0] / 2
    markers_uv = np.stack(np.meshgrid(mu, mv), axis=-1).reshape(-1, 2)        # (M, 2)
    grid_u = (np.arange(W) + 0.5) * pu - cfg.pad_size[1] / 2
    grid_v = (np.arange(H) + 0.5) * pv - cfg.pad_size[0] / 2
    markers_ij = np.stack([np.clip(np.round((markers_uv[:, 1] + cfg.pad_size[0] / 2) / pv - 0.5), 0, H - 1),
                           np.clip(np.round((markers_uv[:, 0] + cfg.pad_size[1] / 2) / pu - 0.5), 0, W - 1)],
                          axis=1).astype(np.int64)
    return _Tables(
        blur_rows=tuple(_gauss_matrix(H, s / pv) for s in cfg.blur_sigmas),
        blur_cols=tuple(_gauss_matrix(W, s / pu).T for s in cfg.blur_sigmas),
        d_rows=_diff_matrix(H, pv), d_cols=_diff_matrix(W, pu).T,
        background=_background(cfg, colors, lights), lights=lights, colors=colors,
        markers_uv=markers_uv, markers_ij=markers_ij, grid_u=grid_u, grid_v=grid_v)


def gel_response(penetration: np.ndarray, cfg: TactileConfig) -> np.ndarray:
    """pybullet penetration (m) -> gel indentation (m).

    pybullet's finger contact is stiff (its penetration at the expert's grip: `--calibrate`, reports/tasks/), a
    gel is softer, so the indentation is `gel_gain` times larger, and it saturates at `gel_max` as a thin gel
    bottoms out.
    """
    return cfg.gel_max * np.tanh(cfg.gel_gain * penetration / cfg.gel_max)


def marker_positions(height: np.ndarray, slide: np.ndarray, cfg: TactileConfig) -> np.ndarray:
    """(M, 2) marker positions (u, v) in m on the pad.

    height: (H, W) gel indentation, m. slide: (2, 3) in-plane rigid motion [R | t] of the touched object
    relative to the pad since contact onset. Markers under contact travel with the object (capped at the
    gel's stick limit); the weight decays outside the contact like Taxim's superposed shear fields. Pressure
    pushes markers down the slope of the smoothed indentation, i.e. outward from the imprint.
    """
    t = _tables(cfg)
    m = t.markers_uv                                                          # (M, 2)
    broad = t.blur_rows[-1] @ height @ t.blur_cols[-1]                        # (H, W) widest elastomer scale
    gv, gu = t.d_rows @ broad, broad @ t.d_cols                               # (H, W) slopes, m/m
    i, j = t.markers_ij[:, 0], t.markers_ij[:, 1]
    spread = -cfg.spread * np.stack([gu[i, j], gv[i, j]], axis=1)             # (M, 2)
    travel = m @ slide[:, :2].T + slide[:, 2] - m                             # (M, 2) object motion at each marker
    norm = np.linalg.norm(travel, axis=1, keepdims=True)
    travel = travel * np.minimum(1.0, cfg.shear_max / np.maximum(norm, 1e-12))
    contact = t.blur_rows[-1] @ (height > 0).astype(np.float64) @ t.blur_cols[-1]
    peak = contact.max()
    weight = contact[i, j] / peak if peak > 0 else np.zeros(len(m))           # (M,) 1 at the contact's heart
    return m + spread + weight[:, None] * travel


def synthesize(height: np.ndarray, slide: np.ndarray | None = None, cfg: TactileConfig = TactileConfig()) -> np.ndarray:
    """Gel indentation (H, W) in m -> uint8 (H, W, 3) GelSight-style image with markers.

    height is the output of `gel_response` (0 = untouched gel); slide is the (2, 3) in-plane motion of the
    touched object since contact onset (None = identity: no shear).
    """
    H, W = cfg.size
    if height.shape != (H, W):
        raise ValueError(f"height map has shape {height.shape}, TactileConfig.size is {cfg.size}")
    slide = np.eye(2, 3) if slide is None else np.asarray(slide, dtype=np.float64)
    t = _tables(cfg)
    smooth = sum(w * (br @ height @ bc) for w, br, bc in zip(cfg.blur_weights, t.blur_rows, t.blur_cols))  # (H, W)
    gv, gu = t.d_rows @ smooth, smooth @ t.d_cols                             # (H, W) slopes along v and u
    normal = np.stack([-cfg.relief * gu, -cfg.relief * gv, np.ones_like(gu)], axis=-1)
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)                  # (H, W, 3), towards the camera
    shade = normal @ t.lights.T - t.lights[:, 2]                              # (H, W, 3): 0 on flat gel
    rgb = t.background + shade @ t.colors + cfg.press_tint * (smooth / cfg.gel_max)[..., None]
    rgb *= 1.0 - cfg.marker_darkness * _marker_mask(marker_positions(height, slide, cfg), cfg)[..., None]
    return np.clip(rgb, 0, 255).astype(np.uint8)


@functools.lru_cache(maxsize=None)
def no_contact_image(cfg: TactileConfig, side: str) -> np.ndarray:
    """uint8 (H, W, 3), read-only: the `side` sensor's gel with nothing pressed, the image
    `TactileSensor.render` gives when no other body reaches the gel. Fixed per sensor and configuration (no
    state, no episode), so it is synthesised once: what a touch-blind evaluation shows the policy in place of
    every tactile image, at every call."""
    if side not in ("left", "right"):
        raise ValueError(f"no_contact_image: side must be 'left' or 'right', got {side!r}")
    image = synthesize(np.zeros(cfg.size), None, cfg)
    image = image if side == "left" else np.ascontiguousarray(image[:, ::-1])
    image.flags.writeable = False
    return image


def _marker_mask(markers_uv: np.ndarray, cfg: TactileConfig) -> np.ndarray:
    """(H, W) coverage in [0, 1] of anti-aliased dots at markers_uv (M, 2), stamped in small patches (fast)."""
    t = _tables(cfg)
    H, W = cfg.size
    pv, pu = cfg.pad_size[0] / H, cfg.pad_size[1] / W
    r = cfg.marker_radius / pu                                                # radius in pixels
    ci = (markers_uv[:, 1] - t.grid_v[0]) / pv                                # (M,) fractional row
    cj = (markers_uv[:, 0] - t.grid_u[0]) / pu                                # (M,) fractional col
    k = np.arange(-int(np.ceil(r + 0.5)), int(np.ceil(r + 0.5)) + 2)          # (P,) patch offsets
    ii = np.floor(ci)[:, None, None] + k[None, :, None]                       # (M, P, 1)
    jj = np.floor(cj)[:, None, None] + k[None, None, :]                       # (M, 1, P)
    cover = np.clip(r + 0.5 - np.sqrt((ii - ci[:, None, None]) ** 2 + (jj - cj[:, None, None]) ** 2), 0.0, 1.0)
    inside = (ii >= 0) & (ii < H) & (jj >= 0) & (jj < W)                      # (M, P, P)
    flat = (np.clip(ii, 0, H - 1) * W + np.clip(jj, 0, W - 1)).astype(np.int64)
    mask = np.zeros(H * W)
    np.maximum.at(mask, np.broadcast_to(flat, cover.shape)[inside], cover[inside])
    return mask.reshape(H, W)


# ----------------------------------------------------------------------------------------------------------------
# The sensor: a depth camera behind a finger pad
# ----------------------------------------------------------------------------------------------------------------

PANDA_FINGER_LINKS = {"left": 9, "right": 10}   # panda_leftfinger, panda_rightfinger
PANDA_PAD_FACE = 1.0e-4    # finger.obj's flat inner face lies 0.02-0.13 mm outside the link's y = 0 plane
PANDA_PAD_HEIGHT = 0.045   # window centre along the finger (z, link frame); the flat face spans z = 36-54 mm


@dataclass(frozen=True)
class PadGeometry:
    """The gel surface in the finger's URDF link frame: a point on it, its outward normal, the fingertip direction."""
    center: tuple[float, float, float]
    normal: tuple[float, float, float]
    up: tuple[float, float, float]


def panda_pad(client_id: int, body_id: int, link_index: int, side: str) -> PadGeometry:
    """The Panda's pad: the flat inner face of finger.obj (left: normal -y; the right mesh is turned 180 deg about z).

    Physics collides with the convex hull inflated by the collision margin (1 mm on the Panda fingers), so the
    gel surface, where contacts happen, sits one margin outside the mesh face.
    """
    margin = p.getDynamicsInfo(body_id, link_index, physicsClientId=client_id)[11]
    sign = -1.0 if side == "left" else 1.0
    return PadGeometry(center=(0.0, sign * (PANDA_PAD_FACE + margin), PANDA_PAD_HEIGHT),
                       normal=(0.0, sign, 0.0), up=(0.0, 0.0, 1.0))


class TactileSensor:
    """One GelSight-style sensor on a finger link.

    Image axes, seen from inside the sensor: row 0 towards the fingertip, columns along normal x up.
    The right sensor draws its lights, background and markers mirrored, so a symmetric grasp gives
    right == left[:, ::-1] (the two GelSights face each other).
    """

    def __init__(self, client_id: int, body_id: int, link_index: int, side: str,
                 cfg: TactileConfig = TactileConfig(), pad: PadGeometry | None = None):
        if side not in ("left", "right"):
            raise ValueError(f"TactileSensor side must be 'left' or 'right', got {side!r}")
        self.client, self.body, self.link, self.side, self.cfg = client_id, body_id, link_index, side, cfg
        self.pad = pad or panda_pad(client_id, body_id, link_index, side)
        H, W = cfg.size
        D = cfg.cam_distance
        self.near, self.far = D - cfg.depth_range, D + 0.0005    # the gel slab, plus a sliver in front of it
        # Frustum through the pad window at distance D. TinyRenderer samples pixel (i, j) at (i + 1, j) pixel
        # units from the top-left corner, so the window is shifted half a pixel to centre samples on pixels.
        k = self.near / D
        hv, hu = cfg.pad_size[0] / 2 * k, cfg.pad_size[1] / 2 * k
        sv, su = cfg.pad_size[0] / H / 2 * k, cfg.pad_size[1] / W / 2 * k
        self._proj = p.computeProjectionMatrix(-hu + su, hu + su, -hv + sv, hv + sv, self.near, self.far)
        n, up = np.asarray(self.pad.normal, float), np.asarray(self.pad.up, float)
        self._pad_axes = np.stack([np.cross(n, up), -up, n], axis=1)   # (3, 3) pad axes (u, v, n) in the link frame
        self._onset: tuple[int, np.ndarray] | None = None          # (touched key, pad->object pose at onset)

    def reset(self) -> None:
        """Forget the contact onset (call on every env reset)."""
        self._onset = None

    def pad_frame(self) -> tuple[np.ndarray, np.ndarray]:
        """World pose of the pad: centre (3,) and rotation (3, 3) with columns (u = image right, v = image down, n)."""
        pos, orn = p.getLinkState(self.body, self.link, physicsClientId=self.client)[4:6]   # URDF link frame
        R_link = np.array(p.getMatrixFromQuaternion(orn)).reshape(3, 3)
        return np.asarray(pos) + R_link @ np.asarray(self.pad.center), R_link @ self._pad_axes

    def penetration(self, frame: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(H, W) depth of other bodies past the gel surface, m, and (H, W) segmentation keys (-1 = none)."""
        H, W = self.cfg.size
        center, R = frame or self.pad_frame()
        D = self.cfg.cam_distance
        view = p.computeViewMatrix((center - R[:, 2] * D).tolist(), center.tolist(), (-R[:, 1]).tolist())
        _, _, _, depth, seg = p.getCameraImage(W, H, view, self._proj, renderer=p.ER_TINY_RENDERER,
                                               flags=p.ER_SEGMENTATION_MASK_OBJECT_AND_LINKINDEX,
                                               physicsClientId=self.client)
        depth, seg = np.asarray(depth, dtype=np.float64).reshape(H, W), np.asarray(seg).reshape(H, W)
        z = self.far * self.near / (self.far - (self.far - self.near) * depth)   # perspective depth buffer -> metric depth
        other = (seg >= 0) & ((seg & 0xFFFFFF) != self.body) & (depth < 1.0)      # only other bodies count
        pen = np.where(other, np.clip(D - z, 0.0, self.cfg.depth_range), 0.0)
        return pen, np.where(pen > 0, seg, -1)

    def _pose_in_pad(self, key: int, center: np.ndarray, R: np.ndarray) -> np.ndarray:
        """(4, 4) pose of the body/link behind segmentation key in the pad frame."""
        uid, link = key & 0xFFFFFF, (key >> 24) - 1
        if link < 0:
            pos, orn = p.getBasePositionAndOrientation(uid, physicsClientId=self.client)
        else:
            pos, orn = p.getLinkState(uid, link, physicsClientId=self.client)[4:6]
        T = np.eye(4)
        T[:3, :3] = R.T @ np.array(p.getMatrixFromQuaternion(orn)).reshape(3, 3)
        T[:3, 3] = R.T @ (np.asarray(pos) - center)
        return T

    def sense(self) -> tuple[np.ndarray, np.ndarray]:
        """(H, W) gel indentation in m and the (2, 3) in-plane slide of the touched object since contact onset.

        The touched object is the body (or link) with the most penetration; its pose in the pad frame is
        stored at onset and compared each frame, so markers follow object-vs-pad motion only.
        """
        center, R = self.pad_frame()
        pen, seg = self.penetration((center, R))
        if not (pen > 0).any():
            self._onset = None
            return gel_response(pen, self.cfg), np.eye(2, 3)
        keys, inverse = np.unique(seg[pen > 0], return_inverse=True)
        key = int(keys[np.argmax(np.bincount(inverse, weights=pen[pen > 0]))])
        T = self._pose_in_pad(key, center, R)
        if self._onset is None or self._onset[0] != key:
            self._onset = (key, T)
        rel = T @ np.linalg.inv(self._onset[1])                     # object motion in the pad frame since onset
        return gel_response(pen, self.cfg), np.concatenate([rel[:2, :2], rel[:2, 3:]], axis=1)

    def render(self) -> np.ndarray:
        """uint8 (H, W, 3) tactile image."""
        height, slide = self.sense()
        if self.side == "left":
            return synthesize(height, slide, self.cfg)
        S = np.diag([-1.0, 1.0])                                    # mirror u: draw in the left sensor's layout
        mirrored = np.concatenate([S @ slide[:, :2] @ S, S @ slide[:, 2:]], axis=1)
        return np.ascontiguousarray(synthesize(np.ascontiguousarray(height[:, ::-1]), mirrored, self.cfg)[:, ::-1])


def attach_panda(client_id: int, panda_id: int, cfg: TactileConfig = TactileConfig()) -> tuple[TactileSensor, TactileSensor]:
    """Left and right sensors on the pybullet_data Panda (stock or low-poly: same link frames and collision meshes)."""
    return tuple(TactileSensor(client_id, panda_id, PANDA_FINGER_LINKS[s], s, cfg) for s in ("left", "right"))


# ----------------------------------------------------------------------------------------------------------------
# Probes and a Panda rig: real pybullet contacts for the calibration, the gallery, the benchmark and the tests
# ----------------------------------------------------------------------------------------------------------------

PROBE_SHAPES = ("sphere", "box", "cylinder")


def _icosphere(radius: float, subdivisions: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """(V, 3) vertices and (F, 3) outward-wound triangles of a subdivided icosahedron."""
    g = (1 + 5 ** 0.5) / 2
    verts = [(-1, g, 0), (1, g, 0), (-1, -g, 0), (1, -g, 0), (0, -1, g), (0, 1, g), (0, -1, -g), (0, 1, -g),
             (g, 0, -1), (g, 0, 1), (-g, 0, -1), (-g, 0, 1)]
    faces = [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9), (5, 11, 4), (11, 10, 2),
             (10, 7, 6), (7, 1, 8), (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8), (3, 8, 9), (4, 9, 5), (2, 4, 11),
             (6, 2, 10), (8, 6, 7), (9, 8, 1)]
    verts = [np.array(v, float) / np.linalg.norm(v) for v in verts]
    for _ in range(subdivisions):
        cache: dict[tuple[int, int], int] = {}

        def mid(a: int, b: int) -> int:
            key = (min(a, b), max(a, b))
            if key not in cache:
                m = verts[a] + verts[b]
                verts.append(m / np.linalg.norm(m))
                cache[key] = len(verts) - 1
            return cache[key]
        faces = [f for a, b, c in faces for f in ((a, mid(a, b), mid(c, a)), (b, mid(b, c), mid(a, b)),
                                                   (c, mid(c, a), mid(b, c)), (mid(a, b), mid(b, c), mid(c, a)))]
    return np.array(verts) * radius, np.array(faces)


def _cylinder_mesh(radius: float, length: float, segments: int = 96) -> tuple[np.ndarray, np.ndarray]:
    """(V, 3) vertices and (F, 3) outward-wound triangles of a capped cylinder along z."""
    a = 2 * np.pi * np.arange(segments) / segments
    ring = np.stack([radius * np.cos(a), radius * np.sin(a)], axis=1)
    verts = np.concatenate([np.c_[ring, np.full(segments, -length / 2)], np.c_[ring, np.full(segments, length / 2)],
                            [[0, 0, -length / 2], [0, 0, length / 2]]])
    k, k1 = np.arange(segments), (np.arange(segments) + 1) % segments
    lo, hi = 2 * segments, 2 * segments + 1
    faces = np.concatenate([np.stack([k, k1, k1 + segments], 1), np.stack([k, k1 + segments, k + segments], 1),
                            np.stack([np.full(segments, lo), k1, k], 1),
                            np.stack([np.full(segments, hi), k + segments, k1 + segments], 1)])
    return verts, faces


def smooth_visual(client_id: int, shape: str, size: float, length: float = 0.04,
                  rgba=(0.8, 0.8, 0.8, 1.0)) -> int:
    """Visual shape of a sphere (radius), cube (half extent) or cylinder (radius, length along z) for the gel.

    pybullet's own sphere and cylinder visuals are coarse polyhedra (~10-16 sides), whose facets would
    print into the gel as flat patches with creases; this one is finely tessellated. Scenes whose round
    objects are touched should use it as the body's visual (physics keeps the exact primitive).
    """
    if shape == "box":
        return p.createVisualShape(p.GEOM_BOX, halfExtents=[size] * 3, rgbaColor=rgba, physicsClientId=client_id)
    if shape not in PROBE_SHAPES:
        raise ValueError(f"probe shape {shape!r} unknown; use one of {PROBE_SHAPES}")
    verts, faces = _icosphere(size, subdivisions=4) if shape == "sphere" else _cylinder_mesh(size, length)
    return p.createVisualShape(p.GEOM_MESH, vertices=verts.tolist(), indices=faces.reshape(-1).tolist(),
                               rgbaColor=rgba, physicsClientId=client_id)


def make_probe(client_id: int, shape: str, size: float, length: float = 0.04, mass: float = 0.0) -> int:
    """A body with an exact collision primitive (see smooth_visual for sizes) and a smooth visual."""
    if shape == "box":
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=[size] * 3, physicsClientId=client_id)
    elif shape == "sphere":
        col = p.createCollisionShape(p.GEOM_SPHERE, radius=size, physicsClientId=client_id)
    elif shape == "cylinder":
        col = p.createCollisionShape(p.GEOM_CYLINDER, radius=size, height=length, physicsClientId=client_id)
    else:
        raise ValueError(f"probe shape {shape!r} unknown; use one of {PROBE_SHAPES}")
    return p.createMultiBody(mass, col, smooth_visual(client_id, shape, size, length), physicsClientId=client_id)


def _quat_from_matrix(R: np.ndarray) -> list[float]:
    """(3, 3) rotation -> pybullet quaternion (x, y, z, w)."""
    w = np.sqrt(max(1e-12, 1 + R[0, 0] + R[1, 1] + R[2, 2])) / 2
    x = np.copysign(np.sqrt(max(0.0, 1 + R[0, 0] - R[1, 1] - R[2, 2])) / 2, R[2, 1] - R[1, 2])
    y = np.copysign(np.sqrt(max(0.0, 1 - R[0, 0] + R[1, 1] - R[2, 2])) / 2, R[0, 2] - R[2, 0])
    z = np.copysign(np.sqrt(max(0.0, 1 - R[0, 0] - R[1, 1] + R[2, 2])) / 2, R[1, 0] - R[0, 1])
    q = np.array([x, y, z, w])
    return (q / np.linalg.norm(q)).tolist()


def place_on_pad(sensor: TactileSensor, body: int, uvn: tuple[float, float, float],
                 rot: np.ndarray = np.eye(3)) -> None:
    """Put body at pad coordinates (u, v, n) m (n > 0 is outside the gel) with orientation rot in the pad frame."""
    center, R = sensor.pad_frame()
    p.resetBasePositionAndOrientation(body, (center + R @ np.asarray(uvn)).tolist(), _quat_from_matrix(R @ rot),
                                      physicsClientId=sensor.client)


def contact_depth(client_id: int, body: int, robot: int, link: int) -> float:
    """Deepest pybullet penetration (m, >= 0) of body into robot's link, after a collision pass (no stepping)."""
    p.performCollisionDetection(physicsClientId=client_id)
    dists = [c[8] for c in p.getContactPoints(body, robot, -1, link, physicsClientId=client_id)]
    return max(0.0, -min(dists)) if dists else 0.0


RIG_ARM_POSE = (0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785)   # hand pointing down over the table, fingers along world y

# The gallery, calibration and benchmark need a robot; the robot lives with the simulator (sim_env.panda_rig), so
# they take its loader from the caller: rig(client, opening) -> the Panda in RIG_ARM_POSE, fingers `opening` apart.
Rig = Callable[[int, float], int]


def grip(client_id: int, robot: int, force: float, steps: int = 480) -> None:
    """Close both fingers with `force` N each (the expert's finger motors give up to 20 N) and let it settle."""
    for j in PANDA_FINGER_LINKS.values():
        p.setJointMotorControl2(robot, j, p.POSITION_CONTROL, 0.0, force=force, physicsClientId=client_id)
    for _ in range(steps):
        p.stepSimulation(physicsClientId=client_id)


def _rot(axis: int, deg: float) -> np.ndarray:
    """(3, 3) rotation about pad axis 0 (u), 1 (v) or 2 (n)."""
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    i, j = [k for k in range(3) if k != axis]
    R = np.eye(3)
    R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
    return R


# name -> (probe, size m, list of (u, v, n, rot) placements; the image is taken after the last one)
GALLERY_SCENES: dict[str, tuple[str, float, list]] = {
    "no contact": ("sphere", 0.010, [(0.0, 0.0, 0.02, np.eye(3))]),
    "sphere 0.15 mm": ("sphere", 0.010, [(0.0, 0.0, 0.010 - 0.00015, np.eye(3))]),
    "sphere 0.6 mm": ("sphere", 0.010, [(0.0, 0.0, 0.010 - 0.0006, np.eye(3))]),
    "box face": ("box", 0.005, [(0.0, 0.0, 0.005 - 0.0004, np.eye(3))]),
    "box edge": ("box", 0.010, [(0.0, 0.0, 0.010 * 2 ** 0.5 - 0.0004, _rot(1, 45.0))]),
    "cylinder side": ("cylinder", 0.008, [(0.0, 0.0, 0.008 - 0.0004, _rot(1, 90.0))]),
    "shear slide +u": ("sphere", 0.010, [(-0.0008, 0.0, 0.010 - 0.0004, np.eye(3)),
                                         (0.0008, 0.0, 0.010 - 0.0004, np.eye(3))]),
}


def gallery_images(rig: Rig, cfg: TactileConfig) -> dict[str, np.ndarray]:
    """Left-sensor image of each GALLERY_SCENES entry, from real pybullet contacts (bodies placed on the pad)."""
    client = p.connect(p.DIRECT)
    try:
        robot = rig(client, 0.06)
        left, _ = attach_panda(client, robot, cfg)
        out = {}
        for name, (shape, size, placements) in GALLERY_SCENES.items():
            body = make_probe(client, shape, size)
            left.reset()
            for u, v, n, rot in placements:
                place_on_pad(left, body, (u, v, n), rot)
                out[name] = left.render()
            p.removeBody(body, physicsClientId=client)
        return out
    finally:
        p.disconnect(client)


def write_gallery(path: str, rig: Rig, cfg: TactileConfig = TactileConfig(), hires: int = 128) -> None:
    """Labelled gallery PNG: the default size (nearest-upscaled) above a hires x hires rendering of the same scenes."""
    rows = [gallery_images(rig, cfg), gallery_images(rig, TactileConfig(size=(hires, hires)))]
    names = list(GALLERY_SCENES)
    label_h, gap = 14, 4
    canvas = Image.new("RGB", (len(names) * (hires + gap) + gap, 2 * (hires + label_h + gap) + gap), (255, 255, 255))
    draw = ImageDraw.Draw(canvas)
    for r, images in enumerate(rows):
        y = gap + r * (hires + label_h + gap)
        for k, name in enumerate(names):
            x = gap + k * (hires + gap)
            size = cfg.size if r == 0 else (hires, hires)
            draw.text((x, y), f"{name} ({size[0]}x{size[1]})" if k == 0 else name, fill=(0, 0, 0))
            canvas.paste(Image.fromarray(images[name]).resize((hires, hires), Image.NEAREST), (x, y + label_h))
    storage.atomic_write(path, lambda tmp: canvas.save(tmp, format="PNG", optimize=True))


# ----------------------------------------------------------------------------------------------------------------
# Calibration
# ----------------------------------------------------------------------------------------------------------------

def calibration_tables(rig: Rig, depths_mm=(0.05, 0.1, 0.2, 0.4, 0.7, 1.0, 1.5, 3.0),
                       forces=(1.0, 2.0, 5.0, 10.0, 20.0), cfg: TactileConfig = TactileConfig()) -> tuple[list, list]:
    """Depth-read penetration vs pybullet's contactDistance.

    Placement sweep: a 10 mm sphere put at nominal depth d into the left pad, at the centre and off centre;
    rows (d, u, v, physics, depth) in mm. Force sweep: the finger motors close on a fixed 10 mm sphere with
    force F; rows (F, normal force N, physics mm, depth mm, peak gel indentation / gel_max).
    """
    client = p.connect(p.DIRECT)
    try:
        robot = rig(client, 0.06)
        left, right = attach_panda(client, robot, cfg)
        sphere = make_probe(client, "sphere", 0.010)
        placed = []
        for u, v in ((0.0, 0.0), (-0.004, -0.004), (0.004, 0.004)):
            for d in depths_mm:
                place_on_pad(left, sphere, (u, v, 0.010 - d * 1e-3))
                placed.append((d, u * 1e3, v * 1e3, contact_depth(client, sphere, robot, left.link) * 1e3,
                               left.penetration()[0].max() * 1e3))
        pressed = []
        for force in forces:
            p.resetJointState(robot, left.link, 0.03, physicsClientId=client)
            p.resetJointState(robot, right.link, 0.03, physicsClientId=client)
            middle = (left.pad_frame()[0] + right.pad_frame()[0]) / 2
            p.resetBasePositionAndOrientation(sphere, middle.tolist(), (0, 0, 0, 1), physicsClientId=client)
            grip(client, robot, force)
            contacts = p.getContactPoints(sphere, robot, -1, left.link, physicsClientId=client)
            height, _ = left.sense()
            pressed.append((force, sum(c[9] for c in contacts), contact_depth(client, sphere, robot, left.link) * 1e3,
                            left.penetration()[0].max() * 1e3, height.max() / cfg.gel_max))
        return placed, pressed
    finally:
        p.disconnect(client)
