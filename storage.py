"""On-disk formats, defined once: the demo files and their manifest (README: "Demos"), atomic writes.

The recorder (`record_demos.py`), the oracle, training and evaluation read and
write demos only through this module:

    DATA/<task>/manifest.json       {"task", "predicate_version", "sim_config", "episodes": {"<e>": row}}
    DATA/<task>/episode_<e>.hdf5    observations/qpos (T, 8), observations/images/<stream> (T, H, W, 3) uint8,
                                    action (T, 8), action_calls (P, 8), attributes (task, episode, seed, ...)

A manifest row is a demo only when it is a replay-verified success
(`is_verified`); its `sha256` pins the file's bytes. Files are written
atomically (`atomic_write`) and without HDF5 timestamps, so the same content
gives the same bytes and the same sha256. It imports no other module of the
project: every other module may import it. The runs' layout and checkpoint files are here too:

    RUNS/<preset>/<task>/<arm>[-seed<k>]/   final.pt, resume.pt (torch), log.jsonl
"""
from __future__ import annotations

import hashlib
import io
import json
import os
import tempfile
from typing import Callable, Sequence

import h5py
import numpy as np
import torch


def atomic_write(path: str, write: Callable[[str], None]) -> None:
    """write(tmp) into a temp file beside `path`, then rename: readers never see half a file."""
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=os.path.basename(path) + ".", suffix=".tmp")
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o644)                      # mkstemp makes 0600; demos and results are meant to be shared
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def atomic_write_bytes(path: str, data: bytes) -> None:
    def write(tmp: str) -> None:
        with open(tmp, "wb") as f:
            f.write(data)
    atomic_write(path, write)


def file_sha256(path: str) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def record_hint(task: str, episodes: str = "E", preset: str | None = None, sim_config: dict | None = None) -> str:
    """The fix every refusal ends with: re-run the recorder for what is missing, at the image sizes of the
    preset or, without one, of the manifest's recorded sim_config (the recorder's defaults are the cpu preset's)."""
    flags = f" --preset {preset}" if preset else ""
    if not preset and sim_config and "image_size" in sim_config:
        tac = sim_config.get("tactile")
        flags = " --image-size {} {}".format(*sim_config["image_size"])
        flags += " --tactile-size {} {}".format(*tac["size"]) if isinstance(tac, dict) and "size" in tac else ""
    return f"record it with `python sim_tasks.py --task {task} --episodes {episodes}{flags} --out DATA`"


# ----------------------------------------------------------------------------- the manifest

def manifest_path(data_dir: str, task: str) -> str:
    return os.path.join(data_dir, task, "manifest.json")


def episode_path(data_dir: str, task: str, episode: int, row: dict | None = None) -> str:
    """The file of `episode`: the row's `file` when it names one, else episode_<e>.hdf5."""
    return os.path.join(data_dir, task, (row or {}).get("file") or f"episode_{episode}.hdf5")


def is_verified(row: dict | None) -> bool:
    """A manifest row is a demo only if the expert succeeded and the replay verified it."""
    return bool(row) and row.get("success") is True and row.get("verified") is True


def load_manifest(data_dir: str, task: str) -> dict:
    """Read and sanity-check DATA/<task>/manifest.json; one-line refusals naming the file."""
    path = manifest_path(data_dir, task)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: no manifest for task {task!r}; " + record_hint(task))
    try:
        with open(path) as f:
            manifest = json.load(f)
    except (OSError, ValueError) as err:  # JSONDecodeError and UnicodeDecodeError are ValueErrors
        raise ValueError(f"{path}: not valid JSON ({err}); delete it and " + record_hint(task)) from None
    if not isinstance(manifest, dict) or not isinstance(manifest.get("episodes"), dict):
        raise ValueError(f"{path}: no 'episodes' table; delete it and " + record_hint(task))
    if manifest.get("task") != task:
        raise ValueError(f"{path}: manifest is for task {manifest.get('task')!r}, not {task!r}; "
                         "point --data at the right folder")
    return manifest


def verified_episodes(manifest: dict) -> set[int]:
    return {int(e) for e, row in manifest["episodes"].items() if is_verified(row)}


