"""The ViT encoder (lesson 06): patching, random masking, attention, token subsets."""
import pytest
import torch
import torch.nn.functional as F

from minivitrl import make_agent, patchify, random_masking, unpatchify
from minivitrl.config import Config
from minivitrl.vit import Attention, ViTEncoder

P, SIDE, C = 12, 7, 9  # the paper's 84x84x9 stack cut into 12x12 patches -> 7x7 = 49 tokens


@pytest.fixture
def obs():
    torch.manual_seed(0)
    return torch.randint(0, 256, (3, C, 84, 84), dtype=torch.uint8)


@pytest.fixture
def vit():
    torch.manual_seed(0)
    return ViTEncoder().eval()


def test_unpatchify_inverts_patchify_exactly():
    x = torch.randn(2, C, 84, 84)
    patches = patchify(x, P)
    assert patches.shape == (2, SIDE * SIDE, P * P * C)
    assert torch.equal(unpatchify(patches, P), x)
    u8 = torch.randint(0, 256, (2, 3, 36, 36), dtype=torch.uint8)
    assert torch.equal(unpatchify(patchify(u8, P), P), u8)


def test_patch_k_is_the_kth_window_row_major_with_pixels_row_col_channel():
    x = torch.randn(2, C, 84, 84)
    patches = patchify(x, P)
    for k in (0, 1, 6, 7, 30, 48):
        r, c = divmod(k, SIDE)  # row-major: k = 7 * grid row + grid column
        window = x[:, :, r * P:(r + 1) * P, c * P:(c + 1) * P]
        assert torch.equal(patches[:, k], window.permute(0, 2, 3, 1).reshape(2, -1))
    # Inside a patch: index (p_row * P + p_col) * C + channel.
    k, i, j, ch = 9, 5, 3, 7
    r, c = divmod(k, SIDE)
    assert patches[1, k, (i * P + j) * C + ch] == x[1, ch, r * P + i, c * P + j]


def test_patchify_rejects_sizes_that_do_not_split():
    with pytest.raises(ValueError, match="12x12"):
        patchify(torch.zeros(1, 3, 84, 80), P)


@pytest.mark.parametrize("ratio, kept", [(0.0, 49), (0.4, 29), (0.5, 24), (0.6, 19), (0.75, 12), (0.9, 4)])
def test_random_masking_keeps_mae_count_per_sample(ratio, kept):
    """MAE keeps int(N * (1 - ratio)): rounding the kept count down (24 of 49 at 50 %, 19 at 60 %)."""
    torch.manual_seed(0)
    n = SIDE * SIDE
    ids_keep, mask, ids_restore = random_masking(64, n, ratio)
    masked = n - kept
    assert mask.dtype == torch.bool and mask.shape == (64, n)
    assert (mask.sum(1) == masked).all()
    assert ids_keep.shape == (64, n - masked)
    assert not mask.gather(1, ids_keep).any()  # the kept ids are exactly the unmasked ones
    assert (ids_restore.sort(1).values == torch.arange(n)).all()  # a permutation per sample


def test_random_masking_count_is_not_lost_to_float_error():
    """10 * (1 - 0.9) is 0.9999999999999998 in floats: a plain int() would keep 0, not 1."""
    ids_keep, mask, _ = random_masking(4, 10, 0.9)
    assert ids_keep.shape == (4, 1) and (mask.sum(1) == 9).all()


def test_masks_differ_across_samples():
    torch.manual_seed(0)
    _, mask, _ = random_masking(16, 49, 0.4)
    assert len({tuple(m.tolist()) for m in mask}) == 16


def test_ids_restore_puts_visible_and_masked_tokens_back_in_place():
    torch.manual_seed(0)
    x = torch.randn(8, 49, 4)
    ids_keep, mask, ids_restore = random_masking(8, 49, 0.75)
    visible = x.gather(1, ids_keep[..., None].expand(-1, -1, 4))
    filler = torch.full((8, 49 - visible.shape[1], 4), -7.0)  # what MAE's mask tokens would be
    restored = torch.cat([visible, filler], 1).gather(1, ids_restore[..., None].expand(-1, -1, 4))
    assert torch.equal(restored[~mask], x[~mask])
    assert (restored[mask] == -7.0).all()


def test_fused_attention_equals_textbook_multi_head_attention():
    torch.manual_seed(0)
    attn, x = Attention(32, 4), torch.randn(2, 5, 32)
    q, k, v = attn.qkv(x).chunk(3, dim=-1)
    heads = []
    for h in range(4):  # softmax(q k^T / sqrt(d)) v, one head at a time
        s = slice(8 * h, 8 * (h + 1))
        weights = F.softmax(q[..., s] @ k[..., s].transpose(1, 2) / 8 ** 0.5, dim=-1)
        heads.append(weights @ v[..., s])
    torch.testing.assert_close(attn(x), attn.proj(torch.cat(heads, -1)))


