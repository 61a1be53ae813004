"""Lesson 07's checks, both ways: MAE's loss, the Data2Vec target, logits and InfoNCE."""
import torch
import torch.nn.functional as F
from torch import nn

from _checks import both_directions, never_says
from minivitrl import patchify
from minivitrl.auxiliary import data2vec_target, info_nce, mae_loss


# ---------------------------------------------------------------- MAE loss

def _target(obs, p, correction=0):
    x = patchify(obs.float() / 255, p)
    return (x - x.mean(-1, keepdim=True)) / (x.var(-1, keepdim=True, correction=correction) + 1e-6).sqrt()


def ml_weighted_sum(obs, pred, mask, patch_size):
    """MAE's own code: (loss * mask).sum() / mask.sum()."""
    per_patch = ((pred - _target(obs, patch_size)) ** 2).mean(dim=-1)
    return (per_patch * mask).sum() / mask.sum()


def ml_unbiased_variance(obs, pred, mask, patch_size):
    """MAE's own code normalises by the unbiased variance: accepted (~0.1 % off)."""
    return (pred - _target(obs, patch_size, correction=1)).pow(2).mean(-1)[mask].mean()


def ml_mse_loss_on_masked(obs, pred, mask, patch_size):
    return F.mse_loss(pred[mask], _target(obs, patch_size)[mask])


def ml_all_patches(obs, pred, mask, patch_size):
    return (pred - _target(obs, patch_size)).pow(2).mean()


def ml_visible_patches(obs, pred, mask, patch_size):
    return (pred - _target(obs, patch_size)).pow(2).mean(-1)[~mask].mean()


def ml_raw_unit_pixels(obs, pred, mask, patch_size):
    return (pred - patchify(obs.float() / 255, patch_size)).pow(2).mean(-1)[mask].mean()


def ml_raw_255_pixels(obs, pred, mask, patch_size):
    return (pred - patchify(obs.float(), patch_size)).pow(2).mean(-1)[mask].mean()


def ml_image_normalised(obs, pred, mask, patch_size):
    x = patchify(obs.float() / 255, patch_size)
    x = (x - x.mean((1, 2), keepdim=True)) / x.std((1, 2), keepdim=True)
    return (pred - x).pow(2).mean(-1)[mask].mean()


def ml_summed_over_values(obs, pred, mask, patch_size):
    return (pred - _target(obs, patch_size)).pow(2).sum(-1)[mask].mean()


def ml_per_sample_mean(obs, pred, mask, patch_size):
    per_patch = (pred - _target(obs, patch_size)).pow(2).mean(-1)
    return ((per_patch * mask).sum(1) / mask.sum(1)).mean()


def ml_absolute_error(obs, pred, mask, patch_size):
    return (pred - _target(obs, patch_size)).abs().mean(-1)[mask].mean()


def ml_masked_product_mean(obs, pred, mask, patch_size):
    return ((pred - _target(obs, patch_size)).pow(2).mean(-1) * mask).mean()


def ml_eps_after_sqrt(obs, pred, mask, patch_size):
    x = patchify(obs.float() / 255, patch_size)
    t = (x - x.mean(-1, keepdim=True)) / (x.var(-1, keepdim=True, correction=0).sqrt() + 1e-6)
    return (pred - t).pow(2).mean(-1)[mask].mean()


def ml_std_without_eps(obs, pred, mask, patch_size):
    x = patchify(obs.float() / 255, patch_size)
    t = (x - x.mean(-1, keepdim=True)) / x.std(-1, keepdim=True)
    return (pred - t).pow(2).mean(-1)[mask].mean()


def ml_detached(obs, pred, mask, patch_size):
    return mae_loss(obs, pred.detach(), mask, patch_size)


def ml_gradient_to_visible(obs, pred, mask, patch_size):
    """Right value, but the visible patches' predictions get gradient (a term worth 0)."""
    err = (pred - _target(obs, patch_size)).pow(2).mean(-1)
    visible = err[~mask].mean()
    return err[mask].mean() + (visible - visible.detach())


# ---------------------------------------------------------------- Data2Vec target

