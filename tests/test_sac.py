"""Soft Actor-Critic (minivitrl.sac): who trains what, the EMA targets, the temperature,
the critic's regression and the tanh-Gaussian log-probability."""
import math

import numpy as np
import pytest
import torch
from torch import nn

from minivitrl import sac
from minivitrl.augment import center_crop
from minivitrl.config import make_config
from minivitrl.encoders import CNNEncoder
from minivitrl.replay import Batch
from minivitrl.sac import Actor, SACAgent
from minivitrl.utils import soft_update

IMAGE, CROP, A, B = 40, 36, 2, 8  # small images keep every update fast


def small_agent(action_dim=A, precision="fp32", **overrides):
    """fp32 unless asked: the formula checks below compare against fp32 references."""
    cfg = make_config("smoke", hidden_dim=64, feature_dim=32, batch_size=B, crop_size=CROP,
                      image_size=IMAGE, device="cpu", precision=precision, **overrides)
    return SACAgent(CNNEncoder(9, CROP, cfg.feature_dim), action_dim, cfg)


def make_batch(b=B, action_dim=A, seed=0, not_done=1.0, image=IMAGE):
    g = torch.Generator().manual_seed(seed)
    return Batch(obs=torch.randint(0, 256, (b, 9, image, image), dtype=torch.uint8, generator=g),
                 action=torch.rand(b, action_dim, generator=g) * 2 - 1,
                 reward=torch.rand(b, 1, generator=g),
                 next_obs=torch.randint(0, 256, (b, 9, image, image), dtype=torch.uint8, generator=g),
                 not_done=torch.full((b, 1), not_done))


def snapshot(module):
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def same(module, snap):
    return all(torch.equal(v, snap[k]) for k, v in module.state_dict().items())


def all_changed(module, snap):
    """Every weight matrix/bias of the module moved."""
    return all(not torch.equal(v, snap[k]) for k, v in module.state_dict().items())


def cropped(agent, batch):
    torch.manual_seed(1)
    return sac.crop_pair(batch.obs, batch.next_obs, agent.cfg.crop_size)


# --- who trains the encoder ----------------------------------------------------------------

@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_critic_gradients_reach_the_encoder(precision):
    agent = small_agent(precision=precision)
    assert agent.bf16 == (precision == "bf16")
    batch = make_batch()
    obs, next_obs = cropped(agent, batch)
    enc, enc_t, actor = snapshot(agent.encoder), snapshot(agent.encoder_target), snapshot(agent.actor)
    crit = snapshot(agent.critic)
    _, h, info = agent.update_critic(obs, batch.action, batch.reward, next_obs, batch.not_done)
    assert not h.requires_grad and h.shape == (B, 32)
    assert math.isfinite(info["critic_loss"]) and info["critic_loss"] > 0
    for name, p in agent.encoder.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    assert all_changed(agent.encoder, enc)      # every conv, fc and LayerNorm tensor moved
    assert all_changed(agent.critic, crit)
    assert same(agent.encoder_target, enc_t)    # the momentum encoder only moves by EMA
    assert same(agent.actor, actor)
    assert all(p.grad is None for p in agent.encoder_target.parameters())


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_actor_update_leaves_the_encoder_unchanged(precision):
    agent = small_agent(precision=precision)
    batch = make_batch()
    obs, next_obs = cropped(agent, batch)
    trunk, h, _ = agent.update_critic(obs, batch.action, batch.reward, next_obs, batch.not_done)
    agent.encoder.zero_grad(set_to_none=True)
    enc, actor, crit = snapshot(agent.encoder), snapshot(agent.actor), snapshot(agent.critic)
    alpha = agent.alpha.item()
    proj = snapshot(agent.actor_projection)
    info = agent.update_actor_and_alpha(trunk, h)
    assert same(agent.encoder, enc)
    assert all(p.grad is None for p in agent.encoder.parameters())  # no gradient got there
    assert all_changed(agent.actor, actor)
    assert all_changed(agent.actor_projection, proj)  # the actor shapes its own features
    assert same(agent.critic, crit)  # the actor's loss steps only the actor
    assert agent.alpha.item() != alpha
    assert {"actor_loss", "alpha_loss", "entropy"} <= set(info)


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_full_update_trains_the_encoder_only_through_the_critic(monkeypatch, precision):
    agent = small_agent(precision=precision)
    batch = make_batch()
    monkeypatch.setattr(agent.critic_opt, "step", lambda *a, **k: None)  # freeze critic+encoder
    enc, actor = snapshot(agent.encoder), snapshot(agent.actor)
    metrics = agent.update(batch, step=2)  # an actor step (2 % actor_update_every == 0)
    assert "actor_loss" in metrics
    assert same(agent.encoder, enc)
    assert all_changed(agent.actor, actor)


