"""The protocol's numbers (Sec. III-C, IV-D): the presets, each field's reason beside it, and `--set` trials.
train.py and evaluate.py read them here, neither from the other.

`paper` holds every number of the paper; `cpu` (the default) keeps the architecture and protocol and scales
what a 2-core laptop cannot afford; `smoke` is tiny, for tests. Every field where a preset (or a `--set`
trial) departs from `paper` is printed with its reason when a run starts.
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field

import act
import afm
import sim_env
from act import why

# ----------------------------------------------------------------------------- presets

@dataclass(frozen=True)
class Preset:
    """Every number of the protocol. Defaults are the paper's (Sec. III-C, IV-D).

    The model's numbers live in its own configs under their own names (`act` is an act.ACTConfig, `afm` an
    afm.AFMConfig, both with the paper's defaults, and their reasons beside their fields there);
    `act.cameras` and `afm.route` are filled per task and arm.
    """
    name: str = "paper"
    # demos: must equal the recorded data's SimConfig (sizes defined once, in sim_env.PRESET_SIZES)
    image_size: tuple[int, int] = why(sim_env.PRESET_SIZES["paper"][0], "rendering and ResNet cost on CPU")
    tactile_size: tuple[int, int] = why(sim_env.PRESET_SIZES["paper"][1], "rendering and ResNet cost on CPU")
    act: act.ACTConfig = field(default_factory=act.ACTConfig)      # Sec. III-C: chunk 50, hidden 512, 8 heads, ...
    afm: afm.AFMConfig = field(default_factory=afm.AFMConfig)      # Sec. III-A/B: N = 100 future frames, 12 slots
    # baseline training only: random shift of each camera image by up to this many pixels (DrQ: replicate-pad,
    # random crop back); 0 = off, as the paper
    augment_shift: int = why(0, "from-scratch encoders on 40-50 demos overfit; random shift is DrQ's and Diffusion "
                                "Policy's remedy (training only; cameras, not tactile pads; off in the AFM family, "
                                "whose current encoders are frozen and cached)")
    # paper: the future ResNet-18s train; False freezes them at their baseline copies, so their features are
    # computed once per demo frame
    train_future_encoders: bool = why(True, "their backward dominates AFM cost; frozen copies are encoded once per "
                                            "frame (the two-camera tasks' fusion MLP still trains where a future "
                                            "is read)")
    # baseline UniVTAC-ACT* (UniVTAC's ACT config): constant lr, AdamW
    act_steps: int = why(4000, "CPU budget: 1800 x 32 samples (the paper's 4000 x 64)")
    act_batch: int = why(64, "CPU budget: chosen on development episodes (reports/recipe/ablation/)")
    act_lr: float = why(1e-5, "backbones start random here (no pretrained weights offline) and train fewer steps")
    act_wd: float = 1e-4
    # AFM family (Sec. IV-D)
    afm_steps: int = why(2000, "CPU budget")
    micro_batch: int = why(1, "memory only: the effective batch is unchanged")
    effective_batch: int = 16        # micro 1 x accumulation 8 x 2 GPUs
    lr: float = why(1e-5, "4x fewer steps than the paper")
    weight_decay: float = 1e-4
    gate_lr: float = why(1e-3, "4x fewer steps: lets the gates travel as far as in the paper's 2000 steps")
    min_lr: float = 1e-6             # cosine annealing floor
    clip: float = 1.0
    diag_every: int = why(100, "shorter run")
    ckpt_every: int = why(500, "shorter run, resumable more often")
    # the preset whose trained baseline the AFM family starts from (None: this one); a preset that only re-runs
    # the AFM stage names another
    baseline_preset: str | None = why(None, "re-runs only the AFM stage, from that preset's baseline checkpoint")
    # a positive control only, beyond the paper: the AFM stage trains on every goal of each training scene
    # (record_demos.episode_reset), the baseline on the scenes' own goals
    afm_every_goal: bool = why(False, "a recipe trial on the control: one scene with every goal, so only the future "
                                      "tells the training demos apart (with one goal per scene a goal-blind policy "
                                      "fits them as well)")

    def validate(self) -> None:
        """The model configs validate themselves when built; what is left is the protocol's own numbers."""
        if self.augment_shift < 0 or 2 * self.augment_shift >= min(self.image_size):
            raise ValueError(f"preset {self.name}: augment_shift={self.augment_shift} must be >= 0 and less than "
                             f"half the image size {self.image_size}")
        if self.effective_batch % self.micro_batch:
            raise ValueError(f"preset {self.name}: effective_batch={self.effective_batch} is not a multiple "
                             f"of micro_batch={self.micro_batch}")


