"""What a dropout mask costs on this CPU, and whether any torch draw gives its bits faster. Usage: python rng_cost.py
Times bernoulli_(0.9) (what nn.Dropout draws), torch.rand float32 / float64 and randint on 4M elements (2 threads),
then checks bernoulli_'s bits against uniform float64 / float32 draws from the same seed compared with p."""
import time
import torch
torch.set_num_threads(2)
n = 4_000_000
x = torch.empty(n)
draws = {"bernoulli_(0.9)": lambda: x.bernoulli_(0.9), "rand float32": lambda: torch.rand(n),
         "rand float64": lambda: torch.rand(n, dtype=torch.float64), "randint": lambda: torch.randint(0, 2 ** 31, (n,))}
for name, draw in draws.items():
    draw()
    t = time.perf_counter()
    for _ in range(5):
        draw()
    print(f"{name:16s} {(time.perf_counter() - t) / 5 / n * 1e9:.2f} ns per element")
mask = torch.empty(1000).bernoulli_(0.9, generator=torch.Generator().manual_seed(0))
for dtype in (torch.float64, torch.float32):
    u = torch.rand(1000, dtype=dtype, generator=torch.Generator().manual_seed(0))
    print(f"bernoulli_ bits == rand({dtype}) < p:", torch.equal(mask, (u < 0.9).float()))
