"""afm.py and the AFM family in act.py: Eq. 3-11, routes, gates, arms, freezing, caching.

Tiny sizes (hidden 32, 4 heads, 32x32 images); the backbones are real ResNet-18s.
Module-scoped models are only read; tests that change weights work on deep copies.
"""
import copy
import math

import pytest
import torch

from act import ACTPolicy, param_groups
from afm import MODALITIES, ROUTES, AFMConfig, SlotReader, TemporalResidual
from test_act import build, make_batch, tiny_cfg

AFM_TINY = dict(n_future=12, future_chunk=8)


def make_future(cfg, B: int = 2, N: int = 6, valid=(6, 4), size: int = 32, seed: int = 1) -> dict:
    """Oracle-like window: sorted phases from 0 to 1 over the valid frames, padding behind them."""
    g = torch.Generator().manual_seed(seed)
    fut = {n: torch.rand(B, N, 3, size, size, generator=g) for n in cfg.streams}
    phase = torch.zeros(B, N)
    mask = torch.zeros(B, N, dtype=torch.bool)
    for b, n in enumerate(valid):
        phase[b, :n] = torch.linspace(0, 1, n)
        mask[b, :n] = True
    fut["phase"], fut["mask"] = phase, mask
    return fut


def with_open_gates(policy: ACTPolicy, seed: int = 0) -> ACTPolicy:
    """A copy whose slot gates and temporal g_m are non-zero, as after some training."""
    p = copy.deepcopy(policy)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        p.future.slot_gate.copy_(0.5 + torch.rand(p.future.slot_gate.shape, generator=g))
        for m in MODALITIES:
            p.future.temporal[m].gate.fill_(0.8)
    return p


@pytest.fixture(scope="module")
def baseline():
    return build(tiny_cfg())


@pytest.fixture(scope="module")
def family(baseline):
    return {arm: ACTPolicy.from_baseline(baseline, arm, AFMConfig(route="ifm" if arm == "ifm" else "afm", **AFM_TINY))
            for arm in ("afm", "ifm", "zero-train")}


@pytest.fixture(scope="module")
def afm2():
    """Two cameras (Insert Tube, Lift Can): head and wrist fused into one H stream."""
    base = build(tiny_cfg(cameras=("cam_high", "cam_wrist")), seed=2)
    return ACTPolicy.from_baseline(base, "afm", AFMConfig(**AFM_TINY))


def random_streams(B: int, N: int, D: int, seed: int = 0, grad: bool = False) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {m: torch.randn(B, N, D, generator=g).requires_grad_(grad) for m in MODALITIES}


# ---------------------------------------------------------------------------- config

def test_afm_config_defaults_and_validation():
    c = AFMConfig()
    assert (c.n_future, c.slots_per_modality, c.sigma, c.temporal_kernel, c.route, c.future_chunk) == \
        (100, 4, 0.18, 5, "afm", 8)
    assert c.anchors == (0.125, 0.375, 0.625, 0.875) and c.n_slots == 12
    for kw, words in [(dict(route="both"), "route"), (dict(anchors=(0.5,)), "one phase anchor per slot"),
                      (dict(temporal_kernel=4), "odd"), (dict(sigma=0.0), "sigma"),
                      (dict(anchors=(0.1, 0.2, 0.3, 1.5)), r"\[0, 1\]")]:
        with pytest.raises(ValueError, match=words):
            AFMConfig(**kw)


def test_bad_arm_route_and_future_inputs_are_refused(baseline, family):
    with pytest.raises(ValueError, match="needs AFMConfig\\(route='ifm'\\)"):
        ACTPolicy.from_baseline(baseline, "ifm", AFMConfig(route="afm"))
    with pytest.raises(ValueError, match="needs an 'act' policy"):
        ACTPolicy.from_baseline(family["afm"], "ifm")
    with pytest.raises(ValueError, match="exactly two tactile"):
        ACTPolicy(tiny_cfg(tactile=("tac_left",)), "afm")
    afm, cfg = family["afm"], family["afm"].cfg
    b = make_batch(cfg)
    with pytest.raises(ValueError, match="reads oracle futures"):
        afm(b["qpos"], b["images"])
    with pytest.raises(ValueError, match="n_future=12"):
        afm(b["qpos"], b["images"], future=make_future(cfg, N=13, valid=(13, 13)))
    with pytest.raises(ValueError, match="no valid frame"):
        afm(b["qpos"], b["images"], future=make_future(cfg, valid=(6, 0)))
    fut = make_future(cfg)
    with pytest.raises(ValueError, match="missing \\['tac_left'\\]"):
        afm(b["qpos"], b["images"], future={k: v for k, v in fut.items() if k != "tac_left"})
    with pytest.raises(ValueError, match="'mask' \\(B, N\\) bool"):
        afm(b["qpos"], b["images"], future={**fut, "mask": fut["mask"].float()})