PAPER = Preset()
# 2-core laptop: same protocol; smaller frames and width, smaller step
# budgets (their cost: reports/speed/), and the baseline recipe
# chosen on development episodes of Put Shelf and Insert Hole
# (reports/recipe/ablation/): batch 32 x 1800 steps, ACT's frozen batch norm
# and seven decoder layers kept (GroupNorm and one decoder layer each won
# on Put Shelf and lost on Insert Hole).
CPU = dataclasses.replace(
    PAPER, name="cpu", image_size=sim_env.PRESET_SIZES["cpu"][0], tactile_size=sim_env.PRESET_SIZES["cpu"][1],
    act=act.ACTConfig(hidden_dim=128, dim_feedforward=512),
    train_future_encoders=False, act_steps=1800, act_batch=32, act_lr=1e-4, afm_steps=500, micro_batch=16,
    lr=1e-4, gate_lr=4e-3, diag_every=50, ckpt_every=100)
PRESETS: dict[str, Preset] = {
    "paper": PAPER,
    "cpu": CPU,
    # the cpu preset with the paper's AFM-stage budget (Sec. IV-D: 2000 steps, lr 1e-5, gate lr 1e-3,
    # checkpoints every 500), from the cpu preset's baseline: the checkpoint the cpu AFM family starts from
    "cpu_afm2000": dataclasses.replace(
        CPU, name="cpu_afm2000", afm_steps=PAPER.afm_steps, lr=PAPER.lr, gate_lr=PAPER.gate_lr,
        ckpt_every=PAPER.ckpt_every, baseline_preset="cpu"),
    # tests only: seconds per run
    "smoke": dataclasses.replace(
        PAPER, name="smoke", image_size=sim_env.PRESET_SIZES["smoke"][0],
        tactile_size=sim_env.PRESET_SIZES["smoke"][1],
        act=act.ACTConfig(chunk_size=10, hidden_dim=32, n_heads=2, enc_layers=1, dec_layers=1, dim_feedforward=64,
                          dropout=0.0, latent_dim=8),
        afm=afm.AFMConfig(n_future=4, future_chunk=2), act_steps=4, act_batch=2, afm_steps=4, micro_batch=1,
        effective_batch=2, diag_every=2, ckpt_every=2),
}


NESTED = ("act", "afm")   # Preset fields that are model configs: their fields are named act.<field>, afm.<field>


def flat_fields(preset: Preset) -> dict[str, object]:
    """Every number of the preset by name: its own fields, and act.<field> / afm.<field> of the model configs."""
    out = {}
    for f in dataclasses.fields(preset):
        value = getattr(preset, f.name)
        if f.name in NESTED:
            out |= {f"{f.name}.{g.name}": getattr(value, g.name) for g in dataclasses.fields(value)}
        elif f.name != "name":
            out[f.name] = value
    return out


def deviations(preset: Preset) -> dict[str, tuple]:
    """{field: (paper value, preset value)} for every field where the preset departs from the paper."""
    paper = flat_fields(PAPER)
    return {name: (paper[name], value) for name, value in flat_fields(preset).items() if paper[name] != value}


def reason(name: str) -> str | None:
    """The reason written beside field `name` of `flat_fields` (act.<field> and afm.<field> in the model configs'
    own classes), printed beside a deviation; None where the field has none."""
    config, _, field_name = name.rpartition(".")
    owner = {"": Preset, "act": act.ACTConfig, "afm": afm.AFMConfig}[config]
    return next((f.metadata.get("why") for f in dataclasses.fields(owner) if f.name == field_name), None)


def override(preset: Preset, assignments: list[str]) -> Preset:
    """The preset with FIELD=VALUE overrides (VALUE read as JSON, else as a string), for recipe trials.

    FIELD is a name of `flat_fields` (act_batch, act.dec_layers, afm.n_future); a model-config field may also
    be given bare (dec_layers) where only one config has it.
    """
    names = list(flat_fields(preset))
    changes: dict[str, dict] = {"": {}, **{n: {} for n in NESTED}}
    for item in assignments:
        name, eq, text = item.partition("=")
        qualified = [n for n in names if n == name or n.split(".")[-1] == name and "." in n and "." not in name]
        if not eq or len(qualified) != 1:
            raise ValueError(f"--set {item!r}: expected FIELD=VALUE with FIELD one of {', '.join(names)}")
        value = field_value(text)
        config, _, field_name = qualified[0].rpartition(".")
        changes[config][field_name] = tuple(value) if isinstance(value, list) else value
    nested = {n: dataclasses.replace(getattr(preset, n), **changes[n]) for n in NESTED if changes[n]}
    return dataclasses.replace(preset, **changes[""], **nested)


def field_value(text: str):
    """A --set VALUE: JSON where it parses (1e-4, true, [], ["tac_left"]), a bracketed list of bare words
    ([tac_left, tac_right]) as those strings, anything else as the string itself."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        if text.startswith("[") and text.endswith("]"):
            return [word.strip() for word in text[1:-1].split(",") if word.strip()]
        return text


def sim_config(preset: Preset) -> sim_env.SimConfig:
    return sim_env.SimConfig(image_size=tuple(preset.image_size), tactile=tuple(preset.tactile_size))
