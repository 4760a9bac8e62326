"""Shared test helpers: small demo folders in the storage.py layout, written for real with h5py."""
from __future__ import annotations

import hashlib
import json
import os

import h5py
import numpy as np


def write_demo_folder(root, task: str, episodes, T: int = 12, cameras=("cam_high",), image_size=(64, 64),
                      tactile_size=(32, 32), seed_of=lambda e: 1000 + e) -> str:
    """Demos with random images and smooth actions, plus their manifest; returns the data folder.

    Stands in for recorded demos where a test exercises training or pairing,
    not the simulator (the simulator's own tests record real ones).
    """
    folder = os.path.join(str(root), task)
    os.makedirs(folder, exist_ok=True)
    sim_config = {"image_size": list(image_size), "tactile": {"size": list(tactile_size)}}
    rows = {}
    for e in episodes:
        rng = np.random.default_rng(e)
        P = 2 * T
        calls = np.linspace(0, 1, P, dtype=np.float32)[:, None] * rng.normal(size=(1, 8)).astype(np.float32)
        path = os.path.join(folder, f"episode_{e}.hdf5")
        with h5py.File(path, "w") as f:
            for name in (*cameras, "tac_left", "tac_right"):
                size = tactile_size if name.startswith("tac") else image_size
                f.create_dataset(f"observations/images/{name}",
                                 data=rng.integers(0, 256, size=(T, *size, 3), dtype=np.uint8))
            f.create_dataset("observations/qpos", data=calls[::2] * 0.5)
            f.create_dataset("action", data=calls[::2])
            f.create_dataset("action_calls", data=calls)
            attrs = dict(task=task, episode=e, seed=seed_of(e), success=True, predicate_version="test",
                         physics_hz=240, control_hz=10, frame_every=2, cameras=json.dumps(list(cameras)),
                         sim_config=json.dumps(sim_config), num_calls=P)
            f.attrs.update(attrs)
        with open(path, "rb") as fh:
            digest = hashlib.sha256(fh.read()).hexdigest()
        rows[str(e)] = {"seed": seed_of(e), "attempts": 1, "frames": T, "calls": P, "success": True,
                        "verified": True, "sha256": digest, "file": f"episode_{e}.hdf5"}
    with open(os.path.join(folder, "manifest.json"), "w") as f:
        json.dump({"task": task, "predicate_version": "test", "sim_config": sim_config, "episodes": rows}, f)
    return str(root)
