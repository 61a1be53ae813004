"""Image encoders: observation stack -> 128-d feature shared by actor and critic (lesson 03).

Every encoder maps uint8 (B, 9, 84, 84) to float (B, feature_dim) and exposes
`feature_dim`; that is all the SAC agent needs, so the ViT (lesson 06) plugs in unchanged.
"""
from __future__ import annotations

import torch
from torch import nn

from .utils import orthogonal_init


class CNNEncoder(nn.Module):
    """The SAC-AE / RAD encoder: 4 conv 3x3 with 32 filters (stride 2, 1, 1, 1).

    84x84 -> 41 -> 39 -> 37 -> 35, flattened (39 200) -> Linear -> LayerNorm -> tanh.
    The LayerNorm + tanh bound the feature scale, which keeps the critic's inputs sane while
    the encoder is trained by the critic's loss only (SAC-AE, sec. 6).
    """

    def __init__(self, in_channels: int = 9, image_size: int = 84, feature_dim: int = 128,
                 filters: int = 32, layers: int = 4):
        super().__init__()
        convs = [nn.Conv2d(in_channels, filters, 3, stride=2)]
        convs += [nn.Conv2d(filters, filters, 3, stride=1) for _ in range(layers - 1)]
        self.convs = nn.ModuleList(convs)
        side = (image_size - 3) // 2 + 1 - 2 * (layers - 1)
        self.fc = nn.Linear(filters * side * side, feature_dim)
        self.ln = nn.LayerNorm(feature_dim)
        self.feature_dim = feature_dim
        self.prefers_bf16 = True  # conv forward+backward ~2x faster under bf16 autocast (bench)
        self.apply(orthogonal_init)

    def forward_conv(self, obs: torch.Tensor) -> torch.Tensor:
        x = obs.float() / 255.0
        for conv in self.convs:
            x = torch.relu(conv(x))
        return x.flatten(1)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.ln(self.fc(self.forward_conv(obs))))


class IdentityEncoder(nn.Module):
    """For `sac-state`: the proprioceptive state vector already is the feature."""

    def __init__(self, state_dim: int):
        super().__init__()
        self.feature_dim = state_dim

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return obs.float()
