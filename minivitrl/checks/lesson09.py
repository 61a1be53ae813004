"""Checks for exercises 09: the EMA as one `_foreach` call, and FLOPs counted by hand."""
from __future__ import annotations

import copy

import torch
from torch import nn

from ..bench import conv2d_flops, count_flops
from ._harness import check, generator
from .lesson04 import _ema_pairs


@check("the EMA of the target networks as one fused call")
def check_soft_update_foreach(chk) -> None:
    """fn(net, target, tau) -> None must give *bit for bit* what the per-tensor loop
    `for t, o in zip(target, net): t.lerp_(o, tau)` gives, with no Python loop: the fused
    `torch._foreach_lerp_` runs the same arithmetic as `lerp_`, so exact equality is the
    test. `t.mul_(1 - tau).add_(tau * o)` is the same formula rounded differently."""
    if not chk.no_loops("write the whole update as one torch._foreach_* call on the two parameter lists"):
        return
    for case, net, target, tau in _ema_pairs(generator()):
        want = copy.deepcopy(target)
        with torch.no_grad():
            for t, o in zip(want.parameters(), net.parameters()):
                t.lerp_(o, tau)
        online = [p.detach().clone() for p in net.parameters()]
        old = [p.detach().clone() for p in target.parameters()]
        ran, _ = chk.call(case, net, target, tau)
        if not ran:
            continue
        now, wants = list(target.parameters()), list(want.parameters())
        if any(not torch.equal(p, o) for p, o in zip(net.parameters(), online)):
            chk.fail(case, "net (the online network) was changed: the target moves towards net, not back")
        elif any(p.grad_fn is not None for p in now):
            chk.fail(case, "target's parameters are now part of the autograd graph: do the update under "
                     "torch.no_grad()")
        elif all(torch.equal(p, w) for p, w in zip(now, wants)):
            chk.ok()
        else:
            swapped = [torch.lerp(o, n, 1 - tau) for o, n in zip(old, online)]
            if tau != 0.5 and all(torch.allclose(p, q, atol=1e-6) for p, q in zip(now, swapped)):
                chk.fail(case, f"target moved by 1 - tau = {1 - tau:g} towards net instead of tau = {tau:g}: the "
                         f"weight is the third argument of lerp, the share of the *online* network")
            elif all(torch.equal(p, o) for p, o in zip(now, old)):
                chk.fail(case, "target did not change: update its tensors in place (a trailing underscore, "
                         "e.g. torch._foreach_lerp_)")
            elif all(torch.allclose(p, w, atol=1e-6, rtol=1e-5) for p, w in zip(now, wants)):
                diff = max((p - w).abs().max().item() for p, w in zip(now, wants))
                chk.fail(case, f"right formula, other rounding (largest difference {diff:.2g}): the loop uses "
                         f"lerp, so use torch._foreach_lerp_ rather than a mul_/add_ pair to match it exactly")
            else:
                chk.fail(case, "target is not tau * net + (1 - tau) * target: torch._foreach_lerp_(targets, "
                         "online, tau) moves each target tensor a fraction tau of the way to its online twin")


def _conv_cases():
    """(case, x shape, w shape, stride): the CNN's layers at lesson sizes, and odd ones."""
    return [("the CNN's first layer: batch 64, 9x84x84 -> 32 channels, 3x3, stride 2", (64, 9, 84, 84), (32, 9, 3, 3), 2),
            ("the CNN's later layers: batch 64, 32x41x41 -> 32, 3x3, stride 1", (64, 32, 41, 41), (32, 32, 3, 3), 1),
            ("batch 1, 3x5x5 -> 2 channels, 1x1 kernel, stride 1 (a per-pixel Linear)", (1, 3, 5, 5), (2, 3, 1, 1), 1),
            ("batch 2, 4x10x7 -> 6 channels, 5x3 kernel, stride 3 (not square, not divisible)", (2, 4, 10, 7), (6, 4, 5, 3), 3)]


