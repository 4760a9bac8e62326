"""Task version 3 (UniVTAC's episodes): an unrecorded pre_move, a per-episode in-hand pose, early stops.

Every task whose predicate_version is "3" is checked here, so a task moved to
version 3 gets these checks by changing its class alone. Real pybullet
physics, headless.
"""
import copy

import numpy as np
import pybullet as p
import pytest

import record_demos
import sim_env
import sim_tasks as st

V3_TASKS = tuple(name for name, task in st.TASKS.items() if task.predicate_version == "3")
IN_HAND = tuple(name for name in V3_TASKS if isinstance(st.TASKS[name], st.InsertionTask))   # held by its hole
SWING_UP = tuple(name for name in V3_TASKS if isinstance(st.TASKS[name], st.SwingUp))        # Lift Bottle, Lift Can


@pytest.fixture(scope="module")
def envs():
    made = {name: st.make_env(name) for name in V3_TASKS}
    yield made
    for env in made.values():
        env.close()


def test_some_task_is_on_version_3():
    assert "insert_hdmi" in IN_HAND


@pytest.mark.parametrize("name", IN_HAND)
def test_first_frame_holds_the_object_in_both_pads_at_the_drawn_start(envs, name):
    """pre_move runs inside reset: no call is counted, both fingers touch the object, and its tip sits
    where the episode's draw put it (start_standoff before the mouth along the hole axis, or straight above
    it when the start is upright, start_offset off that line)."""
    env = envs[name]
    task = env.task
    for seed in (0, 1):
        env.reset(seed, render=False)
        s = env.scene
        assert env.calls == 0 and not env.predicate() and not env.failed
        assert env.finger_contacts(s["held"]) == {9, 10}
        R = sim_env.frame_axes(s["hole_orn"] if task.start_aligned else (0.0, 0.0, 0.0, 1.0))
        rel = (sim_env.point_in_world(env, s["held"], task.tip_local) - s["mouth"]) @ R   # start frame
        np.testing.assert_allclose(rel[:2], s["start_offset"], atol=0.001)
        assert rel[2] == pytest.approx(task.start_standoff, abs=0.001)
        assert task.start_offset_min <= min(abs(v) for v in s["start_offset"])
        assert max(abs(v) for v in s["start_offset"]) <= task.start_offset
        assert abs(np.degrees(s["start_pitch"])) <= task.start_pitch_deg
        assert s["start_depth"] == pytest.approx(s["start_grasp"], abs=0.0015)   # the drawn grasp depth, measured


@pytest.mark.parametrize("name", IN_HAND)
def test_two_seeds_give_other_in_hand_poses(envs, name):
    """The draws (pitch, offsets, grasp depth) differ, and so does the object's pose in the hand (what the
    pads feel)."""
    env = envs[name]
    draws, poses = [], []
    for seed in (0, 2):
        env.reset(seed, render=False)
        s = env.scene
        draws.append((s["start_pitch"], s["start_offset"], s["start_grasp"]))
        pos, orn = sim_env.held_offset(env, s["held"])
        poses.append((np.asarray(pos), np.asarray(orn)))
    assert draws[0] != draws[1]
    (pos0, orn0), (pos1, orn1) = poses
    angle = np.degrees(np.linalg.norm(sim_env.rotation_error(orn0, orn1)))
    assert angle > 1.0 or np.linalg.norm(pos0 - pos1) > 0.0005


@pytest.mark.parametrize("name", IN_HAND)
def test_pre_move_is_deterministic_and_unrecorded(envs, name):
    """The demo holds only the recorded part (fewer calls than the horizon), replays bitwise from the
    seed, and the same seed gives the same first frame whatever the env ran before."""
    env = envs[name]
    env.reset(3, render=False)
    first, mouth = env.state_vector(), env.scene["mouth"].copy()
    sim_env.run_expert(env, 7, render=False)
    assert not np.array_equal(env.scene["mouth"], mouth)                 # the seed sets the scene
    env.reset(3, render=False)
    np.testing.assert_array_equal(env.state_vector(), first)
    ep = sim_env.run_expert(env, 3, render=False)
    assert ep.success and len(ep.action_calls) < env.horizon
    assert record_demos.verify(name, env.sim, ep)


