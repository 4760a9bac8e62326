"""Each task's name is its test: the shortcuts a skeptical reviewer tried fail, successes persist, demos show the release.

Real pybullet physics throughout; the shortcut policies are in tools/audit.py
(`python -m tools.audit --seeds 0-9` counts them over more seeds).
"""
import math
import os
import subprocess
import sys
import time

import numpy as np
import pybullet as p
import pytest

import oracle
import presets
import record_demos
import sim_env
import sim_tasks as st
import storage
from conftest import write_demo_folder
from tools import audit

ALL_TASKS = tuple(st.TASKS)
RELEASE_TASKS = ("put_shelf", "lift_bottle", "lift_can")
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def envs():
    made = {}
    yield lambda name: made.setdefault(name, st.make_env(name))
    for env in made.values():
        env.close()


@pytest.mark.parametrize("task,name", [(t, n) for t, policies in audit.SHORTCUTS.items() for n in policies])
def test_shortcut_fails(envs, task, name):
    env = envs(task)
    for seed in (0, 1):
        ep = sim_env.run_expert(env, seed, render=False, policy=audit.SHORTCUTS[task][name](env))
        assert not ep.success and (len(ep.action_calls) == env.horizon or env.failed), f"{task}: {name}, seed {seed}"


def test_shortcuts_reach_what_version_1_counted(envs):
    """The shortcuts really do the thing version 1 accepted: a plug fully in the port but let go, a gripped
    key pulled on without turning (it stays in its seat)."""
    env = envs("insert_hdmi")
    sim_env.run_expert(env, 2, render=False, policy=audit.plug_dropped_from_the_hover_point(env))  # v3: seed 0's tips
    assert env.task.inserted(env) and not env.finger_contacts(env.scene["held"])
    env = envs("pull_out_key")
    sim_env.run_expert(env, 1, render=False, policy=audit.key_pulled_without_turning(env))
    theta, out = env.task.key_state(env)
    assert out <= env.task.seat_depth and abs(math.degrees(theta)) > 10.0   # the fingers slid up off the bow


def test_lock_holds_a_gripped_key_under_random_wrist_motion(envs):
    """Grip the key, then random joint targets around the grip while pulling up: it never leaves the lock's
    free space or its joint ranges (pybullet's joint limits alone let it turn to 4.4 rad here)."""
    env, task = envs("pull_out_key"), st.TASKS["pull_out_key"]
    rng = np.random.default_rng(0)
    env.reset(3, render=False)
    theta0, _ = task.key_state(env)
    for a in task.grasp_key(env):
        env.step(a, render=False)
    grip, moved = env.last_action.copy(), 0.0
    for i in range(60):
        a = grip.copy()
        a[:7] += rng.normal(0.0, 0.15, 7)
        a[1] -= 0.004 * i                                        # shoulder back: the hand rises, pulling
        env.step(a, render=False)
        theta, out = task.key_state(env)
        assert abs(theta) <= task.turn_limit and 0.0 <= out <= task.pull_limit
        assert out <= task.seat_depth or abs(math.degrees(theta)) <= task.unlock_deg + 1e-9
        moved = max(moved, abs(theta - theta0))
    assert math.degrees(moved) > 2.0 and not env.success()      # the wrist really worked the key


def test_fingers_twisting_a_seated_key_do_not_sink_into_it(envs):
    """The lock's stops are joint limits the solver pushes back with, not only a put-back of the key:
    twisting +-10 degrees while pulling (seed 0) sank the fingers 3.0 mm into the bow with the put-back
    alone, 0.8 mm with the limits (the gel saturates at 1.5 mm)."""
    env = envs("pull_out_key")
    env.reset(0, render=False)
    deepest = 0.0
    for a, _ in zip(audit.key_jiggled_out(env), range(100)):
        env.step(a, render=False)
        pts = p.getContactPoints(env.robot, env.scene["lock"], linkIndexB=env.task.PULL, physicsClientId=env.client)
        deepest = max([deepest] + [-pt[8] for pt in pts])
    assert 0.0 < deepest < 0.0025