def write_manifest(data_dir: str, manifest: dict) -> None:
    atomic_write_bytes(manifest_path(data_dir, manifest["task"]),
                       json.dumps(manifest, indent=1, sort_keys=True).encode())


# ----------------------------------------------------------------------------- episode files

def _untimed_hdf5(path: str) -> h5py.File:
    """A new HDF5 file whose root records no creation/modification times.

    HDF5 stamps every object's header with times by default, so re-recording
    the same demo would change its sha256 and make training and evaluation
    refuse good checkpoints. Datasets take track_times=False; the root and the
    groups need it on their creation property lists (`_untimed_group`).
    """
    fcpl = h5py.h5p.create(h5py.h5p.FILE_CREATE)
    fcpl.set_obj_track_times(False)
    order = h5py.h5p.CRT_ORDER_TRACKED | h5py.h5p.CRT_ORDER_INDEXED     # as h5py's track_order=True
    fcpl.set_link_creation_order(order)
    fcpl.set_attr_creation_order(order)
    return h5py.File(h5py.h5f.create(path.encode(), h5py.h5f.ACC_TRUNC, fcpl=fcpl))


def _untimed_group(parent, name: str) -> h5py.Group:
    gcpl = h5py.h5p.create(h5py.h5p.GROUP_CREATE)
    gcpl.set_obj_track_times(False)
    return h5py.Group(h5py.h5g.create(parent.id, name.encode(), gcpl=gcpl))


def write_episode(path: str, qpos: np.ndarray, images: dict[str, np.ndarray], action: np.ndarray,
                  action_calls: np.ndarray, attrs: dict) -> None:
    """One episode file in the layout above (images gzip-4, one frame per chunk); no timestamps anywhere."""
    def write(tmp: str) -> None:
        with _untimed_hdf5(tmp) as f:
            obs = _untimed_group(f, "observations")
            obs.create_dataset("qpos", data=qpos, track_times=False)
            group = _untimed_group(obs, "images")
            for name, frames in images.items():
                group.create_dataset(name, data=frames, chunks=(1, *frames.shape[1:]), compression="gzip",
                                     compression_opts=4, track_times=False)
            f.create_dataset("action", data=action, track_times=False)
            f.create_dataset("action_calls", data=action_calls, track_times=False)
            for k, v in attrs.items():
                f.attrs[k] = v
    atomic_write(path, write)


def read_episode(path: str, streams: Sequence[str] | None = None, arrays: bool = True) -> dict:
    """Read an episode file: 'attrs' (plain Python values), 'frames' and 'calls' (counts; None where the
    file has no qpos / action_calls), 'images' (`streams`, default all; a missing one is absent) and, with
    `arrays`, 'qpos', 'action', 'action_calls'.

    One-line errors for a missing, truncated or foreign file (HDF5 refuses a
    truncated file at open, so even a rehashed broken file is caught here).
    """
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: no such episode file; record it with "
                                "`python sim_tasks.py --task TASK --episodes E`")
    try:
        with h5py.File(path, "r") as f:
            group = f["observations/images"]
            names = list(group) if streams is None else [n for n in streams if n in group]
            out = {"attrs": {k: v.item() if isinstance(v, np.generic) else v for k, v in f.attrs.items()},
                   "frames": f["observations/qpos"].shape[0] if "observations/qpos" in f else None,
                   "calls": f["action_calls"].shape[0] if "action_calls" in f else None,
                   "images": {n: group[n][()] for n in names}}
            if arrays:
                out |= {"qpos": f["observations/qpos"][()], "action": f["action"][()],
                        "action_calls": f["action_calls"][()]}
    except (OSError, KeyError) as err:
        raise ValueError(f"{path}: unreadable or truncated episode HDF5 ({str(err).splitlines()[0]}); "
                         "delete it and re-record the demo") from None
    return out


# ----------------------------------------------------------------------------- plain array files

def write_arrays(path: str, arrays: dict[str, np.ndarray], attrs: dict) -> None:
    """A flat HDF5 file of named arrays (gzip-4) and attributes, atomic and without timestamps: the same arrays
    give the same bytes (tactile_pretrain.py's contact shards)."""
    def write(tmp: str) -> None:
        with _untimed_hdf5(tmp) as f:
            for name, data in arrays.items():
                f.create_dataset(name, data=data, compression="gzip", compression_opts=4, track_times=False)
            for k, v in attrs.items():
                f.attrs[k] = v
    atomic_write(path, write)