@pytest.mark.parametrize("name", IN_HAND)
def test_predicate_true_at_the_expert_end_and_false_after_a_slip(envs, name):
    """The expert's final state passes; the same state fails once the grasp reference says the object
    slid slip_tol in the hand since the first frame (the version 3 held clause)."""
    env = envs[name]
    assert sim_env.run_expert(env, 0, render=False).success and env.predicate()
    env.scene["start_depth"] = env.task.grasp_depth_now(env) - 1.1 * env.task.slip_tol   # as if 1.1 slip_tol slid
    assert not env.predicate()


@pytest.mark.parametrize("name", V3_TASKS)
def test_expert_succeeds_on_19_of_20_seeds(envs, name):
    env = envs[name]
    wins = sum(sim_env.run_expert(env, seed, render=False).success for seed in range(20))
    assert wins >= 19, f"{name}: the expert succeeded on {wins}/20 seeds"


@pytest.mark.parametrize("name", [n for n in IN_HAND if st.TASKS[n].early_slip is not None])
def test_a_slip_in_the_hand_stops_the_episode_as_a_failure(envs, name):
    """UniVTAC's early stop: the held object moved along its axis in the hand by more than early_slip (here
    teleported 1.25x that far down) ends the episode at the next call."""
    env = envs[name]
    env.reset(0, render=False)
    s = env.scene
    pos, orn = env.body_pose(s["held"])
    axis = sim_env.frame_axes(orn)[:, 2]
    p.resetBasePositionAndOrientation(s["held"], (pos - 1.25 * env.task.early_slip * axis).tolist(), orn.tolist(),
                                      physicsClientId=env.client)
    env.step(env.last_action, render=False)
    assert env.failed and env.finished() and not env.success()
    assert env.task.outcome(env) == {"early_stop": True}


def test_an_early_stop_ends_the_episode_as_a_failure():
    """Env.finished stops the recorder's loop the call the task's early stop fires; the record says so."""
    task = copy.copy(st.TASKS["insert_hdmi"])
    task.early_stop = lambda env: env.calls >= 3
    with sim_env.Env(task, sim_env.SimConfig()) as env:
        ep = sim_env.run_expert(env, 0, render=False)
        assert not ep.success and len(ep.action_calls) == 3
        assert env.failed and env.finished() and task.outcome(env) == {"early_stop": True}
        env.reset(0, render=False)
        assert not env.failed and not env.finished()


def test_an_unaimed_push_fails_where_the_draw_put_the_plug_3_mm_off():
    """Insert HDMI's start offset matters: pushing straight down from the first frame (tools.audit's
    UNAIMED policy) fails on seeds 1 and 2, drawn 3.3 mm and 4.4 mm off the port axis."""
    from tools import audit
    with st.make_env("insert_hdmi") as env:
        for seed in (1, 2):
            ep = sim_env.run_expert(env, seed, render=False, policy=audit.UNAIMED["insert_hdmi"]["push without aiming"](env))
            assert not ep.success and max(abs(v) for v in env.scene["start_offset"]) > 0.003, seed


def test_insert_hole_leans_either_way_and_a_fixed_lean_wins_only_its_half():
    """The hole's 30 degree lean is drawn toward or away from the robot; the expert run as if it always leaned
    toward the robot (tools.audit's UNAIMED policy) succeeds exactly where the draw says so."""
    from tools import audit
    policy = audit.UNAIMED["insert_hole"]["always lean toward the robot"]
    with st.make_env("insert_hole") as env:
        leans = {}
        for seed in (4, 5, 6, 8):                     # leans -1, +1, -1, +1
            ep = sim_env.run_expert(env, seed, render=False, policy=policy(env))
            leans[seed] = env.scene["lean"]
            axis = sim_env.frame_axes(env.scene["hole_orn"])[:, 2]
            assert np.degrees(np.arccos(axis[2])) == pytest.approx(30.0) and np.sign(-axis[0]) == leans[seed]
            assert ep.success == (leans[seed] > 0), seed
        assert set(leans.values()) == {-1.0, 1.0}