@check("the FLOPs of one convolution's forward pass")
def check_conv2d_flops(chk) -> None:
    """fn(x_shape, w_shape, stride) -> int, compared with `bench.conv2d_flops` and with what
    `FlopCounterMode` counts for `conv2d` on tensors of those shapes (no padding)."""
    for case, xs, ws, s in _conv_cases():
        want = conv2d_flops(xs, ws, s)
        # the library's formula is what the counter counts
        assert want == count_flops(torch.nn.functional.conv2d, torch.zeros(xs), torch.zeros(ws), None, s)
        ran, got = chk.call(case, xs, ws, s)
        if not ran:
            continue
        b, c_in, h, w = xs
        c_out, _, kh, kw = ws
        ho, wo = (h - kh) // s + 1, (w - kw) // s + 1
        named = {want // 2: "the multiply-adds: each counts 2 FLOPs (a multiply and an add)",
                 want // b if b > 1 else -1: "one sample: multiply by the batch size B",
                 want // (kh * kw) if kh * kw > 1 else -1: "no kernel taps: each output sums c_in x kh x kw products",
                 2 * b * c_out * h * w * c_in * kh * kw: "the input's height and width where the output's belong",
                 2 * b * c_out * ho * wo * kh * kw: "no input channels: every output sums over c_in x kh x kw",
                 2 * b * c_out * (h // s) * (w // s) * c_in * kh * kw:
                     "output size h // stride: it is (h - kh) // stride + 1 without padding"}
        if got == want:
            chk.ok()
        else:
            hint = named.get(got)
            chk.fail(case, f"expected {want:,} FLOPs, got {got!r}" + (f"; it looks like {hint}" if hint else ""))


class SmallCNN(nn.Module):
    """The exercise's network: conv 9->8 (3x3, stride 2), ReLU, conv 8->8 (3x3), ReLU, Linear."""

    def __init__(self, size: int = 20):
        super().__init__()
        self.c1, self.c2 = nn.Conv2d(9, 8, 3, stride=2), nn.Conv2d(8, 8, 3)
        side = ((size - 3) // 2 + 1) - 2
        self.fc = nn.Linear(8 * side * side, 4)

    def forward(self, x):
        return self.fc(torch.relu(self.c2(torch.relu(self.c1(x)))).flatten(1))


@check("the FLOPs of one training step of a small CNN")
def check_train_step_flops(chk) -> None:
    """fn(batch, size) -> int: forward and backward of `SmallCNN(size)` on a (batch, 9, size,
    size) input that needs no gradient, compared with what `bench.count_flops` (FlopCounterMode)
    counts for the real step."""
    for batch, size in ((1, 20), (16, 20), (32, 36), (5, 27)):
        net = SmallCNN(size)
        x = torch.randn(batch, 9, size, size, generator=generator())
        want = count_flops(lambda: net(x).square().sum().backward())
        case = f"batch {batch}, {size}x{size} input"
        ran, got = chk.call(case, batch, size)
        if not ran:
            continue
        forward = count_flops(net, x)
        first = conv2d_flops((batch, 9, size, size), (8, 9, 3, 3), 2)
        side = (size - 3) // 2 + 1
        second = conv2d_flops((batch, 8, side, side), (8, 8, 3, 3), 1)
        linear = 2 * batch * 8 * (side - 2) ** 2 * 4
        named = {forward: "the forward pass alone: the backward pass computes gradients too",
                 want - 3 * linear: "it leaves out the Linear layer (2 x B x d_in x d_out forward)",
                 first + 3 * (second + linear): "no backward at the first layer: its weights still need their "
                                                "gradient (1 x its forward)",
                 3 * forward: "3 x forward: but the first layer's input needs no gradient, so its backward "
                              "computes the weight gradient only (1 x, not 2 x, its forward)",
                 2 * forward: "2 x forward: the backward of a layer is about 2 x its forward (input and "
                              "weight gradients)"}
        if got == want:
            chk.ok()
        else:
            hint = named.get(got)
            chk.fail(case, f"expected {want:,} FLOPs (forward {forward:,}, first conv {first:,}), got {got!r}"
                     + (f"; it looks like {hint}" if hint else ""))
