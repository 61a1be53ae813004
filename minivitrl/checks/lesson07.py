"""Checks for exercises 07: MAE's loss, the Data2Vec target, contrastive logits and InfoNCE."""
from __future__ import annotations

import torch
import torch.nn.functional as F

from ..augment import random_crop
from ..auxiliary import Contrastive, data2vec_target, info_nce, mae_loss, mae_target
from ..vit import ViTEncoder, patchify, random_masking
from ._data import vit_outputs, walker_stacks
from ._harness import check, compare, generator, gradients, scalar


def _norm_last(x: torch.Tensor, correction: int = 0, eps: float = 1e-6) -> torch.Tensor:
    return (x - x.mean(-1, keepdim=True)) / (x.var(-1, keepdim=True, correction=correction) + eps).sqrt()


def _mae_variants(obs, pred, mask, p) -> dict:
    x, e = patchify(obs.float() / 255, p), pred.detach()
    err = (e - _norm_last(x)).pow(2)
    whole = (x - x.mean((1, 2), keepdim=True)) / x.std((1, 2), keepdim=True, correction=0)
    per_sample = (err.mean(-1) * mask).sum(1) / mask.sum(1).clamp(min=1)
    return {
        "the mean over all patches, visible ones included: average over the masked patches only": err.mean(),
        "the mean over the visible patches (mask is True where a patch is masked)": err.mean(-1)[~mask].mean(),
        "a target of pixels / 255 without the per-patch normalisation": (e - x).pow(2).mean(-1)[mask].mean(),
        "a target of raw 0..255 pixels": (e - 255 * x).pow(2).mean(-1)[mask].mean(),
        "a target normalised over the whole image, not per patch": (e - whole).pow(2).mean(-1)[mask].mean(),
        "the squared errors summed over a patch's values: take their mean": err.sum(-1)[mask].mean(),
        "each sample's mean over its masked patches, then the mean over samples: with unequal counts that "
        "weighs samples differently; take the mean over all masked patches of the batch": per_sample.mean(),
        "the absolute error: MAE's loss is the squared error": (e - _norm_last(x)).abs().mean(-1)[mask].mean(),
        "(error * mask).mean(), which divides by every patch: divide by the number of masked patches":
            (err.mean(-1) * mask).mean(),
        "each patch divided by its variance: normalise by its standard deviation, sqrt(var + 1e-6)":
            (e - (x - x.mean(-1, keepdim=True)) / (x.var(-1, keepdim=True, correction=0) + 1e-6)
             ).pow(2).mean(-1)[mask].mean(),
        "1e-6 added after the square root: MAE adds it to the variance, sqrt(var + 1e-6)":
            (e - (x - x.mean(-1, keepdim=True)) / (x.var(-1, keepdim=True, correction=0).sqrt() + 1e-6)
             ).pow(2).mean(-1)[mask].mean(),
    }