def test_optimizers_own_the_right_parameters():
    agent = small_agent()
    ids = lambda opt: {id(p) for g in opt.param_groups for p in g["params"]}  # noqa: E731
    enc = {id(p) for p in agent.encoder.parameters()}
    assert enc <= ids(agent.critic_opt)
    assert {id(p) for p in agent.critic.parameters()} <= ids(agent.critic_opt)
    assert not enc & ids(agent.actor_opt)
    assert ids(agent.actor_opt) == {id(p) for p in [*agent.actor.parameters(),
                                                    *agent.actor_projection.parameters()]}
    assert not {id(p) for p in agent.actor_projection.parameters()} & ids(agent.critic_opt)
    assert ids(agent.alpha_opt) == {id(agent.log_alpha)}
    g = agent.alpha_opt.param_groups[0]
    assert g["lr"] == 1e-4 and g["betas"] == (0.5, 0.999)
    assert agent.critic_opt.param_groups[0]["lr"] == agent.actor_opt.param_groups[0]["lr"] == 1e-3
    assert not any(p.requires_grad for p in agent.encoder_target.parameters())
    assert not any(p.requires_grad for p in agent.critic_target.parameters())
    # The targets are copies, not the same tensors.
    assert not {p.data_ptr() for p in agent.encoder_target.parameters()} & \
        {p.data_ptr() for p in agent.encoder.parameters()}
    assert agent.alpha.item() == pytest.approx(0.1) and agent.target_entropy == -A


# --- EMA ---------------------------------------------------------------------------------

def test_soft_update_formula():
    torch.manual_seed(0)
    online, target = nn.Sequential(nn.Linear(5, 7), nn.Linear(7, 3)), nn.Sequential(nn.Linear(5, 7), nn.Linear(7, 3))
    before = [p.detach().clone() for p in target.parameters()]
    soft_update(online, target, 0.3)
    for p_t, p_o, old in zip(target.parameters(), online.parameters(), before):
        torch.testing.assert_close(p_t, 0.3 * p_o + 0.7 * old, rtol=1e-6, atol=1e-7)
        assert not torch.equal(p_t, old)
    soft_update(online, target, 1.0)
    assert all(torch.equal(a, b) for a, b in zip(target.parameters(), online.parameters()))
    frozen = [p.detach().clone() for p in target.parameters()]
    with torch.no_grad():
        for p in online.parameters():
            p.add_(1.0)
    soft_update(online, target, 0.0)
    assert all(torch.equal(a, b) for a, b in zip(target.parameters(), frozen))


def test_agent_targets_use_critic_tau_001_and_encoder_tau_005():
    agent = small_agent()
    with torch.no_grad():  # make online and target differ
        for p in [*agent.critic.parameters(), *agent.encoder.parameters()]:
            p.add_(torch.randn_like(p))
    old_c, old_e = snapshot(agent.critic_target), snapshot(agent.encoder_target)
    agent.update_targets()
    for k, v in agent.critic_target.state_dict().items():
        torch.testing.assert_close(v, 0.01 * agent.critic.state_dict()[k] + 0.99 * old_c[k])
    for k, v in agent.encoder_target.state_dict().items():
        torch.testing.assert_close(v, 0.05 * agent.encoder.state_dict()[k] + 0.95 * old_e[k])


def test_actor_and_targets_update_every_second_step():
    agent = small_agent()
    batch = make_batch()
    actor, crit_t, enc_t = snapshot(agent.actor), snapshot(agent.critic_target), snapshot(agent.encoder_target)
    metrics = agent.update(batch, step=1)
    assert "actor_loss" not in metrics
    assert same(agent.actor, actor) and same(agent.critic_target, crit_t) and same(agent.encoder_target, enc_t)
    metrics = agent.update(batch, step=2)
    assert "actor_loss" in metrics
    assert all_changed(agent.actor, actor)
    assert not same(agent.critic_target, crit_t) and not same(agent.encoder_target, enc_t)