def test_vit_has_the_paper_shape_and_the_cnn_interface(vit, obs):
    assert vit.num_patches == 49 and len(vit.blocks) == 4 and vit.feature_dim == 128
    assert vit.blocks[0].attn.heads == 8 and vit.blocks[0].mlp[0].out_features == 128
    assert sum(p.numel() for p in vit.parameters()) == 1_374_208  # CNNEncoder: 5 048 352
    h = vit(obs)
    assert h.shape == (3, 128) and h.dtype == torch.float32
    # The feature is a LayerNorm output (no tanh, as RAD): zero mean, unit variance per sample.
    torch.testing.assert_close(h.mean(1), torch.zeros(3), atol=1e-5, rtol=0)
    torch.testing.assert_close(h.var(1, correction=0), torch.ones(3), atol=1e-3, rtol=0)
    tokens, layers = vit.forward_tokens(obs)
    assert tokens.shape == (3, 49, 128) and len(layers) == 4
    assert all(a.shape == (3, 49, 128) for a in layers)


def test_all_visible_or_unmasked_input_gives_the_plain_forward(vit, obs):
    with torch.no_grad():
        full, _ = vit.forward_tokens(obs)
        in_order = torch.arange(49).expand(3, -1)
        assert torch.equal(vit.forward_tokens(obs, ids_keep=in_order)[0], full)
        no_mask = torch.zeros(3, 49, dtype=torch.bool)
        assert torch.equal(vit.forward_tokens(obs, mask=no_mask)[0], full)
        # Mask ratio 0 keeps every token in a random order: each carries its own positional
        # embedding, and attention is permutation-equivariant, so un-shuffling gives `full`.
        ids_keep, _, ids_restore = random_masking(3, 49, 0.0)
        shuffled, _ = vit.forward_tokens(obs, ids_keep=ids_keep)
        restored = shuffled.gather(1, ids_restore[..., None].expand(-1, -1, 128))
        torch.testing.assert_close(restored, full, rtol=1e-4, atol=1e-5)


def test_dropped_and_masked_patches_hide_their_pixels(vit, obs):
    """Changing the pixels of a dropped (MAE) or masked (Data2Vec) patch changes nothing."""
    torch.manual_seed(1)
    ids_keep, mask, _ = random_masking(3, 49, 0.5)
    changed = patchify(obs, P).clone()
    changed[mask] = 255 - changed[mask]
    changed = unpatchify(changed, P)
    with torch.no_grad():
        assert torch.equal(vit.forward_tokens(obs, ids_keep=ids_keep)[0],
                           vit.forward_tokens(changed, ids_keep=ids_keep)[0])
        assert torch.equal(vit.forward_tokens(obs, mask=mask)[0],
                           vit.forward_tokens(changed, mask=mask)[0])
        assert not torch.equal(vit(obs), vit(changed))


def test_vit_plugs_into_sac():
    agent = make_agent("vit", (9, 100, 100), 2, Config(method="vit", hidden_dim=32))
    assert isinstance(agent.encoder, ViTEncoder) and agent.aux is None
    action = agent.act(torch.randint(0, 256, (9, 100, 100), dtype=torch.uint8))
    assert action.shape == (2,) and abs(action).max() <= 1


def test_bad_method_lists_the_vit_methods():
    with pytest.raises(ValueError, match="vit-mae.*vit-data2vec.*vit-contrastive"):
        make_agent("vit-bert", (9, 100, 100), 2)


def test_attention_function_matches_a_loop_over_heads_and_is_a_reshape_of_the_width():
    from minivitrl.vit import attention

    torch.manual_seed(0)
    qkv = torch.randn(2, 7, 3 * 24)
    q, k, v = qkv.split(24, dim=-1)
    heads = []
    for h in range(3):
        s = slice(8 * h, 8 * (h + 1))
        w = F.softmax(q[..., s] @ k[..., s].transpose(1, 2) / 8 ** 0.5, dim=-1)
        heads.append(w @ v[..., s])
    torch.testing.assert_close(attention(qkv, 3), torch.cat(heads, -1))
    # one head = plain softmax attention over the full width
    w = F.softmax(q @ k.transpose(1, 2) / 24 ** 0.5, dim=-1)
    torch.testing.assert_close(attention(qkv, 1), w @ v)
