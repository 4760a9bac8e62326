"""act.py: the UniVTAC-ACT* baseline, the three ACT quirks, the aggregator, param groups.

Tiny sizes (hidden 32, 32x32 images, 2+2 layers) keep each test to seconds; the
backbones stay real ResNet-18s. test_afm.py imports the helpers below.
"""
import math

import pytest
import torch
import torchvision
from torchvision.ops import FrozenBatchNorm2d

from act import ACTConfig, ACTPolicy, ChunkAggregator, count_parameters, kl_divergence, param_groups, sine_pos_2d


def tiny_cfg(**kw) -> ACTConfig:
    base = dict(chunk_size=5, hidden_dim=32, n_heads=4, enc_layers=2, dec_layers=2, dim_feedforward=64,
                dropout=0.0, latent_dim=4)
    return ACTConfig(**{**base, **kw})


def make_batch(cfg: ACTConfig, B: int = 2, size: int = 32, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    is_pad = torch.zeros(B, cfg.chunk_size, dtype=torch.bool)
    is_pad[0, cfg.chunk_size - 2:] = True
    return {"qpos": torch.randn(B, cfg.state_dim, generator=g),
            "images": {n: torch.rand(B, 3, size, size, generator=g) for n in cfg.streams},
            "actions": torch.randn(B, cfg.chunk_size, cfg.action_dim, generator=g),
            "is_pad": is_pad}


def build(cfg: ACTConfig, seed: int = 0, arm: str = "act", afm_cfg=None) -> ACTPolicy:
    torch.manual_seed(seed)
    return ACTPolicy(cfg, arm, afm_cfg)


@pytest.fixture(scope="module")
def baseline() -> ACTPolicy:
    return build(tiny_cfg())


def test_config_defaults_are_the_paper_numbers():
    c = ACTConfig()
    assert (c.chunk_size, c.action_dim, c.state_dim, c.hidden_dim, c.n_heads) == (50, 8, 8, 512, 8)
    assert (c.enc_layers, c.dec_layers, c.dim_feedforward, c.dropout) == (4, 7, 3200, 0.1)
    assert (c.latent_dim, c.kl_weight, c.temporal_agg_decay) == (32, 10.0, 0.01)
    assert c.hidden_dim // c.n_heads == 64
    assert c.tactile == ("tac_left", "tac_right") and c.cameras == ("cam_high",)
    assert ACTConfig(cameras=["cam_high", "cam_wrist"]).cameras == ("cam_high", "cam_wrist")   # JSON lists


@pytest.mark.parametrize("kw, words", [
    (dict(hidden_dim=500, n_heads=8), "divisible by n_heads"),
    (dict(hidden_dim=34, n_heads=2), "multiple of 4"),
    (dict(dropout=1.0), "dropout"),
    (dict(cameras=()), "cameras is empty"),
    (dict(cameras=("tac_left",)), "distinct"),
    (dict(dec_layers=0), "dec_layers"),
    (dict(camera_stride=8), "camera_stride"),
    (dict(tactile_stride=8), "tactile_stride"),
])
def test_config_rejects_bad_values(kw, words):
    with pytest.raises(ValueError, match=words):
        ACTConfig(**kw)


def test_unknown_arm_and_bad_inputs_are_refused(baseline):
    with pytest.raises(ValueError, match="unknown arm 'oracle'"):
        ACTPolicy(tiny_cfg(), "oracle")
    b = make_batch(baseline.cfg)
    with pytest.raises(ValueError, match="missing 'tac_right'"):
        baseline(b["qpos"], {k: v for k, v in b["images"].items() if k != "tac_right"})
    with pytest.raises(ValueError, match="divide by 255"):
        baseline(b["qpos"], {**b["images"], "cam_high": (b["images"]["cam_high"] * 255).to(torch.uint8)})
    with pytest.raises(ValueError, match="reads no future"):
        baseline(b["qpos"], b["images"], forced_zero=True)


def test_same_seed_same_model_and_output():
    cfg = tiny_cfg()
    a, b = build(cfg, seed=3), build(cfg, seed=3)
    batch = make_batch(cfg)
    for (na, pa), (nb, pb) in zip(a.state_dict().items(), b.state_dict().items()):
        assert na == nb and torch.equal(pa, pb)
    a.eval(), b.eval()
    with torch.no_grad():
        assert torch.equal(a(batch["qpos"], batch["images"])["a_hat"], b(batch["qpos"], batch["images"])["a_hat"])


def test_architecture_matches_act(baseline):
    """Frozen-BN ResNet-18 per stream, spatial camera tokens, one token per tactile sensor, chunk of queries."""
    cfg, b = baseline.cfg, make_batch(baseline.cfg, size=64)
    assert set(baseline.current_cams) == set(cfg.cameras) and set(baseline.current_tacs) == set(cfg.tactile)
    bns = [m for m in baseline.modules() if isinstance(m, (torch.nn.BatchNorm2d, FrozenBatchNorm2d))]
    assert bns and all(isinstance(m, FrozenBatchNorm2d) for m in bns)
    assert len(baseline.decoder.layers) == cfg.dec_layers and len(baseline.encoder.layers) == cfg.enc_layers
    q, current, pos = baseline.current_memory(b["qpos"], b["images"])
    assert q.shape == (2, cfg.hidden_dim)
    assert current.shape == (2, 2 * 2 + 2, cfg.hidden_dim)       # 64x64 -> 2x2 camera tokens + 2 tactile tokens
    assert torch.equal(pos[:4], sine_pos_2d(2, 2, cfg.hidden_dim))
    assert torch.equal(pos[4:], baseline.tactile_pos.weight)
    assert baseline(b["qpos"], b["images"])["a_hat"].shape == (2, cfg.chunk_size, cfg.action_dim)


def test_camera_stride_16_gives_four_times_the_camera_tokens_with_the_same_parameters(baseline):
    """camera_stride=16 (the feature-grid trial): 64x64 -> a 4x4 camera grid and its 2-D sine positions,
    tactile tokens unchanged, the very same parameter names and shapes (a stride-32 state_dict loads)."""
    cfg = tiny_cfg(camera_stride=16)
    fine, b = build(cfg), make_batch(cfg, size=64)
    q, current, pos = fine.current_memory(b["qpos"], b["images"])
    assert current.shape == (2, 4 * 4 + 2, cfg.hidden_dim)
    assert torch.equal(pos[:16], sine_pos_2d(4, 4, cfg.hidden_dim))
    assert {k: v.shape for k, v in fine.state_dict().items()} == {k: v.shape for k, v in baseline.state_dict().items()}
    fine.load_state_dict(baseline.state_dict())
    assert fine.current_tacs["tac_left"].backbone.layer4[0].conv1.stride == (2, 2)     # tactile trunks untouched
    assert fine(b["qpos"], b["images"], b["actions"], b["is_pad"])["a_hat"].shape == (2, cfg.chunk_size, cfg.action_dim)


def test_tactile_stride_16_gives_each_pad_a_grid_of_tokens_and_the_afm_family_refuses_it(baseline):
    """tactile_stride=16 (the touch probe): a 32x32 pad -> a 2x2 grid of tokens, each at its pad's learned
    position plus the cell's sine position (where on the gel a press is becomes which token it is in); same
    parameter shapes as the pooled pads (a stride-32 state_dict loads); the future memory reads one token per
    pad and frame, so the AFM family refuses the grid."""
    cfg = tiny_cfg(tactile_stride=16)
    grid, b = build(cfg), make_batch(cfg, size=64)
    b["images"] = {**b["images"], **{n: torch.rand(2, 3, 32, 32) for n in cfg.tactile}}
    tokens, grids = grid.encode_current(b["images"])
    assert tokens.shape == (2, 2 * 2 + 2 * 4, cfg.hidden_dim) and grids == ((2, 2), (2, 2), (2, 2))
    pos = grid.current_pos(grids, torch.device("cpu"))
    cells = sine_pos_2d(2, 2, cfg.hidden_dim)
    assert torch.equal(pos[4:8], grid.tactile_pos.weight[0] + cells)
    assert torch.equal(pos[8:], grid.tactile_pos.weight[1] + cells)
    assert {k: v.shape for k, v in grid.state_dict().items()} == {k: v.shape for k, v in baseline.state_dict().items()}
    assert grid(b["qpos"], b["images"], b["actions"], b["is_pad"])["a_hat"].shape == (2, cfg.chunk_size, cfg.action_dim)
    assert grid._check(b["qpos"], b["images"], (tokens, grids)) is None
    with pytest.raises(ValueError, match="tactile_stride=16"):
        ACTPolicy(cfg, "ifm")


def test_images_are_imagenet_normalised_inside_the_model(baseline):
    enc = baseline.current_cams["cam_high"]
    x = torch.rand(1, 3, 32, 32)
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    torch.testing.assert_close(enc(x), enc.proj(enc.backbone((x - mean) / std)))


def test_baseline_memory_is_latent_proprio_current(baseline):
    b = make_batch(baseline.cfg)
    latent = torch.randn(2, baseline.cfg.hidden_dim)
    mem, pos = baseline.memory(b["qpos"], b["images"], latent, None)
    q, current, current_pos = baseline.current_memory(b["qpos"], b["images"])
    assert torch.equal(mem[:, 0], latent) and torch.equal(mem[:, 1], q) and torch.equal(mem[:, 2:], current)
    assert torch.equal(pos[:2], baseline.latent_proprio_pos.weight) and torch.equal(pos[2:], current_pos)


def test_decoder_reads_last_layer(baseline):
    """Quirk 1: every decoder layer reaches the loss (ACT's hs[0] leaves layers 2..7 without gradient)."""
    b = make_batch(baseline.cfg)
    baseline.zero_grad()
    out = baseline(b["qpos"], b["images"], b["actions"], b["is_pad"])
    baseline.loss(out, b["actions"], b["is_pad"])["loss"].backward()
    for layer in baseline.decoder.layers:
        assert layer.ff[-1].weight.grad.abs().sum() > 0
    baseline.zero_grad()


def test_l1_divides_by_all_entries(baseline):
    """Quirk 2 / Eq. 12: mean(|a_hat - a| * 1_not-pad) over every entry, padded ones in the denominator."""
    B, k, A = 2, baseline.cfg.chunk_size, baseline.cfg.action_dim
    actions = torch.zeros(B, k, A)
    is_pad = torch.zeros(B, k, dtype=torch.bool)
    is_pad[:, 3:] = True                                           # 3 of 5 steps valid
    out = {"a_hat": torch.ones(B, k, A) * 2.0, "mu": torch.zeros(B, 4), "logvar": torch.zeros(B, 4)}
    losses = baseline.loss(out, actions, is_pad)
    assert losses["l1"].item() == pytest.approx(2.0 * 3 / 5)        # valid-only would give 2.0
    assert losses["kl"].item() == 0.0


def test_baseline_loss_is_l1_plus_weighted_kl(baseline):
    b = make_batch(baseline.cfg)
    torch.manual_seed(1)
    out = baseline(b["qpos"], b["images"], b["actions"], b["is_pad"])
    losses = baseline.loss(out, b["actions"], b["is_pad"])
    mu, logvar = out["mu"], out["logvar"]
    assert mu.shape == (2, baseline.cfg.latent_dim)
    expected_kl = (0.5 * (mu ** 2 + logvar.exp() - 1 - logvar)).sum(1).mean()
    torch.testing.assert_close(losses["kl"], expected_kl)
    torch.testing.assert_close(losses["loss"], losses["l1"] + 10.0 * losses["kl"])
    assert kl_divergence(torch.zeros(3, 4), torch.zeros(3, 4)).item() == 0.0
    with pytest.raises(ValueError, match="CVAE posterior"):
        baseline.loss(baseline(b["qpos"], b["images"]), b["actions"], b["is_pad"])


def test_cvae_reads_actions_in_training_and_z_is_zero_at_inference(baseline):
    b = make_batch(baseline.cfg)
    baseline.eval()
    with torch.no_grad():
        torch.manual_seed(0)
        with_a = baseline(b["qpos"], b["images"], b["actions"], b["is_pad"])["a_hat"]
        torch.manual_seed(0)
        with_other_a = baseline(b["qpos"], b["images"], -b["actions"], b["is_pad"])["a_hat"]
        infer = baseline(b["qpos"], b["images"])
        mem, pos = baseline.memory(b["qpos"], b["images"], baseline.latent_out_proj.bias.expand(2, -1), None)
        by_hand = baseline.action_head(baseline.decoder(
            torch.zeros(2, baseline.cfg.chunk_size, baseline.cfg.hidden_dim), baseline.encoder(mem, pos),
            baseline.query_embed.weight[None], pos))
    baseline.train()
    assert not torch.allclose(with_a, with_other_a)
    assert infer["mu"] is None
    torch.testing.assert_close(infer["a_hat"], by_hand)            # z = 0 -> latent token = latent_out_proj bias


def test_backbone_weights_file(tmp_path):
    torch.manual_seed(5)
    ref = torchvision.models.resnet18(weights=None)
    path = tmp_path / "resnet18.pth"
    torch.save(ref.state_dict(), path)
    model = ACTPolicy(tiny_cfg(camera_weights=str(path), tactile=()))
    torch.testing.assert_close(model.current_cams["cam_high"].backbone.layer4[1].conv2.weight,
                               ref.layer4[1].conv2.weight)
    torch.testing.assert_close(model.current_cams["cam_high"].backbone.bn1.running_var, ref.bn1.running_var)
    with pytest.raises(FileNotFoundError, match="nope.pth"):
        ACTPolicy(tiny_cfg(camera_weights=str(tmp_path / "nope.pth")))
    torch.save({"foo": torch.zeros(1)}, tmp_path / "bad.pth")
    with pytest.raises(ValueError, match="not a resnet18 state_dict"):
        ACTPolicy(tiny_cfg(tactile_weights=str(tmp_path / "bad.pth")))


def test_aggregator_hand_worked():
    """Quirk 3: chunks of 3, decay ln 2 so weights halve per call of age; the newest weighs most."""
    chunks = [torch.tensor([[1.0], [2.0], [3.0]]),      # predicted at call 0
              torch.tensor([[10.0], [20.0], [30.0]]),   # call 1
              torch.tensor([[100.0], [200.0], [300.0]]),
              torch.tensor([[1000.0], [2000.0], [3000.0]])]
    agg = ChunkAggregator(chunk_size=3, decay=math.log(2))
    got = [agg(c).item() for c in chunks]
    expected = [1.0,
                (0.5 * 2.0 + 1.0 * 10.0) / 1.5,                        # ages 1, 0
                (0.25 * 3.0 + 0.5 * 20.0 + 1.0 * 100.0) / 1.75,        # ages 2, 1, 0
                (0.25 * 30.0 + 0.5 * 200.0 + 1.0 * 1000.0) / 1.75]     # chunk 0 expired
    assert got == pytest.approx(expected)
    torch.testing.assert_close(agg.weights(torch.tensor([2.0, 1.0, 0.0])), torch.tensor([1, 2, 4]) / 7.0)

    act_code = ChunkAggregator(chunk_size=3, decay=math.log(2), weigh_newest=False)   # ACT: oldest weighs most
    got = [act_code(c).item() for c in chunks]
    assert got[2] == pytest.approx((4 * 3.0 + 2 * 20.0 + 1 * 100.0) / 7)
    act_code.reset()
    assert act_code(chunks[3]).item() == 1000.0


def test_aggregator_default_decay_and_shape_check():
    agg = ChunkAggregator.from_config(ACTConfig())
    assert agg.decay == 0.01 and agg.weigh_newest
    w = agg.weights(torch.arange(49, -1, -1, dtype=torch.float32))      # 50 chunks cover a call, oldest first
    assert w[-1] == w.max() and (w[-1] / w[0]).item() == pytest.approx(math.exp(0.49))
    with pytest.raises(ValueError, match=r"\(50, action_dim\)"):
        agg(torch.zeros(1, 50, 8))


def test_param_groups_baseline_single_group(baseline):
    groups = param_groups(baseline, lr=1e-5, weight_decay=1e-4, gate_lr=1e-3)
    assert len(groups) == 1 and groups[0]["lr"] == 1e-5 and groups[0]["weight_decay"] == 1e-4
    assert sum(p.numel() for p in groups[0]["params"]) == count_parameters(baseline)[1] == count_parameters(baseline)[0]
