"""The auxiliary tasks (lesson 07): MAE, Data2Vec, momentum contrastive, inside SAC."""
import copy

import pytest
import torch
import torch.nn.functional as F

from minivitrl import load_run, make_agent, make_config, random_crop, random_masking, train
from minivitrl.auxiliary import MAE, Contrastive, Data2Vec, data2vec_target, info_nce, mae_loss
from minivitrl.learner.bench import filled_buffer
from minivitrl.vit import ViTEncoder

AUX_METHODS = ["vit-mae", "vit-data2vec", "vit-contrastive"]
# A narrow, shallow ViT for the agent-level tests: the same code paths at a fraction of the cost.
TINY = dict(vit_dim=32, vit_depth=2, vit_heads=2, vit_mlp_dim=32, mae_decoder_dim=16,
            mae_decoder_depth=1, mae_decoder_heads=2, feature_dim=32)


@pytest.fixture
def batch():
    torch.manual_seed(0)
    raw = torch.randint(0, 256, (8, 9, 100, 100), dtype=torch.uint8)
    return random_crop(raw, 84), raw


@pytest.fixture
def encoders():
    """An online ViT and a momentum copy that *could* take gradients: the tests then show
    that the auxiliary code itself keeps them out, not the requires_grad flag."""
    torch.manual_seed(0)
    encoder = ViTEncoder()
    return encoder, copy.deepcopy(encoder)


def make_task(name: str):
    return {"vit-mae": lambda: MAE(49, 12, 9), "vit-data2vec": Data2Vec,
            "vit-contrastive": lambda: Contrastive(batch_size=8)}[name]()


def test_mae_loss_ignores_predictions_on_visible_patches(batch):
    obs, _ = batch
    mae = MAE(49, 12, 9)
    _, mask, _ = random_masking(8, 49, 0.75)
    pred = torch.randn(8, 49, 12 * 12 * 9)
    loss = mae.forward_loss(obs, pred, mask)
    visible_changed = pred.clone()
    visible_changed[~mask] += 5.0
    assert torch.equal(mae.forward_loss(obs, visible_changed, mask), loss)
    masked_changed = pred.clone()
    masked_changed[mask] += 1.0
    assert not torch.equal(mae.forward_loss(obs, masked_changed, mask), loss)
    # and it is the mean squared error over exactly those patches
    manual = (pred - mae.target(obs))[mask].pow(2).mean()
    torch.testing.assert_close(loss, manual)


def test_mae_target_is_normalised_per_patch(batch):
    obs, _ = batch
    target = MAE(49, 12, 9).target(obs)
    assert target.shape == (8, 49, 12 * 12 * 9)
    torch.testing.assert_close(target.mean(-1), torch.zeros(8, 49), atol=1e-5, rtol=0)
    torch.testing.assert_close(target.var(-1, correction=0), torch.ones(8, 49), atol=1e-3, rtol=0)


def test_mae_decoder_reconstructs_every_patch_from_the_visible_ones(encoders, batch):
    encoder, _ = encoders
    obs, _ = batch
    mae = MAE(49, 12, 9)
    ids_keep, _, ids_restore = random_masking(8, 49, 0.75)
    latent, _ = encoder.forward_tokens(obs, ids_keep=ids_keep)
    assert latent.shape == (8, 12, 128)  # 75 % of 49 masked -> 12 visible tokens
    assert mae.forward_decoder(latent, ids_restore).shape == (8, 49, 12 * 12 * 9)


def test_data2vec_target_is_parameter_free_layernorm_of_top_blocks():
    torch.manual_seed(0)
    layers = [3.0 * torch.randn(2, 49, 128) + i for i in range(4)]

    def layer_norm(a):  # no weight, no bias
        return (a - a.mean(-1, keepdim=True)) / (a.var(-1, keepdim=True, correction=0) + 1e-5).sqrt()

    mean_target = Data2Vec(top_k=2).combine_layers(layers)
    torch.testing.assert_close(mean_target, (layer_norm(layers[2]) + layer_norm(layers[3])) / 2)
    # the paper's literal t = sum_{i=0..K} LayerNorm(a^i): K + 1 = 3 top blocks, summed
    sum_target = Data2Vec(top_k=2, target="sum").combine_layers(layers)
    torch.testing.assert_close(sum_target, sum(layer_norm(a) for a in layers[1:]))
    with pytest.raises(ValueError, match="mean, sum"):
        Data2Vec(target="median")