# ---------------------------------------------------------------------------- Eq. 4

def test_temporal_residual_is_identity_at_init_with_paper_conv():
    tr = TemporalResidual(512, AFMConfig().temporal_kernel)
    assert tr.conv.kernel_size == (5,) and tr.conv.padding == (2,) and tr.conv.groups == 512
    assert tr.conv.weight.shape == (512, 1, 5) and tr.gate.item() == 0.0
    x = torch.randn(2, 7, 512)
    assert torch.equal(tr(x, torch.ones(2, 7, dtype=torch.bool)), x)     # tanh(0) = 0: exactly X


def test_temporal_residual_treats_masked_frames_as_padding():
    torch.manual_seed(0)
    tr = TemporalResidual(16, 5)
    with torch.no_grad():
        tr.gate.fill_(0.7)
    x = torch.randn(1, 6, 16)
    ref = tr(x, torch.ones(1, 6, dtype=torch.bool))
    assert not torch.allclose(ref, x)                                    # the filter is open
    junk = torch.cat([x, 100 * torch.randn(1, 3, 16)], dim=1)
    mask = torch.tensor([[True] * 6 + [False] * 3])
    torch.testing.assert_close(tr(junk, mask)[:, :6], ref)


# ---------------------------------------------------------------------------- Eq. 5-8

def test_equal_content_scores_give_the_gaussian_phase_prior():
    torch.manual_seed(0)
    reader = SlotReader(32, 4, AFMConfig().anchors, 0.18, "afm")
    with torch.no_grad():                                                # k = 0: every content score is 0
        reader.k.weight.zero_()
        reader.k.bias.zero_()
    N = 9
    phase = torch.tensor([[0.0, 0.1, 0.2, 0.35, 0.5, 0.6, 0.8, 1.0, 0.4]])
    mask = torch.tensor([[True] * 8 + [False]])
    _, attn = reader(torch.randn(1, 3, N, 32), phase, mask)              # (1, h, 12, 3N)
    anchors = torch.tensor(AFMConfig().anchors)
    gauss = torch.exp(-(phase[0, :8][None] - anchors[:, None]) ** 2 / (2 * 0.18 ** 2))   # (4, 8)
    gauss = gauss / gauss.sum(-1, keepdim=True)
    for h in range(4):
        torch.testing.assert_close(attn[0, h, :4, :8], gauss)            # visual slots over H
        # AFM tactile slots: one softmax over own + visual positions with equal phases -> half each
        torch.testing.assert_close(attn[0, h, 4:8, N:N + 8], gauss / 2)
        torch.testing.assert_close(attn[0, h, 4:8, :8], gauss / 2)
        torch.testing.assert_close(attn[0, h, 8:, 2 * N:2 * N + 8], gauss / 2)
    assert torch.equal(attn[..., [8, N + 8, 2 * N + 8]], torch.zeros(1, 4, 12, 3))   # masked: exactly zero
    peak = attn[0, 0, :4, :8].argmax(-1)
    assert peak.tolist() == [1, 3, 5, 6]                                   # the frames nearest 0.125 .. 0.875


def test_appending_masked_junk_frames_leaves_every_slot_unchanged(family):
    fm = with_open_gates(family["afm"]).future
    D, N = 32, 5
    streams = random_streams(1, N, D)
    phase = torch.linspace(0, 1, N)[None]
    mask = torch.ones(1, N, dtype=torch.bool)
    ref, _ = fm.read(streams, phase, mask)
    junk = {m: torch.cat([s, 50 * torch.randn(1, 4, D)], dim=1) for m, s in streams.items()}
    got, info = fm.read(junk, torch.cat([phase, torch.rand(1, 4)], 1), torch.cat([mask, torch.zeros(1, 4, dtype=torch.bool)], 1))
    torch.testing.assert_close(got, ref)
    assert torch.equal(info["attn"][..., N:N + 4], torch.zeros_like(info["attn"][..., N:N + 4]))
    assert ref.abs().sum() > 0


