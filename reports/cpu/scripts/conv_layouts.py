"""One ResNet-18 convolution alone, forward + backward at batch 16 (2 torch threads), its weight contiguous or
channels-last, its input channels-last (as act.image_tensor's images make every activation): ms per call.
Usage: python conv_layouts.py. The shapes are the cpu preset's layer3/layer4 (64x64 cameras, 32x32 tactile)."""
import time
import torch

CASES = [(256, 512, 3, 2, 2), (512, 512, 3, 1, 1), (256, 512, 1, 2, 2), (256, 512, 3, 2, 4), (512, 512, 3, 1, 2),
         (256, 512, 1, 2, 4), (128, 256, 3, 2, 4), (256, 256, 3, 1, 2), (256, 256, 3, 1, 4)]
torch.manual_seed(0)
print(f"{'in':>4}{'out':>5}{'k':>3}{'stride':>7}{'input':>7}{'contiguous ms':>15}{'channels-last ms':>18}")
for cin, cout, k, stride, hw in CASES:
    ms = []
    for channels_last in (False, True):
        conv = torch.nn.Conv2d(cin, cout, k, stride=stride, padding=k // 2, bias=False)
        if channels_last:
            conv.to(memory_format=torch.channels_last)
        x = torch.randn(16, cin, hw, hw).contiguous(memory_format=torch.channels_last).requires_grad_()
        for i in range(23):
            if i == 3:
                t = time.perf_counter()
            conv.weight.grad = x.grad = None
            conv(x).sum().backward()
        ms.append((time.perf_counter() - t) / 20 * 1e3)
    print(f"{cin:>4}{cout:>5}{k:>3}{stride:>7}{f'{hw}x{hw}':>7}{ms[0]:>15.2f}{ms[1]:>18.2f}")
