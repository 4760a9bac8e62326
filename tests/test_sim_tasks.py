"""The task framework, the contract every one of the seven tasks keeps, the recorder and replay verification.

Real pybullet physics and rendering throughout; headless runs (render=False)
where images are not what is being tested, to keep the suite fast. The
insertion tasks' own checks (perturbations, predicates) are in
test_insertion_tasks.py.
"""
import copy
import json
import os
import shutil

import numpy as np
import pytest

import record_demos
import sim_env
import sim_tasks as st
import storage

PAPER_TASKS = ("put_shelf", "pull_out_key", "lift_bottle", "insert_hdmi", "insert_hole", "insert_tube", "lift_can")
ALL_TASKS = tuple(st.TASKS)
TWO_CAMERA_TASKS = ("insert_tube", "lift_can")


@pytest.fixture(scope="module")
def envs():
    made = {name: st.make_env(name) for name in ALL_TASKS}
    yield made
    for env in made.values():
        env.close()


def hold_initial_joints(env):
    """A policy that never moves: the home pose, gripper open."""
    while True:
        yield env.last_action.copy()


def test_all_seven_tasks_are_registered_in_the_papers_order():
    assert ALL_TASKS[:7] == PAPER_TASKS


def test_unknown_task_is_a_one_line_error():
    with pytest.raises(ValueError) as err:
        st.make_env("insert_banana")
    msg = str(err.value)
    assert "insert_banana" in msg and "put_shelf" in msg and "\n" not in msg


@pytest.mark.parametrize("name", ALL_TASKS)
def test_task_builds_and_predicate_is_false_at_reset(envs, name):
    env = envs[name]
    obs = env.reset(0, render=False)
    assert obs["qpos"].shape == (8,) and obs["qpos"].dtype == np.float32
    assert not env.predicate() and not env.success()
    assert env.cameras == (("cam_high", "cam_wrist") if name in TWO_CAMERA_TASKS else ("cam_high",))
    assert 0 < env.horizon <= 300


