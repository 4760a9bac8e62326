"""oracle.py: Eq. 1 sampling, Eq. 2 rollout index, demo pairing and the images-only guarantee.

Every test writes its own small demo HDF5 files (the storage.py layout) in tmp_path.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os

import h5py
import numpy as np
import pytest

import oracle
from oracle import (OracleConfig, ReferenceTrajectory, load_reference, rollout_tau_ref, sample_indices,
                    sample_window)

TASK = "put_shelf"
CFG = OracleConfig(n_future=100)   # the paper's N (afm.AFMConfig().n_future)
H = W = 6


def frame_value(stream: int, t: int) -> int:
    """Pixel value of frame t of stream number `stream`, so a gathered frame names its own index."""
    return (7 * stream + t) % 256


def write_demo(folder, episode: int, seed: int, T: int, cameras=("cam_high",), privileged=True,
               attrs_override=None, skip_stream=None) -> str:
    """One demo file in the storage.py layout; privileged=False leaves out action/qpos/action_calls."""
    os.makedirs(folder, exist_ok=True)
    path = os.path.join(folder, f"episode_{episode}.hdf5")
    with h5py.File(path, "w") as f:
        for s, name in enumerate((*cameras, "tac_left", "tac_right")):
            if name == skip_stream:
                continue
            frames = np.stack([np.full((H, W, 3), frame_value(s, t), np.uint8) for t in range(T)])
            f.create_dataset(f"observations/images/{name}", data=frames)
        if privileged:
            f.create_dataset("observations/qpos", data=np.full((T, 8), 0.25, np.float32))
            f.create_dataset("action", data=np.full((T, 8), 0.5, np.float32))
            f.create_dataset("action_calls", data=np.full((2 * T, 8), 0.5, np.float32))
        attrs = dict(task=TASK, episode=episode, seed=seed, success=True, predicate_version="v1",
                     physics_hz=240, control_hz=10, frame_every=2, cameras=json.dumps(list(cameras)),
                     sim_config=json.dumps({"image_size": [H, W]}), num_calls=2 * T)
        attrs.update(attrs_override or {})
        for key, value in attrs.items():
            f.attrs[key] = value
    return path


def sha256(path: str) -> str:
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


def write_manifest(folder, rows: dict) -> None:
    """rows: episode -> dict(seed, T, [overrides]); the sha256 is taken from the file on disk."""
    episodes = {}
    for e, row in rows.items():
        file = os.path.join(folder, f"episode_{e}.hdf5")
        entry = {"seed": row["seed"], "attempts": 1, "frames": row["T"], "calls": 2 * row["T"], "success": True,
                 "verified": True, "sha256": sha256(file) if os.path.exists(file) else "0" * 64,
                 "file": f"episode_{e}.hdf5"}
        entry.update(row.get("override", {}))
        episodes[str(e)] = entry
    manifest = {"task": TASK, "predicate_version": "v1", "sim_config": {}, "episodes": episodes}
    with open(os.path.join(folder, "manifest.json"), "w") as f:
        json.dump(manifest, f)


def make_dataset(tmp_path, T=30, cameras=("cam_high",), privileged=True):
    folder = tmp_path / TASK
    write_demo(folder, 50, seed=1050, T=T, cameras=cameras, privileged=privileged)
    write_manifest(folder, {50: {"seed": 1050, "T": T}})
    return str(tmp_path)


# ---------------------------------------------------------------------------
# Eq. 1
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("n_future", [2, 5, 100])
def test_eq1_sampling_properties_over_all_tau_ref(n_future):
    for T in (1, 2, 3, 7, 101, 150, 257):
        for tau_ref in range(T):
            idx = sample_indices(tau_ref, T, n_future)
            idx_p, phi, mask = sample_window(tau_ref, T, OracleConfig(n_future=n_future))
            remaining = T - tau_ref
            assert len(idx) == min(n_future, remaining)                  # never more than N, all when fewer
            assert np.all(np.diff(idx) > 0)                              # sorted, unique
            assert idx[0] == tau_ref and phi[0] == 0.0                   # tau_ref inclusive, phase 0
            if remaining >= 2:
                assert idx[-1] == T - 1 and phi[mask][-1] == 1.0          # final frame, phase 1
            assert np.all((phi >= 0) & (phi <= 1))
            assert mask.sum() == len(idx) and np.array_equal(idx_p[mask], idx)
            if remaining > n_future:                                     # evenly spread: gaps differ by <= 1
                gaps = np.diff(idx)
                assert gaps.max() - gaps.min() <= 1


def test_eq1_hand_worked_example():
    idx, phi, mask = sample_window(0, 11, OracleConfig(n_future=5))
    # linspace(0, 10, 5) = [0, 2.5, 5, 7.5, 10], rounded half up
    assert idx.tolist() == [0, 3, 5, 8, 10]
    np.testing.assert_allclose(phi, [0.0, 0.3, 0.5, 0.8, 1.0], rtol=0, atol=1e-7)
    assert mask.all()
    idx, phi, mask = sample_window(4, 8, OracleConfig(n_future=6))     # 4 frames remain: all of them, padded
    assert idx.tolist() == [4, 5, 6, 7, 7, 7]                           # padding repeats the last sample
    np.testing.assert_allclose(phi, [0, 1 / 3, 2 / 3, 1, 1, 1], atol=1e-7)
    assert mask.tolist() == [True] * 4 + [False] * 2
    assert idx.dtype == np.int64 and phi.dtype == np.float32 and mask.dtype == bool


@pytest.mark.parametrize("T", [1, 2, 40])
def test_eq1_degenerate_last_frame(T):
    idx, phi, mask = sample_window(T - 1, T, OracleConfig(n_future=4))
    assert idx.tolist() == [T - 1] * 4 and phi.tolist() == [0.0] * 4   # max(1, 0) keeps the phase finite
    assert mask.tolist() == [True, False, False, False]


@pytest.mark.parametrize("tau_ref,T", [(-1, 10), (10, 10), (11, 10), (0, 0)])
def test_eq1_refuses_bad_indices(tau_ref, T):
    with pytest.raises(ValueError, match="oracle"):
        sample_window(tau_ref, T, CFG)


def test_config_refuses_n_below_two():
    with pytest.raises(ValueError, match="n_future"):
        OracleConfig(n_future=1)


# ---------------------------------------------------------------------------
# Eq. 2
# ---------------------------------------------------------------------------

def test_eq2_every_boundary_and_beyond_T():
    T = 5
    expected = [0, 0, 1, 1, 2, 2, 3, 3, 4, 4, 4, 4, 4]                # min(floor(p/2), T-1)
    assert [rollout_tau_ref(p, T, CFG) for p in range(len(expected))] == expected
    assert rollout_tau_ref(10_000, T, CFG) == T - 1
    assert rollout_tau_ref(0, 1, CFG) == 0 and rollout_tau_ref(7, 1, CFG) == 0
    for p in range(2 * T - 3, 2 * T + 3):                                # around the clamp
        assert rollout_tau_ref(p, T, CFG) == min(p // 2, T - 1)
    assert rollout_tau_ref(7, 100, OracleConfig(n_future=100, frame_every=3)) == 2
    with pytest.raises(ValueError, match="p=-1"):
        rollout_tau_ref(-1, T, CFG)


def test_rollout_window_gathers_the_sampled_frames(tmp_path):
    data = make_dataset(tmp_path, T=30)
    ref = load_reference(data, TASK, 50, 1050, OracleConfig(n_future=8))
    assert ref.n_frames == 30 and ref.streams == ("cam_high", "tac_left", "tac_right")
    for p in (0, 1, 2, 3, 27, 57, 58, 59, 60, 61, 500):
        tau_ref = min(p // 2, 29)
        idx, phi, mask = ref.indices_at(p)
        np.testing.assert_array_equal(idx, sample_window(tau_ref, 30, OracleConfig(n_future=8))[0])
        win = ref.window(p)
        assert win["cam_high"].shape == (8, H, W, 3) and win["cam_high"].dtype == np.uint8
        for s, name in enumerate(ref.streams):                          # frame t holds value frame_value(s, t)
            assert win[name][:, 0, 0, 0].tolist() == [frame_value(s, t) for t in idx]
        np.testing.assert_array_equal(win["phase"], phi)
        np.testing.assert_array_equal(win["mask"], mask)
        assert idx[0] == tau_ref


# ---------------------------------------------------------------------------
# Images only: no privileged information
# ---------------------------------------------------------------------------

def test_provider_returns_images_only_even_without_actions_or_qpos(tmp_path):
    data = make_dataset(tmp_path, T=12, cameras=("cam_high", "cam_wrist"), privileged=False)
    with h5py.File(os.path.join(data, TASK, "episode_50.hdf5")) as f:
        assert "action" not in f and "observations/qpos" not in f      # the file truly lacks them
    ref = load_reference(data, TASK, 50, 1050, OracleConfig(n_future=4))

    assert [f.name for f in dataclasses.fields(ReferenceTrajectory)] == ["frames", "cfg"]
    assert set(ref.frames) == {"cam_high", "cam_wrist", "tac_left", "tac_right"}
    for frames in ref.frames.values():
        assert isinstance(frames, np.ndarray) and frames.dtype == np.uint8 and frames.shape == (12, H, W, 3)
        assert not frames.flags.writeable                               # nobody edits the oracle in place
    with pytest.raises(TypeError):
        ref.frames["action"] = np.zeros((12, 8))                        # the mapping itself is read-only

    win = ref.window(3)
    assert set(win) == {"cam_high", "cam_wrist", "tac_left", "tac_right", "phase", "mask"}
    for key in ("cam_high", "cam_wrist", "tac_left", "tac_right"):
        assert win[key].dtype == np.uint8 and win[key].shape == (4, H, W, 3)
    assert win["phase"].dtype == np.float32 and win["mask"].dtype == bool


def test_privileged_datasets_never_read(tmp_path):
    """With action/qpos/attributes present in the file, the public surface is still images + config."""
    data = make_dataset(tmp_path, T=10)
    ref = load_reference(data, TASK, 50, 1050, OracleConfig(n_future=4))
    public = {name for name in dir(ref) if not name.startswith("_")}
    assert public == {"frames", "cfg", "streams", "n_frames", "indices_at", "window"}
    assert [f.name for f in dataclasses.fields(ref.cfg)] == ["n_future", "frame_every"]
    assert all(x.ndim == 4 and x.shape[-1] == 3 for x in ref.frames.values())  # no (T, 8) array anywhere


# ---------------------------------------------------------------------------
# Pairing: every mismatch refused with one line naming the file
# ---------------------------------------------------------------------------

def corrupt(tmp_path, kind: str) -> tuple[int, int]:
    """Damage the dataset of make_dataset in one way; returns the (episode, seed) to ask for."""
    folder = tmp_path / TASK
    demo = folder / "episode_50.hdf5"
    if kind == "no_manifest":
        os.remove(folder / "manifest.json")
    elif kind == "manifest_other_task":
        m = json.loads((folder / "manifest.json").read_text())
        m["task"] = "lift_can"
        (folder / "manifest.json").write_text(json.dumps(m))
    elif kind == "manifest_not_json":
        (folder / "manifest.json").write_text("{truncated")
    elif kind == "unknown_episode":
        return 51, 1051
    elif kind == "seed_mismatch":
        return 50, 1051
    elif kind in ("unverified", "failed"):
        key = "verified" if kind == "unverified" else "success"
        write_manifest(folder, {50: {"seed": 1050, "T": 20, "override": {key: False}}})
    elif kind == "missing_demo":
        os.remove(demo)
    elif kind == "sha_mismatch":
        with h5py.File(demo, "a") as f:
            f["observations/images/cam_high"][0] = 255
    elif kind in ("truncated", "truncated_rehashed"):
        data = demo.read_bytes()
        demo.write_bytes(data[: len(data) // 2])
        if kind == "truncated_rehashed":                                # a recorder that hashed a broken file
            write_manifest(folder, {50: {"seed": 1050, "T": 20}})
    elif kind == "file_of_other_seed":                                  # right name, wrong initialisation
        write_demo(folder, 50, seed=999, T=20)
        write_manifest(folder, {50: {"seed": 1050, "T": 20}})
    elif kind == "wrong_frame_every":
        write_demo(folder, 50, seed=1050, T=20, attrs_override={"frame_every": 3})
        write_manifest(folder, {50: {"seed": 1050, "T": 20}})
    elif kind == "missing_tactile":
        write_demo(folder, 50, seed=1050, T=20, skip_stream="tac_right")
        write_manifest(folder, {50: {"seed": 1050, "T": 20}})
    elif kind == "frame_count":
        write_manifest(folder, {50: {"seed": 1050, "T": 21}})
    else:
        raise AssertionError(kind)
    return 50, 1050


@pytest.mark.parametrize("kind,error,names", [
    ("no_manifest", FileNotFoundError, "manifest.json"),
    ("manifest_other_task", ValueError, "manifest.json"),
    ("manifest_not_json", ValueError, "manifest.json"),
    ("unknown_episode", ValueError, "manifest.json"),
    ("seed_mismatch", ValueError, "manifest.json"),
    ("unverified", ValueError, "manifest.json"),
    ("failed", ValueError, "manifest.json"),
    ("missing_demo", FileNotFoundError, "episode_50.hdf5"),
    ("sha_mismatch", ValueError, "episode_50.hdf5"),
    ("truncated", ValueError, "episode_50.hdf5"),
    ("truncated_rehashed", ValueError, "episode_50.hdf5"),
    ("file_of_other_seed", ValueError, "episode_50.hdf5"),
    ("wrong_frame_every", ValueError, "episode_50.hdf5"),
    ("missing_tactile", ValueError, "episode_50.hdf5"),
    ("frame_count", ValueError, "episode_50.hdf5"),
])
def test_pairing_refuses_every_mismatch(tmp_path, kind, error, names):
    data = make_dataset(tmp_path, T=20)
    load_reference(data, TASK, 50, 1050, CFG)                           # intact: accepted
    episode, seed = corrupt(tmp_path, kind)
    with pytest.raises(error) as info:
        load_reference(data, TASK, episode, seed, CFG)
    message = str(info.value)
    assert names in message and "\n" not in message
    assert any(fix in message for fix in ("record", "re-record", "--data", "mapping"))  # says what to do


# ---------------------------------------------------------------------------
# Providers beyond the paper: the oracle with one effect put back
# ---------------------------------------------------------------------------

def two_demos(tmp_path) -> tuple[ReferenceTrajectory, ReferenceTrajectory]:
    """Episode 50 (T 12) and episode 51 (T 7, stream values offset by 100) as references."""
    folder = tmp_path / TASK
    write_demo(folder, 50, seed=1050, T=12)
    write_demo(folder, 51, seed=1051, T=7)
    write_manifest(folder, {50: {"seed": 1050, "T": 12}, 51: {"seed": 1051, "T": 7}})
    cfg = OracleConfig(n_future=4)
    return load_reference(str(tmp_path), TASK, 50, 1050, cfg), load_reference(str(tmp_path), TASK, 51, 1051, cfg)


def assert_images_only(ref: ReferenceTrajectory, T: int) -> None:
    assert [f.name for f in dataclasses.fields(ReferenceTrajectory)] == ["frames", "cfg"]
    assert ref.streams == ("cam_high", "tac_left", "tac_right") and ref.n_frames == T
    for frames in ref.frames.values():
        assert frames.dtype == np.uint8 and frames.shape == (T, H, W, 3) and not frames.flags.writeable
    assert set(ref.window(5)) == {"cam_high", "tac_left", "tac_right", "phase", "mask"}


def test_mismatched_providers_swap_one_modality_phase_aligned(tmp_path):
    own, donor = two_demos(tmp_path)
    vis = oracle.visual_mismatch(own, donor)
    assert_images_only(vis, 12)
    phase_aligned = np.floor(np.linspace(0, 6, 12) + 0.5).astype(int)       # donor frame at the same phase
    np.testing.assert_array_equal(vis.frames["cam_high"], donor.frames["cam_high"][phase_aligned])
    assert vis.frames["cam_high"][[0, -1], 0, 0, 0].tolist() == [donor.frames["cam_high"][0, 0, 0, 0],
                                                                  donor.frames["cam_high"][6, 0, 0, 0]]
    for name in ("tac_left", "tac_right"):
        assert vis.frames[name] is own.frames[name]                  # the paired demo's touch, untouched
    tac = oracle.tactile_mismatch(own, donor)
    assert_images_only(tac, 12)
    assert tac.frames["cam_high"] is own.frames["cam_high"]
    assert tac.frames["tac_left"][-1, 0, 0, 0] == donor.frames["tac_left"][-1, 0, 0, 0]


def test_tactile_shift_delays_touch_behind_vision(tmp_path):
    own, _ = two_demos(tmp_path)
    shifted = oracle.tactile_shift(own, 5)
    assert_images_only(shifted, 12)
    assert shifted.frames["cam_high"] is own.frames["cam_high"]
    assert shifted.frames["tac_left"][:, 0, 0, 0].tolist() == [frame_value(1, max(0, t - 5)) for t in range(12)]
    assert oracle.tactile_shift(own, 0).frames["tac_right"].tolist() == own.frames["tac_right"].tolist()
    with pytest.raises(ValueError, match="k=-1"):
        oracle.tactile_shift(own, -1)


def test_derangement_never_pairs_an_episode_with_itself():
    for episodes in ([50, 51], list(range(50, 100)), [7, 3, 5]):
        donors = oracle.derangement(episodes)
        assert sorted(donors) == sorted(episodes) and sorted(donors.values()) == sorted(episodes)
        assert all(d != e for e, d in donors.items())
        assert donors == oracle.derangement(list(reversed(episodes)))      # fixed by the set, not the order
    with pytest.raises(ValueError, match="at least 2"):
        oracle.derangement([50])


def test_nearest_demo_by_l2_with_ties_to_the_lower_episode():
    library = {3: np.array([0.0, 0.0]), 1: np.array([1.0, 1.0]), 2: np.array([1.0, 1.0])}
    assert oracle.nearest_demo(np.array([0.9, 1.2]), library) == 1
    assert oracle.nearest_demo(np.array([0.1, -0.1]), library) == 3
    with pytest.raises(ValueError, match="non-empty"):
        oracle.nearest_demo(np.zeros(2), {})