def dv_layer_norm_module(layers, top_k=2, mode="mean"):
    n = top_k if mode == "mean" else top_k + 1
    norm = nn.LayerNorm(layers[0].shape[-1], elementwise_affine=False)
    with torch.no_grad():
        stacked = torch.stack([norm(a) for a in layers[-n:]])
        return stacked.mean(0) if mode == "mean" else stacked.sum(0)


def dv_manual(layers, top_k=2, mode="mean"):
    n = top_k if mode == "mean" else top_k + 1
    total = 0
    for a in layers[-n:]:
        a = a.detach()
        total = total + (a - a.mean(-1, keepdim=True)) / (a.var(-1, keepdim=True, unbiased=False) + 1e-5).sqrt()
    return total / n if mode == "mean" else total


def dv_detach_after(layers, top_k=2, mode="mean"):
    """Built with gradient, then detached: the result is the same constant."""
    n = top_k if mode == "mean" else top_k + 1
    out = sum(F.layer_norm(a, a.shape[-1:]) for a in layers[-n:])
    return (out / n if mode == "mean" else out).detach()


def _top(layers, n):
    return [F.layer_norm(a.detach(), a.shape[-1:]) for a in layers[-n:]]


def dv_bottom_layers(layers, top_k=2, mode="mean"):
    n = top_k if mode == "mean" else top_k + 1
    xs = [F.layer_norm(a.detach(), a.shape[-1:]) for a in layers[:n]]
    return sum(xs) / n if mode == "mean" else sum(xs)


def dv_no_layer_norm(layers, top_k=2, mode="mean"):
    n = top_k if mode == "mean" else top_k + 1
    xs = [a.detach() for a in layers[-n:]]
    return sum(xs) / n if mode == "mean" else sum(xs)


def dv_norm_after_mean(layers, top_k=2, mode="mean"):
    n = top_k if mode == "mean" else top_k + 1
    xs = [a.detach() for a in layers[-n:]]
    out = sum(xs) / n if mode == "mean" else sum(xs)
    return F.layer_norm(out, out.shape[-1:])


def dv_norm_over_tokens(layers, top_k=2, mode="mean"):
    n = top_k if mode == "mean" else top_k + 1
    xs = [a.detach() for a in layers[-n:]]
    xs = [(a - a.mean(1, keepdim=True)) / (a.var(1, keepdim=True, unbiased=False) + 1e-5).sqrt() for a in xs]
    return sum(xs) / n if mode == "mean" else sum(xs)


def dv_unbiased(layers, top_k=2, mode="mean"):
    n = top_k if mode == "mean" else top_k + 1
    xs = [a.detach() for a in layers[-n:]]
    xs = [(a - a.mean(-1, keepdim=True)) / (a.var(-1, keepdim=True) + 1e-5).sqrt() for a in xs]
    return sum(xs) / n if mode == "mean" else sum(xs)


def dv_k_plus_one_always(layers, top_k=2, mode="mean"):
    xs = _top(layers, top_k + 1)
    return sum(xs) / len(xs) if mode == "mean" else sum(xs)


def dv_k_always(layers, top_k=2, mode="mean"):
    xs = _top(layers, top_k)
    return sum(xs) / len(xs) if mode == "mean" else sum(xs)


def dv_always_sum(layers, top_k=2, mode="mean"):
    return sum(_top(layers, top_k if mode == "mean" else top_k + 1))


def dv_always_mean(layers, top_k=2, mode="mean"):
    xs = _top(layers, top_k if mode == "mean" else top_k + 1)
    return sum(xs) / len(xs)


def dv_with_grad(layers, top_k=2, mode="mean"):
    n = top_k if mode == "mean" else top_k + 1
    out = sum(F.layer_norm(a, a.shape[-1:]) for a in layers[-n:])
    return out / n if mode == "mean" else out


def dv_in_place(layers, top_k=2, mode="mean"):
    n = top_k if mode == "mean" else top_k + 1
    with torch.no_grad():
        for a in layers[-n:]:
            a.sub_(a.mean(-1, keepdim=True)).div_((a.var(-1, keepdim=True, unbiased=False) + 1e-5).sqrt())
        out = sum(layers[-n:])
    return out / n if mode == "mean" else out


# ---------------------------------------------------------------- InfoNCE

