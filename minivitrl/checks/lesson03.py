"""Checks for exercises 03: the random crop, the CNN's output sizes."""
from __future__ import annotations

import numbers

import torch

from ..encoders import CNNEncoder
from ._data import coordinate_batch
from ._harness import check, generator, independence_z, shape_of, uniform_problem


def crop_offsets(chk, case: str, obs: torch.Tensor, got, size: int, source: str = ""):
    """(dy, dx) of each crop of `obs` read off its top-left pixel, or None after recording why
    `got` is not a batch of size x size windows, each of its own sample of `obs`."""
    b, c, h, w = obs.shape
    if not isinstance(got, torch.Tensor) or tuple(got.shape) != (b, c, size, size):
        chk.fail(case, f"{source}expected a tensor of shape {(b, c, size, size)}, got {shape_of(got)}")
        return None
    if got.dtype != torch.uint8:
        chk.fail(case, f"{source}expected dtype torch.uint8 (crop before converting to float), got {got.dtype}")
        return None
    dy = got[:, 0, 0, 0].long().clamp(max=h - size)
    dx = got[:, 1, 0, 0].long().clamp(max=w - size)
    # Every crop's corners against its window, and the first 512 crops pixel by pixel.
    windows = obs.unfold(2, size, 1).unfold(3, size, 1)
    rows, cols = torch.tensor([0, 0, size - 1, size - 1]), torch.tensor([0, size - 1, 0, size - 1])
    at = obs.permute(0, 2, 3, 1)[torch.arange(b)[:, None], dy[:, None] + rows, dx[:, None] + cols]  # (B, 4, C)
    wrong = (got[:, :, rows, cols].transpose(1, 2) != at).flatten(1).any(1)
    n = min(b, 512)
    wrong[:n] |= (got[:n] != windows[torch.arange(n), :, dy[:n], dx[:n]]).flatten(1).any(1)
    wrong = torch.nonzero(wrong).squeeze(1)
    if wrong.numel():
        i = int(wrong[0])
        src = int(got[i, 2, 0, 0])
        chk.fail(case, f"{source}{wrong.numel()} crops are not a {size}x{size} window of their own image, e.g. "
                 f"sample {i} (its top-left pixel says offset ({int(dy[i])}, {int(dx[i])}))"
                 + (f"; it holds pixels of sample {src}" if src != i % 256 else ""))
        return None
    return dy, dx


def offsets_problem(dy, dx, h: int, w: int, size: int) -> str:
    """'' when the offsets are independent uniform draws per sample and axis, else why not."""
    b, ny, nx = len(dy), h - size + 1, w - size + 1
    if b > 1 and ny * nx > 1 and (dy == dy[0]).all() and (dx == dx[0]).all():
        return (f"every sample got the same offset ({int(dy[0])}, {int(dx[0])}): draw one offset per sample, "
                f"a tensor of B values per axis")
    for axis, d, n in (("row offsets", dy, ny), ("column offsets", dx, nx)):
        if b >= 256 and (problem := uniform_problem(d, n, axis)):
            return problem
    if b >= 256 and ny == nx and ny > 1 and (dy == dx).float().mean() > 0.5:
        return (f"dy == dx in {int((dy == dx).sum())} of {b} samples: draw the row and column offsets "
                f"separately")
    if b >= 2048 and ny > 1 and nx > 1 and independence_z(dy, dx, ny, nx) > 5:
        return "row and column offsets are not independent of each other: draw them separately"
    return ""


