"""Does a rollout row's chunk depend on its batch-mates in the transformer? Usage: python row_bits.py
At the cpu preset (Lift Can and Put Shelf; baseline and Zero-Train, whose future needs no demo), a worker's frozen
policy (one thread), 16 random observations: the current ResNet-18s once on all 16, then the transformer on the
first b rows together against each row alone, b = 2..16. Prints whether all b rows were bitwise equal."""
import sys, os
sys.path.insert(0, os.getcwd())
import numpy as np, torch
import act, presets, train, evaluate as ev
torch.set_num_threads(1)
preset = presets.PRESETS["cpu"]
stats = {"qpos_mean": np.zeros(8, np.float32), "qpos_std": np.ones(8, np.float32)}
for task in ("lift_can", "put_shelf"):
    for arm in ("act", "zero-train"):
        torch.manual_seed(0)
        afm_cfg = train.afm_config(preset, arm) if arm != "act" else None
        policy = ev.inference_policy(act.ACTPolicy(train.act_config(preset, task), arm, afm_cfg))
        sizes = {n: preset.image_size for n in policy.cfg.cameras} | {n: preset.tactile_size for n in policy.cfg.tactile}
        rng = np.random.default_rng(0)
        obs = [{"qpos": rng.normal(size=8).astype(np.float32),
                "images": {n: rng.integers(0, 256, (*hw, 3), dtype=np.uint8) for n, hw in sizes.items()}}
               for _ in range(16)]
        qpos, images = act.preprocess(np.stack([o["qpos"] for o in obs]),
                                      {n: np.stack([o["images"][n] for o in obs]) for n in policy.cfg.streams}, stats)
        with torch.no_grad():
            tokens, grids = policy.encode_current(images)
            alone = [policy(qpos[i:i + 1], {}, current=(tokens[i:i + 1], grids))["a_hat"][0] for i in range(16)]
            equal = {}
            for b in range(2, 17):
                together = policy(qpos[:b], {}, current=(tokens[:b], grids))["a_hat"]
                equal[b] = all(torch.equal(together[i], alone[i]) for i in range(b))
        print(task, arm, "rows bitwise equal alone and together, by batch size:", equal)
