"""Soft Actor-Critic on top of any encoder (lessons 04-05).

One update, in the order of SAC-AE/RAD (Haarnoja et al. 2018; Yarats et al. 2019). The
encoder is a shared trunk t(s) (convolutions or ViT tokens) and a projection; the critic
has the encoder's own projection f(s) = P(t(s)), the actor a projection of its own,
g(s) = P_pi(t(s)), on the trunk *detached*:
  critic   y = r + gamma * not_done * (min_i Q'_i(f'(s'), a') - alpha * log pi(a'|s')),
           a' ~ pi(g(s')); loss = sum_i (Q_i(f(s), a) - y)^2   -> trains critic + encoder
  actor    every 2 steps: loss = alpha * log pi(a|s) - min_i Q_i(f(s), a), a ~ pi(g(s)):
           the actor's gradient trains P_pi and the policy, never the trunk
  alpha    loss = -alpha * (log pi + target_entropy), target_entropy = -|A|
  targets  every 2 steps: Q' <- EMA(Q, 0.01), f' <- EMA(f, 0.05)
  auxiliary (if any): its own loss and optimiser on encoder + head (lesson 07).
The encoder is whatever `make_agent` (at the end) plugs in for a method of the registry;
the update only calls its `forward_trunk`, `project` and `new_projection`.
"""
from __future__ import annotations

import copy
import math

import torch
import torch.nn.functional as F
from torch import nn

from .augment import center_crop, random_crop
from .auxiliary import MAE, Contrastive, Data2Vec
from .config import Config, check_action_dim
from .encoders import CNNEncoder, IdentityEncoder, freeze_trunk, load_encoder_weights
from .methods import check_method
from .utils import mlp, orthogonal_init, pick_device, resolve_precision, soft_update
from .vit import ViTEncoder


def tanh_gaussian(mu: torch.Tensor, log_std: torch.Tensor, noise: torch.Tensor):
    """A reparameterised tanh-Gaussian sample and its log-probability (lesson 04).

    u = mu + exp(log_std) * noise, action = tanh(u), and (SAC paper, appendix C, Eq. 21)
    log pi = sum over action dims of log N(u; mu, std) - log(1 - tanh(u)^2), shape (B, 1);
    the 1e-6 of SAC-AE keeps the log finite where tanh(u) rounds to +-1.
    """
    u = mu + noise * log_std.exp()
    action = torch.tanh(u)
    log_normal = -0.5 * noise.pow(2) - log_std - 0.5 * math.log(2 * math.pi)
    log_prob = log_normal.sum(-1, keepdim=True) - torch.log(1 - action.pow(2) + 1e-6).sum(-1, keepdim=True)
    return action, log_prob


def sac_target(reward, not_done, next_q1, next_q2, next_log_prob, alpha, discount: float):
    """The soft clipped double-Q target (lesson 04), (B, 1):
    y = r + discount * not_done * (min(Q'_1, Q'_2)(s', a') - alpha * log pi(a'|s'))."""
    return reward + discount * not_done * (torch.min(next_q1, next_q2) - alpha * next_log_prob)


def actor_loss(log_prob, q1, q2, alpha: torch.Tensor) -> torch.Tensor:
    """mean(alpha * log pi(a|s) - min(Q_1, Q_2)(s, a)), a ~ pi (lesson 04): high Q, high
    entropy. alpha is detached: this loss trains the policy, never the temperature."""
    return (alpha.detach() * log_prob - torch.min(q1, q2)).mean()


def alpha_loss(log_alpha: torch.Tensor, log_prob, target_entropy: float) -> torch.Tensor:
    """mean(-alpha * (log pi + target_entropy)), alpha = exp(log_alpha) (lesson 04): its
    gradient raises alpha while the entropy -log pi is below the target and lowers it above.
    log pi is detached: this loss trains the temperature, never the policy."""
    return (log_alpha.exp() * (-log_prob - target_entropy).detach()).mean()


