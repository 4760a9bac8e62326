"""train.py: the protocol (param groups, schedule, clipping), checkpoints, resume, refusals and DDP."""
from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

import act
import evaluate as ev
import oracle
import presets
import protocol
import sim_tasks
import speedups
import storage
import train
from conftest import write_demo_folder

TASK = "put_shelf"
SMOKE = presets.PRESETS["smoke"]
EPISODES = [0, 1]
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """Demos + a baseline checkpoint shared by the tests of this module."""
    root = tmp_path_factory.mktemp("train")
    torch.set_num_threads(1)
    data = write_demo_folder(root / "data", TASK, EPISODES, image_size=SMOKE.image_size,
                             tactile_size=SMOKE.tactile_size)
    runs = str(root / "runs")
    base = train.train("act", TASK, SMOKE, data, runs, episodes=EPISODES, log=lambda *_: None)
    return data, runs, base


def test_baseline_checkpoint_carries_its_provenance(trained):
    data, runs, base = trained
    ckpt = storage.load_checkpoint(base, "act", TASK, "smoke")
    assert ckpt["step"] == SMOKE.act_steps
    assert ckpt["data"]["train_episodes"] == EPISODES and len(ckpt["data"]["demos_sha256"]) == 64
    assert ckpt["code_version"] == storage.code_version()
    assert ckpt["act_config"]["hidden_dim"] == SMOKE.act.hidden_dim and ckpt["preset_config"]["name"] == "smoke"
    # normalisation comes from the training split only: recompute it from the files
    demos, _ = train.load_demos(data, TASK, EPISODES, SMOKE)
    np.testing.assert_allclose(ckpt["norm"]["action_mean"], train.norm_stats(demos)["action_mean"], rtol=1e-6)
    assert "optimizer" not in ckpt        # final.pt is the model; resume.pt holds the optimiser


def test_afm_family_trains_from_the_baseline_and_logs_diagnostics(trained):
    data, runs, base = trained
    final = train.train("afm", TASK, SMOKE, data, runs, episodes=EPISODES, log=lambda *_: None)
    ckpt = storage.load_checkpoint(final, "afm", TASK, "smoke")
    base_ckpt = storage.load_checkpoint(base, "act")
    assert ckpt["baseline_sha256"] == train.storage.file_sha256(base) and base_ckpt["baseline_sha256"] is None
    # the frozen current encoders are exactly the baseline's after training
    for k, v in base_ckpt["model"].items():
        if k.startswith(("current_cams.", "current_tacs.", "state_proj.")):
            assert torch.equal(v, ckpt["model"][k]), k
    lines = [json.loads(ln) for ln in open(os.path.join(os.path.dirname(final), "log.jsonl"))]
    assert [ln["step"] for ln in lines] == [1, 2, 4]
    last = lines[-1]
    assert {"loss", "grad_norm", "lr", "slot_abs_cos", "attn_entropy/H", "gate/s1", "gate/temporal_L"} <= set(last)
    assert lines[0]["lr"] == {"default": SMOKE.lr, "gates": SMOKE.gate_lr}


def test_future_loss_compares_the_own_future_with_a_donors(trained, capsys):
    from tools import future_loss
    data, runs, _ = trained
    train.train("afm", TASK, SMOKE, data, runs, episodes=EPISODES, log=lambda *_: None)   # no-op if trained
    assert future_loss.donors([0, 1, 0, 2], 4) == [1, 2, 3, 0]                  # next demo of another goal
    assert future_loss.donors([0, 1, 0, 2], 4, same_goal=True) == [2, 2, 0, 0]  # of the same goal, else next
    assert future_loss.donors(None, 3) == [1, 2, 0]
    policy, norm, _ = future_loss.load(runs, "smoke", TASK, "afm", 0)
    demos, _ = train.load_demos(data, TASK, EPISODES, SMOKE)
    cached = future_loss.cached_inputs(policy, demos)
    own = future_loss.sample_losses(policy, demos, norm, cached, None)
    # per-sample means average to Eq. 12 over one batch of every frame
    items = [(i, t) for i, d in enumerate(demos) for t in range(d.T)]
    b = train.make_batch(demos, items, policy.cfg.streams, norm, policy.cfg.chunk_size, *cached)
    with torch.no_grad():
        out = policy(b["qpos"], b["images"], future_features=b["future_features"], current=b["current"])
    assert np.concatenate(own).mean() == pytest.approx(policy.loss(out, b["actions"], b["is_pad"])["l1"].item(),
                                                       rel=1e-5)
    itself = future_loss.sample_losses(policy, demos, norm, cached, [0, 1])
    swapped = future_loss.sample_losses(policy, demos, norm, cached, [1, 0])
    assert all(np.array_equal(a, b) for a, b in zip(own, itself))
    assert not all(np.array_equal(a, b) for a, b in zip(own, swapped))          # the gates opened a little
    assert future_loss.main(["--task", TASK, "--preset", "smoke", "--data", data, "--runs", runs,
                             "--episodes", "0-1", "--against", "none"]) == 0
    printed = capsys.readouterr().out
    assert "afm, own future" in printed and "afm, donor: next demo" in printed