# ---------------------------------------------------------------------------- Eq. 9 / 10

@pytest.mark.parametrize("arm", ["afm", "ifm"])
def test_routing_by_gradients(family, arm):
    fm = with_open_gates(family[arm]).future
    streams = random_streams(2, 6, 32, grad=True)
    phase = torch.linspace(0, 1, 6).expand(2, 6)
    mask = torch.ones(2, 6, dtype=torch.bool)
    s, attn = fm.slots(streams, phase, mask)                             # (2, 12, D) before the gates
    w = torch.randn_like(s)                                              # LN outputs sum to ~0: project randomly
    reads = {}
    for i, slot_mod in enumerate(MODALITIES):
        objective = (s[:, 4 * i:4 * i + 4] * w[:, 4 * i:4 * i + 4]).sum()
        grads = torch.autograd.grad(objective, [streams[m] for m in MODALITIES], retain_graph=True)
        reads[slot_mod] = {m for m, g in zip(MODALITIES, grads) if g.abs().sum() > 0}
    expected = {"H": {"H"}, "L": {"L", "H"}, "R": {"R", "H"}} if arm == "afm" else \
               {"H": {"H"}, "L": {"L"}, "R": {"R"}}
    assert reads == expected                                             # L never reads R, R never L, H no tactile
    # one joint softmax: a tactile slot's weights over its own AND the visual positions sum to one together
    N = 6
    own_l, vis_l = attn[:, :, 4:8, N:2 * N].sum(-1), attn[:, :, 4:8, :N].sum(-1)
    torch.testing.assert_close(own_l + vis_l, torch.ones_like(own_l))
    if arm == "afm":
        assert bool(((own_l > 0.01) & (own_l < 0.99)).all())
    else:
        assert torch.equal(vis_l, torch.zeros_like(vis_l))


def test_afm_and_ifm_differ_only_in_the_route_mask(family):
    afm, ifm = family["afm"], family["ifm"]
    assert [(n, p.shape) for n, p in afm.named_parameters()] == [(n, p.shape) for n, p in ifm.named_parameters()]
    assert {k: v.shape for k, v in afm.state_dict().items()} == {k: v.shape for k, v in ifm.state_dict().items()}
    diff = torch.tensor(ROUTES["afm"]) != torch.tensor(ROUTES["ifm"])
    assert diff.nonzero().tolist() == [[1, 0], [2, 0]]                   # exactly the H->L and H->R edges


# ---------------------------------------------------------------------------- arms and gates

def test_closed_gates_make_actions_independent_of_the_future(family):
    afm = family["afm"]
    b = make_batch(afm.cfg)
    afm.eval()
    with torch.no_grad():
        a1 = afm(b["qpos"], b["images"], future=make_future(afm.cfg, seed=1))["a_hat"]
        a2 = afm(b["qpos"], b["images"], future=make_future(afm.cfg, seed=2))["a_hat"]
    afm.train()
    assert torch.equal(a1, a2)
    opened = with_open_gates(afm).eval()
    with torch.no_grad():
        o1 = opened(b["qpos"], b["images"], future=make_future(afm.cfg, seed=1))["a_hat"]
        o2 = opened(b["qpos"], b["images"], future=make_future(afm.cfg, seed=2))["a_hat"]
    assert not torch.allclose(o1, o2)


def test_forced_zero_equals_zeroed_slots(family):
    model = with_open_gates(family["afm"]).eval()
    b, fut = make_batch(model.cfg), make_future(model.cfg)
    with torch.no_grad():
        oracle = model(b["qpos"], b["images"], future=fut)["a_hat"]
        forced = model(b["qpos"], b["images"], forced_zero=True)
        model.future.slot_gate.zero_()
        zeroed = model(b["qpos"], b["images"], future=fut)["a_hat"]
        slots = torch.zeros(2, 12, 32)
        mem, pos = model.memory(b["qpos"], b["images"], model.latent_out_proj(torch.zeros(2, 4)), slots)
    assert torch.equal(forced["a_hat"], zeroed) and forced["future_info"] is None
    assert torch.equal(mem[:, 2:13], slots[:, 1:]) and not torch.allclose(oracle, forced["a_hat"])
    with pytest.raises(ValueError, match="forced_zero zeroes every slot"):
        model(b["qpos"], b["images"], future=fut, forced_zero=True)


