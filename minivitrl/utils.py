"""Small helpers shared by the agent and the trainer (lessons 04-05)."""
from __future__ import annotations

import os
import platform
import random
import re

import numpy as np
import torch
from torch import nn

from .errors import ConfigError


def soft_update(net: nn.Module, target: nn.Module, tau: float) -> None:
    """Polyak average in place, target <- tau * net + (1 - tau) * target (lesson 04).

    The paper's Eq. (EMA) writes the weights the other way round; every codebase it builds
    on (SAC-AE, RAD, CURL) uses this form, with tau = 0.01 critic and 0.05 encoder (NOTES 3).
    No gradient: the target moves only by this average. One fused lerp over all tensors.
    """
    with torch.no_grad():
        online, targets = list(net.parameters()), list(target.parameters())
        if online:
            torch._foreach_lerp_(targets, online, tau)


def mlp(in_dim: int, hidden: int, out_dim: int) -> nn.Sequential:
    """Linear-ReLU-Linear-ReLU-Linear, the SAC-AE trunk for actor and critic."""
    return nn.Sequential(nn.Linear(in_dim, hidden), nn.ReLU(inplace=True),
                         nn.Linear(hidden, hidden), nn.ReLU(inplace=True),
                         nn.Linear(hidden, out_dim))


def orthogonal_init(module: nn.Module) -> None:
    """Orthogonal Linear weights; delta-orthogonal convolutions; zero biases (SAC-AE, RAD).

    A delta-orthogonal kernel is zero except at its centre tap, which holds an orthogonal
    (out x in) matrix with ReLU gain (Xiao et al. 2018): at initialisation each convolution
    is an orthogonal map of its input channels, so the signal keeps its scale through depth.
    """
    if isinstance(module, nn.Linear):
        nn.init.orthogonal_(module.weight.data)
    elif isinstance(module, nn.Conv2d):
        w = module.weight.data
        w.zero_()
        nn.init.orthogonal_(w[:, :, w.shape[2] // 2, w.shape[3] // 2], gain=nn.init.calculate_gain("relu"))
    else:
        return
    if module.bias is not None:
        module.bias.data.zero_()


def set_seed(seed: int) -> None:
    """Seed Python, NumPy and torch: the same seed on the same machine gives the same run."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def pick_device(device: str = "auto") -> torch.device:
    """'auto' takes CUDA when present, else the CPU; 'cuda' without a GPU is an error."""
    if not isinstance(device, str) or not re.fullmatch(r"auto|cpu|cuda(:\d+)?", device):
        raise ConfigError(f"unknown device {device!r}; valid: auto, cpu, cuda, cuda:N")
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda"):
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if count == 0:
            raise ConfigError(f"device {device!r} was asked for but torch sees no CUDA GPU; "
                              f"valid here: cpu, auto")
        if torch.device(device).index is not None and torch.device(device).index >= count:
            raise ConfigError(f"device {device!r} does not exist; valid: cuda:0..cuda:{count - 1}")
    return torch.device(device)


def bf16_supported(device: torch.device) -> bool:
    """Native bf16 matmuls: AMX or AVX-512-BF16 on a CPU, compute capability >= 8 on CUDA.
    Elsewhere bf16 is emulated and slower than fp32, so `auto` keeps fp32 there."""
    if device.type == "cuda":  # not is_bf16_supported(): it also says yes where bf16 is emulated
        return torch.cuda.is_available() and torch.cuda.get_device_capability(device)[0] >= 8
    cpu = torch.cpu
    return any(getattr(cpu, name, lambda: False)()
               for name in ("_is_amx_tile_supported", "_is_avx512_bf16_supported"))


PRECISIONS = ("auto", "fp32", "bf16")


def resolve_precision(precision: str, device: torch.device, prefers_bf16: bool) -> str:
    """'auto' -> 'bf16' for encoders measured faster in bf16 on hardware that has it."""
    if precision not in PRECISIONS:
        raise ConfigError(f"unknown precision {precision!r}; valid: {', '.join(PRECISIONS)}")
    if precision == "auto":
        return "bf16" if prefers_bf16 and bf16_supported(device) else "fp32"
    return precision


def numpy_state(state: tuple) -> dict:
    """A NumPy RandomState's state as a tensor and plain values, which a weights-only
    `torch.load` accepts (an ndarray it refuses)."""
    name, keys, pos, has_gauss, gauss = state
    return {"name": name, "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
            "has_gauss": int(has_gauss), "gauss": float(gauss)}


def numpy_state_tuple(state: dict) -> tuple:
    """The inverse of `numpy_state`, for `RandomState.set_state`."""
    return (state["name"], state["keys"].numpy().astype(np.uint32), state["pos"],
            state["has_gauss"], state["gauss"])


def rng_states() -> dict:
    """Every RNG the trainer draws from, for a checkpoint that resumes bit-for-bit; only
    tensors and plain values, so the checkpoint loads with weights_only=True."""
    state = {"python": random.getstate(), "numpy": numpy_state(np.random.get_state()),
             "torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_states(state: dict) -> None:
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    np.random.set_state(numpy_state_tuple(state["numpy"]))
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def machine_info() -> dict:
    """What a timing or a run was measured on: CPU model, cores, threads, bf16, torch, GPU."""
    model = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            model = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return {"cpu": model, "cores": os.cpu_count(), "torch_threads": torch.get_num_threads(),
            "bf16_native": bf16_supported(torch.device("cpu")),
            "torch": torch.__version__, "cuda": torch.cuda.get_device_name() if torch.cuda.is_available() else None}