def test_param_groups_schedule_and_clipping_follow_the_paper():
    paper = presets.PRESETS["paper"]
    model = act.ACTPolicy.from_baseline(act.ACTPolicy(train.act_config(SMOKE, TASK), "act"), "afm",
                                        train.afm_config(SMOKE, "afm"))
    opt, sched = train.build_optimizer(model, train.stage(paper, "afm"))
    groups = {g["name"]: g for g in opt.param_groups}
    assert (groups["default"]["lr"], groups["default"]["weight_decay"]) == (1e-5, 1e-4)
    assert (groups["gates"]["lr"], groups["gates"]["weight_decay"]) == (1e-3, 0.0)
    assert len(groups["gates"]["params"]) == 4                  # 12 slot gates (one tensor) + three g_m
    frozen = {id(p) for m in model.frozen_modules() for p in m.parameters()}
    assert frozen and not frozen & {id(p) for g in opt.param_groups for p in g["params"]}
    lambdas = train.lr_lambdas(train.stage(paper, "afm", steps=2000), opt.param_groups)
    for g, f in zip(opt.param_groups, lambdas):
        assert f(0) == 1.0
        assert g["lr"] * f(2000) == pytest.approx(1e-6)          # cosine to 1e-6 for both groups
        assert g["lr"] * f(1000) == pytest.approx(1e-6 + (g["lr"] - 1e-6) / 2)
    assert train.lr_lambdas(train.stage(paper, "act"), opt.param_groups)[0](3999) == 1.0   # baseline: constant
    for p in model.parameters():
        p.grad = torch.full_like(p, 10.0) if p.requires_grad else None
    before = train.optimizer_step(opt, sched, clip=1.0)
    after = torch.norm(torch.stack([p.grad.norm() for g in opt.param_groups for p in g["params"]]))
    assert before > 100 and after == pytest.approx(1.0, rel=1e-3)


def test_unclipped_baseline_step_skips_the_norm_on_unlogged_steps_and_changes_no_bit():
    def step(measure: bool | None):
        torch.manual_seed(0)
        net = torch.nn.Sequential(torch.nn.Linear(6, 5), torch.nn.Linear(5, 3))
        opt = torch.optim.AdamW(net.parameters(), lr=1e-3, fused=True)
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0)
        net(torch.randn(4, 6)).square().sum().backward()
        if measure is None:                                   # the old step: clip_grad_norm_ to infinity
            norm = torch.nn.utils.clip_grad_norm_(list(net.parameters()), float("inf")).item()
            opt.step()
        else:
            norm = train.optimizer_step(opt, sched, clip=None, measure=measure)
        return norm, [p.detach().clone() for p in net.parameters()]
    (old_norm, old), (norm, logged), (skipped, unlogged) = step(None), step(True), step(False)
    assert norm == old_norm > 0 and skipped is None
    assert all(torch.equal(a, b) and torch.equal(a, c) for a, b, c in zip(old, logged, unlogged))