# --- temperature -------------------------------------------------------------------------

def _fixed_log_prob_actor(agent, monkeypatch, log_prob):
    gaussian = agent.actor.gaussian

    def forward(h, deterministic=False):  # the mean action, with a log-probability we choose
        action = torch.tanh(gaussian(h)[0])
        return action, torch.full((h.shape[0], 1), float(log_prob))
    monkeypatch.setattr(agent.actor, "forward", forward)


@pytest.mark.parametrize("log_prob, direction", [(5.0, +1), (3.0, +1), (1.5, -1), (-4.0, -1), (2.0, 0)])
def test_temperature_moves_towards_the_target_entropy(monkeypatch, log_prob, direction):
    """target entropy = -|A| = -2. Entropy (-log pi) below it -> alpha up, above -> down."""
    agent = small_agent()
    _fixed_log_prob_actor(agent, monkeypatch, log_prob)
    trunk, h = torch.randn(B, agent.encoder.trunk_dim), torch.randn(B, 32)
    alphas = [agent.alpha.item()]
    for _ in range(3):
        info = agent.update_actor_and_alpha(trunk, h)
        alphas.append(agent.alpha.item())
    assert info["entropy"] == pytest.approx(-log_prob)
    steps = np.diff(alphas)
    if direction == 0:
        assert np.all(steps == 0)
    else:
        assert np.all(np.sign(steps) == direction), alphas


@pytest.mark.parametrize("raw_log_std, direction", [(-5.0, +1), (math.atanh(2 / 3), -1)])
def test_temperature_with_a_tiny_real_actor(raw_log_std, direction):
    """A real tanh-Gaussian actor whose std is pinned by its last bias: std ~ e^-10 has an
    entropy far below -|A| (alpha must rise); std = 1 is well above it (alpha must fall)."""
    agent = small_agent(action_dim=1)
    last = agent.actor.mlp[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.copy_(torch.tensor([0.0, raw_log_std]))
    agent.actor_opt = torch.optim.SGD(agent.actor.parameters(), lr=0.0)  # keep the policy fixed
    trunk, h = torch.randn(256, agent.encoder.trunk_dim), torch.randn(256, 32)
    alphas = [agent.alpha.item()]
    for _ in range(3):
        info = agent.update_actor_and_alpha(trunk, h)
        alphas.append(agent.alpha.item())
    assert (info["entropy"] < -1) == (direction > 0)
    assert np.all(np.sign(np.diff(alphas)) == direction), alphas


# --- critic ------------------------------------------------------------------------------

def test_critic_loss_falls_on_a_fixed_batch():
    agent = small_agent()
    batch = make_batch(b=16)
    obs, next_obs = cropped(agent, batch)
    losses = [agent.update_critic(obs, batch.action, batch.reward, next_obs, batch.not_done)[2]["critic_loss"]
              for _ in range(80)]
    assert all(math.isfinite(x) for x in losses)
    # The target moves a little (a' is sampled afresh each call): ~0.10-0.15 over seeds.
    assert np.mean(losses[-10:]) < 0.25 * np.mean(losses[:5]), losses


def test_critic_target_is_clipped_double_q_and_stops_at_termination(monkeypatch):
    agent = small_agent()
    noise = torch.randn(B, A)
    monkeypatch.setattr(sac.torch, "randn_like", lambda x: noise.clone())
    with torch.no_grad():  # make the two target Q-networks clearly different
        agent.critic_target.q2[-1].bias.add_(0.7)
    for nd in (1.0, 0.0):
        batch = make_batch(not_done=nd)
        obs, next_obs = cropped(agent, batch)
        with torch.no_grad():
            a2, logp2 = agent.actor(agent.actor_projection(agent.encoder.forward_trunk(next_obs)))
            tq1, tq2 = agent.critic_target(agent.encoder_target(next_obs), a2)
            assert not torch.allclose(tq1, tq2)
            y = batch.reward + nd * 0.99 * (torch.min(tq1, tq2) - agent.alpha * logp2)
            if nd == 0.0:
                assert torch.equal(y, batch.reward)
            q1, q2 = agent.critic(agent.encoder(obs), batch.action)
            expected = ((q1 - y) ** 2).mean() + ((q2 - y) ** 2).mean()
        *_, info = agent.update_critic(obs, batch.action, batch.reward, next_obs, batch.not_done)
        assert info["critic_loss"] == pytest.approx(expected.item(), rel=1e-5)
        assert info["q"] == pytest.approx(q1.mean().item(), rel=1e-5, abs=1e-7)


# --- actor -------------------------------------------------------------------------------

def test_actor_log_prob_matches_torch_distributions(monkeypatch):
    from torch.distributions import Normal, TransformedDistribution
    from torch.distributions.transforms import TanhTransform

    torch.manual_seed(0)
    actor = Actor(feature_dim=10, action_dim=3, hidden_dim=64)
    h = torch.cat([torch.randn(64, 10), 20 * torch.randn(8, 10)])  # include extreme log-stds
    noise = torch.randn(72, 3)
    monkeypatch.setattr(sac.torch, "randn_like", lambda x: noise.clone())
    action, log_prob = actor(h)
    assert action.shape == (72, 3) and log_prob.shape == (72, 1)
    with torch.no_grad():
        mu, raw = actor.mlp(h).chunk(2, dim=-1)
        log_std = -10 + 0.5 * (2 - -10) * (torch.tanh(raw) + 1)  # the squash, written out
        torch.testing.assert_close(actor.gaussian(h), (mu, log_std))
        assert log_std.min() >= -10 and log_std.max() <= 2
        u = mu + noise * log_std.exp()
        normal = Normal(mu, log_std.exp())
        torch.testing.assert_close(action, torch.tanh(u))
        ref = (normal.log_prob(u) - torch.log(1 - torch.tanh(u) ** 2 + 1e-6)).sum(-1, keepdim=True)
        torch.testing.assert_close(log_prob, ref, rtol=1e-4, atol=1e-4)
        # The exact change of variables, where tanh is not saturated (the 1e-6 guard aside).
        squashed = TransformedDistribution(normal, [TanhTransform(cache_size=1)])
        exact = squashed.log_prob(torch.tanh(u)).sum(-1, keepdim=True)
        ok = (torch.tanh(u).abs() < 0.99).all(-1)
        assert ok.sum() > 30
        torch.testing.assert_close(log_prob[ok], exact[ok], rtol=1e-3, atol=1e-3)
    # The log-probability carries the gradient of the reparameterised sample.
    log_prob.sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in actor.parameters())


