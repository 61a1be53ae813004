"""The methods registry: a name -> (encoder, auxiliary task) for the same SAC (lesson 05).

The RL update is identical for every method of the paper; only the encoder and the
auxiliary loss change (paper Fig. 1), so a method is just a recipe for those two.
"""
from __future__ import annotations

from .config import Config
from .encoders import CNNEncoder, IdentityEncoder
from .sac import SACAgent


def _rad(cfg: Config, obs_shape, action_dim):
    return CNNEncoder(obs_shape[0], cfg.crop_size, cfg.feature_dim), None


def _sac_state(cfg: Config, obs_shape, action_dim):
    return IdentityEncoder(obs_shape[0]), None


# name -> (builds encoder and aux, uses pixels)
METHODS = {
    "rad": (_rad, True),
    "sac-state": (_sac_state, False),
}


def check_method(method: str) -> None:
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; valid: {', '.join(METHODS)}")


def uses_pixels(method: str) -> bool:
    check_method(method)
    return METHODS[method][1]


def make_agent(method: str, obs_shape, action_dim: int, cfg: Config | None = None) -> SACAgent:
    """The SAC agent of `method` for observations of `obs_shape` (e.g. (9, 100, 100))."""
    check_method(method)
    cfg = cfg or Config(method=method)
    build, pixels = METHODS[method]
    encoder, aux = build(cfg, obs_shape, action_dim)
    agent = SACAgent(encoder, action_dim, cfg, pixels=pixels, aux=aux)
    return agent