def contiguous(obj):
    """obj with every tensor in it contiguous: a checkpoint as train.py wrote it before conv_weights_in_run_layout."""
    if isinstance(obj, dict):
        return {k: contiguous(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [contiguous(v) for v in obj]
    return obj.contiguous() if torch.is_tensor(obj) else obj


def test_logged_grad_norm_sums_channels_last_gradients_in_the_contiguous_order():
    """The baseline's logged norm is the one its contiguous weights gave before conv_weights_in_run_layout, to the
    last bit: a channels-last gradient summed in its own memory order differs (here in the 7th digit)."""
    torch.manual_seed(0)
    conv = torch.nn.Conv2d(128, 256, 3, bias=False).to(memory_format=torch.channels_last)
    conv.weight.grad = torch.randn(256, 128, 3, 3).contiguous(memory_format=torch.channels_last)
    contiguous_norm = torch.nn.utils.get_total_norm([conv.weight.grad.contiguous()]).item()
    assert torch.nn.utils.get_total_norm([conv.weight.grad]).item() != contiguous_norm
    opt = torch.optim.AdamW(conv.parameters(), lr=1e-3, fused=True)
    assert train.optimizer_step(opt, torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0), clip=None) == contiguous_norm


def uninterrupted_and_resumed(arm: str, preset, data: str, root, monkeypatch, old_layout: bool = False
                              ) -> tuple[str, str]:
    """final.pt of an uninterrupted run in root/full and of a run killed after its step-2 resume.pt (with
    old_layout, written with contiguous tensors) and resumed, in root/cut."""
    quiet = dict(episodes=EPISODES, log=lambda *_: None)
    full = train.train(arm, TASK, preset, data, str(root / "full"), **quiet)
    real_save = storage.save_checkpoint

    def save_then_die(obj, path):
        cut = obj.get("step") == 2 and path.endswith("resume.pt")
        real_save(contiguous(obj) if cut and old_layout else obj, path)
        if cut:
            raise KeyboardInterrupt
    monkeypatch.setattr(storage, "save_checkpoint", save_then_die)
    with pytest.raises(KeyboardInterrupt):
        train.train(arm, TASK, preset, data, str(root / "cut"), **quiet)
    monkeypatch.setattr(storage, "save_checkpoint", real_save)
    return full, train.train(arm, TASK, preset, data, str(root / "cut"), resume=True, **quiet)


def test_a_checkpoint_saved_twice_has_the_same_bytes(trained, tmp_path):
    """Records name a checkpoint by its file's sha256: the same weights must give the same file, whatever the
    temporary name torch.save wrote through."""
    ckpt = torch.load(trained[2], weights_only=False)
    for name in ("a.pt", "b.pt"):
        storage.save_checkpoint(ckpt, str(tmp_path / name))
    assert storage.file_sha256(str(tmp_path / "a.pt")) == storage.file_sha256(str(tmp_path / "b.pt"))
    again = torch.load(tmp_path / "b.pt", weights_only=False)["model"]
    assert all(torch.equal(again[k], v) for k, v in ckpt["model"].items())


def test_resume_after_interruption_matches_an_uninterrupted_run(trained, tmp_path, monkeypatch):
    data, runs, base = trained
    for sub in ("full", "cut"):
        os.makedirs(tmp_path / sub / "smoke" / TASK / "act")
        os.link(base, tmp_path / sub / "smoke" / TASK / "act" / "final.pt")
    full, resumed = uninterrupted_and_resumed("ifm", SMOKE, data, tmp_path, monkeypatch)
    a, b = torch.load(full, weights_only=False)["model"], torch.load(resumed, weights_only=False)["model"]
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    steps = [json.loads(ln)["step"] for ln in open(tmp_path / "cut" / "smoke" / TASK / "ifm" / "log.jsonl")]
    assert steps == sorted(set(steps)) and steps[-1] == SMOKE.afm_steps


def test_baseline_resumes_exactly_from_an_older_resume_pt_with_contiguous_weights(trained, tmp_path, monkeypatch):
    """A resume.pt written before the baseline's conv weights took their run layout (contiguous weights and
    AdamW moments) resumes to the uninterrupted run's bits: fused AdamW needs the moments in the weights' layout."""
    full, resumed = uninterrupted_and_resumed("act", SMOKE, trained[0], tmp_path, monkeypatch, old_layout=True)
    rewritten = torch.load(tmp_path / "cut" / "smoke" / TASK / "act" / "resume.pt", weights_only=False)
    assert rewritten["step"] == SMOKE.act_steps          # written again by the resumed run, in the run layout
    assert rewritten["optimizer"]["state"][0]["exp_avg"].is_contiguous(memory_format=torch.channels_last)
    a, b = torch.load(full, weights_only=False)["model"], torch.load(resumed, weights_only=False)["model"]
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_conv_weights_in_run_layout_change_no_bit(trained, tmp_path, monkeypatch):
    """The baseline's conv weights are channels-last where the conv's input is larger than 1x1 (the images'
    order) and contiguous where it is 1x1; a baseline trained with every weight contiguous logs the same losses
    and grad norms and ends at the same weights: the layout saves copies, not arithmetic."""
    data, _, base = trained
    weights = torch.load(base, weights_only=False)["model"]
    first, last = "current_cams.cam_high.backbone.conv1.weight", "current_tacs.tac_left.backbone.layer4.1.conv2.weight"
    assert weights[first].is_contiguous(memory_format=torch.channels_last) and not weights[first].is_contiguous()
    assert weights[last].is_contiguous() and weights[last].shape[-2:] == (3, 3)    # its input is 1x1 at 32x32
    monkeypatch.setattr(train, "conv_weights_in_run_layout", lambda model, optimizer, preset: None)
    plain = train.train("act", TASK, SMOKE, data, str(tmp_path), episodes=EPISODES, log=lambda *_: None)
    logs = [[(r["loss"], r["grad_norm"]) for r in map(json.loads, open(os.path.join(os.path.dirname(p), "log.jsonl")))]
            for p in (base, plain)]
    assert len(logs[0]) > 1 and logs[0] == logs[1]
    other = torch.load(plain, weights_only=False)["model"]
    assert all(v.is_contiguous() for v in other.values())
    assert other.keys() == weights.keys() and all(torch.equal(weights[k], other[k]) for k in weights)


def test_refusals_name_the_file(trained, tmp_path):
    data, runs, base = trained
    with pytest.raises(ValueError, match="for arm 'act', not 'afm'"):
        storage.load_checkpoint(base, "afm")
    with pytest.raises(ValueError, match="for task 'put_shelf', not 'lift_can'"):
        storage.load_checkpoint(base, "act", "lift_can")
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        storage.load_checkpoint(str(tmp_path / "none.pt"))
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="unreadable checkpoint"):
        storage.load_checkpoint(str(tmp_path / "bad.pt"))
    other = dataclasses.replace(SMOKE, image_size=(48, 48))
    with pytest.raises(ValueError, match="recorded with"):
        train.load_demos(data, TASK, EPISODES, other)
    with pytest.raises(ValueError, match="episode 7 has no verified demo"):
        train.load_demos(data, TASK, [7], SMOKE)


