"""Real inputs the checks share, made once per kernel (cached): pass clones to the learner."""
from __future__ import annotations

import functools

import numpy as np
import torch

from ..envs import make_env
from ._harness import SEED


@functools.lru_cache(maxsize=None)
def cartpole_observations(frame_stack: int, n_steps: int = 5) -> tuple[np.ndarray, ...]:
    """The observations of a real cartpole-swingup pixel episode: reset + `n_steps` pushes."""
    env = make_env("cartpole-swingup", SEED, frame_stack=frame_stack)
    obs, _ = env.reset()
    observations = [obs]
    for i in range(n_steps):
        obs, *_ = env.step(np.array([1.0 if i % 2 == 0 else -0.7]))
        observations.append(obs)
    for o in observations:
        o.setflags(write=False)
    return tuple(observations)


@functools.lru_cache(maxsize=None)
def walker_stacks(n: int = 12) -> torch.Tensor:
    """uint8 (n, 9, 100, 100): the observations of a real walker-walk episode (random actions)."""
    env = make_env("walker-walk", SEED)
    obs, _ = env.reset()
    rng = np.random.default_rng(SEED)
    stacks = [obs]
    for _ in range(n - 1):
        obs, *_ = env.step(rng.uniform(-1, 1, env.action_dim))
        stacks.append(obs)
    return torch.as_tensor(np.stack(stacks))


@functools.lru_cache(maxsize=None)
def coordinate_batch(b: int, c: int, h: int, w: int, tag: int = 0) -> torch.Tensor:
    """(b, c, h, w) uint8 whose pixels say where they come from: channel 0 = row, 1 = column,
    2 = sample index (mod 256), 3 = `tag`; the others a real cartpole frame. A crop's offset
    can be read off its top-left pixel. Cached: hand the learner a clone."""
    x = torch.zeros((b, c, h, w), dtype=torch.uint8)
    x[:, 0] = torch.arange(h, dtype=torch.uint8)[:, None]
    x[:, 1] = torch.arange(w, dtype=torch.uint8)[None, :]
    x[:, 2] = (torch.arange(b) % 256).to(torch.uint8)[:, None, None]
    if c > 3:
        x[:, 3] = tag
    if c > 4:
        real = torch.from_numpy(cartpole_observations(3, 1)[-1].copy())
        x[:, 4:] = real[: c - 4, :h, :w]
    return x


def seeded_cache(build):
    """lru_cache for builders that draw from torch's RNG: the same result in every kernel,
    whichever check asks first, and torch's RNG left where it was."""
    @functools.lru_cache(maxsize=None)
    @functools.wraps(build)
    def cached(*args):
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(SEED)
            return build(*args)
    return cached


@seeded_cache
def _built(name: str):
    from ..config import make_config
    from ..sac import make_agent

    obs_shape = (5,) if name == "sac-state" else (9, 100, 100)
    return make_agent(name, obs_shape, 2, make_config("smoke", method=name, hidden_dim=64, device="cpu",
                                                      precision="fp32"))


def built(name: str):
    """A fresh copy of a real agent, 'sac-state', 'rad' or 'vit' (2 action dims, hidden 64),
    built once per kernel: the CNN's two 39 200 x 128 orthogonal projections take ~0.5 s."""
    import copy

    return copy.deepcopy(_built(name))


@seeded_cache
def vit_outputs() -> dict:
    """What an untrained ViT (the paper's sizes) and MAE decoder make of 8 real walker-walk
    crops: the first block's fused qkv, every block's output, the decoder's predictions for
    a 75 % mask (and that mask). Detached tensors."""
    from ..auxiliary import MAE
    from ..augment import center_crop
    from ..vit import ViTEncoder, patchify, random_masking

    vit, mae = ViTEncoder(), MAE(49, 12, 9)
    crops = center_crop(walker_stacks(), 84)[:8]
    with torch.no_grad():
        block = vit.blocks[0]
        qkv = block.attn.qkv(block.norm1(vit.patch_embed(patchify(crops.float() / 255, 12)) + vit.pos_embed))
        _, layers = vit.forward_tokens(crops)
        ids_keep, mask, ids_restore = random_masking(8, 49, 0.75)
        decoded = mae.forward_decoder(vit.forward_tokens(crops, ids_keep=ids_keep)[0], ids_restore)
    return {"crops": crops, "qkv": qkv, "layers": layers, "decoded": decoded, "mask75": mask}
