"""Where a training step's time goes in a py-spy raw profile: shares of the call made directly from
train.fit (Tensor.backward = backward, Module._wrapped_call_impl = forward, optimizer_step, make_batch, ...).
Usage: python spy_shares.py OUT.jsonl.spySTEP.txt   (written by watch_train.py)"""
import collections
import sys

shares, total = collections.Counter(), 0
for line in open(sys.argv[1]):
    stack, n = line.rstrip().rsplit(" ", 1)
    frames = stack.split(";")
    at = next((k for k, f in enumerate(frames) if f.startswith("fit (train.py")), None)
    below = frames[at + 1].split(" (")[0] if at is not None and at + 1 < len(frames) else "outside fit's calls"
    shares[below] += int(n)
    total += int(n)
print(f"{total} samples")
for name, n in shares.most_common(8):
    print(f"{n / total:6.1%}  {name}")