def test_batches_are_keyed_by_step_and_split_across_processes():
    demos = [train.Demo(0, np.zeros((5, 8), np.float32), {}, np.zeros((10, 8), np.float32), 2),
             train.Demo(1, np.zeros((7, 8), np.float32), {}, np.zeros((14, 8), np.float32), 2)]
    a = train.step_items(demos, seed=3, step=11, count=16)
    assert a == train.step_items(demos, seed=3, step=11, count=16)
    assert a != train.step_items(demos, seed=3, step=12, count=16)
    assert all(0 <= t < demos[i].T for i, t in a)
    assert train.batch_layout(train.stage(presets.PRESETS["paper"], "afm"), world=1) == (1, 16)
    assert train.batch_layout(train.stage(presets.PRESETS["paper"], "afm"), world=2) == (1, 8)
    with pytest.raises(ValueError, match="cannot be split"):
        train.batch_layout(train.stage(presets.PRESETS["paper"], "afm"), world=3)


def test_chunk_targets_start_at_the_frames_policy_call(trained):
    data, _, _ = trained
    demos, _ = train.load_demos(data, TASK, EPISODES, SMOKE)
    stats = {k: np.zeros(8, np.float32) for k in ("qpos_mean", "action_mean")}
    stats |= {k: np.ones(8, np.float32) for k in ("qpos_std", "action_std")}
    d = demos[0]
    t = d.T - 3
    batch = train.make_batch(demos, [(0, t)], ("cam_high", "tac_left", "tac_right"), stats, chunk=10,
                             ocfg=oracle.OracleConfig(n_future=4))
    valid = 2 * d.T - 2 * t                                      # calls left after call 2t
    np.testing.assert_array_equal(batch["actions"][0, :valid].numpy(), d.action_calls[2 * t:])
    assert batch["is_pad"][0].tolist() == [False] * valid + [True] * (10 - valid)
    assert batch["future"]["mask"][0].tolist() == [True, True, True, False]
    assert batch["future"]["phase"][0, :3].tolist() == [0.0, 0.5, 1.0]


