"""Machine-specific speed code, apart from the paper's protocol: each piece changes where memory lives or
how a benchmark names its machine, never a computed value (the tests pin that), so train.py and
evaluate.py read as the protocol with one call each.
"""
from __future__ import annotations

import ctypes
import os
import platform

import torch

import act
from presets import Preset


def conv_weights_in_run_layout(model: act.ACTPolicy, optimizer: torch.optim.Optimizer, preset: Preset) -> None:
    """Store each baseline convolution weight (and its AdamW moments) in the memory layout torch runs that
    convolution in, so that it is not copied into that layout at every forward and backward call.

    act.image_tensor permutes HWC frames to CHW without a copy, so the ResNet-18s run channels-last, and torch
    copied every contiguous weight into that order per call and each weight gradient back; except where a
    convolution's input is 1x1 (the tactile layer4 at 32x32: such a tensor is both layouts), which torch runs
    contiguous. One probe forward at the preset's image sizes finds those. The same bits, faster on
    the CPUs measured (reports/speed/README.md). Moments follow their weight because fused AdamW steps a
    channels-last weight with contiguous moments wrongly, silently (a resume.pt written before this change
    holds contiguous ones). The AFM family trains no convolution (its ResNet-18s are frozen and cached); on
    a GPU, where this was not measured, the weights stay contiguous."""
    area: dict[torch.nn.Conv2d, int] = {}
    hooks = [m.register_forward_pre_hook(lambda m, x: area.__setitem__(m, x[0].shape[-2] * x[0].shape[-1]))
             for m in model.modules() if isinstance(m, torch.nn.Conv2d)]
    with torch.no_grad():
        for encoders, (h, w) in ((model.current_cams, preset.image_size), (model.current_tacs, preset.tactile_size)):
            for enc in encoders.values():
                enc(torch.zeros(1, 3, h, w).contiguous(memory_format=torch.channels_last))
    for hook in hooks:
        hook.remove()
    for conv in (c for c, a in area.items() if a > 1):
        weight, state = conv.weight, optimizer.state.get(conv.weight, {})
        weight.data = weight.data.contiguous(memory_format=torch.channels_last)
        for key, v in state.items():
            if torch.is_tensor(v) and v.shape == weight.shape:
                state[key] = v.contiguous(memory_format=torch.channels_last)


def machine() -> str:
    """The CPU a benchmark ran on, printed with its figures: s/step is a property of the machine as much as
    of the code (reports/speed/README.md compares machines)."""
    try:
        with open("/proc/cpuinfo") as f:
            model = next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), "")
    except OSError:
        model = ""
    return (f"{model or platform.processor() or platform.machine()} ({os.cpu_count()} cores, "
            f"torch {torch.backends.cpu.get_cpu_capability()} kernels)")


M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3    # glibc's mallopt parameters (<malloc.h>)


def keep_freed_memory() -> bool:
    """Let glibc keep the memory a training step frees, for the next step to reuse.

    By default glibc serves large blocks (above a threshold it raises to at most 32 MiB as it goes) with
    fresh mmap pages and trims the heap's free top back to the kernel, so every step's activations and
    gradients are faulted in and zeroed by the kernel again (page faults measured in reports/speed/README.md).
    A fixed 32 MiB threshold and no trimming (the heap stays at its peak, about what a step holds anyway).
    Exact: only where memory comes from changes, no value computed in it. Returns False off glibc."""
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return False
    return bool(libc.mallopt(M_MMAP_THRESHOLD, 32 << 20)) and bool(libc.mallopt(M_TRIM_THRESHOLD, 2**31 - 1))
