"""Checks for exercises 09: the EMA as one `_foreach` call, and FLOPs counted by hand."""
from __future__ import annotations

import copy
import math
import numbers

import torch
from torch import nn

from ..learner.bench import conv2d_flops, count_flops
from ._harness import check, generator
from .lesson04 import _ema_pairs


def _count_hint(why, got, want) -> str:
    """The end of a wrong FLOP count's message: the diagnosed slip if there is one, else what
    the value says (not a number, right but not an int, or off by a factor)."""
    if why:
        return f"; it looks like {why}"
    if not isinstance(got, numbers.Real) or isinstance(got, bool):
        return f": return a Python int, not {type(got).__name__}"
    if got == want:
        return ": the value is right, return it as an int (integer division //)"
    return f"; that is {got / want:.4g} x the right count" if want else ""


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
            ("batch 2, 4x10x7 -> 6 channels, 5x3 kernel, stride 3 (not square, not divisible)", (2, 4, 10, 7), (6, 4, 5, 3), 3),
            ("batch 3, 5x12x12 -> 4 channels, 4x4 kernel, stride 2 (an even kernel)", (3, 5, 12, 12), (4, 5, 4, 4), 2)]


# Output sides n' of an unpadded convolution, the right one first, then the usual slips:
# name -> (n, k, s) -> side. Each is tried in place of the right one, for every layer.
SIDES = {
    "right": lambda n, k, s: (n - k) // s + 1,
    "the input's height and width where the output's belong: H_out = (H - kh) // stride + 1":
        lambda n, k, s: n,
    "output size H // stride: it is (H - kh) // stride + 1 without padding": lambda n, k, s: n // s,
    "output size (H - kh) // stride, without the + 1": lambda n, k, s: (n - k) // s,
    "output size (H - kh + 1) // stride: the + 1 comes after the division, (H - kh) // stride + 1":
        lambda n, k, s: (n - k + 1) // s,
    "output size rounded up: the division floors, (H - kh) // stride + 1": lambda n, k, s: -(-(n - k) // s) + 1,
    "output size (H - kh) / stride + 1 with true division: the side is an integer, (H - kh) // stride + 1":
        lambda n, k, s: (n - k) / s + 1,
    "padding kh // 2 assumed (a 'same' convolution): these have none, H_out = (H - kh) // stride + 1":
        lambda n, k, s: (n + 2 * (k // 2) - k) // s + 1,
    "the stride left out of the output size: H_out = (H - kh) // stride + 1": lambda n, k, s: n - k + 1,
}


def _conv_terms(xs, ws, s, side="right", kernel="right") -> dict:
    """The factors of a conv's count (each mistake changes one) and its output count."""
    b, c_in, h, w = xs
    c_out, _, kh, kw = ws
    f = SIDES[side]
    ho, wo = (f(h, kh, s), f(w, kw, s)) if kernel == "right" else (f(h, kw, s), f(w, kh, s))
    return {"unit": 2, "batch": b, "c_out": c_out, "out": ho * wo, "c_in": c_in,
            "taps": kh * (kh if kernel == "square" else kw)}


# (slot, change, what it means): one slot per factor of the count; a diagnosis changes each
# slot at most once, and the fewest changes that explain every case name the mistake(s).
CONV_MISTAKES = [
    ("unit", lambda t, xs, ws, s: {**t, "unit": 1}, "the multiply-adds: each counts 2 FLOPs (a multiply and an add)"),
    ("batch", lambda t, xs, ws, s: {**t, "batch": 1}, "one sample: multiply by the batch size B"),
    ("c_out", lambda t, xs, ws, s: {**t, "c_out": 1}, "one output channel: each of the C_out filters makes its own outputs"),
    ("c_in", lambda t, xs, ws, s: {**t, "c_in": 1}, "no input channels: every output sums over C_in x kh x kw products"),
    ("taps", lambda t, xs, ws, s: {**t, "taps": 1}, "no kernel taps: each output sums C_in x kh x kw products"),
    ("taps", lambda t, xs, ws, s: {**t, "taps": ws[2] * ws[2]},
     "a square kernel assumed (kh x kh taps): the taps are kh x kw"),
    ("out", lambda t, xs, ws, s: {**t, "out": _conv_terms(xs, ws, s, kernel="swapped")["out"]},
     "kh and kw swapped: H_out uses kh, W_out uses kw"),
    ("extra", lambda t, xs, ws, s: {**t, "extra": 1},
     "a bias add per output: these convolutions have none (bias=None), and FlopCounterMode counts none"),
    ("extra", lambda t, xs, ws, s: {**t, "extra": -1},
     "2 C_in kh kw - 1 FLOPs per output (one add fewer than products): count 2 per multiply-add, as "
     "FlopCounterMode does"),
] + [("out", (lambda name: lambda t, xs, ws, s: {**t, "out": _conv_terms(xs, ws, s, side=name)["out"]})(name), name)
     for name in SIDES if name != "right"]


def _conv_count(t: dict):
    outputs = t["batch"] * t["c_out"] * t["out"]
    return t["unit"] * outputs * t["c_in"] * t["taps"] + t.get("extra", 0) * outputs


def _explain(results, mistakes, count, terms, most: int = 2) -> str | None:
    """What the fewest (at most `most`) mistakes, one per slot, that reproduce every returned
    value mean: results is [(args, got)], terms(*args) the right factors, count(factors) the
    number; None when no such combination reproduces them all."""
    def fits(combo):
        for args, got in results:
            t = terms(*args)
            for _, change, _ in combo:
                t = change(t, *args)
            value = count(t)
            if not (isinstance(got, numbers.Real) and not isinstance(got, bool)
                    and (got == value or math.isclose(got, value, rel_tol=1e-9))):
                return False
        return True
    singles = [(m,) for m in mistakes]
    pairs = [(a, b) for i, a in enumerate(mistakes) for b in mistakes[i + 1:] if a[0] != b[0]]
    for combos in (singles, pairs)[:most]:
        for combo in combos:
            if fits(combo):
                return "; and ".join(why for *_, why in combo)
    return None


@check("the FLOPs of one convolution's forward pass")
def check_conv2d_flops(chk) -> None:
    """fn(x_shape, w_shape, stride) -> int, compared with `bench.conv2d_flops` and with what
    `FlopCounterMode` counts for `conv2d` on tensors of those shapes (no padding).

    A wrong count is explained by the fewest slips (2 FLOPs per multiply-add, the batch,
    the channels, the taps, the output-size formula, a bias) that reproduce it in *every*
    case, so a coincidence in one case (an output size off by the batch's factor) names
    nothing."""
    results = []
    for case, xs, ws, s in _conv_cases():
        want = conv2d_flops(xs, ws, s)
        # the library's formula is what the counter counts
        assert want == count_flops(torch.nn.functional.conv2d, torch.zeros(xs), torch.zeros(ws), None, s)
        ran, got = chk.call(case, xs, ws, s)
        if ran:
            results.append((case, (xs, ws, s), want, got))
    wrong = [r for r in results if not (_is_count(r[3]) and r[3] == r[2])]
    why = _explain([(args, got) for _, args, _, got in results], CONV_MISTAKES, _conv_count, _conv_terms) if wrong else None
    for case, (xs, ws, s), want, got in results:
        if _is_count(got) and got == want:
            chk.ok()
            continue
        b, c_in, h, w = xs
        c_out, _, kh, kw = ws
        ho, wo = (h - kh) // s + 1, (w - kw) // s + 1
        detail = f"= 2 x B {b} x C_out {c_out} x H_out {ho} x W_out {wo} x C_in {c_in} x kh {kh} x kw {kw}"
        chk.fail(case, f"expected {want:,} FLOPs {detail}, got {got!r}{_count_hint(why, got, want)}")


def _is_count(x) -> bool:
    return isinstance(x, numbers.Integral) and not isinstance(x, bool)


class SmallCNN(nn.Module):
    """The exercise's network: conv 9->8 (3x3, stride 2), ReLU, conv 8->8 (3x3), ReLU, Linear."""

    def __init__(self, size: int = 20):
        super().__init__()
        self.c1, self.c2 = nn.Conv2d(9, 8, 3, stride=2), nn.Conv2d(8, 8, 3)
        side = ((size - 3) // 2 + 1) - 2
        self.fc = nn.Linear(8 * side * side, 4)

    def forward(self, x):
        return self.fc(torch.relu(self.c2(torch.relu(self.c1(x)))).flatten(1))


def _step_terms(batch, size, side="right") -> dict:
    """The forward FLOPs of SmallCNN's three layers (with an output-size formula), their
    output counts, and how many times each is counted in a training step: forward, weight
    gradient, and the input gradient everywhere but at the first layer (the pixels)."""
    f = SIDES[side]
    s1 = f(size, 3, 2)
    s2 = f(s1, 3, 1)
    return {"unit": 2, "fwd": (batch * 8 * s1 * s1 * 9 * 9, batch * 8 * s2 * s2 * 8 * 9, batch * 8 * s2 * s2 * 4),
            "outputs": (batch * 8 * s1 * s1, batch * 8 * s2 * s2, batch * 4), "times": (2, 3, 3), "extra": 0}


def _step_count(t: dict):
    return t["unit"] * sum(m * f for m, f in zip(t["times"], t["fwd"])) + t["extra"]


def _times(times, why):
    return ("times", lambda t, b, n: {**t, "times": times}, why)


STEP_MISTAKES = [
    _times((1, 1, 1), "the forward pass alone: the backward pass computes gradients too"),
    _times((2, 2, 2), "2 x forward: the backward of a layer is about 2 x its forward (input and weight gradients)"),
    _times((3, 3, 3), "3 x forward: but the first layer's input needs no gradient, so its backward computes the "
                      "weight gradient only (1 x, not 2 x, its forward)"),
    _times((1, 2, 2), "the backward pass alone: add the forward pass"),
    _times((0, 1, 1), "the backward pass alone: add the forward pass"),
    _times((2, 3, 0), "it leaves out the Linear layer (2 x B x d_in x d_out forward)"),
    _times((2, 0, 3), "it leaves out the second convolution"),
    _times((0, 3, 3), "it leaves out the first convolution (its forward and its weight gradient)"),
    _times((1, 3, 3), "no backward at the first layer: its weights still need their gradient (1 x its forward)"),
    _times((2, 3, 1), "no backward at the Linear layer: its weights and its input need gradients (2 x its forward)"),
    _times((2, 2, 3), "the second convolution's backward as 1 x its forward: its input needs a gradient too, "
                      "so 2 x (only the first layer's input, the pixels, needs none)"),
    _times((2, 3, 2), "the Linear's backward as 1 x its forward: its input needs a gradient too, so 2 x"),
    ("unit", lambda t, b, n: {**t, "unit": 1}, "the multiply-adds: each counts 2 FLOPs (a multiply and an add)"),
    ("extra", lambda t, b, n: {**t, "extra": sum(t["outputs"])},
     "a bias add per output counted: FlopCounterMode counts the convolutions and matrix products only"),
    ("extra", lambda t, b, n: {**t, "extra": sum(t["outputs"][:2])},
     "the ReLUs counted: FlopCounterMode counts the convolutions and matrix products only"),
    ("extra", lambda t, b, n: {**t, "extra": 2 * sum(t["outputs"][:2])},
     "the ReLUs counted (forward and backward): FlopCounterMode counts the convolutions and matrix products only"),
] + [("side", (lambda name: lambda t, b, n: {**t, **{k: v for k, v in _step_terms(b, n, name).items()
                                                      if k in ("fwd", "outputs")}})(name), name)
     for name in SIDES if name != "right"]


@check("the FLOPs of one training step of a small CNN")
def check_train_step_flops(chk) -> None:
    """fn(batch, size) -> int: forward and backward of `SmallCNN(size)` on a (batch, 9, size,
    size) input that needs no gradient, compared with what `bench.count_flops` (FlopCounterMode)
    counts for the real step.

    A wrong count is explained by the fewest slips (how many times each layer is counted,
    a layer left out, 2 FLOPs per multiply-add, the output-size formula, bias or ReLU
    counted) that reproduce it in every case; otherwise each layer's share is printed."""
    results = []
    for batch, size in ((1, 20), (16, 20), (32, 36), (5, 27), (3, 16)):
        net = SmallCNN(size)
        x = torch.randn(batch, 9, size, size, generator=generator())
        want = count_flops(lambda: net(x).square().sum().backward())
        assert want == _step_count(_step_terms(batch, size))  # the model below is what the counter counts
        case = f"batch {batch}, {size}x{size} input"
        ran, got = chk.call(case, batch, size)
        if ran:
            results.append((case, (batch, size), want, got))
    wrong = [r for r in results if not (_is_count(r[3]) and r[3] == r[2])]
    why = _explain([(args, got) for _, args, _, got in results], STEP_MISTAKES, _step_count, _step_terms) \
        if wrong else None
    for case, (batch, size), want, got in results:
        if _is_count(got) and got == want:
            chk.ok()
            continue
        first, second, linear = (2 * f for f in _step_terms(batch, size)["fwd"])
        detail = (f"= forward (conv1 {first:,} + conv2 {second:,} + Linear {linear:,}) + weight gradients (as much "
                  f"again) + input gradients of conv2 and the Linear (as much again; none for the pixels)")
        chk.fail(case, f"expected {want:,} FLOPs {detail}, got {got!r}{_count_hint(why, got, want)}")
