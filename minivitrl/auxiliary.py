"""The paper's three self-supervised auxiliary tasks for the ViT encoder (lesson 07).

Each task is a small module holding its own head; SACAgent.update_aux calls
    loss, info = task.loss(obs, raw_obs, encoder, encoder_target)
with obs the critic's 84x84 random crops (uint8 (B, 9, 84, 84)), raw_obs the uncropped
(B, 9, 100, 100) stacks, encoder the online ViT and encoder_target its momentum (EMA) copy,
and steps one Adam optimiser over encoder + task parameters. So the loss must send gradient
into `encoder` and never into `encoder_target`, which moves only by the agent's EMA.
`info` holds float diagnostics for the log.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .augment import random_crop
from .utils import orthogonal_init
from .vit import Block, patchify, random_masking


class MAE(nn.Module):
    """Masked autoencoder (He et al. 2022; paper sec. III-B).

    Mask 75 % of the patches per sample, encode only the visible ones, and let a light ViT
    decoder (Linear 128 -> 64, a learnable mask token, its own positional embedding, 2 blocks
    of width 64 / 4 heads, Linear -> 12*12*9 pixels) reconstruct every patch. With so few
    patches visible the task cannot be solved by copying neighbours, so the encoder has to
    model the scene. The decoder's MLP dim equals its width (64), the 1:1 ratio the paper
    uses for its encoder ("2 layers with 64 hidden units").
    """

    def __init__(self, num_patches: int, patch_size: int, channels: int, encoder_dim: int = 128,
                 mask_ratio: float = 0.75, dim: int = 64, depth: int = 2, heads: int = 4):
        super().__init__()
        self.patch_size, self.mask_ratio = patch_size, mask_ratio
        self.decoder_embed = nn.Linear(encoder_dim, dim)
        self.mask_token = nn.Parameter(torch.randn(dim) * 0.02)
        self.pos_embed = nn.Parameter(torch.randn(1, num_patches, dim) * 0.02)
        self.blocks = nn.ModuleList([Block(dim, heads, dim) for _ in range(depth)])
        self.norm = nn.LayerNorm(dim)
        self.pred = nn.Linear(dim, patch_size * patch_size * channels)
        self.apply(orthogonal_init)

    def forward_decoder(self, latent: torch.Tensor, ids_restore: torch.Tensor) -> torch.Tensor:
        """Visible tokens (B, N_keep, 128) -> pixel predictions for all N patches (B, N, p*p*C).

        Mask tokens are appended after the visible tokens and `ids_restore` un-shuffles the
        sequence, so token k of the result is patch k; the decoder's positional embedding
        then tells each mask token which patch to paint.
        """
        x = self.decoder_embed(latent)
        b, n_keep, d = x.shape
        x = torch.cat([x, self.mask_token.expand(b, ids_restore.shape[1] - n_keep, d)], dim=1)
        x = x.gather(1, ids_restore.unsqueeze(-1).expand(-1, -1, d)) + self.pos_embed
        for block in self.blocks:
            x = block(x)
        return self.pred(self.norm(x))

    def target(self, obs: torch.Tensor) -> torch.Tensor:
        """Each patch's pixels in [0, 1], normalised by that patch's own mean and variance.

        MAE (sec. 3, "reconstruction target") found this improves the representation: the
        decoder is asked for local contrast and edges, not for the mean colour of a patch.
        """
        x = patchify(obs.float() / 255.0, self.patch_size)
        mean, var = x.mean(-1, keepdim=True), x.var(-1, keepdim=True, correction=0)
        return (x - mean) / (var + 1e-6).sqrt()

    def forward_loss(self, obs: torch.Tensor, pred: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """MSE over the masked patches only: visible patches were seen, so they teach nothing."""
        per_patch = (pred - self.target(obs)).pow(2).mean(-1)
        return per_patch[mask].mean()

    def loss(self, obs, raw_obs, encoder, encoder_target):
        ids_keep, mask, ids_restore = random_masking(len(obs), encoder.num_patches,
                                                     self.mask_ratio, obs.device)
        latent, _ = encoder.forward_tokens(obs, ids_keep=ids_keep)
        pred = self.forward_decoder(latent, ids_restore)
        return self.forward_loss(obs, pred, mask), {}


class Data2Vec(nn.Module):
    """Predict the teacher's features of masked patches (Baevski et al. 2022; paper sec. III-A).

    student: the online encoder on the input with 40 % of patch embeddings replaced by the
             encoder's learnable mask vector; a 2-layer ReLU MLP maps its final tokens to p.
    teacher: the momentum encoder on the *full* input, without gradient (original Data2Vec;
             the paper's prose swaps the roles, NOTES 1).
    target:  t = mean of LayerNorm(a_l) over the top K = 2 block outputs a_l, with a
             parameter-free LayerNorm per token (it stops the features collapsing to a
             constant). target='sum' is the paper's literal t = sum_{i=0..K} LayerNorm(a^i),
             K + 1 layers summed (NOTES 2).
    loss:    smooth-L1 with beta = 2 on the masked positions: quadratic for |t - p| < beta,
             linear beyond, so it is scale-sensitive: the 'sum' target, up to (K+1)x larger,
             puts more of its errors in the linear part.
    Original Data2Vec takes a_l before the block's last residual; here a_l is the block output.
    """

    def __init__(self, dim: int = 128, mask_ratio: float = 0.4, top_k: int = 2,
                 beta: float = 2.0, target: str = "mean"):
        super().__init__()
        if target not in ("mean", "sum"):
            raise ValueError(f"unknown Data2Vec target {target!r}; valid: mean, sum")
        self.mask_ratio, self.top_k, self.beta, self.target = mask_ratio, top_k, beta, target
        self.regressor = nn.Sequential(nn.Linear(dim, dim), nn.ReLU(inplace=True), nn.Linear(dim, dim))
        self.apply(orthogonal_init)

    def combine_layers(self, layers: list[torch.Tensor]) -> torch.Tensor:
        """Block outputs [(B, N, D)] -> target (B, N, D): see the class docstring."""
        n = self.top_k if self.target == "mean" else self.top_k + 1
        if len(layers) < n:
            raise ValueError(f"the target needs {n} blocks, the encoder has {len(layers)}")
        normed = [F.layer_norm(a, a.shape[-1:]) for a in layers[-n:]]
        total = torch.stack(normed).sum(0)
        return total / n if self.target == "mean" else total

    @torch.no_grad()
    def forward_target(self, obs: torch.Tensor, encoder_target: nn.Module) -> torch.Tensor:
        _, layers = encoder_target.forward_tokens(obs)
        return self.combine_layers(layers)

    def loss(self, obs, raw_obs, encoder, encoder_target):
        _, mask, _ = random_masking(len(obs), encoder.num_patches, self.mask_ratio, obs.device)
        tokens, _ = encoder.forward_tokens(obs, mask=mask)
        pred = self.regressor(tokens)
        target = self.forward_target(obs, encoder_target)
        return F.smooth_l1_loss(pred[mask], target[mask], beta=self.beta), {}


class Contrastive(nn.Module):
    """Momentum contrastive learning, CURL's bilinear InfoNCE (Srinivas et al. 2020; sec. III-C).

    query q: online encoder on the critic's crop; key k: momentum encoder on a second random
    crop of the same 100x100 stack, without gradient (no masking, NOTES 7). Both go through
    one small head, separate from the RL head (paper, Implementation Details): each token -> 16 values,
    flattened (49 x 16) -> Linear -> LayerNorm -> tanh. It keeps the patch layout, which is
    what tells two frames of one task apart (where the pole is), at 1/8 of the RL head's size.
    The key reuses the head's weights under no_grad; its slow drift comes from the momentum
    encoder, the one copy the agent averages.
    loss = -log softmax_j(q_i^T W k_j)[j = i] (the paper's Eq. 3 lacks the minus, NOTES 4):
    row i's positive is its own key, the other items of the batch are its negatives.
    Uses the first `batch_size` samples: 128 in the paper, which found a batch smaller than
    SAC's 512 stabilises this loss (Implementation Details).
    """

    def __init__(self, dim: int = 128, num_patches: int = 49, latent_dim: int = 128,
                 batch_size: int = 128, crop_size: int = 84, token_dim: int = 16):
        super().__init__()
        self.batch_size, self.crop_size = batch_size, crop_size
        self.head = nn.Sequential(nn.Linear(dim, token_dim), nn.Flatten(),
                                  nn.Linear(num_patches * token_dim, latent_dim),
                                  nn.LayerNorm(latent_dim), nn.Tanh())
        self.W = nn.Parameter(torch.eye(latent_dim))
        self.apply(orthogonal_init)

    def project(self, encoder: nn.Module, obs: torch.Tensor) -> torch.Tensor:
        tokens, _ = encoder.forward_tokens(obs)
        return self.head(tokens)

    def logits(self, q: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        """(B, B) bilinear similarities q_i^T W k_j, minus each row's max.

        The shift leaves the softmax (and the loss) unchanged and keeps exp() in range.
        W starts at the identity, i.e. at the plain dot product of SimCLR/MoCo, and learns
        from there; CURL's U(0, 1) start has an all-positive mean, so its first logits rank
        keys by the sum of their coordinates rather than by similarity to the query.
        """
        logits = q @ self.W @ k.T
        return logits - logits.max(dim=1, keepdim=True).values

    def loss(self, obs, raw_obs, encoder, encoder_target):
        n = self.batch_size
        q = self.project(encoder, obs[:n])
        with torch.no_grad():
            k = self.project(encoder_target, random_crop(raw_obs[:n], self.crop_size))
        logits = self.logits(q, k)
        labels = torch.arange(len(q), device=logits.device)
        accuracy = (logits.argmax(1) == labels).float().mean().item()
        return F.cross_entropy(logits, labels), {"contrastive_acc": accuracy}