def nce_logsumexp(q, k, W):
    logits = q @ W @ k.T
    logits = logits - logits.max(dim=1, keepdim=True).values
    return logits, -(logits.diagonal() - logits.logsumexp(dim=1)).mean()


def nce_einsum_log_softmax(q, k, W):
    logits = torch.einsum("id,de,je->ij", q, W, k)
    logits = logits - logits.amax(1, keepdim=True)
    return logits, -torch.log_softmax(logits, 1).diagonal().mean()


def nce_gather_log_softmax(q, k, W):
    logits = q @ W @ k.T
    logits = logits - logits.detach().max(dim=1, keepdim=True).values
    labels = torch.arange(len(q))
    return logits, -torch.log_softmax(logits, 1).gather(1, labels[:, None]).mean()


def nce_no_row_max(q, k, W):
    logits = q @ W @ k.T
    return logits, F.cross_entropy(logits, torch.arange(len(q)))


def nce_column_max(q, k, W):
    logits = q @ W @ k.T
    logits = logits - logits.max(0, keepdim=True).values
    return logits, F.cross_entropy(logits, torch.arange(len(q)))


def nce_paper_sign(q, k, W):
    logits, loss = info_nce(q, k, W)
    return logits, -loss


def nce_transposed(q, k, W):
    return info_nce(k, q, W)


def nce_w_transposed(q, k, W):
    return info_nce(q, k, W.T)


def nce_without_w(q, k, W):
    logits = q @ k.T
    logits = logits - logits.max(1, keepdim=True).values
    return logits, F.cross_entropy(logits, torch.arange(len(q)))


def nce_naive_overflow(q, k, W):
    logits, _ = info_nce(q, k, W)
    raw = q @ W @ k.T
    return logits, -torch.log(raw.diagonal().exp() / raw.exp().sum(1)).mean()


def nce_summed(q, k, W):
    logits, loss = info_nce(q, k, W)
    return logits, loss * len(q)


def nce_column_softmax(q, k, W):
    logits, _ = info_nce(q, k, W)
    return logits, F.cross_entropy(logits.T, torch.arange(len(q)))


def nce_label_zero(q, k, W):
    logits, _ = info_nce(q, k, W)
    return logits, F.cross_entropy(logits, torch.zeros(len(q), dtype=torch.long))


def nce_w_detached(q, k, W):
    return info_nce(q, k, W.detach())


CORRECT = {
    "check_mae_loss": [mae_loss, ml_weighted_sum, ml_unbiased_variance, ml_mse_loss_on_masked],
    "check_data2vec_target": [data2vec_target, dv_layer_norm_module, dv_manual, dv_detach_after],
    "check_info_nce": [info_nce, nce_logsumexp, nce_einsum_log_softmax, nce_gather_log_softmax],
}