@check("random crop")
def check_random_crop(chk) -> None:
    """fn(obs, size, generator) -> (B, C, size, size): an independent uniform offset per
    sample, 0..H-size and 0..W-size inclusive, drawn from `generator`; no Python loop.

    Checks on uint8 batches whose pixels encode their own coordinates (so each crop's offset
    can be read back): shape and dtype, that each crop is a real window of its own sample,
    that the offsets are uniform over every position (chi-square tests on 2048-4096 crops),
    independent per sample and per axis, that the generator makes it reproducible, and that
    the input is left untouched."""
    chk.no_loops("crop the whole batch at once (one offset tensor per axis, then unfold + "
                 "advanced indexing or gather)")
    for b, c, h, w, size in ((4096, 3, 60, 60, 44), (256, 9, 100, 100, 84), (2048, 3, 88, 88, 84),
                             (256, 9, 100, 100, 64), (2048, 3, 100, 90, 84), (8, 9, 84, 84, 84),
                             (1, 9, 100, 100, 84)):
        case = f"a (B={b}, C={c}, {h}x{w}) uint8 batch cropped to {size}x{size}"
        before = coordinate_batch(b, c, h, w)
        obs = before.clone()
        ran, got = chk.call(case, obs, size, generator(0))
        if not ran:
            continue
        if not torch.equal(obs, before):
            chk.fail(case, "the input batch was modified in place; return a new tensor")
            continue
        offsets = crop_offsets(chk, case, obs, got, size)
        if offsets is None:
            continue
        if problem := offsets_problem(*offsets, h, w, size):
            chk.fail(case, problem)
            continue
        chk.ok()
    case = "three calls on the same batch, generators seeded 7, 7 and 8"
    crops = [chk.call(case, coordinate_batch(64, 9, 100, 100).clone(), 84, generator(seed)) for seed in (7, 7, 8)]
    if all(ran and isinstance(v, torch.Tensor) for ran, v in crops):
        a, b, c = (v for _, v in crops)
        if a.shape != b.shape or not torch.equal(a, b):
            chk.fail(case, "the same seed gave different crops: draw the offsets with "
                     "torch.randint(..., generator=generator)")
        elif a.shape == c.shape and torch.equal(a, c):
            chk.fail(case, "different seeds gave identical crops: the offsets must be random")
        else:
            chk.ok()


def _sides_variants(n: int, layers: int) -> dict:
    def run(step, strides=None):
        sides, m = [], n
        for i in range(layers):
            m = step(m, (strides or [2] + [1] * (layers - 1))[i])
            sides.append(m)
        return sides
    return {
        "(n - 3) / stride + 1 with true division: the side is an integer, floor((n - 3) / stride) + 1 (//)":
            run(lambda m, s: (m - 3) / s + 1),
        "rounded up: the formula floors, (n - 3) // stride + 1": run(lambda m, s: -(-(m - 3) // s) + 1),
        "(n - 3) // stride without the + 1": run(lambda m, s: (m - 3) // s),
        "padding 1 assumed: these convolutions have none, n' = (n - 3) // stride + 1":
            run(lambda m, s: (m - 1) // s + 1),
        "stride 2 in every layer: only the first convolution has stride 2, the others 1":
            run(lambda m, s: (m - 3) // 2 + 1, [2] * layers),
        "n // 2 - 1 for the first layer, which is floor((n - 3) / 2) + 1 only for even n":
            run(lambda m, s: m // 2 - 1 if s == 2 else m - 2),
        "the sides of the input as well: return one side per convolution, after it":
            [n] + run(lambda m, s: (m - 3) // s + 1),
    }


@check("CNN output sizes")
def check_conv_sizes(chk) -> None:
    """fn(image_size, layers) -> [side after conv 1, ..., side after conv `layers`] for the
    SAC-AE/RAD CNN: 3x3 convolutions, no padding, the first with stride 2, the others 1.

    Compared with the shapes the library's `CNNEncoder` really produces (forward hooks on a
    batch of one; `encoders.conv_sides` is how it computes them), for even and odd sizes."""
    for size, layers in ((84, 4), (100, 4), (85, 4), (64, 2), (99, 6), (84, 1), (9, 2)):
        with torch.device("meta"):  # shapes only: no weights, no initialisation, no compute
            enc = CNNEncoder(9, size, 8, layers=layers)
            sides = []
            for conv in enc.convs:
                conv.register_forward_hook(lambda m, i, o: sides.append(o.shape[-1]))
            enc(torch.zeros(1, 9, size, size, dtype=torch.uint8))
        case = f"image_size={size}, layers={layers}"
        ran, got = chk.call(case, size, layers)
        if not ran:
            continue
        if not isinstance(got, (list, tuple)):
            chk.fail(case, f"expected a list of {layers} ints, got {got!r}")
            continue
        got = list(got)
        if got == sides and all(isinstance(v, numbers.Integral) and not isinstance(v, bool) for v in got):
            chk.ok()
            continue
        hint = next((f"; it looks like {d}" for d, v in _sides_variants(size, layers).items()
                     if v != sides and got == v), "")
        if not hint and got == sides:
            hint = "; the values are right but not ints: use integer division (//)"
        if not hint and len(got) == 1 and layers > 1:
            hint = "; return one side per convolution, not only the last"
        chk.fail(case, f"CNNEncoder's convolutions give sides {sides}, got {got}{hint}")
