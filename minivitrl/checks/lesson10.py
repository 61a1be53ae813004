"""Checks for exercises 10: a pre-training mix at a stated ratio with no held-out frames, and
pre-trained weights loaded into the encoder's trunk, never silently past a mismatched key set."""
from __future__ import annotations

import torch

from ..encoders import trunk_state_dict
from ..experiment.frames import mix_indices
from ..vit import ViTEncoder
from ._harness import chi2_z, check, fmt


def _episodes(lengths) -> torch.Tensor:
    return torch.cat([torch.full((n,), e) for e, n in enumerate(lengths)])


def _mix_cases():
    ten, eight = _episodes([20] * 10), _episodes([30] * 8)
    uneven = _episodes([126, 40, 126, 3, 126, 126])
    return [  # (case, expert episodes, random episodes, ratio, size, held_out)
        ("10 expert episodes of 20 frames, 8 random ones of 30, half of 100, 1 held out", ten, eight, 0.5, 100, 1),
        ("the same sets, ratio 0.29 of 100 (0.29 * 100 is 28.999999999999996 in floating point)", ten, eight, 0.29, 100, 1),
        ("the same sets, ratio 0.7 of 50, 2 episodes held out", ten, eight, 0.7, 50, 2),
        ("episodes of unequal length (126, 40, 126, 3, 126, 126 frames), ratio 0.25 of 200, 2 held out",
         uneven, uneven, 0.25, 200, 2),
        ("random frames only: ratio 0 of 60", ten, eight, 0.0, 60, 1),
        ("expert frames only: ratio 1 of every one of the 160 training frames, 2 held out", ten, eight, 1.0, 160, 2),
    ]


def _tensor_of_indices(chk, case, what, x) -> bool:
    if not isinstance(x, torch.Tensor) or x.dim() != 1 or x.is_floating_point():
        chk.fail(case, f"{what} should be a 1-D tensor of integer indices, got "
                 f"{type(x).__name__ if not isinstance(x, torch.Tensor) else f'{x.dtype} of shape {tuple(x.shape)}'}")
        return False
    return True


@check("a pre-training mix at a stated ratio, held-out episodes left out")
def check_mix_indices(chk) -> None:
    """fn(expert_episode, random_episode, ratio, size, held_out=1, generator=None) ->
    (expert frames, random frames): 1-D integer tensors indexing each set, round(ratio * size)
    expert frames and size - round(ratio * size) random ones, each frame at most once, drawn
    uniformly (with `generator`) from the set's training episodes: never from its last
    `held_out` episodes. A set with too few training frames raises an exception.

    Compared with `frames.mix_indices` on sets of equal and unequal episode lengths, ratios
    0, 0.25, 0.29, 0.5, 0.7, 1 and 1 or 2 held-out episodes; the draw is checked for
    uniformity over 300 generator seeds and for reproducibility under one seed."""
    for case, expert, random, ratio, size, held in _mix_cases():
        want = mix_indices(expert, random, ratio, size, held)
        ran, got = chk.call(case, expert.clone(), random.clone(), ratio, size, held, torch.Generator().manual_seed(1))
        if not ran:
            continue
        if not isinstance(got, (tuple, list)) or len(got) != 2:
            chk.fail(case, f"should return a pair (expert frames, random frames), got {type(got).__name__}")
            continue
        if not all(_tensor_of_indices(chk, case, what, x) for what, x in zip(("expert frames", "random frames"), got)):
            continue
        problem = _mix_problem(got, want, expert, random, ratio, size, held)
        if problem:
            chk.fail(case, problem)
        else:
            chk.ok()
    _check_draw(chk)
    _check_too_few(chk)


