"""Are two checkpoints' weights the same to the last bit? Usage: python same_weights.py A.pt B.pt
Prints how many of the model's tensors are bitwise equal, the first that is not, and whether the optimizer's
moments (exp_avg, exp_avg_sq) are equal too (they need not be for the weights to be)."""
import sys

import torch

a, b = (torch.load(p, weights_only=False, map_location="cpu") for p in sys.argv[1:3])
names = list(a["model"])
same = [n for n in names if torch.equal(a["model"][n], b["model"][n])]
print(f"model: {len(same)}/{len(names)} tensors bitwise equal"
      + ("" if len(same) == len(names) else f"; first differing: {next(n for n in names if n not in same)}"))
if "optimizer" in a and "optimizer" in b:
    sa, sb = a["optimizer"]["state"], b["optimizer"]["state"]
    for key in ("exp_avg", "exp_avg_sq"):
        eq = sum(torch.equal(sa[i][key], sb[i][key]) for i in sa)
        print(f"optimizer {key}: {eq}/{len(sa)} tensors bitwise equal")