@check("MAE loss")
def check_mae_loss(chk) -> None:
    """fn(obs, pred, mask, patch_size) -> scalar: the squared error between the predictions
    pred (B, N, p*p*C) and each patch of obs / 255 normalised by its own mean and variance,
    averaged over a patch's values and over the masked patches only (mask True).

    Compared with `auxiliary.mae_loss` (the value, and the gradient into pred: masked patches
    only) on real walker-walk crops with the predictions of a real (untrained) ViT + MAE
    decoder, with random ones, with perfect ones, with a mask whose count varies per
    sample, on crops with patches of one colour (variance 0), and with 10x10 patches of
    3-channel frames. (The unbiased variance of MAE's own code is accepted: it changes the
    loss by ~0.1 %.)"""
    g, real = generator(), vit_outputs()
    crops, decoded, mask75, frames = real["crops"], real["decoded"], real["mask75"], walker_stacks()[:4, -3:]
    target = mae_target(crops, 12)
    uneven = torch.rand(8, 49, generator=g) < torch.linspace(0.2, 0.9, 8)[:, None]
    walled = crops.clone()  # two patch rows of one colour, two more of one colour +- 1 grey level
    walled[:, :, :24] = 100
    walled[:, :, 24:48] = 100 + torch.randint(0, 2, walled[:, :, 24:48].shape, generator=g, dtype=torch.uint8)
    infinite = []
    for case, obs, pred, mask, p in (
            ("8 real walker-walk crops, the predictions of an untrained ViT + MAE decoder, 75 % masked",
             crops, decoded, mask75, 12),
            ("the same crops, random predictions N(0, 1), 40 % masked", crops, torch.randn(8, 49, 1296, generator=g),
             random_masking(8, 49, 0.4)[1], 12),
            ("the same crops, predictions equal to the target on the masked patches and noise on the visible "
             "ones: the loss is 0", crops, torch.where(mask75[..., None], target, torch.randn(target.shape, generator=g)),
             mask75, 12),
            ("the same crops, a mask hiding 20 % of sample 0's patches up to 90 % of sample 7's, predictions "
             "exact on the visible patches and off by noise growing from sample 0 to 7 on the masked ones", crops,
             target + uneven[..., None] * torch.randn(target.shape, generator=g) * torch.linspace(0.5, 4, 8)[:, None, None],
             uneven, 12),
            ("the same crops with a wall in their top half: 14 patches of one colour (variance 0) and 14 of one "
             "colour +- 1 grey level, random predictions, 75 % masked", walled,
             torch.randn(8, 49, 1296, generator=g), mask75, 12),
            ("the newest frames of 4 stacks (3 channels, 100x100), patch 10, random predictions, 75 % masked",
             frames, torch.randn(4, 100, 300, generator=g), random_masking(4, 100, 0.75)[1], 10)):
        want = mae_loss(obs, pred, mask, p)
        leaf, ref = pred.clone().requires_grad_(True), pred.clone().requires_grad_(True)
        ran, got = chk.call(case, obs.clone(), leaf, mask.clone(), p)
        if not ran or (loss := scalar(chk, case, "the loss", got)) is None:
            continue
        if not bool(torch.isfinite(loss)):
            infinite.append((case, loss.item()))  # named after the loop: an epsilon only where it is the fix
            continue
        if not compare(chk, case, "the loss", loss, want.detach(), _mae_variants(obs, pred, mask, p),
                       atol=1e-6, rtol=3e-3):
            continue
        if not loss.requires_grad:
            chk.fail(case, "the loss is not differentiable in pred (no .detach(), no numpy): the decoder and "
                     "the encoder learn through it")
            continue
        chk.grads_later(case, gradients(loss, {"pred": leaf}), gradients(mae_loss(obs, ref, mask, p), {"pred": ref}),
                        atol=1e-3, rtol=3e-3, floor=3e-8, hints={("pred", "differs"): ": only the masked patches' "
                                                                 "predictions may receive gradient, each 2 (p - t) / (D |M|)"})

    flat = "of one colour" in " ".join(case for case, _ in infinite)
    for case, value in infinite:
        if flat and not chk.failures:
            chk.fail(case, f"the loss is {value} (right on every other case): a patch of one colour has variance 0, "
                     f"so divide by sqrt(var + 1e-6), not by the standard deviation alone")
        else:
            chk.fail(case, f"the loss is {value} here, where MAE's loss is finite"
                     + (": the other cases show the formula differs; fix that first" if chk.failures else
                        ": a log, a division or a square root of a value that can be 0 or negative"))


def _d2v_variants(layers, k, mode) -> dict:
    n = k if mode == "mean" else k + 1
    ln = [F.layer_norm(a, a.shape[-1:]) for a in layers]
    mean_or_sum = (lambda xs: sum(xs) / len(xs)) if mode == "mean" else (lambda xs: sum(xs))
    out = {
        "the bottom blocks (the first K): the target averages the top K block outputs, the last ones":
            mean_or_sum(ln[:n]),
        "no LayerNorm: normalise each block output per token (parameter-free LayerNorm) before combining":
            mean_or_sum([a for a in layers[-n:]]),
        "the LayerNorm applied after combining the blocks: normalise each block output, then combine":
            F.layer_norm(mean_or_sum(layers[-n:]), layers[0].shape[-1:]),
        "a normalisation over the tokens (dim 1) instead of each token's features (the last dim)":
            mean_or_sum([(a - a.mean(1, keepdim=True)) / (a.var(1, keepdim=True, correction=0) + 1e-5).sqrt()
                         for a in layers[-n:]]),
        "a normalisation over each sample's tokens and features together: LayerNorm normalises each token":
            mean_or_sum([(a - a.mean((1, 2), keepdim=True)) / (a.var((1, 2), keepdim=True, correction=0) + 1e-5).sqrt()
                         for a in layers[-n:]]),
        "the unbiased variance (torch.var's default): LayerNorm divides by the biased one, correction=0":
            mean_or_sum([_norm_last(a, 1, 1e-5) for a in layers[-n:]]),
    }
    if mode == "mean":
        out.update({
            "the top K + 1 blocks: 'mean' averages the top K (K + 1 is the paper's 'sum')": sum(ln[-k - 1:]) / (k + 1),
            "the sum of the top K: mode 'mean' averages them": sum(ln[-k:])})
        if k > 1:
            out["the top K - 1 blocks: average the top K"] = sum(ln[-k + 1:]) / (k - 1)
    else:
        out.update({
            "the top K blocks: mode 'sum' adds the top K + 1, the paper's t = sum_{i=0..K} LN(a^i) (NOTES 2)":
                sum(ln[-k:]),
            "the mean of the top K + 1: mode 'sum' adds them": sum(ln[-k - 1:]) / (k + 1),
            "the mean of the top K: mode 'sum' adds the top K + 1": sum(ln[-k:]) / k})
    return out