def _mix_problem(got, want, expert, random, ratio, size, held) -> str:
    (e, r), (we, _) = got, want
    n_e = len(we)
    if len(e) != n_e:
        hint = (f": int(ratio * size) truncates {ratio * size!r} to {int(ratio * size)}; round it"
                if len(e) == int(ratio * size) and int(ratio * size) != n_e else
                ": that is the share of random frames; ratio is the expert share" if len(e) == round((1 - ratio) * size)
                else "")
        return f"expected {n_e} expert frames (round({ratio} * {size})), got {len(e)}{hint}"
    if len(e) + len(r) != size:
        return f"expected {size} frames in all ({n_e} expert + {size - n_e} random), got {len(e)} + {len(r)}"
    for name, x, episode in (("expert", e, expert), ("random", r, random)):
        if len(x) and (x.min() < 0 or x.max() >= len(episode)):
            return f"{name} indices should lie in 0..{len(episode) - 1}, got {int(x.min())}..{int(x.max())}"
        if len(set(x.tolist())) != len(x):
            return (f"{len(x) - len(set(x.tolist()))} {name} frame(s) drawn more than once: draw without "
                    f"replacement (torch.randperm(n)[:k]), so the mix holds `size` distinct frames")
        last = int(episode.max()) + 1
        leaked = sorted(set(episode[x].tolist()) & set(range(last - held, last)))
        if leaked:
            first = bool(len(x)) and int(episode[x].min()) >= held
            hint = (f"; you left out the first {held} episode(s): the held-out ones are the *last* {held}" if first
                    else ": they are kept aside to measure the loss on frames pre-training never saw")
            return f"{name} frames from held-out episode(s) {leaked} (the last {held} of {last}){hint}"
        train = int((episode < last - held).sum())
        if 0 < len(x) < train and torch.equal(x.sort().values, torch.arange(len(x))):
            return (f"the {name} frames are the first {len(x)} training frames, so the mix sees only the "
                    f"first episodes: draw uniformly over all {train} training frames (torch.randperm)")
    return ""


def _check_draw(chk) -> None:
    case = "300 draws, generators seeded 0..299: 25 expert frames of the 160 training frames of 10 episodes of 20"
    expert, random = _episodes([20] * 10), _episodes([30] * 8)
    counts = torch.zeros(200)
    for seed in range(300):
        ran, got = chk.call(case, expert, random, 0.5, 50, 2, torch.Generator().manual_seed(seed))
        if not ran:
            return
        if not isinstance(got, (tuple, list)) or len(got) != 2 or not isinstance(got[0], torch.Tensor) \
                or len(got[0]) != 25 or len(set(got[0].tolist())) != 25:
            return  # the per-case checks above name this mistake
        counts[got[0].long()] += 1
    train = counts[:160]
    z = chi2_z(train, torch.full((160,), 300 * 25 / 160))
    if z > 5:
        chk.fail(case, f"the training frames are not drawn uniformly (counts from {int(train.min())} to "
                 f"{int(train.max())}, about {300 * 25 / 160:.0f} each expected; chi-square z = {z:.0f}): "
                 f"torch.randperm(n, generator=generator)[:k] draws every k-subset alike")
        return
    ran, a = chk.call(case, expert, random, 0.5, 50, 2, torch.Generator().manual_seed(7))
    ran2, b = chk.call(case, expert, random, 0.5, 50, 2, torch.Generator().manual_seed(7))
    if ran and ran2:
        if all(torch.equal(x.sort().values, y.sort().values) for x, y in zip(a, b)):
            chk.ok()
        else:
            chk.fail("two calls with generators seeded 7", "they drew different frames: pass `generator` "
                     "to the random draw (torch.randperm(n, generator=generator)), so a seed gives the same mix")


def _check_too_few(chk) -> None:
    expert, random = _episodes([20] * 10), _episodes([30] * 8)
    for case, ratio, size in (("ratio 1 of 181 frames, one more than the expert set's 180 training frames", 1.0, 181),
                              ("ratio 0 of 211 frames, one more than the random set's 210 training frames", 0.0, 211)):
        try:
            got = chk.fn(expert, random, ratio, size, 1, torch.Generator().manual_seed(1))
        except NotImplementedError:
            raise
        except Exception:  # noqa: BLE001 - any exception is the right answer here
            chk.ok()
            continue
        lengths = [len(x) for x in got] if isinstance(got, (tuple, list)) else "something"
        chk.fail(case, f"returned {fmt(lengths)} frames instead of raising: a set too small for the mix must "
                 f"raise (naming the counts), not give a smaller mix or one that leaks held-out frames")


# ----------------------------------------------------------------- loading pre-trained weights

def _encoders(seed: int):
    torch.manual_seed(seed)
    small = ViTEncoder(9, 36, 12, 32, 2, 2, 32, 16)
    torch.manual_seed(seed + 100)
    return small, trunk_state_dict(ViTEncoder(9, 36, 12, 32, 2, 2, 32, 16))