def test_deterministic_action_is_tanh_of_the_mean():
    torch.manual_seed(0)
    actor = Actor(10, 3, 64)
    h = torch.randn(5, 10)
    action, log_prob = actor(h, deterministic=True)
    assert log_prob is None
    torch.testing.assert_close(action, torch.tanh(actor.gaussian(h)[0]))
    a1, _ = actor(h)
    a2, _ = actor(h)
    assert not torch.equal(a1, a2) and (a1.abs() <= 1).all()


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_act_centre_crops_and_returns_a_numpy_action(precision):
    agent = small_agent(precision=precision)
    obs = torch.randint(0, 256, (9, IMAGE, IMAGE), dtype=torch.uint8)
    a = agent.act(obs.numpy(), deterministic=True)
    assert isinstance(a, np.ndarray) and a.shape == (A,) and np.all(np.abs(a) <= 1)
    with torch.no_grad():
        x = center_crop(obs, CROP)[None]
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16"):
            h = agent.actor_projection(agent.encoder.forward_trunk(x)).float()
        expected, _ = agent.actor(h, deterministic=True)
    np.testing.assert_allclose(a, expected[0].numpy(), rtol=1e-6)
    np.testing.assert_array_equal(a, agent.act(obs, deterministic=True))
    assert not np.array_equal(agent.act(obs), agent.act(obs))  # stochastic without deterministic


def test_full_size_rad_update_metrics():
    """The paper-sized encoder (100 -> 84 crop, 9 channels) through one full update."""
    from minivitrl.sac import make_agent

    cfg = make_config("smoke", hidden_dim=64, batch_size=4)
    agent = make_agent("rad", (9, 100, 100), 1, cfg)
    assert agent.encoder.feature_dim == 128
    assert agent.encoder(torch.zeros(2, 9, 84, 84, dtype=torch.uint8)).shape == (2, 128)
    metrics = agent.update(make_batch(b=4, action_dim=1, image=100), step=2)
    assert {"critic_loss", "q", "actor_loss", "alpha_loss", "entropy", "temperature"} <= set(metrics)
    assert all(math.isfinite(v) for v in metrics.values())