def test_zero_train_never_reads_future_data(family):
    zt = with_open_gates(family["zero-train"])
    b = make_batch(zt.cfg)
    with pytest.raises(ValueError, match="never reads future data"):
        zt(b["qpos"], b["images"], future=make_future(zt.cfg))
    streams, phase, mask = zt.future.zero_input(2, torch.device("cpu"))
    assert torch.equal(torch.cat([streams[m] for m in MODALITIES], 1), torch.zeros(2, 12, 32))   # literal zeros
    assert torch.equal(phase[0], torch.tensor(AFMConfig().anchors)) and bool(mask.all())
    zt.zero_grad()
    out = zt(b["qpos"], b["images"], b["actions"], b["is_pad"])
    zt.loss(out, b["actions"], b["is_pad"])["loss"].backward()
    assert all(p.grad is None for p in zt.future.encoders.parameters())          # no future frame ever encoded
    assert zt.future.reader.q.weight.grad.abs().sum() > 0                        # the future modules do run
    with torch.no_grad():
        forced = zt(b["qpos"], b["images"], forced_zero=True)["a_hat"]
    assert not torch.allclose(out["a_hat"], forced)                              # zeros go in BEFORE the modules


def test_memory_order_eq11_token_by_token(afm2):
    model = with_open_gates(afm2).eval()
    b, fut = make_batch(model.cfg, size=64), make_future(model.cfg, size=64)
    with torch.no_grad():
        slots, _ = model.future(fut)                                             # (2, 12, D) gated
        z0 = model.latent_out_proj(torch.zeros(2, 4))
        mem, pos = model.memory(b["qpos"], b["images"], z0, slots)
        q, current, current_pos = model.current_memory(b["qpos"], b["images"])
        by_hand = model.action_head(model.decoder(torch.zeros(2, 5, 32), model.encoder(mem, pos),
                                                  model.query_embed.weight[None], pos))
        a_hat = model(b["qpos"], b["images"], future=fut)["a_hat"]
    assert current.shape[1] == 2 * 4 + 2                                         # 2 cameras x 2x2 tokens + 2 tactile
    assert mem.shape[1] == 1 + 1 + 11 + current.shape[1]
    torch.testing.assert_close(z0, model.latent_out_proj.bias.expand(2, -1))     # z = 0 -> z0 is the bias
    assert torch.equal(mem[:, 0], z0 + slots[:, 0])                              # z0 + s1
    assert torch.equal(mem[:, 1], q)                                             # q
    for j in range(2, 13):                                                       # s2 .. s12
        assert torch.equal(mem[:, j], slots[:, j - 1])
    assert torch.equal(mem[:, 13:], current)                                     # M_current
    assert torch.equal(pos[:2], model.latent_proprio_pos.weight)
    assert torch.equal(pos[2:13], torch.zeros(11, 32)) and torch.equal(pos[13:], current_pos)
    torch.testing.assert_close(a_hat, by_hand)


def test_cvae_is_unused_in_the_afm_family(family):
    for arm, model in family.items():
        assert not hasattr(model, "cvae") and not any(k.startswith("cvae.") for k in model.state_dict())
    afm = with_open_gates(family["afm"])                                         # train mode, dropout 0
    b, fut = make_batch(afm.cfg), make_future(afm.cfg)
    out = afm(b["qpos"], b["images"], b["actions"], b["is_pad"], future=fut)
    other = afm(b["qpos"], b["images"], -b["actions"], b["is_pad"], future=fut)
    assert torch.equal(out["a_hat"], other["a_hat"]) and out["mu"] is None       # targets never reach the model
    losses = afm.loss(out, b["actions"], b["is_pad"])
    assert set(losses) == {"loss", "l1"} and torch.equal(losses["loss"], losses["l1"])   # Eq. 12 only


# ---------------------------------------------------------------------------- freezing and initialisation

FROZEN = ("current_cams.", "current_tacs.", "state_proj.")


def test_trainable_and_frozen_sets_are_the_papers(family):
    for model in family.values():
        for name, p in model.named_parameters():
            assert p.requires_grad == (not name.startswith(FROZEN)), name
        trainable = {n.split(".")[0] for n, p in model.named_parameters() if p.requires_grad}
        assert trainable == {"future", "latent_out_proj", "latent_proprio_pos", "tactile_pos", "encoder",
                             "decoder", "query_embed", "action_head"}