def _raises_naming(chk, case, fn, encoder, trunk, keys, what) -> None:
    before = {k: v.clone() for k, v in encoder.state_dict().items()}
    try:
        fn(encoder, trunk)
    except NotImplementedError:
        raise
    except Exception as exc:  # noqa: BLE001
        text = str(exc)
        unnamed = [k for k in keys if k not in text]
        if unnamed:
            chk.fail(case, f"it raised {type(exc).__name__}({text[:120]!r}), which does not name {', '.join(unnamed)}: "
                     f"say which keys are {what}, so the learner sees what does not fit")
        else:
            chk.ok()
        return
    changed = [k for k, v in encoder.state_dict().items() if not torch.equal(v, before[k])]
    chk.fail(case, f"it raised nothing{f' and loaded {len(changed)} tensor(s)' if changed else ''}: a key set "
             f"that does not match ({what}: {', '.join(keys)}) must be an error, not ignored silently "
             f"(load_state_dict(strict=False) does exactly that)")


@check("pre-trained weights loaded into the encoder's trunk")
def check_load_encoder_weights(chk) -> None:
    """fn(encoder, trunk) copies `trunk` (name -> tensor, the trunk's weights: everything but
    the projection `fc.*`, `ln.*`) into `encoder` in place, into the Parameters it already
    has (an optimiser may hold them), leaving `fc` and `ln` as they are; a key set other
    than the encoder's trunk keys (one missing, one extra such as `fc.weight`) or a shape
    that differs raises an exception naming the keys.

    Compared on a 2-block ViT: its exact trunk, a trunk with one block missing, with the
    projection's weights added, with another model's key added, and with a positional
    embedding of another number of tokens."""
    encoder, trunk = _encoders(1)
    case = "the exact trunk of another ViT of the same shape"
    params = {k: id(p) for k, p in encoder.named_parameters()}
    projection = {k: v.clone() for k, v in encoder.state_dict().items() if k.startswith(("fc.", "ln."))}
    source = {k: v.clone() for k, v in trunk.items()}
    ran, _ = chk.call(case, encoder, trunk)
    if ran:
        state = encoder.state_dict()
        wrong = [k for k in trunk if not torch.equal(state[k], source[k])]
        if wrong:
            chk.fail(case, f"{len(wrong)} trunk tensor(s) not loaded, e.g. {wrong[0]}")
        elif any(not torch.equal(state[k], v) for k, v in projection.items()):
            chk.fail(case, "the projection fc/ln changed: pre-training never trains it, the RL run starts it fresh")
        elif any(id(p) != params[k] for k, p in encoder.named_parameters()):
            chk.fail(case, "the encoder's Parameter objects were replaced: an optimiser built on the encoder "
                     "would still hold the old ones; copy the values into them (p.copy_ under no_grad, or "
                     "load_state_dict)")
        else:
            with torch.no_grad():
                for v in trunk.values():
                    v.add_(1.0)
            if any(torch.equal(encoder.state_dict()[k], trunk[k]) for k in trunk):
                chk.fail(case, "the encoder shares memory with the given tensors (changing them changed it): "
                         "copy the values (p.copy_(v) or load_state_dict), do not assign p.data = v")
            else:
                chk.ok()
    encoder, trunk = _encoders(2)
    gone = {k: v for k, v in trunk.items() if not k.startswith("blocks.1.")}
    _raises_naming(chk, "the trunk without its second block (blocks.1.*): it would stay random under "
                        "pre-trained ones", chk.fn, encoder, gone,
                   ["blocks.1.attn.qkv.weight", "blocks.1.mlp.0.weight"], "missing")
    encoder, trunk = _encoders(3)
    full = {**trunk, "fc.weight": torch.zeros(16, 9 * 32), "fc.bias": torch.zeros(16)}
    _raises_naming(chk, "the trunk plus the projection's fc.weight and fc.bias", chk.fn, encoder, full,
                   ["fc.weight", "fc.bias"], "unexpected")
    encoder, trunk = _encoders(4)
    _raises_naming(chk, "the trunk plus an MAE decoder's decoder_embed.weight", chk.fn, encoder,
                   {**trunk, "decoder_embed.weight": torch.zeros(16, 32)}, ["decoder_embed.weight"], "unexpected")
    encoder, trunk = _encoders(5)
    _raises_naming(chk, "the trunk with a positional embedding for 16 tokens instead of 9", chk.fn, encoder,
                   {**trunk, "pos_embed": torch.zeros(1, 16, 32)}, ["pos_embed"], "of another shape")