def test_two_process_ddp_matches_one_process(trained, tmp_path):
    """torchrun with 2 CPU processes (gloo): same optimizer steps, same effective batch, same weights
    (two steps: the second applies AdamW moments built from gradients all-reduced over both processes)."""
    data, runs, base = trained
    for sub in ("one", "two"):
        os.makedirs(tmp_path / sub / "smoke" / TASK / "act")
        os.link(base, tmp_path / sub / "smoke" / TASK / "act" / "final.pt")
    common = ["--arm", "afm", "--task", TASK, "--preset", "smoke", "--data", data, "--episodes", "0-1",
              "--set", "afm_steps=2"]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    train.train("afm", TASK, SMOKE, data, str(tmp_path / "one"), steps=2, episodes=EPISODES, log=lambda *_: None)
    subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port",
                    "29517", "train.py", *common, "--runs", str(tmp_path / "two")], cwd=ROOT, env=env,
                   check=True, capture_output=True)
    one = torch.load(tmp_path / "one/smoke" / TASK / "afm/final.pt", weights_only=False)
    two = torch.load(tmp_path / "two/smoke" / TASK / "afm/final.pt", weights_only=False)
    assert one["step"] == two["step"] == 2
    for k in one["model"]:
        torch.testing.assert_close(one["model"][k], two["model"][k], rtol=1e-4, atol=1e-5, msg=k)
    changed = [k for k in one["model"] if not torch.equal(one["model"][k], storage.load_checkpoint(base)["model"].get(k, one["model"][k]))]
    assert changed        # the run really trained something


def test_frozen_future_encoders_are_encoded_once_and_stay_frozen(trained, tmp_path):
    """cpu preset path: future features computed once per demo frame give the same outputs as images."""
    data, runs, base = trained
    frozen = dataclasses.replace(SMOKE, name="smoke", train_future_encoders=False)
    demos, _ = train.load_demos(data, TASK, EPISODES, frozen)
    model = act.ACTPolicy.from_baseline(act.ACTPolicy.from_checkpoint(storage.load_checkpoint(base)), "afm",
                                        train.afm_config(frozen, "afm")).eval()
    torch.nn.init.constant_(model.future.slot_gate, 0.5)          # open the gates so slots reach the actions
    ocfg = oracle.OracleConfig(n_future=frozen.afm.n_future)
    stats = {k: np.asarray(v, np.float32) for k, v in storage.load_checkpoint(base)["norm"].items()}
    items = [(0, 0), (1, 5)]
    streams = model.cfg.streams
    with torch.no_grad():
        by_image = train.make_batch(demos, items, streams, stats, frozen.act.chunk_size, ocfg)
        by_feature = train.make_batch(demos, items, streams, stats, frozen.act.chunk_size, ocfg,
                                      train.encode_demos(model, demos))
        a = model(by_image["qpos"], by_image["images"], future=by_image["future"])["a_hat"]
        b = model(by_feature["qpos"], by_feature["images"], future_features=by_feature["future_features"])["a_hat"]
    torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
    with torch.no_grad():                                          # the current tokens cached per frame, too
        by_cache = train.make_batch(demos, items, streams, stats, frozen.act.chunk_size, ocfg, train.encode_demos(model, demos),
                                    train.encode_current_demos(model, demos))
        c = model(by_cache["qpos"], by_cache["images"], future_features=by_cache["future_features"],
                  current=by_cache["current"])["a_hat"]
    assert not by_cache["images"]                                  # no image is even converted
    torch.testing.assert_close(a, c, rtol=1e-4, atol=1e-5)
    grads = []                                                     # and the same gradients, tactile positions included
    for batch in (by_image, by_cache):
        model.zero_grad()
        out = model(batch["qpos"], batch["images"], batch["actions"], batch["is_pad"],
                    future_features=by_feature["future_features"], current=batch.get("current"))
        model.loss(out, batch["actions"], batch["is_pad"])["loss"].backward()
        grads.append({n: q.grad.clone() for n, q in model.named_parameters() if q.grad is not None})
    assert grads[0].keys() == grads[1].keys() and "tactile_pos.weight" in grads[1]
    for n in grads[0]:
        torch.testing.assert_close(grads[0][n], grads[1][n], rtol=1e-4, atol=1e-6, msg=n)
    os.makedirs(tmp_path / "smoke" / TASK / "act")
    os.link(base, tmp_path / "smoke" / TASK / "act" / "final.pt")
    final = train.train("afm", TASK, frozen, data, str(tmp_path), episodes=EPISODES, log=lambda *_: None)
    after = torch.load(final, weights_only=False)["model"]
    before = storage.load_checkpoint(base)["model"]
    for k, v in after.items():
        if k.startswith("future.encoders."):
            src = k.replace("future.encoders.cams.", "current_cams.").replace("future.encoders.tacs.", "current_tacs.")
            assert torch.equal(v, before[src]), k
    torch.manual_seed(0)                                           # train()'s own initialisation, seed 0
    init = act.ACTPolicy.from_baseline(act.ACTPolicy.from_checkpoint(storage.load_checkpoint(base)), "afm",
                                       train.afm_config(frozen, "afm"))
    assert not torch.equal(after["future.reader.slots"], init.future.reader.slots.detach())  # the reader trained