def test_future_encoders_copy_the_trained_current_ones_without_sharing_storage(baseline):
    trained = copy.deepcopy(baseline)
    with torch.no_grad():                                                        # stand-in for baseline training
        for p in trained.parameters():
            p.add_(0.01 * torch.randn_like(p))
        trained.current_cams["cam_high"].backbone.bn1.running_mean.add_(0.3)
    model = ACTPolicy.from_baseline(trained, "afm", AFMConfig(**AFM_TINY))
    pairs = [(trained.current_cams, model.future.encoders.cams), (trained.current_tacs, model.future.encoders.tacs),
             (model.current_cams, model.future.encoders.cams)]
    for src, dst in pairs:
        s, d = src.state_dict(), dst.state_dict()
        assert s.keys() == d.keys() and all(torch.equal(s[k], d[k]) for k in s)
    torch.testing.assert_close(model.state_proj.weight, trained.state_proj.weight)
    ptrs = lambda m: {t.data_ptr() for t in m.state_dict().values()}
    assert not ptrs(model.future.encoders) & (ptrs(model.current_cams) | ptrs(model.current_tacs) | ptrs(trained))
    assert not ptrs(model) & ptrs(trained)


def test_training_step_leaves_current_encoders_and_bn_statistics_untouched(family):
    model = with_open_gates(family["afm"]).train()
    b, fut = make_batch(model.cfg), make_future(model.cfg)
    frozen_before = {k: v.clone() for k, v in model.state_dict().items() if k.startswith(FROZEN)}
    future_before = model.future.encoders.tacs["tac_left"].proj.weight.clone()
    opt = torch.optim.AdamW(param_groups(model, 1e-3, 1e-4, 1e-3))
    out = model(b["qpos"], b["images"], b["actions"], b["is_pad"], future=fut)
    model.loss(out, b["actions"], b["is_pad"])["loss"].backward()
    assert model.future.encoders.tacs["tac_left"].backbone.conv1.weight.grad.abs().sum() > 0
    opt.step()
    after = model.state_dict()
    assert all(torch.equal(frozen_before[k], after[k]) for k in frozen_before)   # weights and BN buffers
    assert any("running_var" in k for k in frozen_before)
    assert not torch.equal(future_before, model.future.encoders.tacs["tac_left"].proj.weight)


def test_param_groups_give_gates_their_own_lr_without_decay(family):
    model = family["afm"]
    groups = param_groups(model, lr=1e-5, weight_decay=1e-4, gate_lr=1e-3)
    default, gates = groups
    assert (gates["lr"], gates["weight_decay"], default["lr"], default["weight_decay"]) == (1e-3, 0.0, 1e-5, 1e-4)
    assert sum(p.numel() for p in gates["params"]) == 12 + 3
    ids = [id(p) for g in groups for p in g["params"]]
    assert len(ids) == len(set(ids))
    assert set(ids) == {id(p) for p in model.parameters() if p.requires_grad}


# ---------------------------------------------------------------------------- Eq. 3 and the (a)/(b) split

def test_two_camera_h_stream_is_a_two_layer_mlp_fusion(afm2, family):
    enc = afm2.future.encoders
    lin1, act, lin2 = enc.fuse
    assert (lin1.in_features, lin1.out_features, lin2.out_features) == (64, 32, 32) and isinstance(act, torch.nn.ReLU)
    fut = make_future(afm2.cfg, N=3, valid=(3, 3))
    with torch.no_grad():
        H = enc(fut, fut["mask"])["H"]
        head = enc.cams["cam_high"](fut["cam_high"].flatten(0, 1)).mean((-2, -1))
        wrist = enc.cams["cam_wrist"](fut["cam_wrist"].flatten(0, 1)).mean((-2, -1))
        single = family["afm"].future.encoders
        H1 = single(fut, fut["mask"])["H"]
    torch.testing.assert_close(H, enc.fuse(torch.cat([head, wrist], -1)).view(2, 3, 32))
    assert single.fuse is None
    torch.testing.assert_close(H1, single.cams["cam_high"](fut["cam_high"].flatten(0, 1)).mean((-2, -1)).view(2, 3, 32))