WRONG = [
    ("check_mae_loss", ml_all_patches, "visible ones included"),
    ("check_mae_loss", ml_visible_patches, "the mean over the visible patches"),
    ("check_mae_loss", ml_raw_unit_pixels, "without the per-patch normalisation"),
    ("check_mae_loss", ml_raw_255_pixels, "raw 0..255 pixels"),
    ("check_mae_loss", ml_image_normalised, "whole image"),
    ("check_mae_loss", ml_summed_over_values, "summed over a patch's values"),
    ("check_mae_loss", ml_per_sample_mean, "each sample's mean over its masked patches"),
    ("check_mae_loss", ml_absolute_error, "the absolute error"),
    ("check_mae_loss", ml_detached, "not differentiable"),
    ("check_mae_loss", ml_masked_product_mean, "divides by every patch"),
    ("check_mae_loss", ml_eps_after_sqrt, "1e-6 added after the square root"),
    ("check_mae_loss", ml_std_without_eps, "a patch of one colour has variance 0"),
    ("check_mae_loss", ml_gradient_to_visible, "only the masked patches' predictions may receive gradient"),
    ("check_data2vec_target", dv_bottom_layers, "the bottom blocks"),
    ("check_data2vec_target", dv_no_layer_norm, "no LayerNorm"),
    ("check_data2vec_target", dv_norm_after_mean, "the LayerNorm applied after combining"),
    ("check_data2vec_target", dv_norm_over_tokens, "a normalisation over the tokens (dim 1)"),
    ("check_data2vec_target", dv_unbiased, "the unbiased variance"),
    ("check_data2vec_target", dv_k_plus_one_always, "the top K + 1 blocks: 'mean' averages the top K"),
    ("check_data2vec_target", dv_k_always, "the top K blocks: mode 'sum' adds the top K + 1"),
    ("check_data2vec_target", dv_always_sum, "the sum of the top K: mode 'mean' averages them"),
    ("check_data2vec_target", dv_always_mean, "the mean of the top K + 1: mode 'sum' adds them"),
    ("check_data2vec_target", dv_with_grad, "compute it under torch.no_grad()"),
    ("check_data2vec_target", dv_in_place, "modified in place"),
    ("check_info_nce", nce_no_row_max, "without subtracting each row's max"),
    ("check_info_nce", nce_column_max, "each column's max subtracted"),
    ("check_info_nce", nce_paper_sign, "without its minus sign"),
    ("check_info_nce", nce_transposed, "k W q^T"),
    ("check_info_nce", nce_w_transposed, "q W^T k^T"),
    ("check_info_nce", nce_without_w, "q k^T without W"),
    ("check_info_nce", nce_naive_overflow, "overflowed"),
    ("check_info_nce", nce_summed, "mean over the B rows"),
    ("check_info_nce", nce_column_softmax, "a softmax over each column"),
    ("check_info_nce", nce_label_zero, "the positive of row i is key i"),
    ("check_info_nce", nce_w_detached, "no gradient reaches W"),
]


# ---------------------------------------------------------------- an epsilon only where it is the fix

def ml_divided_by_variance(obs, pred, mask, patch_size):
    """Divides by the variance, not its square root: wrong everywhere, infinite on flat patches."""
    x = patchify(obs.float() / 255, patch_size)
    t = (x - x.mean(-1, keepdim=True)) / x.var(-1, keepdim=True, correction=0)
    return (pred - t).pow(2).mean(-1)[mask].mean()


def ml_all_patches_without_eps(obs, pred, mask, patch_size):
    """Two slips: every patch averaged, and no epsilon (infinite on flat patches)."""
    x = patchify(obs.float() / 255, patch_size)
    t = (x - x.mean(-1, keepdim=True)) / x.std(-1, keepdim=True, correction=0)
    return (pred - t).pow(2).mean()


def ml_layer_norm_target(obs, pred, mask, patch_size):
    """Correct: the target is a parameter-free LayerNorm with eps 1e-6."""
    x = patchify(obs.float() / 255, patch_size)
    t = F.layer_norm(x, x.shape[-1:], eps=1e-6)
    return F.mse_loss(pred, t, reduction="none").mean(-1).masked_select(mask).mean()


def ml_var_mean(obs, pred, mask, patch_size):
    """Correct: torch.var_mean, rsqrt, and the masked mean as a weighted sum."""
    x = patchify(obs.float() / 255, patch_size)
    var, mean = torch.var_mean(x, dim=-1, keepdim=True, correction=0)
    err = ((pred - (x - mean) * torch.rsqrt(var + 1e-6)) ** 2).mean(-1)
    w = mask.float()
    return (err * w).sum() / w.sum()


CORRECT["check_mae_loss"] += [ml_layer_norm_target, ml_var_mean]

WRONG += [
    ("check_mae_loss", ml_divided_by_variance, "each patch divided by its variance"),
    ("check_mae_loss", ml_all_patches_without_eps, "the other cases show the formula differs; fix that first"),
]

MISLEADING = [
    ("check_mae_loss", ml_divided_by_variance, "divided by its variance", ["a patch of one colour has variance 0"]),
    ("check_mae_loss", ml_all_patches_without_eps, "the mean over all patches", ["a patch of one colour has variance 0"]),
    ("check_mae_loss", ml_std_without_eps, "right on every other case", ["fix that first"]),
]


def nce_loss_only(q, k, W):
    return info_nce(q, k, W)[1]


WRONG += [("check_info_nce", nce_loss_only, "expected a pair (logits, loss), got one Tensor")]

test_accepts, test_rejects = both_directions(CORRECT, WRONG)
test_not_misleading = never_says(MISLEADING)