def test_insert_tube_jams_on_its_offset_first_push_and_re_aims():
    """UniVTAC's Insert Tube: the first push starts 1-4 mm off the slot axis (1 mm clearance a side). Pushed
    hard (25 N) and never re-aimed it fails on seed 0 and slides in on seed 3 (the mouth's edge funnels it);
    the expert's blind push stops at 8 N, backs off and re-aims, and succeeds on both, seed 3's demo longer
    than the one push."""
    from tools import audit
    straight_on = audit.UNAIMED["insert_tube"]["push straight on, no re-aim"]
    with st.make_env("insert_tube") as env:
        pushed = [sim_env.run_expert(env, seed, render=False, policy=straight_on(env)) for seed in (0, 3)]
        assert [ep.success for ep in pushed] == [False, True]
        experts = [sim_env.run_expert(env, seed, render=False) for seed in (0, 3)]
    assert all(ep.success for ep in experts)
    assert len(experts[1].action_calls) > len(pushed[1].action_calls) + 5      # the jam and the re-aim are in the demo


def test_pull_out_key_starts_with_the_key_held_in_its_lock_at_the_drawn_grasp(envs):
    """Version 3: the first frame holds the key's bow in both pads, the key still seated and turned
    U(-90, -45) degrees, gripped the drawn U(10, 15) mm below the bow's top; two seeds differ in both."""
    env, task = envs["pull_out_key"], st.TASKS["pull_out_key"]
    grips = []
    for seed in (0, 1):
        env.reset(seed, render=False)
        s = env.scene
        theta, out = task.key_state(env)
        assert env.calls == 0 and out < task.seat_depth and -92.0 <= np.degrees(theta) <= -43.0   # the grasp turns it a little
        assert env.finger_contacts(s["lock"], link=task.PULL) == {9, 10}
        assert 0.010 <= s["grasp_depth"] <= 0.015 and 0.09 <= s["over_rotate"] <= 0.16
        bow_top = task.key_position(env)[2] + 0.005 + 2 * task.bow_half[2]
        assert bow_top - env.link_pose()[0][2] == pytest.approx(s["grasp_depth"], abs=0.002)
        grips.append((s["grasp_depth"], theta))
    assert grips[0][0] != grips[1][0] and grips[0][1] != grips[1][1]


def test_pull_out_key_fails_when_let_go_and_stops_when_the_hand_leaves_the_key(envs):
    """The expert's end passes and stops passing once the gripper opens; pulling the unturned key (the
    lock holds it) takes the hand off the bow, UniVTAC's early stop."""
    from tools import audit
    env, task = envs["pull_out_key"], st.TASKS["pull_out_key"]
    assert sim_env.run_expert(env, 0, render=False).success and env.predicate()
    for a in sim_env.release(env):
        env.step(a, render=False)
    assert not env.predicate()
    ep = sim_env.run_expert(env, 0, render=False, policy=audit.SHORTCUTS["pull_out_key"]["pull without turning"](env))
    assert not ep.success and env.failed and len(ep.action_calls) < env.horizon
    assert task.outcome(env) == {"early_stop": True}


def test_put_shelf_starts_with_the_bottle_held_at_the_drawn_grasp(envs):
    """Version 3: the first frame holds the standing bottle in both pads, gripped the drawn U(0.11, 0.12) m
    over its base with the hand pitched the drawn U(+-10) degrees about the finger axis; two seeds differ
    in both, and so does the bottle's pose in the hand."""
    env, task = envs["put_shelf"], st.TASKS["put_shelf"]
    draws, poses = [], []
    for seed in (0, 1):
        env.reset(seed, render=False)
        s = env.scene
        assert env.calls == 0 and not env.predicate() and not env.failed
        assert env.finger_contacts(s["bottle"]) == {9, 10} and sim_env.tilt_deg(env, s["bottle"]) < 2.0
        assert 0.11 <= s["start_grasp"] <= 0.12 and abs(np.degrees(s["start_pitch"])) <= 10.0
        base = sim_env.point_in_world(env, s["bottle"], (0.0, 0.0, -task.height / 2))
        ee, orn = env.link_pose()
        assert ee[2] - base[2] == pytest.approx(s["start_grasp"], abs=0.003)
        hand_down = -sim_env.frame_axes(orn)[:, 2]                      # the hand's approach axis, pitched
        assert np.degrees(np.arccos(hand_down[2])) == pytest.approx(abs(np.degrees(s["start_pitch"])), abs=1.0)
        draws.append((s["start_grasp"], s["start_pitch"]))
        poses.append(sim_env.held_offset(env, s["bottle"]))
    assert draws[0][0] != draws[1][0] and draws[0][1] != draws[1][1]
    (pos0, orn0), (pos1, orn1) = poses
    assert np.degrees(np.linalg.norm(sim_env.rotation_error(orn0, orn1))) > 1.0


