"""The exercises cannot drift from their solutions, and every check in minivitrl.checks
tells a wrong answer from the library's own.

(a) exercises/ is exactly what tools/make_exercises.py generates from solutions/ now;
(b) no exercise still holds a solution region (or an output);
(c) each check_* fails on typical wrong implementations and passes on the library's.
"""
import importlib.util
import math
import re
from collections import deque
from pathlib import Path
from types import SimpleNamespace
from unittest import mock

import nbformat
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from minivitrl import checks, patchify, random_crop, random_masking
from minivitrl.auxiliary import MAE, Contrastive, info_nce
from minivitrl.checks import CheckFailed
from minivitrl.encoders import CNNEncoder
from minivitrl.envs import DMCEnv
from minivitrl.replay import ReplayBuffer
from minivitrl.sac import Actor, SACAgent

ROOT = Path(__file__).resolve().parents[1]


def _tool():
    spec = importlib.util.spec_from_file_location("make_exercises", ROOT / "tools" / "make_exercises.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# ---------------------------------------------------------------- (a) and (b): no drift

def test_exercises_are_generated_from_solutions():
    expected = _tool().expected_exercises()
    assert expected, "solutions/ holds no NN_*.ipynb"
    actual = {p.name: p.read_text() for p in (ROOT / "exercises").glob("[0-9][0-9]_*.ipynb")}
    assert sorted(actual) == sorted(expected), "run: python tools/make_exercises.py"
    for name, text in expected.items():
        assert actual[name] == text, f"exercises/{name} is out of date: run python tools/make_exercises.py"


def test_every_lesson_has_its_solution_notebook():
    lessons = {p.name for p in (ROOT / "notebooks").glob("0[1-467]_*.ipynb")}
    solutions = {p.name for p in (ROOT / "solutions").glob("0[1-467]_*.ipynb")}
    assert lessons and lessons == solutions


def test_no_exercise_holds_a_solution():
    for path in sorted((ROOT / "exercises").glob("*.ipynb")):
        nb = nbformat.read(path, as_version=4)
        code = [c for c in nb.cells if c.cell_type == "code"]
        stubs = sum(c.source.count("raise NotImplementedError") for c in code)
        regions = sum(c.source.count("# BEGIN SOLUTION") for c in
                      nbformat.read(ROOT / "solutions" / path.name, as_version=4).cells)
        assert stubs == regions >= 1, f"{path.name}: {stubs} stubs for {regions} solution regions"
        for i, cell in enumerate(code):
            assert "BEGIN SOLUTION" not in cell.source and "END SOLUTION" not in cell.source, \
                f"{path.name}, code cell {i} still holds a solution region"
            assert cell.outputs == [] and cell.execution_count is None, \
                f"{path.name}, code cell {i} keeps outputs of a run"


def test_strip_solutions_keeps_indentation_and_rejects_broken_regions():
    tool = _tool()
    source = "def f(x):\n    y = 1\n    # BEGIN SOLUTION\n    return x + y\n    # END SOLUTION\n"
    stripped, n = tool.strip_solutions(source)
    assert n == 1
    assert stripped == ("def f(x):\n    y = 1\n    # YOUR CODE HERE\n"
                        '    raise NotImplementedError("write f")\n')
    for broken in ("# BEGIN SOLUTION\nx = 1\n", "x = 1\n# END SOLUTION\n",
                   "# BEGIN SOLUTION\n# BEGIN SOLUTION\n# END SOLUTION\n"):
        with pytest.raises(tool.SolutionRegionError):
            tool.strip_solutions(broken)


def test_solutions_call_every_check():
    """Each check function is used by a solution notebook, right after its exercise."""
    used = set()
    for path in (ROOT / "solutions").glob("*.ipynb"):
        for cell in nbformat.read(path, as_version=4).cells:
            used |= set(re.findall(r"^(check_\w+)\(", cell.source, flags=re.M))
    defined = {name for name in dir(checks) if name.startswith("check_")}
    assert used == defined


# ---------------------------------------------------------------- the library's own functions

def library_frame_stack(frames, k):
    """DMCEnv's own reset/observe code, fed the given frames instead of renders."""
    env = DMCEnv.__new__(DMCEnv)
    env.pixels, env.frame_stack, env._frames = True, k, deque(maxlen=k)
    queue = iter(frames)
    env.render = lambda: next(queue)
    env._env = SimpleNamespace(reset=lambda: None)
    observations = [env.reset()[0]]
    observations += [env._observe(None) for _ in frames[1:]]
    return observations


def library_repeat_step(raw_env, action, repeat):
    """DMCEnv.step on the given dm_control env (actions already in its [-1, 1] range)."""
    env = DMCEnv.__new__(DMCEnv)
    env._env, env.action_repeat = raw_env, repeat
    env._low, env._high = np.array([-1.0]), np.array([1.0])
    seen = []
    env._observe = seen.append
    _, reward, _, _, info = env.step(action)
    return reward, seen[0], info["frames"]


def library_done_flags(time_step):
    env = DMCEnv.__new__(DMCEnv)
    env._env, env.action_repeat = SimpleNamespace(step=lambda a: time_step), 1
    env._low, env._high = np.array([-1.0]), np.array([1.0])
    env._observe = lambda ts: None
    _, _, terminated, truncated, _ = env.step(np.zeros(1))
    return terminated, truncated


def library_stack_indices(slots, step_in_episode, frame_stack, capacity):
    ring = SimpleNamespace(step_in_episode=step_in_episode, frame_stack=frame_stack, capacity=capacity)
    return ReplayBuffer.stack_indices(ring, slots)


def library_valid_slots(step_in_episode, size, ptr, capacity, frame_stack):
    ring = SimpleNamespace(step_in_episode=step_in_episode, size=size, ptr=ptr, capacity=capacity,
                           frame_stack=frame_stack)
    return ReplayBuffer._valid_slots(ring)


def library_conv_sizes(image_size, layers=4):
    with torch.device("meta"):
        encoder = CNNEncoder(9, image_size, 8, layers=layers)
        x, sides = torch.zeros(1, 9, image_size, image_size), []
        for conv in encoder.convs:
            x = conv(x)
            sides.append(x.shape[-1])
    return sides


def library_tanh_gaussian(mu, log_std, noise):
    """The library's Actor, its trunk replaced by the given mean and log-std, its noise by `noise`."""
    lo, hi = -10.0, 2.0
    raw = torch.atanh((log_std - lo) / (0.5 * (hi - lo)) - 1)   # inverts the actor's log-std squash
    actor = SimpleNamespace(trunk=lambda h: torch.cat([mu, raw], dim=-1), log_std_min=lo, log_std_max=hi)
    with mock.patch.object(torch, "randn_like", lambda x: noise):
        return Actor.forward(actor, torch.zeros(mu.shape[0], 1))


def library_sac_target(reward, not_done, next_q1, next_q2, next_log_prob, alpha, discount):
    """The target SACAgent.update_critic computes, caught where it enters the loss."""
    targets = []
    q = torch.zeros_like(reward, requires_grad=True)
    agent = SimpleNamespace(
        actor=lambda h: (torch.zeros_like(reward), next_log_prob),
        critic_target=lambda h, a: (next_q1, next_q2), critic=lambda h, a: (q, q),
        encode=lambda encoder, obs: obs, trunk=lambda encoder, obs: obs,
        project=lambda projection, trunk: projection(trunk), policy=lambda t: (torch.zeros_like(reward), next_log_prob),
        encoder=SimpleNamespace(project=lambda t: t), encoder_target=None,
        alpha=torch.as_tensor(alpha), cfg=SimpleNamespace(discount=discount),
        critic_opt=SimpleNamespace(zero_grad=lambda **kw: None, step=lambda: None))

    def mse(input, target):
        targets.append(target)
        return ((input - target) ** 2).mean()

    with mock.patch("minivitrl.sac.F.mse_loss", mse):
        SACAgent.update_critic(agent, reward, None, reward, reward, not_done)
    return targets[0]


def library_mae_loss(obs, pred, mask, patch_size):
    return MAE(mask.shape[1], patch_size, obs.shape[1]).forward_loss(obs, pred, mask)


def library_info_nce(q, k, W):
    """The library's auxiliary.info_nce."""
    return info_nce(q, k, W)


LIBRARY = {
    "check_frame_stack": library_frame_stack,
    "check_repeat_step": library_repeat_step,
    "check_done_flags": library_done_flags,
    "check_stack_indices": library_stack_indices,
    "check_valid_slots": library_valid_slots,
    "check_random_crop": random_crop,
    "check_conv_sizes": library_conv_sizes,
    "check_tanh_gaussian": library_tanh_gaussian,
    "check_sac_target": library_sac_target,
    "check_patchify": patchify,
    "check_random_masking": random_masking,
    "check_mae_loss": library_mae_loss,
    "check_info_nce": library_info_nce,
}


@pytest.mark.parametrize("check", sorted(LIBRARY))
def test_check_passes_the_library(check, capsys):
    getattr(checks, check)(LIBRARY[check])
    assert "All checks passed" in capsys.readouterr().out


# ---------------------------------------------------------------- wrong implementations

def fs_newest_first(frames, k):
    return [np.concatenate([frames[max(i, 0)] for i in range(t, t - k, -1)]) for t in range(len(frames))]


def fs_zero_padding(frames, k):
    zero = np.zeros_like(frames[0])
    return [np.concatenate([frames[i] if i >= 0 else zero for i in range(t - k + 1, t + 1)])
            for t in range(len(frames))]


def rs_last_frame_reward(env, action, repeat):
    for frames in range(1, repeat + 1):
        ts = env.step(action)
        if ts.last():
            break
    return ts.reward, ts, frames


def rs_no_early_stop(env, action, repeat):
    reward = 0.0
    for _ in range(repeat):
        ts = env.step(action)
        reward += ts.reward or 0.0
    return reward, ts, repeat


def df_time_limit_terminates(ts):
    return ts.last(), False


def si_no_clamp(slots, step_in_episode, k, capacity):
    return (slots[:, None] - torch.arange(k, -1, -1)) % capacity


def si_no_wrap(slots, step_in_episode, k, capacity):
    return slots[:, None] - torch.minimum(torch.arange(k, -1, -1)[None], step_in_episode[slots][:, None])


def vs_keeps_oldest(step_in_episode, size, ptr, capacity, k):
    return torch.nonzero(step_in_episode[:size] > 0).squeeze(1)


def vs_keeps_reset_frames(step_in_episode, size, ptr, capacity, k):
    ok = torch.ones(size, dtype=torch.bool)
    if size == capacity:
        ok[(ptr + torch.arange(k)) % capacity] = False
    return torch.nonzero(ok).squeeze(1)


def _gather(obs, dy, dx, size):
    return obs.unfold(2, size, 1).unfold(3, size, 1)[torch.arange(obs.shape[0]), :, dy, dx]


def rc_same_offset_for_all(obs, size=84, generator=None):
    b, _, h, w = obs.shape
    dy = torch.randint(0, h - size + 1, (1,), generator=generator).expand(b)
    dx = torch.randint(0, w - size + 1, (1,), generator=generator).expand(b)
    return _gather(obs, dy, dx, size)


def rc_high_end_excluded(obs, size=84, generator=None):
    b, _, h, w = obs.shape
    dy = torch.randint(0, h - size, (b,), generator=generator)
    dx = torch.randint(0, w - size, (b,), generator=generator)
    return _gather(obs, dy, dx, size)


def rc_one_offset_both_axes(obs, size=84, generator=None):
    d = torch.randint(0, obs.shape[2] - size + 1, (obs.shape[0],), generator=generator)
    return _gather(obs, d, d, size)


def rc_python_loop(obs, size=84, generator=None):
    b, _, h, w = obs.shape
    dy = torch.randint(0, h - size + 1, (b,), generator=generator).tolist()
    dx = torch.randint(0, w - size + 1, (b,), generator=generator).tolist()
    return torch.stack([obs[i, :, dy[i]:dy[i] + size, dx[i]:dx[i] + size] for i in range(b)])


def rc_ignores_generator(obs, size=84, generator=None):
    b, _, h, w = obs.shape
    return _gather(obs, torch.randint(0, h - size + 1, (b,)), torch.randint(0, w - size + 1, (b,)), size)


def rc_float_output(obs, size=84, generator=None):
    return random_crop(obs, size, generator).float() / 255


def cs_halving(image_size, layers=4):
    sides = [image_size // 2 - 1]
    for _ in range(layers - 1):
        sides.append(sides[-1] - 2)
    return sides


def _log_normal(noise, log_std):
    return -0.5 * noise ** 2 - log_std - 0.5 * math.log(2 * math.pi)


def tg_no_tanh_correction(mu, log_std, noise):
    return torch.tanh(mu + noise * log_std.exp()), _log_normal(noise, log_std).sum(-1, keepdim=True)


def tg_not_summed(mu, log_std, noise):
    a = torch.tanh(mu + noise * log_std.exp())
    return a, _log_normal(noise, log_std) - torch.log(1 - a ** 2 + 1e-6)


def tg_correction_added(mu, log_std, noise):
    a = torch.tanh(mu + noise * log_std.exp())
    return a, (_log_normal(noise, log_std) + torch.log(1 - a ** 2 + 1e-6)).sum(-1, keepdim=True)


def tg_detached(mu, log_std, noise):
    return library_tanh_gaussian(mu.detach(), log_std.detach(), noise)


def st_max_of_critics(r, nd, q1, q2, lp, alpha, gamma):
    return r + gamma * nd * (torch.max(q1, q2) - alpha * lp)


def st_ignores_not_done(r, nd, q1, q2, lp, alpha, gamma):
    return r + gamma * (torch.min(q1, q2) - alpha * lp)


def st_entropy_sign(r, nd, q1, q2, lp, alpha, gamma):
    return r + gamma * nd * (torch.min(q1, q2) + alpha * lp)


def st_one_critic(r, nd, q1, q2, lp, alpha, gamma):
    return r + gamma * nd * (q1 - alpha * lp)


def _patch_axes(images, patch):
    b, c, h, w = images.shape
    return images.reshape(b, c, h // patch, patch, w // patch, patch)  # (B, C, gy, py, gx, px)


def pf_channel_first(images, patch):
    return _patch_axes(images, patch).permute(0, 2, 4, 1, 3, 5).flatten(3).flatten(1, 2)


def pf_column_major(images, patch):
    return _patch_axes(images, patch).permute(0, 4, 2, 3, 5, 1).flatten(3).flatten(1, 2)


def pf_plain_reshape(images, patch):
    b, c, h, w = images.shape
    return images.reshape(b, h * w // patch ** 2, -1)


def pf_float_output(images, patch):
    return patchify(images.float(), patch)


def _masking(noise, ratio, count=None):
    b, n = noise.shape
    keep = int(n * (1 - ratio) + 1e-9) if count is None else n - count(ratio * n)
    ids_shuffle = noise.argsort(dim=1)
    ids_restore = ids_shuffle.argsort(dim=1)
    return ids_shuffle[:, :keep], ids_restore >= keep, ids_restore


def rm_same_for_all(b, n, ratio):
    return _masking(torch.rand(1, n).expand(b, n), ratio)


def rm_coin_flips(b, n, ratio):
    ids_keep, _, ids_restore = random_masking(b, n, ratio)
    return ids_keep, torch.rand(b, n) < ratio, ids_restore


def rm_round_count(b, n, ratio):
    """Counts the masked tokens with round(): one token off MAE's count at 50 % and 60 %."""
    return _masking(torch.rand(b, n), ratio, count=round)


def rm_inverted(b, n, ratio):
    ids_keep, mask, ids_restore = random_masking(b, n, ratio)
    return ids_keep, ~mask, ids_restore


def rm_restore_is_shuffle(b, n, ratio):
    ids_keep, mask, ids_restore = random_masking(b, n, ratio)
    return ids_keep, mask, ids_restore.argsort(dim=1)


def rm_numpy_rng(b, n, ratio):
    return _masking(torch.as_tensor(np.random.default_rng().random((b, n))), ratio)


def rm_python_loop(b, n, ratio):
    return _masking(torch.stack([torch.rand(n) for _ in range(b)]), ratio)


def _mae_target(obs, patch_size, normalise=True):
    x = patchify(obs.float() / 255, patch_size)
    if not normalise:
        return x
    return (x - x.mean(-1, keepdim=True)) / (x.var(-1, keepdim=True, correction=0) + 1e-6).sqrt()


def ml_all_patches(obs, pred, mask, patch_size):
    return (pred - _mae_target(obs, patch_size)).pow(2).mean()


def ml_raw_pixels(obs, pred, mask, patch_size):
    return (pred - _mae_target(obs, patch_size, normalise=False)).pow(2).mean(-1)[mask].mean()


def ml_image_normalised(obs, pred, mask, patch_size):
    x = _mae_target(obs, patch_size, normalise=False)
    x = (x - x.mean((1, 2), keepdim=True)) / x.std((1, 2), keepdim=True)
    return (pred - x).pow(2).mean(-1)[mask].mean()


def ml_unbiased_variance(obs, pred, mask, patch_size):  # MAE's own code: accepted
    x = patchify(obs.float() / 255, patch_size)
    x = (x - x.mean(-1, keepdim=True)) / (x.var(-1, keepdim=True) + 1e-6).sqrt()
    return (pred - x).pow(2).mean(-1)[mask].mean()


def ml_detached(obs, pred, mask, patch_size):
    return library_mae_loss(obs, pred.detach(), mask, patch_size)


def nce_no_row_max(q, k, W):
    logits = q @ W @ k.T
    return logits, F.cross_entropy(logits, torch.arange(len(q)))


def nce_paper_sign(q, k, W):
    logits, loss = library_info_nce(q, k, W)
    return logits, -loss


def nce_transposed(q, k, W):
    return library_info_nce(k, q, W)


def nce_naive_overflow(q, k, W):
    logits, _ = library_info_nce(q, k, W)
    raw = q @ W @ k.T
    return logits, -torch.log(raw.diagonal().exp() / raw.exp().sum(1)).mean()


def nce_summed(q, k, W):
    logits, loss = library_info_nce(q, k, W)
    return logits, loss * len(q)


def not_implemented(*args):
    raise NotImplementedError("write this")


WRONG = [
    ("check_frame_stack", fs_newest_first, "newest first"),
    ("check_frame_stack", fs_zero_padding, "zero padding"),
    ("check_repeat_step", rs_last_frame_reward, "last frame's reward"),
    ("check_repeat_step", rs_no_early_stop, "stop the loop at time_step.last()"),
    ("check_done_flags", df_time_limit_terminates, "not a terminal state"),
    ("check_stack_indices", si_no_clamp, "clamp"),
    ("check_stack_indices", si_no_wrap, "% capacity"),
    ("check_valid_slots", vs_keeps_oldest, "oldest"),
    ("check_valid_slots", vs_keeps_reset_frames, "reset frame"),
    ("check_random_crop", rc_same_offset_for_all, "same offset"),
    ("check_random_crop", rc_high_end_excluded, "never drawn"),
    ("check_random_crop", rc_one_offset_both_axes, "separately"),
    ("check_random_crop", rc_python_loop, "list comprehension"),
    ("check_random_crop", rc_ignores_generator, "generator"),
    ("check_random_crop", rc_float_output, "torch.uint8"),
    ("check_conv_sizes", cs_halving, "floor"),
    ("check_tanh_gaussian", tg_no_tanh_correction, "tanh correction"),
    ("check_tanh_gaussian", tg_not_summed, "keepdim"),
    ("check_tanh_gaussian", tg_correction_added, "wrong sign"),
    ("check_tanh_gaussian", tg_detached, "not differentiable"),
    ("check_sac_target", st_max_of_critics, "max instead of min"),
    ("check_sac_target", st_ignores_not_done, "must not bootstrap"),
    ("check_sac_target", st_entropy_sign, "- alpha * log pi"),
    ("check_sac_target", st_one_critic, "expected y ="),
    ("check_patchify", pf_channel_first, "channel-first order inside a patch"),
    ("check_patchify", pf_column_major, "column-major"),
    ("check_patchify", pf_plain_reshape, "plain reshape"),
    ("check_patchify", pf_float_output, "keep dtype torch.uint8"),
    ("check_random_masking", rm_same_for_all, "the same mask in every sample"),
    ("check_random_masking", rm_coin_flips, "coin flip"),
    ("check_random_masking", rm_round_count, "count the kept tokens as MAE does"),
    ("check_random_masking", rm_inverted, "inverted"),
    ("check_random_masking", rm_restore_is_shuffle, "inverse permutation"),
    ("check_random_masking", rm_numpy_rng, "torch.manual_seed"),
    ("check_random_masking", rm_python_loop, "no per-sample loop"),
    ("check_mae_loss", ml_all_patches, "visible ones included"),
    ("check_mae_loss", ml_raw_pixels, "without the per-patch normalisation"),
    ("check_mae_loss", ml_image_normalised, "whole image"),
    ("check_mae_loss", ml_detached, "not differentiable"),
    ("check_info_nce", nce_no_row_max, "without subtracting each row's max"),
    ("check_info_nce", nce_paper_sign, "without its minus sign"),
    ("check_info_nce", nce_transposed, "k W q^T"),
    ("check_info_nce", nce_naive_overflow, "overflowed"),
    ("check_info_nce", nce_summed, "mean over the B rows"),
]


@pytest.mark.parametrize("check, wrong, feedback", WRONG, ids=[w.__name__ for _, w, _ in WRONG])
def test_check_rejects_a_wrong_implementation(check, wrong, feedback, capsys):
    with pytest.raises(CheckFailed):
        getattr(checks, check)(wrong)
    out = " ".join(capsys.readouterr().out.split())  # undo the line wrapping
    assert "All checks passed" not in out
    assert feedback in out, f"{check}({wrong.__name__}) printed:\n{out}"


def test_mae_check_accepts_the_unbiased_variance_of_maes_own_code(capsys):
    checks.check_mae_loss(ml_unbiased_variance)
    assert "All checks passed" in capsys.readouterr().out


def test_every_check_has_wrong_implementations():
    assert {c for c, _, _ in WRONG} == set(LIBRARY)


@pytest.mark.parametrize("check", sorted(LIBRARY))
def test_check_reports_an_unwritten_exercise(check, capsys):
    with pytest.raises(CheckFailed, match="NotImplementedError"):
        getattr(checks, check)(not_implemented)
    assert "still raises NotImplementedError" in capsys.readouterr().out