def test_frozen_future_encoders_keep_the_two_camera_fusion_mlp_trainable(tmp_path):
    """Lift Can (head + wrist): with the future ResNet-18s frozen and cached, the MLP fusing the two cameras
    into H (Eq. 3) is still optimised and moves; the ResNet-18s stay the baseline's."""
    task = "lift_can"
    data = write_demo_folder(tmp_path / "data", task, EPISODES, cameras=train.cameras_of(task),
                             image_size=SMOKE.image_size, tactile_size=SMOKE.tactile_size)
    runs = str(tmp_path / "runs")
    base = train.train("act", task, SMOKE, data, runs, steps=1, episodes=EPISODES, log=lambda *_: None)
    frozen = dataclasses.replace(SMOKE, train_future_encoders=False)
    torch.manual_seed(0)                                           # train()'s own initialisation, seed 0
    init = act.ACTPolicy.from_baseline(act.ACTPolicy.from_checkpoint(storage.load_checkpoint(base)), "afm",
                                       train.afm_config(frozen, "afm"))
    final = train.train("afm", task, frozen, data, runs, steps=2, episodes=EPISODES, log=lambda *_: None)
    after = torch.load(final, weights_only=False)["model"]
    before = storage.load_checkpoint(base)["model"]
    fuse = {k for k in after if k.startswith("future.encoders.fuse.")}
    assert len(fuse) == 4                                          # two Linear layers: weights and biases
    assert all(not torch.equal(after[k], init.state_dict()[k]) for k in fuse), fuse
    for k, v in after.items():
        if k.startswith(("future.encoders.cams.", "future.encoders.tacs.")):
            src = k.replace("future.encoders.cams.", "current_cams.").replace("future.encoders.tacs.", "current_tacs.")
            assert torch.equal(v, before[src]), k
    resume = os.path.join(os.path.dirname(final), "resume.pt")     # as written before the fusion MLP trained:
    state = torch.load(resume, weights_only=False)                 # its optimizer lacks the MLP's 4 tensors
    state["optimizer"]["param_groups"][0]["params"] = state["optimizer"]["param_groups"][0]["params"][4:]
    torch.save(state, resume)
    os.remove(final)
    with pytest.raises(ValueError, match="resume.pt: its optimizer state is for other trainable parameters"):
        train.train("afm", task, frozen, data, runs, steps=2, episodes=EPISODES, resume=True, log=lambda *_: None)


def test_development_split_never_overlaps_training_or_evaluation():
    """Recipes are chosen on dev episodes (100-119, Put Shelf also 40-49), never on the evaluation episodes."""
    for task in protocol.TASK_NAMES:
        s = protocol.split_episodes(task)
        assert set(range(100, 120)) <= set(s["dev"])
        assert not set(s["dev"]) & set(s["train"]) and not set(s["dev"]) & set(s["eval"])
        assert not set(s["train"]) & set(s["eval"]) and s["eval"] == list(range(50, 100))
    assert protocol.split_episodes("put_shelf")["dev"][:10] == list(range(40, 50))


def test_group_norm_backbones_build_train_and_stay_frozen_in_the_afm_family(trained, tmp_path):
    """--set backbone_norm=group: every ResNet-18 normalises with GroupNorm, the baseline's GroupNorm weights
    train, and the AFM family keeps its current encoders (GroupNorm included) exactly the baseline's."""
    data, _, _ = trained
    gn = presets.override(SMOKE, ["backbone_norm=group"])
    assert gn == presets.override(SMOKE, ["act.backbone_norm=group"])          # bare or qualified: one field
    assert gn.act.backbone_norm == "group" and presets.deviations(gn)["act.backbone_norm"] == ("frozen_bn", "group")
    base = train.train("act", TASK, gn, data, str(tmp_path), steps=1, episodes=EPISODES, log=lambda *_: None)
    ckpt = storage.load_checkpoint(base, "act", TASK, "smoke")
    model = act.ACTPolicy.from_checkpoint(ckpt)
    norms = [m for m in model.current_cams.modules() if isinstance(m, torch.nn.GroupNorm)]
    assert len(norms) == 20 and not any(isinstance(m, act.FrozenBatchNorm2d) for m in model.modules())
    torch.manual_seed(0)
    init = act.ACTPolicy(train.act_config(gn, TASK), "act")
    assert not torch.equal(ckpt["model"]["current_cams.cam_high.backbone.bn1.weight"],
                           init.state_dict()["current_cams.cam_high.backbone.bn1.weight"])   # GroupNorm's affine trained
    final = train.train("ifm", TASK, gn, data, str(tmp_path), steps=1, episodes=EPISODES, log=lambda *_: None)
    after = torch.load(final, weights_only=False)["model"]
    for k, v in ckpt["model"].items():
        if k.startswith(("current_cams.", "current_tacs.")):
            assert torch.equal(v, after[k]), k
    with pytest.raises(ValueError, match="--set"):
        presets.override(SMOKE, ["no_such_field=1"])