def test_encoding_in_chunks_of_8_equals_one_pass(afm2):
    enc = afm2.future.encoders
    fut = make_future(afm2.cfg, N=10, valid=(10, 7))                    # 17 valid frames: chunks 8 + 8 + 1
    assert enc.future_chunk == 8
    with torch.no_grad():
        chunked = enc(fut, fut["mask"])
        enc.future_chunk = 10_000
        try:
            one_pass = enc(fut, fut["mask"])
        finally:
            enc.future_chunk = 8
    for m in MODALITIES:
        torch.testing.assert_close(chunked[m], one_pass[m], rtol=1e-5, atol=1e-5)
        assert torch.equal(chunked[m][1, 7:], torch.zeros(3, 32))        # masked rows are not encoded


@pytest.mark.parametrize("cameras", [1, 2])
def test_cached_encoding_then_read_equals_the_plain_forward(family, afm2, cameras):
    """(a) once, then (b) on its features: bitwise the image path, and with two cameras the fusion MLP (part of
    (b)) gets the image path's gradient, which is what lets it train over frozen, cached ResNet-18s."""
    model = with_open_gates(family["ifm"] if cameras == 1 else afm2).eval()
    b, fut = make_batch(model.cfg), make_future(model.cfg)
    with torch.no_grad():
        plain = model(b["qpos"], b["images"], future=fut)["a_hat"]
        streams = model.future.encode_frames({n: fut[n] for n in model.cfg.streams}, fut["mask"])
        split = model(b["qpos"], b["images"], future_features={**streams, "phase": fut["phase"], "mask": fut["mask"]})
        # evaluate.py: encode every demo frame once, then gather each window's rows by index
        T = 9
        demo = {n: torch.rand(1, T, 3, 32, 32) for n in model.cfg.streams}
        every_frame = model.future.encode_frames(demo)
        rows = torch.tensor([2, 4, 6, 8])
        gathered = {n: every_frame[n][:, rows] for n in model.cfg.streams}
        direct = model.future.encode_frames({n: demo[n][:, rows] for n in demo})
    assert set(streams) == set(model.cfg.streams) and torch.equal(plain, split["a_hat"])
    for n in model.cfg.streams:
        torch.testing.assert_close(gathered[n], direct[n], rtol=1e-5, atol=1e-5)
    if cameras == 2:
        fuse_grads = []
        for kwargs in ({"future": fut}, {"future_features": {**streams, "phase": fut["phase"], "mask": fut["mask"]}}):
            model.zero_grad()
            model(b["qpos"], b["images"], **kwargs)["a_hat"].square().sum().backward()
            fuse_grads.append([p.grad.clone() for p in model.future.encoders.fuse.parameters()])
        assert all(g.abs().sum() > 0 for g in fuse_grads[1])
        for g_image, g_cached in zip(*fuse_grads):
            assert torch.equal(g_image, g_cached)
    with pytest.raises(ValueError, match="not both"):
        model(b["qpos"], b["images"], future=fut, future_features={**streams, "phase": fut["phase"], "mask": fut["mask"]})


# ---------------------------------------------------------------------------- diagnostics

def test_diagnostics(family):
    afm, ifm = family["afm"], family["ifm"]
    b, fut = make_batch(afm.cfg), make_future(afm.cfg, valid=(6, 6))
    with torch.no_grad():
        d_afm = afm.diagnostics(afm(b["qpos"], b["images"], future=fut))
        d_ifm = ifm.diagnostics(ifm(b["qpos"], b["images"], future=fut))
        d_forced = afm.diagnostics(afm(b["qpos"], b["images"], forced_zero=True))
    gates = [f"gate/s{j}" for j in range(1, 13)] + [f"gate/temporal_{m}" for m in MODALITIES]
    assert all(d_afm[k] == 0.0 for k in gates)                           # tanh of zero-initialised gates
    assert 0.0 <= d_afm["slot_abs_cos"] <= 1.0
    assert set(d_forced) == set(gates)
    for m in MODALITIES:
        assert 0.0 < d_ifm[f"attn_entropy/{m}"] <= math.log(6) + 1e-5
    assert d_afm["attn_entropy/H"] <= math.log(6) + 1e-5
    assert 0.0 < d_afm["attn_entropy/L"] <= math.log(12) + 1e-5           # AFM tactile slots read 2N positions
