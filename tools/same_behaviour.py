"""No-behaviour-change check for a refactor: the smoke-size pipeline of two code trees, output by output.

    python tools/same_behaviour.py OLD_TREE NEW_TREE     # e.g. a `git worktree` of the old commit, and .

In each tree (one torch thread, so the bits do not depend on the machine's
cores) it runs the commands a user runs: record three put_shelf demos at the
smoke preset, train the baseline and AFM on two of them, roll out act and
oracle on the third with a GIF, then the oracle with every other future
provider and both touch-blind. Then it compares the demo files and the
manifest byte for byte, every tensor of every checkpoint (model and optimizer;
the files themselves differ, they carry the code version), the normalisation,
the training logs (less the timings) and the rollout records and GIFs (the GIF
pins every action of the rollout, not only its outcome). Prints each output's
digest for both trees and exits 1 on the first difference.
"""
from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
import tempfile

import torch

TASK = "put_shelf"


def run_pipeline(code: str, out: str) -> None:
    env = dict(os.environ, OMP_NUM_THREADS="1")
    data, runs, results = (os.path.join(out, d) for d in ("data", "runs", "results"))
    commands = [["sim_tasks.py", "--task", TASK, "--episodes", "0-1,50", "--preset", "smoke", "--out", data,
                 "--workers", "1"],
                ["train.py", "--arm", "afm", "--task", TASK, "--preset", "smoke", "--data", data, "--runs", runs,
                 "--episodes", "0-1"]]
    commands += [["evaluate.py", "--task", TASK, "--conditions", c, "--episodes", "50", "--preset", "smoke",
                  "--data", data, "--runs", runs, "--results", results, "--workers", "1", "--envs", "1",
                  "--gif", os.path.join(out, c + ".gif")] for c in ("act", "oracle")]
    smoke_eval = ["--task", TASK, "--preset", "smoke", "--data", data, "--runs", runs, "--results", results + "_short",
                  "--workers", "1", "--envs", "2", "--max-calls", "20"]      # their own folder: another horizon
    commands += [["evaluate.py", *smoke_eval, "--conditions", "oracle", "--episodes", "1,50", "--providers",
                  "visual-mismatch,tactile-mismatch,tactile-shift,retrieval"],
                 ["evaluate.py", *smoke_eval, "--conditions", "act,oracle", "--episodes", "50", "--touch-blind"]]
    for command in commands:
        done = subprocess.run([sys.executable, *command], cwd=code, env=env, capture_output=True, text=True)
        if done.returncode:
            raise SystemExit(f"{code}: `python {' '.join(command)}` failed:\n{done.stderr[-2000:]}")


def sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()[:16]


def tensors(obj, prefix: str = ""):
    if isinstance(obj, torch.Tensor):
        yield prefix, obj
    elif isinstance(obj, dict):
        for k in sorted(obj, key=str):
            yield from tensors(obj[k], f"{prefix}/{k}")
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            yield from tensors(v, f"{prefix}/{i}")


def digest(out: str) -> dict:
    d = {}
    folder = os.path.join(out, "data", TASK)
    for name in sorted(os.listdir(folder)):
        if name.endswith(".hdf5") or name == "manifest.json":
            d[f"data/{name}"] = sha(open(os.path.join(folder, name), "rb").read())
    for arm in ("act", "afm"):
        run = os.path.join(out, "runs", "smoke", TASK, arm)
        for name in ("final.pt", "resume.pt"):
            ckpt = torch.load(os.path.join(run, name), map_location="cpu", weights_only=False)
            h = hashlib.sha256()
            for key, t in tensors({"model": ckpt["model"], "optimizer": ckpt.get("optimizer", {})}):
                h.update(key.encode())
                h.update(t.detach().contiguous().numpy().tobytes())
            d[f"{arm}/{name}"] = [h.hexdigest()[:16], sha(json.dumps(ckpt["norm"]).encode()), ckpt["step"]]
        lines = [{k: v for k, v in json.loads(ln).items() if k != "sec_per_step"}
                 for ln in open(os.path.join(run, "log.jsonl"))]
        d[f"{arm}/log.jsonl"] = sha(json.dumps(lines).encode())
    for condition in ("act", "oracle"):
        d[f"rollout/{condition}.gif"] = sha(open(os.path.join(out, condition + ".gif"), "rb").read())
    for results in ("results", "results_short"):
        folder = os.path.join(out, results, TASK)
        for name in sorted(os.listdir(folder)):
            if name.endswith(".jsonl"):
                records = [{k: v for k, v in json.loads(ln).items() if k not in ("checkpoint", "seconds")}
                           for ln in open(os.path.join(folder, name))]
                d[f"{results}/{name}"] = sha(json.dumps(records).encode())
        d[f"{results}/mapping.json"] = sha(open(os.path.join(folder, "mapping.json"), "rb").read())
    return d


def main(argv: list[str]) -> int:
    if len(argv) != 2 or not all(os.path.isfile(os.path.join(t, "train.py")) for t in argv):
        print("error: usage: python tools/same_behaviour.py OLD_TREE NEW_TREE (each a checkout with train.py)",
              file=sys.stderr)
        return 2
    found = []
    with tempfile.TemporaryDirectory(prefix="same_behaviour_") as root:
        for k, tree in enumerate(argv):
            out = os.path.join(root, str(k))
            run_pipeline(os.path.abspath(tree), out)
            found.append(digest(out))
    old, new = found
    for key in sorted(old.keys() | new.keys()):
        print(f"{'same' if old.get(key) == new.get(key) else 'DIFFERENT':9s} {key}: {old.get(key)} {new.get(key)}")
    differ = sorted(k for k in old.keys() | new.keys() if old.get(k) != new.get(k))
    print(f"{len(old)} outputs compared: " + (f"{len(differ)} differ ({', '.join(differ)})" if differ else "all bitwise the same"))
    return 1 if differ else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
