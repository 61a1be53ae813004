"""bf16 autocast must not change what is learned: same batch, same weights -> close loss and
gradients (issue 4). Uses precision='bf16' explicitly, so it runs on any CPU (emulated where
bf16 is not native: slower, same numerics)."""
import pytest
import torch
import torch.nn.functional as F

import minivitrl as mv
from minivitrl.utils import resolve_precision


def _agents(method="rad"):
    torch.manual_seed(0)
    agents = {p: mv.make_agent(method, (9, 100, 100), 2, mv.make_config(
        "smoke", method=method, precision=p, hidden_dim=64, batch_size=16)) for p in ("fp32", "bf16")}
    agents["bf16"].load_state_dict(agents["fp32"].state_dict())
    return agents


def _batch(b=16):
    g = torch.Generator().manual_seed(1)
    obs = torch.randint(0, 256, (b, 9, 84, 84), generator=g, dtype=torch.uint8)
    next_obs = torch.randint(0, 256, (b, 9, 84, 84), generator=g, dtype=torch.uint8)
    action = torch.rand(b, 2, generator=g) * 2 - 1
    reward = torch.rand(b, 1, generator=g)
    return obs, action, reward, next_obs, torch.ones(b, 1)


@pytest.mark.parametrize("method", ["rad", "vit"])
def test_bf16_critic_loss_and_encoder_gradients_match_fp32(method):
    agents, batch = _agents(method), _batch()
    assert agents["bf16"].bf16 and not agents["fp32"].bf16
    losses, grads = {}, {}
    for p, agent in agents.items():
        torch.manual_seed(2)  # same policy noise for the target action
        *_, metrics = agent.update_critic(*batch)
        losses[p] = metrics["critic_loss"]
        grads[p] = torch.cat([q.grad.flatten() for q in agent.encoder.parameters()
                              if q.grad is not None])  # the ViT's mask vector: aux tasks only
    assert abs(losses["bf16"] - losses["fp32"]) <= 0.05 * abs(losses["fp32"]) + 1e-4
    cos = F.cosine_similarity(grads["bf16"], grads["fp32"], dim=0).item()
    assert cos > 0.98, f"encoder gradients diverge under bf16 (cosine {cos:.4f})"
    ratio = (grads["bf16"].norm() / grads["fp32"].norm()).item()
    assert 0.9 < ratio < 1.1


@pytest.mark.parametrize("method", ["rad", "vit"])
def test_bf16_features_are_close_and_returned_as_fp32(method):
    agents, (obs, *_) = _agents(method), _batch()
    h32 = agents["fp32"].encode(agents["fp32"].encoder, obs)
    h16 = agents["bf16"].encode(agents["bf16"].encoder, obs)
    assert h16.dtype == torch.float32
    assert (h16 - h32).abs().max().item() < 0.05  # tanh features in [-1, 1]
    assert not torch.equal(h16, h32)  # bf16 really ran


def test_auto_precision_picks_bf16_only_where_it_pays():
    cpu = torch.device("cpu")
    assert resolve_precision("fp32", cpu, True) == "fp32"
    assert resolve_precision("bf16", cpu, False) == "bf16"
    assert resolve_precision("auto", cpu, False) == "fp32"  # e.g. sac-state's small MLPs
    native = mv.utils.bf16_supported(cpu)
    assert resolve_precision("auto", cpu, True) == ("bf16" if native else "fp32")


@pytest.mark.parametrize("method", ["vit-mae", "vit-data2vec", "vit-contrastive"])
def test_bf16_auxiliary_loss_and_gradients_match_fp32(method):
    agents, (obs, *_) = _agents(method), _batch()
    losses, grads = {}, {}
    for p, agent in agents.items():
        torch.manual_seed(3)  # same masks and second crops
        losses[p] = agent.update_aux(mv.random_crop(obs, agent.cfg.crop_size), obs)["aux_loss"]
        grads[p] = torch.cat([q.grad.flatten() for q in agent.encoder.parameters() if q.grad is not None])
    assert abs(losses["bf16"] - losses["fp32"]) <= 0.05 * abs(losses["fp32"]) + 1e-3, losses
    cos = F.cosine_similarity(grads["bf16"], grads["fp32"], dim=0).item()
    assert cos > 0.98, f"{method}: encoder gradients diverge under bf16 (cosine {cos:.4f})"
