"""Image encoders: observation stack -> 128-d feature shared by actor and critic (lesson 03).

Every encoder maps uint8 (B, 9, 84, 84) to float (B, feature_dim) in two steps the SAC
agent can call apart: `forward_trunk` (convolutions, or the ViT's tokens, flattened) and
`project` (Linear -> LayerNorm to `feature_dim`). The critic trains both; the
actor reads the trunk detached through a projection of its own (`new_projection`), as in
SAC-AE, RAD, CURL and DrQ-v2, so only the trunk is shared. The ViT (lesson 06) plugs in
unchanged.
"""
from __future__ import annotations

import torch
from torch import nn

from .errors import ConfigError
from .utils import orthogonal_init

PROJECTION = ("fc.", "ln.")  # the projection head's keys: not part of a pre-trained trunk


def to_unit_float(obs: torch.Tensor) -> torch.Tensor:
    """uint8 pixels -> [0, 1], made directly in bf16 when bf16 autocast is on (lesson 09).

    Autocast would round an fp32 copy to bf16 at the first layer anyway; converting once
    skips a full-size fp32 tensor and its division (about 7 % of a RAD update here).
    """
    kind = obs.device.type
    on = kind in ("cpu", "cuda") and torch.is_autocast_enabled(kind)  # not on "meta" tensors
    dtype = torch.get_autocast_dtype(kind) if on else torch.float32
    return obs.to(dtype).div_(255.0)


def projection(in_dim: int, feature_dim: int) -> nn.Sequential:
    """Linear -> LayerNorm: the LayerNorm fixes the feature scale, which keeps the critic's
    inputs sane while the encoder is trained by the critic's loss (SAC-AE, sec. 6). RAD and
    CURL feed the LayerNorm output on as it is; SAC-AE adds a tanh (docs/paper-notes.md, 8)."""
    head = nn.Sequential(nn.Linear(in_dim, feature_dim), nn.LayerNorm(feature_dim))
    head.apply(orthogonal_init)
    return head


def conv_sides(image_size: int, layers: int = 4) -> list[int]:
    """The side of the feature map after each of the CNN's 3x3 convolutions, no padding,
    stride 2 then 1 (lesson 03): n' = floor((n - 3) / stride) + 1, e.g. 84 -> [41, 39, 37, 35]."""
    sides, n = [], image_size
    for stride in [2] + [1] * (layers - 1):
        n = (n - 3) // stride + 1
        sides.append(n)
    return sides


class Encoder(nn.Module):
    """What CNN and ViT share: `fc` + `ln` on top of a `forward_trunk` of `trunk_dim` values."""

    def project(self, trunk: torch.Tensor) -> torch.Tensor:
        return self.ln(self.fc(trunk))

    def new_projection(self) -> nn.Module:
        """A fresh Linear -> LayerNorm on this trunk: the actor's own (RAD, DrQ-v2)."""
        return projection(self.trunk_dim, self.feature_dim)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.project(self.forward_trunk(obs))


class CNNEncoder(Encoder):
    """The SAC-AE / RAD encoder: 4 conv 3x3 with 32 filters (stride 2, 1, 1, 1).

    84x84 -> 41 -> 39 -> 37 -> 35, flattened (39 200) -> Linear -> LayerNorm.
    The convolutions run in channels-last layout, which oneDNN prefers: ~10 % faster under
    bf16 (lesson 09) and, measured A/B in one process on a 2-core AVX2-only EPYC, 1096 ->
    975 ms for a whole fp32 update at batch 128 (issue 15); the values are the same.
    """

    def __init__(self, in_channels: int = 9, image_size: int = 84, feature_dim: int = 128,
                 filters: int = 32, layers: int = 4):
        super().__init__()
        convs = [nn.Conv2d(in_channels, filters, 3, stride=2)]
        convs += [nn.Conv2d(filters, filters, 3, stride=1) for _ in range(layers - 1)]
        self.convs = nn.ModuleList(convs)
        self.trunk_dim = filters * conv_sides(image_size, layers)[-1] ** 2
        self.fc = nn.Linear(self.trunk_dim, feature_dim)
        self.ln = nn.LayerNorm(feature_dim)
        self.feature_dim = feature_dim
        self.prefers_bf16 = True  # conv forward+backward ~2x faster under bf16 autocast (bench)
        self.apply(orthogonal_init)

    def forward_trunk(self, obs: torch.Tensor) -> torch.Tensor:
        x = to_unit_float(obs).contiguous(memory_format=torch.channels_last)
        for conv in self.convs:
            x = torch.relu(conv(x))
        return x.flatten(1)


class IdentityEncoder(Encoder):
    """For `sac-state`: the proprioceptive state vector already is the feature (no projection)."""

    def __init__(self, state_dim: int):
        super().__init__()
        self.feature_dim = self.trunk_dim = state_dim

    def forward_trunk(self, obs: torch.Tensor) -> torch.Tensor:
        return obs.float()

    def project(self, trunk: torch.Tensor) -> torch.Tensor:
        return trunk

    def new_projection(self) -> nn.Module:
        return nn.Identity()


def trunk_state_dict(encoder: nn.Module) -> dict:
    """The encoder's weights but its projection head (`fc`, `ln`): what pre-training learns (lesson 10)."""
    return {k: v.detach().clone() for k, v in encoder.state_dict().items() if not k.startswith(PROJECTION)}


def load_encoder_weights(encoder: nn.Module, trunk: dict) -> nn.Module:
    """Copy pre-trained trunk weights into `encoder`, leaving its projection head as it is (lesson 10).

    The keys must be exactly the encoder's trunk keys: a missing key would leave a random
    layer under pre-trained ones, an extra one (a projection, another model's) would be
    dropped unseen, so either is a ConfigError naming the keys; so is a shape that differs.
    Returns the encoder."""
    want = {k: v for k, v in encoder.state_dict().items() if not k.startswith(PROJECTION)}
    missing, unexpected = sorted(set(want) - set(trunk)), sorted(set(trunk) - set(want))
    if missing or unexpected:
        raise ConfigError(f"the pre-trained weights do not fit the encoder's trunk: missing "
                          f"{', '.join(missing) or 'none'}; unexpected {', '.join(unexpected) or 'none'}")
    for k, v in want.items():
        if tuple(trunk[k].shape) != tuple(v.shape):
            raise ConfigError(f"the pre-trained {k} has shape {tuple(trunk[k].shape)}, the encoder's "
                              f"{tuple(v.shape)}: pre-train with the run's ViT fields")
    with torch.no_grad():
        for k, v in want.items():
            v.copy_(trunk[k])
    return encoder


def freeze_trunk(encoder: nn.Module) -> nn.Module:
    """`encoder_mode = frozen` (lesson 10): the trunk never moves in RL, its projection still learns."""
    for name, p in encoder.named_parameters():
        if not name.startswith(PROJECTION):
            p.requires_grad_(False)
    return encoder