@pytest.mark.parametrize("name", ALL_TASKS)
def test_random_actions_fail(envs, name):
    env = envs(name)
    rng = np.random.default_rng(1)
    home = np.array(sim_env.PANDA_HOME)

    def random_policy():
        while True:
            yield np.append(home + rng.normal(0.0, 0.3, 7), rng.uniform(0.0, 0.08)).astype(np.float32)

    assert not sim_env.run_expert(env, 0, render=False, policy=random_policy()).success


def test_success_needs_the_predicate_for_the_whole_dwell(envs):
    """A predicate that holds for fewer than dwell_calls consecutive calls is not a success."""
    env = envs("put_shelf_choice")
    env.reset(0, render=False)
    expert = env.task.expert(env)
    while not env.predicate() and env.calls < env.horizon:
        env.step(next(expert), render=False)
    assert env.predicate()
    first = env.calls
    for _ in range(env.dwell_calls // 2):
        env.step(next(expert), render=False)
        assert env.predicate() and not env.success()
    bottle, target = env.scene["bottle"], env.scene["target"]
    p.resetBasePositionAndOrientation(bottle, (target - (0.03, 0.0, 0.0)).tolist(), (0, 0, 0, 1),
                                      physicsClientId=env.client)                 # 3 cm out toward the opening
    env.step(env.last_action, render=False)
    assert env.streak == 0 and not env.success()
    p.resetBasePositionAndOrientation(bottle, target.tolist(), (0, 0, 0, 1), physicsClientId=env.client)
    while not env.success() and env.calls < env.horizon:
        env.step(env.last_action, render=False)
    assert env.calls - first > env.dwell_calls + env.dwell_calls // 2
    assert env.streak == env.dwell_calls


def test_demo_ends_when_the_success_has_persisted(envs):
    env = envs("insert_hole")
    ep = sim_env.run_expert(env, 0, render=False)
    assert ep.success and env.streak == env.dwell_calls
    env.reset(0, render=False)
    held = []
    for a in ep.action_calls:
        env.step(a, render=False)
        held.append(env.predicate())
    assert all(held[-env.dwell_calls:]) and not all(held[-env.dwell_calls - 1:])


def test_object_supported_by_the_hand_is_not_released(envs):
    """The bottle stands on its target with the open hand's palm resting on its top: no finger touches it,
    but it is not standing by itself."""
    env = envs("put_shelf_choice")
    env.reset(0, render=False)
    bottle, target, task = env.scene["bottle"], env.scene["target"], env.task
    p.resetBasePositionAndOrientation(bottle, target.tolist(), (0, 0, 0, 1), physicsClientId=env.client)
    top = target[2] + task.height / 2
    q = env.ik((target[0], target[1], top - 0.041), sim_env.top_down(math.pi / 2))   # palm ~1 mm into the top
    for j, v in zip(sim_env.PANDA_ARM_JOINTS, q):
        p.resetJointState(env.robot, j, float(v), physicsClientId=env.client)
    for _ in range(5):
        env.step(sim_env.action(q, sim_env.PANDA_MAX_WIDTH), render=False)
    assert not env.finger_contacts(bottle) and env.touching(env.robot, bottle)   # the palm, not a finger
    pos, _ = env.body_pose(bottle)
    assert np.all(np.abs(pos - target) < task.tol) and sim_env.tilt_deg(env, bottle) < task.max_tilt
    assert not env.released(bottle) and not env.predicate()


@pytest.mark.parametrize("name", RELEASE_TASKS)
def test_demos_go_on_after_the_release(envs, name):
    """The release is not the demo's last action: the expert lets go and retreats while the dwell runs.

    The predicate can hold from the release call itself, so at least dwell_calls - 1 calls follow it.
    """
    env = envs(name)
    for seed in (0, 1):
        ep = sim_env.run_expert(env, seed, render=False)
        after = audit.calls_after_release(ep.action_calls)
        assert ep.success and after is not None and after >= env.dwell_calls - 1, f"{name} seed {seed}: {after}"


def test_a_knocked_off_object_lands_on_the_floor(envs):
    env = envs("lift_can")
    env.reset(0, render=False)
    p.resetBasePositionAndOrientation(env.scene["can"], (1.4, 0.0, 0.3), (0, 0, 0, 1), physicsClientId=env.client)
    for _ in range(20):
        env.step(env.last_action, render=False)
    z = env.body_pose(env.scene["can"])[0][2]
    assert sim_env.FLOOR_Z < z < sim_env.FLOOR_Z + 0.1 and env.body_speed(env.scene["can"]) < 0.05


# ----------------------------------------------------------------------------- the recorder's reliability

def test_identical_content_gives_identical_files(tmp_path, envs):
    env = envs("lift_can")
    ep = sim_env.run_expert(env, 0, render=True)
    a, b = str(tmp_path / "a.hdf5"), str(tmp_path / "b.hdf5")
    record_demos.write_episode(a, ep, 0, env.sim, env.task)
    time.sleep(1.1)                                                   # HDF5 stamps times in whole seconds
    record_demos.write_episode(b, ep, 0, env.sim, env.task)
    assert storage.file_sha256(a) == storage.file_sha256(b)
    np.testing.assert_array_equal(storage.read_episode(a)["action_calls"], ep.action_calls)


def test_stale_temp_files_are_removed_and_a_rehashed_truncated_file_is_re_recorded(tmp_path, capsys):
    out = str(tmp_path / "data")
    record_demos.record("lift_bottle", [0], out, sim_env.SimConfig(), workers=1)
    folder = os.path.join(out, "lift_bottle")
    stale = os.path.join(folder, "episode_7.hdf5.abc123.tmp")
    with open(stale, "wb") as f:
        f.write(b"half a file")
    path = os.path.join(folder, "episode_0.hdf5")
    with open(path, "r+b") as f:
        f.truncate(os.path.getsize(path) // 2)
    manifest = record_demos.read_manifest(out, "lift_bottle", sim_env.SimConfig())
    manifest["episodes"]["0"]["sha256"] = storage.file_sha256(path)    # someone "fixed" the hash
    storage.write_manifest(out, manifest)
    again = record_demos.record("lift_bottle", [0], out, sim_env.SimConfig(), workers=1)
    assert again["recorded"] == 1 and not os.path.exists(stale)
    assert "removed 1 temp file" in capsys.readouterr().out
    assert record_demos.is_finished(out, "lift_bottle", record_demos.read_manifest(out, "lift_bottle", sim_env.SimConfig())["episodes"]["0"])
    with record_demos.recorder_lock(out, "lift_bottle"):                        # a second recorder on the same task waits its turn
        with pytest.raises(ValueError, match="another recorder"):
            record_demos.record("lift_bottle", [1], out, sim_env.SimConfig(), workers=1)


def test_bad_command_lines_get_one_line_errors(capsys):
    assert record_demos.main(["--task", "put_shelf", "--image-size", "0", "0", "--out", "/nonexistent"]) == 2
    assert record_demos.main(["--task", "put_shelf", "--episodes", "5-2", "--out", "/nonexistent"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "image_size (0, 0)" in err[0] and "reversed" in err[1] and "2-5" in err[1]
    import evaluate
    assert evaluate.main(["--task", "put_shelf", "--max-calls", "5", "--conditions", "act"]) == 2
    assert "persist 10 calls" in capsys.readouterr().err
    run = subprocess.run([sys.executable, "train.py", "--arm", "act", "--workers", "0", "--data", "/nonexistent"],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert run.returncode != 0 and "--workers 0" in run.stderr.strip().splitlines()[-1]


def test_hint_after_a_missing_demo_names_the_preset(tmp_path):
    """Demos at the smoke preset's sizes: the hint must re-record at those sizes, not the recorder's default."""
    import train
    smoke = presets.PRESETS["smoke"]
    data = write_demo_folder(tmp_path, "put_shelf", [0], image_size=smoke.image_size, tactile_size=smoke.tactile_size)
    with pytest.raises(ValueError) as err:
        train.load_demos(data, "put_shelf", [0, 1], smoke)
    assert "episode 1" in str(err.value) and "--preset smoke" in str(err.value)
    with pytest.raises(ValueError) as err:                            # the oracle's pairing: the manifest's sizes
        oracle.load_reference(data, "put_shelf", 1, 1001, oracle.OracleConfig(n_future=smoke.afm.n_future))
    assert "--image-size 32 32 --tactile-size 32 32" in str(err.value)