def test_data2vec_teacher_sees_the_full_input_without_gradient(encoders, batch):
    encoder, teacher = encoders
    obs, raw = batch
    d2v = Data2Vec()
    target = d2v.forward_target(obs, teacher)
    assert not target.requires_grad
    _, layers = teacher.forward_tokens(obs)
    torch.testing.assert_close(target, d2v.combine_layers(layers))  # unmasked input
    loss, _ = d2v.loss(obs, raw, encoder, teacher)
    loss.backward()
    assert all(p.grad is None for p in teacher.parameters())
    assert encoder.mask_token.grad.abs().sum() > 0  # the student's mask vector learns


def test_contrastive_logits_are_b_by_b_with_positives_on_the_diagonal():
    torch.manual_seed(0)
    task = Contrastive(latent_dim=16)
    with torch.no_grad():
        task.W.copy_(torch.eye(16))
    q = F.normalize(torch.randn(6, 16), dim=1)
    logits, loss = info_nce(q, q, task.W)  # identical views, W = I: q_i . q_j is largest at j = i
    assert logits.shape == (6, 6)
    # -log softmax at the diagonal, by hand
    manual = -(logits.diag() - logits.exp().sum(1).log()).mean()
    torch.testing.assert_close(loss, manual)
    assert (logits.argmax(1) == torch.arange(6)).all()
    assert torch.equal(logits.max(1).values, torch.zeros(6))  # each row's max subtracted


def test_contrastive_uses_its_batch_and_learns_identical_views():
    torch.manual_seed(0)
    encoder = ViTEncoder(dim=32, depth=2, heads=2, mlp_dim=32, feature_dim=32)
    target = copy.deepcopy(encoder)
    obs = torch.randint(0, 256, (12, 9, 84, 84), dtype=torch.uint8)
    task = Contrastive(dim=32, latent_dim=32, batch_size=8)
    seen = {}
    project = task.project
    task.project = lambda enc, x: seen.setdefault(id(enc), project(enc, x))
    task.loss(obs, obs, encoder, target)
    # the first `batch_size` samples only, for the query and for the key
    assert seen[id(encoder)].shape == (8, 32) and seen[id(target)].shape == (8, 32)
    del task.project
    # raw_obs already 84x84: the "second crop" is the same image, so keys match queries.
    opt = torch.optim.Adam([*encoder.parameters(), *task.parameters()], lr=1e-3)
    first, _ = task.loss(obs, obs, encoder, target)
    for _ in range(15):
        loss, info = task.loss(obs, obs, encoder, target)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 0.5 * first.item() and info["contrastive_acc"] == 1.0
    assert all(p.grad is None for p in target.parameters())


@pytest.mark.parametrize("name", AUX_METHODS)
def test_aux_loss_trains_the_online_encoder_only(name, encoders, batch):
    encoder, target = encoders
    obs, raw = batch
    task = make_task(name)
    loss, info = task.loss(obs, raw, encoder, target)
    assert loss.ndim == 0 and torch.isfinite(loss)
    # numbers for the log: floats, or detached 0-dim tensors (no .item() sync per update)
    assert all(isinstance(v, float) or (torch.is_tensor(v) and v.ndim == 0 and not v.requires_grad)
               for v in info.values())
    loss.backward()
    for p in (encoder.patch_embed.weight, encoder.pos_embed, encoder.blocks[-1].mlp[2].weight):
        assert p.grad is not None and p.grad.abs().sum() > 0
    assert all(p.grad is not None for p in task.parameters())
    assert all(p.grad is None for p in target.parameters())


def _params(module):
    return [p.detach().clone() for p in module.parameters()]