def test_put_shelf_needs_the_swing_and_its_predicate_fails_near_misses(envs):
    """The expert's demo holds the swing (the bottle tilted with the hand, then hanging upright again in the
    loosened grip); its final state passes; the same state fails with the bottle 3 cm toward the opening or
    tilted 20 degrees; placing the bottle as it hangs tilted, without the swing, fails (tools.audit)."""
    from tools import audit
    env, task = envs["put_shelf"], st.TASKS["put_shelf"]
    env.reset(0, render=False)
    tilts, expert = [], task.expert(env)
    while not env.finished():
        env.step(next(expert), render=False)
        tilts.append(sim_env.tilt_deg(env, env.scene["bottle"]))
    assert env.success() and env.predicate()
    peak = int(np.argmax(tilts))
    assert tilts[peak] > 45.0 and min(tilts[peak:]) < task.max_tilt
    bottle, target = env.scene["bottle"], env.scene["target"]
    for pos, orn in ((target - (0.03, 0.0, 0.0), (0, 0, 0, 1)), (target, p.getQuaternionFromEuler((0.35, 0, 0)))):
        p.resetBasePositionAndOrientation(bottle, list(pos), list(orn), physicsClientId=env.client)
        assert not env.predicate()
    ep = sim_env.run_expert(env, 0, render=False, policy=audit.bottle_placed_tilted(env))
    assert not ep.success


@pytest.mark.parametrize("name", [n for n in V3_TASKS if getattr(st.TASKS[n], "early_press", None)])
def test_a_pad_pressed_deeper_than_3_mm_stops_the_episode(envs, name):
    """UniVTAC's early stop on a crushing press (Put Shelf, Lift Can): a fixed block reaching 4 mm past the
    left pad's gel surface (teleported there, a collision pass run) is a press the early stop reads, and it
    is gone with the block. That Env.step turns an early stop into a failure that ends the episode:
    test_an_early_stop_ends_the_episode_as_a_failure."""
    env, task = envs[name], st.TASKS[name]
    env.reset(0)                                                 # rendered: the sensors are attached
    assert env.pad_press() < task.early_press and not task.early_stop(env)   # the first frame's own press
    centre, _ = env.tactile_sensors[0].pad_frame()
    block = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.004] * 3, physicsClientId=env.client)
    body = p.createMultiBody(0, block, -1, centre.tolist(), physicsClientId=env.client)   # 4 mm each way
    p.performCollisionDetection(physicsClientId=env.client)
    assert env.pad_press() == pytest.approx(0.004, abs=0.001) and task.early_stop(env)
    p.removeBody(body, physicsClientId=env.client)
    p.performCollisionDetection(physicsClientId=env.client)
    assert not task.early_stop(env)


@pytest.mark.parametrize("name", SWING_UP)
def test_swing_up_starts_open_around_the_lying_object_and_the_pitch_sets_the_in_hand_pose(envs, name):
    """Version 3 (UniVTAC's Lift Bottle and Lift Can): the first frame has the object lying and the fingers
    open around it (no pad touches it), the grasp point over the spot grasp_from_base along its axis, the
    hand pitched within the drawn range; once the expert's light grip closes, the object's pose in the hand
    differs between two seeds by about the difference of their pitches."""
    env, task = envs[name], st.TASKS[name]
    pitches, poses = [], []
    for seed in (0, 1):
        env.reset(seed, render=False)
        s, held = env.scene, env.scene["held"]
        assert env.calls == 0 and not env.finger_contacts(held) and not env.failed and not env.predicate()
        assert abs(sim_env.axis_z(env, held)[2]) < 0.05
        base, top = task.base(env), sim_env.point_in_world(env, held, (0.0, 0.0, task.height / 2))
        g = base + (top - base) * task.grasp_from_base / task.height
        g[2] = max(g[2] - task.grasp_below_axis, task.min_grasp_z)
        np.testing.assert_allclose(env.link_pose()[0], g, atol=0.006)
        assert task.pitch_deg[0] <= np.degrees(s["start_pitch"]) <= task.pitch_deg[1]
        for a in sim_env.close_lightly(env, held, task.grip_n):
            env.step(a, render=False)
        assert env.finger_contacts(held) == {9, 10}
        pitches.append(s["start_pitch"])
        poses.append(sim_env.held_offset(env, held)[1])
    turn = np.degrees(np.linalg.norm(sim_env.rotation_error(*poses)))
    assert turn == pytest.approx(abs(np.degrees(pitches[0] - pitches[1])), abs=2.5) and turn > 1.0


