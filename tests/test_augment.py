"""Random and centre crops (minivitrl.augment)."""
import pytest
import torch

from minivitrl.augment import center_crop, random_crop


def coordinate_images(b, size=100, dtype=torch.float32):
    """(b, 3, size, size): channel 0 = row, channel 1 = column, channel 2 = sample index."""
    rows = torch.arange(size).view(size, 1).expand(size, size)
    cols = torch.arange(size).view(1, size).expand(size, size)
    img = torch.stack([rows, cols, torch.zeros(size, size, dtype=torch.long)])
    img = img.unsqueeze(0).repeat(b, 1, 1, 1)
    img[:, 2] = torch.arange(b).view(b, 1, 1)
    return img.to(dtype)


def recover_offsets(out):
    return out[:, 0, 0, 0].long(), out[:, 1, 0, 0].long()


def test_random_crop_is_the_slice_at_its_offset():
    obs = coordinate_images(300)
    out = random_crop(obs, 84, generator=torch.Generator().manual_seed(0))
    assert out.shape == (300, 3, 84, 84) and out.dtype == obs.dtype
    dy, dx = recover_offsets(out)
    for b in range(300):
        assert torch.equal(out[b], obs[b, :, dy[b]: dy[b] + 84, dx[b]: dx[b] + 84])
    assert torch.equal(out[:, 2, 0, 0].long(), torch.arange(300))  # samples stay in order


def test_random_crop_offsets_cover_0_to_16_independently():
    n = 6000
    out = random_crop(coordinate_images(n), 84, generator=torch.Generator().manual_seed(1))
    dy, dx = recover_offsets(out)
    assert set(dy.tolist()) == set(range(17)) and set(dx.tolist()) == set(range(17))
    # Roughly uniform: each of 17 offsets is expected n/17 ~ 353 times.
    for d in (dy, dx):
        counts = torch.bincount(d, minlength=17)
        assert counts.min() > 250 and counts.max() < 460
    # Independent per sample and between axes: almost every (dy, dx) pair appears and the
    # two axes are uncorrelated; consecutive samples are uncorrelated too.
    assert len(set(zip(dy.tolist(), dx.tolist()))) > 280  # of 289
    corr = torch.corrcoef(torch.stack([dy[1:], dx[1:], dy[:-1]]).float())
    assert corr[0, 1].abs() < 0.06 and corr[0, 2].abs() < 0.06


def test_random_crop_uint8_frame_stacks_share_one_offset_across_channels():
    base = coordinate_images(64, dtype=torch.uint8)[:, :2]
    obs = torch.cat([base, base + 100, base], dim=1)  # 6 channels, all coordinate-coded
    out = random_crop(obs, 84, generator=torch.Generator().manual_seed(2))
    assert out.dtype == torch.uint8
    dy, dx = recover_offsets(out)
    for c in range(0, 6, 2):
        shift = 100 if c == 2 else 0
        assert torch.equal(out[:, c, 0, 0].long() - shift, dy)
        assert torch.equal(out[:, c + 1, 0, 0].long() - shift, dx)
    assert len(set(dy.tolist())) > 5  # different samples, different offsets


def test_random_crop_generator_reproducible_and_global_rng_used_without_one():
    obs = coordinate_images(50)
    a = random_crop(obs, 84, generator=torch.Generator().manual_seed(5))
    b = random_crop(obs, 84, generator=torch.Generator().manual_seed(5))
    c = random_crop(obs, 84, generator=torch.Generator().manual_seed(6))
    assert torch.equal(a, b) and not torch.equal(a, c)
    torch.manual_seed(3)
    d = random_crop(obs, 84)
    torch.manual_seed(3)
    assert torch.equal(d, random_crop(obs, 84))


def test_random_crop_other_sizes_and_errors():
    obs = coordinate_images(200, size=20)
    out = random_crop(obs, 16, generator=torch.Generator().manual_seed(0))
    dy, dx = recover_offsets(out)
    assert set(dy.tolist()) == set(range(5)) and set(dx.tolist()) == set(range(5))
    same = random_crop(coordinate_images(4, size=84), 84)
    assert torch.equal(same, coordinate_images(4, size=84))  # nothing to crop
    with pytest.raises(ValueError, match="cannot crop"):
        random_crop(coordinate_images(2, size=80), 84)


def test_center_crop_offset_8():
    obs = coordinate_images(3)
    out = center_crop(obs, 84)
    assert out.shape == (3, 3, 84, 84)
    assert torch.equal(out, obs[:, :, 8:92, 8:92])
    assert (out[:, 0, 0, 0] == 8).all() and (out[:, 1, 0, 0] == 8).all()
    single = center_crop(obs[0], 84)  # (C, H, W) works too
    assert single.shape == (3, 84, 84) and torch.equal(single, out[0])
    assert int(center_crop(coordinate_images(1, size=90), 84)[0, 0, 0, 0]) == 3
