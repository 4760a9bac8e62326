"""A fixed CPU workload timed in a fresh process: ResNet-18 forward + backward on one seeded batch, 2 threads.

It reads no project file, so its seconds say how fast the machine is at that moment, whatever a training
process beside it has become (watch_train.py pauses the training while it runs)."""
import time

import torch
import torchvision

torch.manual_seed(0)
torch.set_num_threads(2)
model = torchvision.models.resnet18(num_classes=10)
x = torch.randn(32, 3, 96, 96)                        # (B, C, H, W)
for _ in range(3):                                    # warm-up: allocator, oneDNN primitives
    model(x).sum().backward()
t, n = time.perf_counter(), 15
for _ in range(n):
    model.zero_grad()
    model(x).sum().backward()
print(f"microbench {(time.perf_counter() - t) / n:.4f} s/iter")