@pytest.mark.parametrize("name", SWING_UP)
def test_swing_up_predicate_true_at_the_expert_end_and_false_lifted_or_tilted(envs, name):
    """The expert's final state passes; the same state fails with the object 2 cm off the table or tilted
    20 degrees, and passes again set back upright on the table."""
    env = envs[name]
    assert sim_env.run_expert(env, 0, render=False).success and env.predicate()
    held = env.scene["held"]
    pos, orn = env.body_pose(held)
    for centre, tilt in ((pos + (0.0, 0.0, 0.02), orn), (pos, p.getQuaternionFromEuler((0.35, 0, 0)))):
        p.resetBasePositionAndOrientation(held, list(centre), list(tilt), physicsClientId=env.client)
        assert not env.predicate()
    p.resetBasePositionAndOrientation(held, list(pos), list(orn), physicsClientId=env.client)
    assert env.predicate()


def test_lift_bottle_fails_short_of_its_target(envs):
    """Lift Bottle's place clause: the expert's final state with the bottle standing 3 cm short of the
    target (toward the robot) fails, and passes at the target."""
    env, task = envs["lift_bottle"], st.TASKS["lift_bottle"]
    assert sim_env.run_expert(env, 0, render=False).success
    b, target = env.scene["bottle"], env.scene["target"]
    up = np.array([0.0, 0.0, task.height / 2])
    p.resetBasePositionAndOrientation(b, list(target + up - (0.03, 0.0, 0.0)), [0, 0, 0, 1], physicsClientId=env.client)
    assert not env.predicate()
    p.resetBasePositionAndOrientation(b, list(target + up), [0, 0, 0, 1], physicsClientId=env.client)
    assert env.predicate()


def test_lift_bottle_stops_when_the_bottle_still_lies_at_60_percent_of_the_horizon(envs):
    """UniVTAC's early stop: a policy that never lifts the bottle ends at 60 % of the horizon, a failure."""
    env, task = envs["lift_bottle"], st.TASKS["lift_bottle"]
    ep = sim_env.run_expert(env, 0, render=False, policy=sim_env.hold_still(env))
    assert not ep.success and env.failed and len(ep.action_calls) == int(np.ceil(task.lying_after * env.horizon))
    assert task.outcome(env) == {"early_stop": True}


def test_lift_can_stops_when_the_upright_can_slides_5_cm_in_the_hand(envs):
    """UniVTAC's slip early stop: with the can in both pads and turned upright about the pads' contact line,
    a grasp point 1.1 x early_slip along the axis from where the pads first both touched the can stops the
    episode; where it was, it does not."""
    env, task = envs["lift_can"], st.TASKS["lift_can"]
    env.reset(0, render=False)
    s, can = env.scene, env.scene["can"]
    for move in (task.swing(env), sim_env.grasp(env, can)):      # each generator reads the state as it goes
        for a in move:
            env.step(a, render=False)
    assert env.finger_contacts(can) == {9, 10} and s["grip_at"] is not None and not env.failed
    ee, _ = env.link_pose()
    pos, orn = env.body_pose(can)
    ax = sim_env.axis_z(env, can)
    turn = sim_env.rotate_about(orn, s["lateral"], float(np.arctan2(-ax[0], ax[2])))   # axis straight up
    R = sim_env.frame_axes(turn) @ sim_env.frame_axes(orn).T
    p.resetBasePositionAndOrientation(can, list(ee + R @ (pos - ee)), list(turn), physicsClientId=env.client)
    p.performCollisionDetection(physicsClientId=env.client)
    assert task.upright(env) and env.finger_contacts(can) == {9, 10} and not task.early_stop(env)
    s["grip_at"] = task.grip_along(env) - 1.1 * task.early_slip
    assert task.early_stop(env)