def test_camera_stride_16_trains_the_baseline_and_the_afm_family_on_the_finer_grid(trained, tmp_path):
    """--set camera_stride=16: a named deviation; the baseline trains, and the AFM family's cached current
    tokens (computed once per frame) carry the 4x finer camera grid through to the actions."""
    data, _, _ = trained
    fine = presets.override(SMOKE, ["camera_stride=16"])
    assert fine.act.camera_stride == 16 and presets.deviations(fine)["act.camera_stride"] == (32, 16)
    base = train.train("act", TASK, fine, data, str(tmp_path), steps=1, episodes=EPISODES, log=lambda *_: None)
    model = act.ACTPolicy.from_checkpoint(storage.load_checkpoint(base, "act", TASK, "smoke"))
    h, w = fine.image_size
    frame = torch.rand(1, 3, h, w)
    assert model.current_cams["cam_high"](frame).shape[-2:] == (h // 16, w // 16)
    final = train.train("ifm", TASK, fine, data, str(tmp_path), steps=1, episodes=EPISODES, log=lambda *_: None)
    assert torch.load(final, weights_only=False)["act_config"]["camera_stride"] == 16


def test_tactile_stride_16_trains_the_baseline_on_a_grid_per_pad_and_the_afm_stage_refuses_it(trained, tmp_path):
    """--set act.tactile_stride=16: a named deviation; the baseline trains and evaluates on 2x2 tokens per pad;
    an AFM-family stage from that baseline stops with a one-line reason before training."""
    data, _, _ = trained
    grid = presets.override(SMOKE, ["act.tactile_stride=16"])
    assert presets.deviations(grid)["act.tactile_stride"] == (32, 16) and presets.reason("act.tactile_stride")
    base = train.train("act", TASK, grid, data, str(tmp_path), steps=1, episodes=EPISODES, log=lambda *_: None)
    model = act.ACTPolicy.from_checkpoint(storage.load_checkpoint(base, "act", TASK, "smoke")).eval()
    h, w = grid.tactile_size
    images = {n: torch.rand(1, 3, *(grid.image_size if n in model.cfg.cameras else grid.tactile_size))
              for n in model.cfg.streams}
    tokens, grids = model.encode_current(images)
    assert grids[len(model.cfg.cameras):] == ((-(-h // 16), -(-w // 16)),) * 2
    assert tokens.shape[1] == sum(a * b for a, b in grids)
    assert model(torch.zeros(1, model.cfg.state_dim), images)["a_hat"].shape[1] == model.cfg.chunk_size
    with pytest.raises(ValueError, match="tactile_stride=16"):
        train.train("ifm", TASK, grid, data, str(tmp_path), episodes=EPISODES, log=lambda *_: None)


def test_random_shift_is_keyed_by_seed_and_step_and_crops_the_padded_image():
    """DrQ's shift: corners drawn from (seed, step) alone; corner (pad, pad) is the identity, (0, 0) moves the
    image down-right by pad with the border replicated."""
    a = train.shift_offsets(0, 7, 6, ("cam_high", "cam_wrist"), pad=3)
    assert all(np.array_equal(a[n], b) for n, b in train.shift_offsets(0, 7, 6, ("cam_high", "cam_wrist"), 3).items())
    assert not np.array_equal(a["cam_high"], train.shift_offsets(0, 8, 6, ("cam_high",), 3)["cam_high"])
    assert not np.array_equal(a["cam_high"], a["cam_wrist"])              # each camera its own crop
    assert a["cam_high"].shape == (6, 2) and a["cam_high"].min() >= 0 and a["cam_high"].max() <= 6
    x = torch.arange(2 * 3 * 5 * 5, dtype=torch.float32).reshape(2, 3, 5, 5)
    y = train.random_shift(x, np.array([[2, 2], [0, 0]]), pad=2)
    assert torch.equal(y[0], x[0])
    assert torch.equal(y[1, :, 2:, 2:], x[1, :, :3, :3]) and torch.equal(y[1, :, 0, 0], x[1, :, 0, 0])


def test_augmented_baseline_is_deterministic_resumes_exactly_and_evaluates_unshifted(trained, tmp_path, monkeypatch):
    """augment_shift trains the baseline on shifted camera images (another model than without), twice the same;
    a run cut at step 2 and resumed ends bitwise equal; a rollout of it never calls the shift."""
    data, _, plain = trained
    full, resumed = uninterrupted_and_resumed("act", presets.override(SMOKE, ["augment_shift=2"]), data, tmp_path,
                                              monkeypatch)
    a, b = torch.load(full, weights_only=False)["model"], torch.load(resumed, weights_only=False)["model"]
    assert all(torch.equal(a[k], b[k]) for k in a)
    c = torch.load(plain, weights_only=False)["model"]
    assert not all(torch.equal(a[k], c[k]) for k in a)                   # the shift changed what was learned

    def no_shift(*_):
        raise AssertionError("evaluation must not shift images")
    monkeypatch.setattr(train, "random_shift", no_shift)
    ckpt = storage.load_checkpoint(full)
    policy = act.ACTPolicy.from_checkpoint(ckpt).eval()
    stats = {k: np.asarray(v, np.float32) for k, v in ckpt["norm"].items()}
    with sim_tasks.make_env(TASK, presets.sim_config(SMOKE)) as env:
        assert ev.rollout(env, policy, stats, "act", 0, horizon=2).steps == 2
    with pytest.raises(ValueError, match="augment_shift"):
        presets.override(SMOKE, ["augment_shift=16"]).validate()


def test_keeping_freed_memory_changes_no_bit(trained, tmp_path):
    """speedups.keep_freed_memory (set by train.py and every rollout worker) moves memory, not values: in a
    fresh process (glibc's defaults), a baseline trained before it is set ends bitwise equal to one trained
    after."""
    data = trained[0]
    script = ("import os, sys, presets, speedups, train\n"
              "for keep in ('0', '1'):\n"
              "    assert keep == '0' or speedups.keep_freed_memory()\n"
              "    train.train('act', 'put_shelf', presets.PRESETS['smoke'], sys.argv[1], os.path.join(sys.argv[2], keep),"
              " episodes=[0, 1], log=lambda *_: None)")
    subprocess.run([sys.executable, "-c", script, data, str(tmp_path)], cwd=ROOT, check=True)
    finals, logs = [], []
    for keep in ("0", "1"):
        out = tmp_path / keep / "smoke" / TASK / "act"
        logs.append([(r["loss"], r["grad_norm"]) for r in map(json.loads, open(out / "log.jsonl"))])
        finals.append(torch.load(out / "final.pt", weights_only=False)["model"])
    assert len(logs[0]) > 1 and logs[0] == logs[1]
    assert finals[0].keys() == finals[1].keys() and all(torch.equal(finals[0][k], finals[1][k]) for k in finals[0])


def test_bench_times_every_arm_on_the_real_loop(capsys):
    """tools.bench train at smoke size: one row per arm with positive s/step and samples/s = batch / s/step."""
    from tools import bench
    arms = ("act", "ifm")                          # a baseline row and an AFM-family row (the others: its loop)
    rows = bench.bench_train(SMOKE, TASK, arms, steps=bench.BENCH_WARMUP + 1)
    assert list(rows) == list(arms)
    for arm, r in rows.items():
        assert r["sec_per_step"] > 0 and r["batch"] == (SMOKE.act_batch if arm == "act" else SMOKE.effective_batch)
        assert r["samples_per_s"] == pytest.approx(r["batch"] / r["sec_per_step"])
    printed = capsys.readouterr().out.splitlines()
    assert printed[1].split() == ["arm", "batch", "s/step", "samples/s"] and len(printed) == 2 + len(arms)
    assert printed[0].endswith(f"on {speedups.machine()}") and "cores, torch" in printed[0]   # names its machine
    with pytest.raises(ValueError, match="--steps"):
        bench.bench_train(SMOKE, TASK, ("act",), steps=bench.BENCH_WARMUP)
