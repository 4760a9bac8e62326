"""Put Shelf v3: where does the baseline's rollout stop, with touch and touch-blind? A diagnostic of the
trained policy on development episodes, not a result table.

For each episode it runs evaluate.rollout (the plain single-environment loop) for the baseline with touch
and touch-blind, and follows the bottle per call: the largest tilt reached (did the policy pitch it, as
the demos do, 60-80 deg), the smallest tilt after that peak (did it let the bottle swing back upright),
the call of the release (no finger touches it any more) and the outcome.

    PYTHONPATH=. python reports/touch/v3/scripts/put_shelf_phases.py runs/v3/cpu/put_shelf/act/final.pt runs/data_ps3
"""
from __future__ import annotations

import sys

import numpy as np
import torch

import evaluate
import sim_env
import sim_tasks
import storage

EPISODES = (100, 101, 102, 103, 104, 105, 106, 107)      # development episodes


class Follow(sim_env.Env):
    """An Env that notes the bottle's tilt and its finger contacts after every call."""
    def step(self, action, render: bool = True):
        obs = super().step(action, render)
        b = self.scene["bottle"]
        self.trace.append((sim_env.tilt_deg(self, b), len(self.finger_contacts(b))))
        return obs


def main(ckpt_path: str, data: str) -> None:
    torch.set_num_threads(1)
    policy, stats = evaluate.worker_policy(ckpt_path, evaluate.file_sha12(ckpt_path))
    manifest = storage.load_manifest(data, "put_shelf")
    env = Follow(sim_tasks.TASKS["put_shelf"], sim_env.SimConfig.from_dict(manifest["sim_config"]))
    print("| episode | condition | peak tilt (deg) at call | min tilt after it | release call | calls | success |")
    print("|---|---|---|---|---|---|---|")
    for e in EPISODES:
        seed = manifest["episodes"][str(e)]["seed"]
        for condition in ("act", "act@touch-blind"):
            env.trace = []
            trace = evaluate.rollout(env, policy, stats, condition, seed, env.horizon)
            tilt, held = (np.array(c) for c in zip(*env.trace))
            peak = int(tilt.argmax())
            free = [i for i in range(peak, len(held)) if held[i] == 0]
            print(f"| {e} | {condition} | {tilt[peak]:.0f} at {peak} | {tilt[peak:].min():.0f} | "
                  f"{free[0] if free else '-'} | {trace.steps} | {trace.success} |", flush=True)
    env.close()


if __name__ == "__main__":
    main(*sys.argv[1:3])
