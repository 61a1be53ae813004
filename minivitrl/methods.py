"""The methods registry: a name -> (encoder, auxiliary task) for the same SAC (lessons 05, 07).

The RL update is identical for every method of the paper; only the encoder and the
auxiliary loss change (paper Fig. 1), so a method is just a recipe for those two:
  rad              CNN, random crop, no auxiliary loss (Laskin et al. 2020)
  vit              the paper's ViT (lesson 06), no auxiliary loss
  vit-mae          ViT + masked autoencoder (lesson 07)
  vit-data2vec     ViT + Data2Vec, momentum-encoder teacher (lesson 07)
  vit-contrastive  ViT + CURL-style momentum contrastive loss (lesson 07)
  sac-state        SAC on the proprioceptive state vector, no pixels
This module is data only and imports nothing of the library, so that Config can check a
method's name and the agent builder (`sac.make_agent`) can read its recipe without a cycle.
"""
from __future__ import annotations

from typing import NamedTuple

from .errors import ConfigError


class Method(NamedTuple):
    encoder: str        # cnn | vit | state
    aux: str | None     # mae | data2vec | contrastive | None
    pixels: bool        # observations are rendered frames (False: the state vector)


METHODS: dict[str, Method] = {
    "rad": Method("cnn", None, True),
    "vit": Method("vit", None, True),
    "vit-mae": Method("vit", "mae", True),
    "vit-data2vec": Method("vit", "data2vec", True),
    "vit-contrastive": Method("vit", "contrastive", True),
    "sac-state": Method("state", None, False),
}
PAPER_METHODS = ("rad", "vit", "vit-mae", "vit-data2vec", "vit-contrastive")  # Table I's columns


def check_method(method: str) -> Method:
    """The recipe of `method`; ConfigError naming the valid ones for any other name."""
    if method not in METHODS:
        raise ConfigError(f"unknown method {method!r}; valid: {', '.join(METHODS)}")
    return METHODS[method]


def uses_pixels(method: str) -> bool:
    return check_method(method).pixels