def read_arrays(path: str) -> dict[str, np.ndarray]:
    """Every array of a `write_arrays` file; a one-line error for a missing or unreadable one."""
    try:
        with h5py.File(path, "r") as f:
            return {name: f[name][()] for name in f}
    except (OSError, KeyError) as err:
        raise ValueError(f"{path}: unreadable or truncated HDF5 ({str(err).splitlines()[0]}); delete it and "
                         "make it again") from None


# ----------------------------------------------------------------------------- runs and checkpoints

SOURCE_FILES = ("storage.py", "sim_env.py", "sim_tasks.py", "record_demos.py", "tactile.py", "oracle.py", "afm.py", "act.py",
                "presets.py", "protocol.py", "train.py")


def code_version() -> str:
    """sha256 (12 hex) of the source files that define data, model and protocol."""
    here = os.path.dirname(os.path.abspath(__file__))
    digest = hashlib.sha256()
    for name in SOURCE_FILES:
        with open(os.path.join(here, name), "rb") as f:
            digest.update(f.read())
    return digest.hexdigest()[:12]


def append_jsonl(path: str, record: dict) -> None:
    """A training log line (log.jsonl): one JSON object per diagnostic step."""
    with open(path, "a") as f:
        f.write(json.dumps(record) + "\n")


def trim_log(path: str, step: int) -> None:
    """On resume, drop log lines past the checkpoint (written by the interrupted run after it)."""
    if not os.path.isfile(path):
        return
    with open(path) as f:
        lines = [ln for ln in f if ln.strip().endswith("}") and json.loads(ln)["step"] <= step]
    atomic_write_bytes(path, "".join(lines).encode())


def run_dir(runs: str, preset: str, task: str, arm: str, seed: int = 0) -> str:
    """RUNS/<preset>/<task>/<arm>, or <arm>-seed<k> for a stage seed k other than 0."""
    return os.path.join(runs, preset, task, arm if seed == 0 else f"{arm}-seed{seed}")


def arm_folder(arm: str, vision_only: bool = False) -> str:
    """A run's folder name: the arm's, and act-vision for a baseline trained without tactile streams."""
    return "act-vision" if arm == "act" and vision_only else arm


def demos_digest(manifest: dict, episodes) -> str:
    """sha256 over the (episode, file sha256) rows of `episodes`: the demos a checkpoint was trained on.

    Recording other episodes later (the evaluation oracles, say) leaves it unchanged.
    """
    try:
        rows = [(int(e), manifest["episodes"][str(e)]["sha256"]) for e in sorted(episodes)]
    except KeyError as err:
        raise ValueError(f"manifest of {manifest.get('task')!r} has no demo for episode {err}; "
                         + record_hint(manifest.get("task", "TASK"), str(err).strip("'"),
                                             sim_config=manifest.get("sim_config"))) from None
    return hashlib.sha256(json.dumps(rows).encode()).hexdigest()


def save_checkpoint(obj, path: str) -> None:
    """torch.save, atomically and to the same bytes for the same tensors (a checkpoint, pretrained weights).

    torch.save names the archive inside the file after the file it writes, here a random temporary name, so
    two saves of the same weights would differ (and so would the digests rollout records name): the object
    is serialised in memory, under a fixed archive name, then written."""
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    atomic_write_bytes(path, buffer.getvalue())


def load_checkpoint(path: str, arm: str | None = None, task: str | None = None, preset: str | None = None) -> dict:
    """torch.load with a one-line refusal for a missing file or one of another arm / task / preset."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: no checkpoint; train it with `python train.py --arm {arm or 'ARM'} "
                                f"--task {task or 'TASK'} --preset {preset or 'PRESET'}`")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as err:  # a truncated or foreign file: torch raises several types
        raise ValueError(f"{path}: unreadable checkpoint ({str(err).splitlines()[0]}); delete it and retrain") from None
    for key, want in (("arm", arm), ("task", task), ("preset", preset)):
        if want is not None and ckpt.get(key) != want:
            raise ValueError(f"{path}: checkpoint is for {key} {ckpt.get(key)!r}, not {want!r}")
    return ckpt