@pytest.mark.parametrize("name", ALL_TASKS)
def test_expert_succeeds_on_two_fixed_seeds(envs, name):
    for seed in (0, 1):
        ep = sim_env.run_expert(envs[name], seed, render=False)
        assert ep.success, f"{name} seed {seed}"
        assert len(ep.action_calls) < envs[name].horizon              # early stop on success
        assert len(ep.qpos) == -(-len(ep.action_calls) // 2)          # T = ceil(P / 2)
        np.testing.assert_array_equal(ep.action, ep.action_calls[::2])


@pytest.mark.parametrize("name", ALL_TASKS)
def test_holding_the_initial_joints_fails(envs, name):
    env = envs[name]
    ep = sim_env.run_expert(env, 0, render=False, policy=hold_initial_joints(env))
    assert not ep.success and (len(ep.action_calls) == env.horizon or env.failed)   # or a version 3 early stop


def test_off_centre_grasp_fails_put_shelf_version_2():
    """Put Shelf version 2's 1 cm lateral tolerance (the control keeps it): a grasp 15 mm off the bottle's
    axis lands outside it."""
    task = copy.copy(st.CONTROLS["put_shelf_choice"])
    task.grasp_offset = (0.015, 0.0)
    with sim_env.Env(task, sim_env.SimConfig()) as env:
        for seed in (0, 1):
            assert not sim_env.run_expert(env, seed, render=False).success


def test_same_seed_is_bitwise_reproducible_and_seeds_differ(envs):
    env = envs["lift_can"]
    env.reset(3, render=False)
    first = env.state_vector()
    ep_a = sim_env.run_expert(env, 3, render=False)
    env.reset(3, render=False)
    np.testing.assert_array_equal(env.state_vector(), first)
    ep_b = sim_env.run_expert(env, 3, render=False)
    np.testing.assert_array_equal(ep_a.action_calls, ep_b.action_calls)
    np.testing.assert_array_equal(ep_a.final_state, ep_b.final_state)
    env.reset(4, render=False)
    assert not np.array_equal(env.state_vector(), first)


def test_replay_verification_accepts_the_demo_and_rejects_a_changed_one(envs):
    env = envs["pull_out_key"]
    ep = sim_env.run_expert(env, 1, render=False)
    assert record_demos.verify("pull_out_key", env.sim, ep)
    tampered = copy.copy(ep)
    tampered.action_calls = ep.action_calls.copy()
    tampered.action_calls[:, 6] += 0.02                               # a slightly different wrist: other final state
    assert not record_demos.verify("pull_out_key", env.sim, tampered)


def test_ik_is_exact_with_the_hand_tilted(envs):
    """pybullet's solver alone left 2-6 mm here (29 degrees of tilt from home); Env.ik refines to IK_TOL."""
    env = envs["insert_tube"]
    env.reset(0, render=False)
    orn = sim_env.quat((np.pi, -0.5, 0.0))                                 # hand tilted ~29 degrees off vertical
    pos = np.array([0.52, 0.10, 0.20])
    q = env.ik(pos, orn)                                               # from the home posture
    got_p, got_o = env.fk(q)
    assert np.linalg.norm(got_p - pos) < 2e-5 and abs(float(np.dot(got_o, orn))) > 1 - 1e-9
    assert np.linalg.norm(sim_env.rotation_error(got_o, orn)) < 2e-5


def test_rotation_error_resolves_small_angles():
    """pybullet's float32 axis-angle reads a 1e-4 rad turn as 0 or 7e-4 rad about a wrong axis."""
    q0 = sim_env.quat((0.3, -0.2, 1.1))
    for axis, angle in (((0.0, 0.0, 1.0), 1e-4), ((0.6, 0.8, 0.0), 0.5), ((1.0, 0.0, 0.0), -2.0)):
        got = sim_env.rotation_error(q0, sim_env.rotate_about(q0, axis, angle))
        np.testing.assert_allclose(got, np.asarray(axis) * angle, atol=1e-6)


def test_step_rejects_a_bad_action(envs):
    env = envs["lift_bottle"]
    env.reset(0, render=False)
    with pytest.raises(ValueError, match="8 finite numbers"):
        env.step(np.zeros(7))


def test_rendered_observation_has_the_camera_contract():
    with st.make_env("lift_can", sim_env.SimConfig(image_size=(48, 64), tactile=(24, 24))) as env:
        obs = env.reset(0, render=True)
        assert set(obs["images"]) == {"cam_high", "cam_wrist", "tac_left", "tac_right"}
        assert obs["images"]["cam_high"].shape == (48, 64, 3) and obs["images"]["cam_wrist"].dtype == np.uint8
        assert obs["images"]["tac_left"].shape == (24, 24, 3)
        assert obs["images"]["cam_high"].std() > 5                    # a real picture, not a blank frame


def test_recorder_writes_the_layout_resumes_and_refuses_truncated_files(tmp_path):
    out = str(tmp_path / "data")
    sim = sim_env.SimConfig()
    stats = record_demos.record("lift_bottle", [0], out, sim, workers=1)
    assert stats["recorded"] == 1 and stats["first_try"] == 1
    path = os.path.join(out, "lift_bottle", "episode_0.hdf5")
    ep = storage.read_episode(path)
    T, P = len(ep["qpos"]), len(ep["action_calls"])
    assert T == -(-P // 2) and ep["qpos"].shape == (T, 8) and ep["qpos"].dtype == np.float32
    assert ep["action"].shape == (T, 8) and ep["action_calls"].dtype == np.float32
    assert set(ep["images"]) == {"cam_high", "tac_left", "tac_right"}
    for frames in ep["images"].values():
        assert frames.dtype == np.uint8 and frames.ndim == 4 and frames.shape[0] == T and frames.shape[-1] == 3
    a = ep["attrs"]
    assert (a["task"], a["episode"], a["seed"], bool(a["success"])) == ("lift_bottle", 0, 0, True)
    assert (a["physics_hz"], a["control_hz"], a["frame_every"], a["num_calls"]) == (240, 10, 2, P)
    assert json.loads(a["cameras"]) == ["cam_high"] and json.loads(a["sim_config"]) == sim.to_dict()

    with open(os.path.join(out, "lift_bottle", "manifest.json")) as f:
        manifest = json.load(f)
    row = manifest["episodes"]["0"]
    assert row["seed"] == 0 and row["attempts"] == 1 and row["verified"] and row["frames"] == T
    assert row["sha256"] == storage.file_sha256(path) and row["calls"] == P
    assert not [n for n in os.listdir(os.path.dirname(path)) if n.endswith(".tmp")]

    again = record_demos.record("lift_bottle", [0], out, sim, workers=1)       # finished episodes are skipped
    assert again["done"] == 1 and again["recorded"] == 0

    broken = str(tmp_path / "broken.hdf5")
    shutil.copy(path, broken)
    with open(broken, "r+b") as f:
        f.truncate(os.path.getsize(broken) // 2)
    with pytest.raises(ValueError) as err:
        storage.read_episode(broken)
    assert "broken.hdf5" in str(err.value) and "\n" not in str(err.value)
    with pytest.raises(FileNotFoundError):
        storage.read_episode(str(tmp_path / "missing.hdf5"))


def test_manifest_of_another_configuration_is_refused(tmp_path):
    out = str(tmp_path)
    storage.write_manifest(out, {"task": "lift_can", "predicate_version": st.TASKS["lift_can"].predicate_version,
                            "sim_config": sim_env.SimConfig(image_size=(32, 32)).to_dict(), "episodes": {}})
    with pytest.raises(ValueError, match="sim_config"):
        record_demos.read_manifest(out, "lift_can", sim_env.SimConfig())


def test_cli_list_and_episode_parsing(capsys):
    assert record_demos.main(["--list"]) == 0
    printed = capsys.readouterr().out
    assert all(name in printed for name in ALL_TASKS)
    assert record_demos.parse_episodes("0-2,7") == [0, 1, 2, 7]
    with pytest.raises(ValueError, match="--episodes"):
        record_demos.parse_episodes("a-b")
    assert record_demos.main(["--task", "nope"]) == 2


def test_cli_gif_of_an_insertion_expert(tmp_path):
    """--gif: head camera beside the two tactile views (scaled to its height), one frame per stored frame."""
    from PIL import Image
    path = str(tmp_path / "hole.gif")
    assert record_demos.main(["--task", "insert_hole", "--episodes", "0", "--gif", path,
                    "--image-size", "32", "32", "--tactile-size", "16", "16"]) == 0
    with Image.open(path) as gif:
        assert gif.size == (3 * 3 * 32, 3 * 32)                      # three 32x32 views, scaled 3x
        shown_ms = 0
        for i in range(gif.n_frames):                                 # Pillow merges repeated frames, adding durations
            gif.seek(i)
            shown_ms += gif.info["duration"]
    with st.make_env("insert_hole") as env:
        calls = len(sim_env.run_expert(env, 0, render=False).action_calls)
    assert shown_ms == 200 * -(-calls // 2)                           # 0.2 s per stored frame (2 calls at 10 Hz)


def test_sim_config_round_trips_through_json():
    sim = sim_env.SimConfig(image_size=(48, 64), tactile=(24, 24))
    d = json.loads(json.dumps(sim.to_dict()))
    assert sim_env.SimConfig.from_dict(d).to_dict() == sim.to_dict()
    assert d["tactile"]["size"] == [24, 24] and sim.steps_per_call == 24


@pytest.mark.parametrize("task,seed", [("insert_hdmi", 2), ("put_shelf", 0)])   # differed by 84 / 3 levels
def test_recorded_frames_equal_what_a_rollout_renders(task, seed):
    """Demos render every 2nd call, rollouts every call: the stored frames must still be identical
    (the tactile markers' contact onset is tracked at every call in both)."""
    env = st.make_env(task)
    try:
        ep = sim_env.run_expert(env, seed=seed, render=True)
        obs = env.reset(seed)
        seen = {k: [v] for k, v in obs["images"].items()}
        for a in ep.action_calls[:-1]:
            for k, v in env.step(a, render=True)["images"].items():
                seen[k].append(v)
    finally:
        env.close()
    for name, frames in ep.images.items():
        np.testing.assert_array_equal(np.stack(seen[name][::2]), frames, err_msg=name)
    assert any(f.std() > 0 for f in ep.images["tac_left"][1:] - ep.images["tac_left"][0])   # contact was seen


def test_every_registered_task_is_trained_evaluated_reported_and_audited_under_all(monkeypatch):
    """One task list everywhere: `--task all` trains, evaluates and reports the registry's tasks in Table 1's
    order, each with its class's title and splits, and the audit reads each one's decisive bodies from its
    class; the controls are in none of them."""
    import evaluate
    import protocol
    import train
    from tools import audit
    tasks = list(st.TASKS)
    trained = []
    monkeypatch.setattr(train, "run_task", lambda args, preset, task, arms: trained.append(task))
    train.run(train.parse_args(["--arm", "act", "--task", "all"]))
    assert trained == tasks
    assert evaluate.checked_tasks(evaluate.parse_args(["--task", "all"])) == tasks
    assert protocol.TASK_NAMES == {t: st.TASKS[t].title for t in tasks} and all(protocol.TASK_NAMES.values())
    assert set(protocol.CONTROL_NAMES) == set(st.CONTROLS)
    for task in tasks:
        assert set(protocol.split_episodes(task)) == {"train", "dev", "eval"}
        assert st.TASKS[task].decisive, task
    assert set(audit.SHORTCUTS) | set(audit.UNAIMED) <= set(tasks)
    assert not set(st.CONTROLS) & set(protocol.TASK_NAMES)