@check("Data2Vec target")
def check_data2vec_target(chk) -> None:
    """fn(layers, top_k, mode) -> (B, N, D): each of the teacher's block outputs (B, N, D)
    normalised per token by a parameter-free LayerNorm; mode 'mean' averages the top K
    (the last K blocks, original Data2Vec), mode 'sum' adds the top K + 1 (the paper's
    literal formula, NOTES 2). No gradient flows into the teacher: the result must not
    require grad, and the block outputs must be left as they are.

    Compared with `auxiliary.data2vec_target` on the 4 block outputs of a real ViT on 8
    walker-walk crops (K = 2 and 3 mean, K = 2 and 1 sum) and on 6 random layers with their
    own scale and offset (K = 3 mean)."""
    g = generator()
    real = [a.clone().requires_grad_(True) for a in vit_outputs()["layers"]]  # as if from a ViT with grad
    scaled = [(torch.randn(4, 10, 32, generator=g) * (1 + i) + 3 * i) for i in range(6)]
    for case, layers, k, mode in (
            ("the 4 block outputs of a real ViT on 8 walker-walk crops, top_k=2, mode='mean'", real, 2, "mean"),
            ("the same block outputs, top_k=3, mode='mean'", real, 3, "mean"),
            ("the same block outputs, top_k=2, mode='sum' (the top 3 summed)", real, 2, "sum"),
            ("the same block outputs, top_k=1, mode='sum' (the top 2 summed)", real, 1, "sum"),
            ("6 random layers (4, 10, 32), layer i scaled by 1 + i and shifted by 3i, top_k=3, mode='mean'",
             [a.requires_grad_(True) for a in scaled], 3, "mean")):
        want = data2vec_target(layers, k, mode)
        before = [a.detach().clone() for a in layers]
        ran, got = chk.call(case, list(layers), k, mode)
        if not ran:
            continue
        if any(not torch.equal(a.detach(), b) for a, b in zip(layers, before)):
            chk.fail(case, "a block output was modified in place (e.g. normalised with sub_/div_): the teacher's "
                     "outputs are read, not changed")
            continue
        plain = [a.detach() for a in layers]
        if not compare(chk, case, "the target", got, want, _d2v_variants(plain, k, mode), atol=1e-4, rtol=1e-4):
            continue
        if got.requires_grad:
            chk.fail(case, "the target requires grad: compute it under torch.no_grad() (the teacher is the "
                     "momentum encoder; no gradient may flow into it)")
            continue
        chk.ok()


def _nce_variants(q, k, W, want_logits, want_loss, labels) -> tuple[dict, dict]:
    raw = q @ W @ k.T

    def shifted(s):
        return s - s.max(dim=1, keepdim=True).values
    logits = {
        "q W k^T without subtracting each row's max (logits.max(dim=1, keepdim=True)): the softmax is the "
        "same, but exp() overflows once W grows": raw,
        "each column's max subtracted (dim=0): subtract each row's max": raw - raw.max(0, keepdim=True).values,
        "the overall max subtracted: subtract each row's own max": raw - raw.max(),
        "k W q^T: row i holds query i against every key j": shifted(k @ W @ q.T),
        "q W^T k^T: the similarity is q_i^T W k_j": shifted(q @ W.T @ k.T),
        "q k^T without W": shifted(q @ k.T)}
    loss = {
        "the paper's Eq. 3 as printed, without its minus sign (NOTES 4): the loss is -log softmax, whose "
        "minimum makes each positive the most likely key": -want_loss,
        "the sum over the batch: take the mean over the B rows": want_loss * len(q),
        "a softmax over each column (the queries) instead of each row (the keys)":
            F.cross_entropy(want_logits.T, labels),
        "the log-softmax of the first key for every row: the positive of row i is key i, on the diagonal":
            -torch.log_softmax(want_logits, 1)[:, 0].mean()}
    return logits, loss