def optimizer_params(agent: "SACAgent") -> dict:
    """Which optimiser owns which parameters (lesson 05), {name: [parameters]}.

    critic: the Q-networks and the encoder (trunk and its projection): the critic's loss is
    what trains the encoder. actor: the policy MLP and the actor's own projection; it reads
    the trunk detached, so the encoder is not here (SAC-AE, RAD). alpha: log alpha.
    aux (lesson 07): the encoder again, and the auxiliary head. The EMA targets are in none,
    nor is a frozen pre-trained trunk (requires_grad False, lesson 10).
    """
    encoder = [p for p in agent.encoder.parameters() if p.requires_grad]
    params = {"critic": [*agent.critic.parameters(), *encoder],
              "actor": [*agent.actor.parameters(), *agent.actor_projection.parameters()],
              "alpha": [agent.log_alpha]}
    if agent.aux is not None:
        params["aux"] = [*encoder, *agent.aux.parameters()]
    return params


def crop_pair(obs: torch.Tensor, next_obs: torch.Tensor, size: int = 84,
              generator: torch.Generator | None = None):
    """RAD's augmentation of a replay batch (lesson 05): obs and next_obs each get their own
    random crop, drawn independently per sample, so Q(s, a) and its target see different
    shifts of the scene (RAD sec. 4; DrQ's "K=1, M=1")."""
    return random_crop(obs, size, generator), random_crop(next_obs, size, generator)


def adam(params, lr: float, betas=(0.9, 0.999)) -> torch.optim.Adam:
    """Adam with the fused kernel: one pass over all tensors instead of ~10 small ops per
    tensor; on a 2-core CPU this cut the optimiser step of ~10M parameters about 7x (lesson 09)."""
    return torch.optim.Adam(params, lr=lr, betas=betas, fused=True)


class Actor(nn.Module):
    """Tanh-squashed Gaussian policy: an MLP gives the mean and log-std of u, a = tanh(u)."""

    def __init__(self, feature_dim: int, action_dim: int, hidden_dim: int,
                 log_std_min: float = -10.0, log_std_max: float = 2.0):
        super().__init__()
        self.mlp = mlp(feature_dim, hidden_dim, 2 * action_dim)
        self.log_std_min, self.log_std_max = log_std_min, log_std_max
        self.apply(orthogonal_init)

    def gaussian(self, h: torch.Tensor):
        """-> (mu, log_std), the log-std squashed smoothly into [log_std_min, log_std_max]
        by a tanh (SAC-AE): no clipping, so its gradient never vanishes at a bound."""
        mu, raw = self.mlp(h).chunk(2, dim=-1)
        log_std = self.log_std_min + 0.5 * (self.log_std_max - self.log_std_min) * (torch.tanh(raw) + 1)
        return mu, log_std

    def forward(self, h: torch.Tensor, deterministic: bool = False):
        """-> (action in [-1, 1], log pi(action) or None when deterministic)."""
        mu, log_std = self.gaussian(h)
        if deterministic:
            return torch.tanh(mu), None
        return tanh_gaussian(mu, log_std, torch.randn_like(mu))


class Critic(nn.Module):
    """Two independent Q-networks on (feature, action): clipped double Q (TD3/SAC)."""

    def __init__(self, feature_dim: int, action_dim: int, hidden_dim: int):
        super().__init__()
        self.q1 = mlp(feature_dim + action_dim, hidden_dim, 1)
        self.q2 = mlp(feature_dim + action_dim, hidden_dim, 1)
        self.apply(orthogonal_init)

    def forward(self, h: torch.Tensor, action: torch.Tensor):
        x = torch.cat([h, action], dim=-1)
        return self.q1(x), self.q2(x)