@pytest.mark.parametrize("name", AUX_METHODS)
def test_sac_update_moves_the_encoder_and_the_target_only_by_ema(name):
    torch.manual_seed(0)
    cfg = make_config("smoke", method=name, hidden_dim=32, batch_size=8, contrastive_batch=8, **TINY)
    agent = make_agent(name, (9, 100, 100), 2, cfg)
    buf = filled_buffer((3, 100, 100), 2, 64)
    buf.frames.random_(0, 256)
    enc0, tgt0, aux0 = _params(agent.encoder), _params(agent.encoder_target), _params(agent.aux)

    metrics = agent.update(buf.sample(8), step=1)  # odd step: no target update
    assert torch.isfinite(torch.tensor(metrics["aux_loss"]))
    assert all(torch.equal(a, b) for a, b in zip(_params(agent.encoder_target), tgt0))
    assert any(not torch.equal(a, b) for a, b in zip(_params(agent.encoder), enc0))
    assert all(not torch.equal(a, b) for a, b in zip(_params(agent.aux), aux0))

    # The auxiliary step on its own moves the encoder and leaves the target alone.
    enc1, tgt1 = _params(agent.encoder), _params(agent.encoder_target)
    batch = buf.sample(8)
    agent.update_aux(random_crop(batch.obs, agent.cfg.crop_size), batch.obs)
    assert any(not torch.equal(a, b) for a, b in zip(_params(agent.encoder), enc1))
    assert all(torch.equal(a, b) for a, b in zip(_params(agent.encoder_target), tgt1))

    # On an even step the target moves by exactly one EMA step towards the online encoder.
    online_at_ema = {}
    update_targets = agent.update_targets

    def spy():
        online_at_ema["params"] = _params(agent.encoder)
        update_targets()

    agent.update_targets = spy
    agent.update(buf.sample(8), step=2)
    for old, online, new in zip(tgt1, online_at_ema["params"], agent.encoder_target.parameters()):
        torch.testing.assert_close(new, old + cfg.encoder_tau * (online - old))


@pytest.mark.parametrize("method", ["vit", *AUX_METHODS])
def test_smoke_training_run(method, tmp_path):
    """One cartpole episode end to end: action repeat 25 makes it 40 agent steps, 10 updates;
    a small replay keeps the two checkpoints small."""
    cfg = make_config("smoke", method=method, action_repeat=25, steps=40, init_steps=30,
                      eval_every=40, eval_episodes=1, batch_size=16, replay_capacity=200,
                      hidden_dim=64, contrastive_batch=16, out=str(tmp_path / method), **TINY)
    run = load_run(train(cfg, progress=False))
    assert len(run.train) == 1 and [r["step"] for r in run.eval] == [0, 40]
    row = run.train[0]
    assert row["critic_loss"] is not None
    assert (row["aux_loss"] is None) == (method == "vit")


def test_data2vec_target_is_the_mean_of_top_k_layer_norms_without_gradient():
    torch.manual_seed(0)
    layers = [torch.randn(2, 5, 8, requires_grad=True) * (i + 1) + i for i in range(4)]
    ln = [F.layer_norm(a, (8,)) for a in layers]
    mean = data2vec_target(layers, 2, "mean")
    torch.testing.assert_close(mean, (ln[2] + ln[3]) / 2)
    total = data2vec_target(layers, 2, "sum")  # the paper's K + 1 = 3 layers, summed
    torch.testing.assert_close(total, ln[1] + ln[2] + ln[3])
    assert not mean.requires_grad and not total.requires_grad
    with pytest.raises(ValueError, match="needs 5 blocks"):
        data2vec_target(layers, 4, "sum")
    with pytest.raises(ValueError, match="valid: mean, sum"):
        data2vec_target(layers, 2, "median")


def test_mae_loss_function_is_what_the_module_uses():
    torch.manual_seed(0)
    obs = torch.randint(0, 256, (3, 9, 84, 84), dtype=torch.uint8)
    pred, mask = torch.randn(3, 49, 1296), random_masking(3, 49, 0.75)[1]
    torch.testing.assert_close(mae_loss(obs, pred, mask, 12), MAE(49, 12, 9).forward_loss(obs, pred, mask))