@check("contrastive logits and InfoNCE")
def check_info_nce(chk) -> None:
    """fn(q, k, W) -> (logits, loss): logits (B, B) = q W k^T minus each row's max, and loss =
    the mean over rows i of -log softmax_j(logits[i, j]) at j = i (positives on the diagonal).

    Compared with `auxiliary.info_nce` (values, and the gradients into q and W) on a
    hand-made batch and on the queries and keys of a real ViT + contrastive head for two
    random crops of walker-walk stacks with a non-symmetric W; then (values only) on logits
    in the thousands (a W that has grown), where exp() overflows unless the row max is
    subtracted first."""
    stacks, g = walker_stacks(), generator()
    encoder, task = ViTEncoder(), Contrastive(batch_size=len(stacks))
    with torch.no_grad():
        real_q = task.project(encoder, random_crop(stacks, 84, g))
        real_k = task.project(encoder, random_crop(stacks, 84, g))
    hand_q = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.5, 0.5, 0.5]])
    hand_k = torch.tensor([[0.9, 0.1, 0.0], [0.0, 0.8, 0.3], [0.2, 0.0, 1.0], [0.4, 0.6, 0.5]])
    hand_w = torch.tensor([[1.0, 0.5, 0.0], [0.0, 1.0, 0.2], [0.3, 0.0, 1.0]])
    for case, q, k, W in (
            ("hand-made: B=4, 3-d queries and keys, a non-symmetric 3x3 W", hand_q, hand_k, hand_w),
            (f"{len(stacks)} real walker-walk stacks: q and k from a ViT + contrastive head on two random crops, "
             f"W = I + 0.1 N(0, 1)", real_q, real_k, torch.eye(128) + 0.1 * torch.randn(128, 128, generator=g)),
            ("the same queries, keys = queries + small noise, W = 40 I: logits in the thousands",
             real_q, real_q + 0.01 * torch.randn(real_q.shape, generator=g), 40 * torch.eye(128))):
        labels = torch.arange(len(q))
        want_logits, want_loss = info_nce(q, k, W)
        q_, w_ = q.clone().requires_grad_(True), W.clone().requires_grad_(True)
        ran, got = chk.call(case, q_, k.clone(), w_)
        if not ran:
            continue
        got = chk.unpack(case, got, ("logits", "loss"))
        if got is None:
            continue
        logits, loss = got
        logit_variants, loss_variants = _nce_variants(q, k, W, want_logits, want_loss, labels)
        atol = 1e-5 * max(1.0, (q @ W @ k.T).abs().max().item())
        if not compare(chk, case, "the logits", logits, want_logits, logit_variants, atol=atol, rtol=1e-5):
            continue
        if (loss := scalar(chk, case, "the loss", loss)) is None:
            continue
        if not torch.isfinite(loss):
            chk.fail(case, f"the loss is {loss.item()}: exp() overflowed; compute it from the shifted logits "
                     f"(F.cross_entropy or logsumexp), not as log(exp(.) / sum(exp(.))) of q W k^T")
            continue
        if not compare(chk, case, "the loss", loss, want_loss, loss_variants, atol=1e-5, rtol=1e-4):
            continue
        if not loss.requires_grad:
            chk.fail(case, "the loss is not differentiable in q and W (no .detach(), no numpy)")
            continue
        rq, rw = q.clone().requires_grad_(True), W.clone().requires_grad_(True)
        if "thousands" in case:  # the loss is ~1e-7, float32's resolution: its gradient is noise
            chk.ok()
        else:
            chk.grads_later(case, gradients(loss, {"q": q_, "W": w_}),
                            gradients(info_nce(rq, k, rw)[1], {"q": rq, "W": rw}), atol=1e-5, rtol=1e-3)