class SACAgent(nn.Module):
    """SAC with a pluggable encoder and an optional auxiliary task (see module docstring)."""

    def __init__(self, encoder: nn.Module, action_dim: int, cfg: Config, pixels: bool = True,
                 aux: nn.Module | None = None):
        super().__init__()
        self.cfg, self.pixels, self.action_dim = cfg, pixels, action_dim
        self.encoder = encoder
        self.encoder_target = copy.deepcopy(encoder).requires_grad_(False)
        d = encoder.feature_dim
        self.actor = Actor(d, action_dim, cfg.hidden_dim, cfg.log_std_min, cfg.log_std_max)
        # The actor's own Linear + LayerNorm on the shared trunk (RAD's actor encoder shares
        # only the convolutions with the critic's): the policy gets features it can shape.
        self.actor_projection = encoder.new_projection()
        self.critic = Critic(d, action_dim, cfg.hidden_dim)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.log_alpha = nn.Parameter(torch.tensor(math.log(cfg.init_temperature)))
        self.target_entropy = -float(action_dim)
        self.aux = aux
        self.device = pick_device(cfg.device)
        self.to(self.device)
        self.bf16 = resolve_precision(cfg.precision, self.device,
                                      getattr(encoder, "prefers_bf16", False)) == "bf16"
        # The encoder learns from the critic (and the auxiliary loss); never from the actor.
        params = optimizer_params(self)
        self.critic_opt = adam(params["critic"], cfg.lr)
        self.actor_opt = adam(params["actor"], cfg.lr)
        self.alpha_opt = adam(params["alpha"], cfg.alpha_lr, betas=(cfg.alpha_beta, 0.999))
        self.aux_opt = adam(params["aux"], cfg.lr) if aux is not None else None

    @property
    def alpha(self) -> torch.Tensor:
        return self.log_alpha.exp()

    def optimizers(self) -> dict:
        opts = {"critic": self.critic_opt, "actor": self.actor_opt, "alpha": self.alpha_opt}
        if self.aux_opt is not None:
            opts["aux"] = self.aux_opt
        return opts

    def autocast(self):
        """bf16 autocast around the encoder-side work where it pays (lesson 09); the SAC
        heads, losses and optimiser steps stay in fp32."""
        return torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.bf16)

    def trunk(self, encoder: nn.Module, obs: torch.Tensor) -> torch.Tensor:
        with self.autocast():
            return encoder.forward_trunk(obs)

    def project(self, projection, trunk: torch.Tensor) -> torch.Tensor:
        with self.autocast():
            return projection(trunk).float()

    def encode(self, encoder: nn.Module, obs: torch.Tensor) -> torch.Tensor:
        """The critic-side feature f(s) (or f'(s) with the momentum encoder)."""
        return self.project(encoder.project, self.trunk(encoder, obs))

    def policy(self, trunk: torch.Tensor, deterministic: bool = False):
        """pi(. | g(s)) from the trunk: the actor's own projection, then the Gaussian head."""
        return self.actor(self.project(self.actor_projection, trunk), deterministic=deterministic)

    @torch.no_grad()
    def act(self, obs, deterministic: bool = False):
        """One observation (numpy or tensor, uncropped) -> action as a numpy array."""
        obs = torch.as_tensor(obs, device=self.device).unsqueeze(0)
        if self.pixels:
            obs = center_crop(obs, self.cfg.crop_size)
        action, _ = self.policy(self.trunk(self.encoder, obs), deterministic=deterministic)
        return action[0].cpu().numpy()

    def update_critic(self, obs, action, reward, next_obs, not_done):
        with torch.no_grad():  # y is a regression target: a' ~ pi(g(s')), Q' on f'(s')
            next_action, next_log_prob = self.policy(self.trunk(self.encoder, next_obs))
            next_q1, next_q2 = self.critic_target(self.encode(self.encoder_target, next_obs), next_action)
            y = sac_target(reward, not_done, next_q1, next_q2, next_log_prob, self.alpha, self.cfg.discount)
        trunk = self.trunk(self.encoder, obs)
        h = self.project(self.encoder.project, trunk)
        q1, q2 = self.critic(h, action)
        loss = F.mse_loss(q1, y) + F.mse_loss(q2, y)
        self.critic_opt.zero_grad(set_to_none=True)
        loss.backward()
        self.critic_opt.step()
        return trunk.detach(), h.detach(), {"critic_loss": loss.item(), "q": q1.mean().item()}

    def update_actor_and_alpha(self, trunk: torch.Tensor, h: torch.Tensor) -> dict:
        """`trunk` and the critic's features `h` are detached: this step leaves the encoder's
        weights untouched."""
        action, log_prob = self.policy(trunk)
        self.critic.requires_grad_(False)  # dQ/da is needed, dQ/dweights is not: skip them
        try:
            q1, q2 = self.critic(h, action)
            pi_loss = actor_loss(log_prob, q1, q2, self.alpha)
            self.actor_opt.zero_grad(set_to_none=True)
            pi_loss.backward()
        finally:
            self.critic.requires_grad_(True)
        self.actor_opt.step()
        temperature_loss = alpha_loss(self.log_alpha, log_prob, self.target_entropy)
        self.alpha_opt.zero_grad(set_to_none=True)
        temperature_loss.backward()
        self.alpha_opt.step()
        return {"actor_loss": pi_loss.item(), "alpha_loss": temperature_loss.item(),
                "entropy": -log_prob.mean().item()}

    def update_targets(self) -> None:
        soft_update(self.critic, self.critic_target, self.cfg.critic_tau)
        soft_update(self.encoder, self.encoder_target, self.cfg.encoder_tau)

    def update_aux(self, obs: torch.Tensor, raw_obs: torch.Tensor) -> dict:
        with self.autocast():
            loss, info = self.aux.loss(obs, raw_obs, self.encoder, self.encoder_target)
        loss = loss.float()
        self.aux_opt.zero_grad(set_to_none=True)
        loss.backward()
        self.aux_opt.step()
        return {"aux_loss": loss.item(), **info}

    def update(self, batch, step: int) -> dict:
        """One full agent update on a replay batch; returns scalar metrics."""
        obs, next_obs = batch.obs, batch.next_obs
        if self.pixels:
            obs, next_obs = crop_pair(obs, next_obs, self.cfg.crop_size)
        # The actor reuses the critic pass's trunk and features, detached: this saves one
        # encoder forward per update (the encoder moved one Adam step since, as in DrQ).
        trunk, h, metrics = self.update_critic(obs, batch.action, batch.reward, next_obs,
                                               batch.not_done)
        if step % self.cfg.actor_update_every == 0:
            metrics.update(self.update_actor_and_alpha(trunk, h))
        if step % self.cfg.target_update_every == 0:
            self.update_targets()
        if self.aux is not None:
            metrics.update(self.update_aux(obs, batch.obs))
        metrics["temperature"] = self.alpha.item()
        return metrics


def make_encoder(method: str, cfg: Config, obs_shape) -> tuple[nn.Module, nn.Module | None]:
    """The encoder and auxiliary head of `method`'s recipe (methods.METHODS), sized by `cfg`."""
    recipe = check_method(method)
    if recipe.encoder == "cnn":
        return CNNEncoder(obs_shape[0], cfg.crop_size, cfg.feature_dim), None
    if recipe.encoder == "state":
        return IdentityEncoder(obs_shape[0]), None
    vit = ViTEncoder(obs_shape[0], cfg.crop_size, cfg.patch_size, cfg.vit_dim, cfg.vit_depth,
                     cfg.vit_heads, cfg.vit_mlp_dim, cfg.feature_dim)
    if recipe.aux == "mae":
        return vit, MAE(vit.num_patches, cfg.patch_size, obs_shape[0], cfg.vit_dim, cfg.mae_mask_ratio,
                        cfg.mae_decoder_dim, cfg.mae_decoder_depth, cfg.mae_decoder_heads)
    if recipe.aux == "data2vec":
        return vit, Data2Vec(cfg.vit_dim, cfg.d2v_mask_ratio, cfg.d2v_top_k, cfg.d2v_beta, cfg.d2v_target)
    if recipe.aux == "contrastive":
        return vit, Contrastive(cfg.vit_dim, vit.num_patches, cfg.feature_dim, cfg.contrastive_batch, cfg.crop_size)
    return vit, None


def make_agent(method: str, obs_shape, action_dim: int, cfg: Config | None = None,
               trunk: dict | None = None) -> SACAgent:
    """The SAC agent of `method` for observations of `obs_shape` (e.g. (9, 100, 100)), with
    `cfg`'s hyperparameters (a Config of another method is taken as one of `method`).
    `trunk`: pre-trained encoder weights to start from (lesson 10), frozen if
    `cfg.encoder_mode` is frozen. Raises ConfigError for a bad method or action_dim."""
    cfg = Config(method=method) if cfg is None else cfg if cfg.method == method else cfg.replace(method=method)
    check_action_dim(action_dim)
    encoder, aux = make_encoder(method, cfg, obs_shape)
    if trunk is not None:
        load_encoder_weights(encoder, trunk)
    if cfg.encoder_mode == "frozen":
        freeze_trunk(encoder)
    return SACAgent(encoder, action_dim, cfg, pixels=check_method(method).pixels, aux=aux)
