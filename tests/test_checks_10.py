"""Lesson 10's checks, both ways: the pre-training mix and loading a pre-trained trunk."""
import torch

from _checks import both_directions
from minivitrl.experiment.frames import mix_indices
from minivitrl.experiment.pretrain import load_encoder_weights

# ---------------------------------------------------------------- the mix


def _train(episode, held_out):
    return torch.nonzero(episode < int(episode.max()) + 1 - held_out).squeeze(1)


def mi_rand_argsort(expert_episode, random_episode, ratio, size, held_out=1, generator=None):
    """Uniform k-subsets by sorting uniform noise; lists, not sorted tensors, are fine too."""
    n_e = round(ratio * size)
    out = []
    for episode, n in ((expert_episode, n_e), (random_episode, size - n_e)):
        train = _train(episode, held_out)
        if n > len(train):
            raise ValueError(f"{n} frames wanted, {len(train)} training frames")
        out.append(train[torch.rand(len(train), generator=generator).argsort()[:n]])
    return tuple(out)


def mi_multinomial(expert_episode, random_episode, ratio, size, held_out=1, generator=None):
    n_e = round(ratio * size)
    picks = []
    for episode, n in ((expert_episode, n_e), (random_episode, size - n_e)):
        train = _train(episode, held_out)
        assert n <= len(train), "too few training frames"
        idx = torch.multinomial(torch.ones(len(train)), n, replacement=False, generator=generator) if n else \
            torch.zeros(0, dtype=torch.long)
        picks.append(train[idx])
    return picks[0], picks[1]


def mi_half_up(expert_episode, random_episode, ratio, size, held_out=1, generator=None):
    """Rounds half up rather than to even, and selects with index_select: the same mixes here."""
    n_e = int(ratio * size + 0.5)
    out = []
    for episode, n in ((expert_episode, n_e), (random_episode, size - n_e)):
        keep = torch.where(episode <= episode.max() - held_out)[0]
        if len(keep) < n:
            raise IndexError("not enough training frames")
        out.append(keep.index_select(0, torch.randperm(len(keep), generator=generator)[:n]).tolist())
    return torch.tensor(out[0], dtype=torch.long), torch.tensor(out[1], dtype=torch.long)


def _wrong_mix(count=round, share=lambda r: r, held=lambda episode, h: _train(episode, h), draw="perm",
               gen=True, check=True):
    def fn(expert_episode, random_episode, ratio, size, held_out=1, generator=None):
        n_e = count(share(ratio) * size)
        out = []
        for episode, n in ((expert_episode, n_e), (random_episode, size - n_e)):
            train = held(episode, held_out)
            if check and n > len(train):
                raise ValueError("too few")
            g = generator if gen else None
            if draw == "perm":
                idx = torch.randperm(len(train), generator=g)[:n]
            elif draw == "first":
                idx = torch.arange(min(n, len(train)))
            else:
                idx = torch.randint(len(train), (n,), generator=g)
            out.append(train[idx])
        return tuple(out)
    return fn


mi_int_truncation = _wrong_mix(count=int)
mi_random_share = _wrong_mix(share=lambda r: 1 - r)
mi_no_held_out = _wrong_mix(held=lambda episode, h: torch.arange(len(episode)))
mi_first_held_out = _wrong_mix(held=lambda episode, h: torch.nonzero(episode >= h).squeeze(1))
mi_frame_level_split = _wrong_mix(held=lambda episode, h: torch.arange(len(episode) - h * 20))
mi_with_replacement = _wrong_mix(draw="randint")
mi_first_frames = _wrong_mix(draw="first")
mi_ignores_generator = _wrong_mix(gen=False)
mi_no_error_when_too_few = _wrong_mix(check=False)
for name, fn in list(globals().items()):
    if name.startswith("mi_") and fn.__name__ == "fn":
        fn.__name__ = name


# ---------------------------------------------------------------- loading weights

def lw_manual_copy(encoder, trunk):
    want = [k for k in encoder.state_dict() if not k.startswith(("fc.", "ln."))]
    missing, extra = set(want) - set(trunk), set(trunk) - set(want)
    if missing or extra:
        raise KeyError(f"missing {sorted(missing)}, unexpected {sorted(extra)}")
    state = encoder.state_dict()
    bad = [k for k in want if state[k].shape != trunk[k].shape]
    if bad:
        raise ValueError(f"shapes differ: {bad}")
    with torch.no_grad():
        for k, p in encoder.named_parameters():
            if k in trunk:
                p.copy_(trunk[k])   # a ViT's trunk is parameters only (no buffers)


def lw_merge_then_strict(encoder, trunk):
    head = {k: v for k, v in encoder.state_dict().items() if k.startswith(("fc.", "ln."))}
    if set(trunk) & set(head) or set(trunk) | set(head) != set(encoder.state_dict()):
        raise ValueError(f"keys {sorted(set(trunk) ^ (set(encoder.state_dict()) - set(head)))} do not fit")
    encoder.load_state_dict({**trunk, **head})
    return encoder


def lw_keys_then_torch(encoder, trunk):
    """Key sets compared first; load_state_dict itself names a shape that differs."""
    want = {k for k in encoder.state_dict() if not k.startswith(("fc.", "ln."))}
    if set(trunk) != want:
        raise KeyError(f"missing {sorted(want - set(trunk))}; unexpected {sorted(set(trunk) - want)}")
    encoder.load_state_dict(trunk, strict=False)
    return encoder


def lw_strict_false(encoder, trunk):
    encoder.load_state_dict(trunk, strict=False)


def lw_strict_true(encoder, trunk):
    encoder.load_state_dict(trunk)


def lw_only_missing_checked(encoder, trunk):
    result = encoder.load_state_dict(trunk, strict=False)
    missing = [k for k in result.missing_keys if not k.startswith(("fc.", "ln."))]
    if missing:
        raise KeyError(f"missing {missing}")


def lw_unnamed_error(encoder, trunk):
    want = {k for k in encoder.state_dict() if not k.startswith(("fc.", "ln."))}
    if set(trunk) != want:
        raise ValueError("the weights do not match the encoder")
    encoder.load_state_dict(trunk, strict=False)


def lw_alias_data(encoder, trunk):
    lw_unnamed_error(encoder, dict(trunk))   # checks keys (naming nothing is fine when they fit)
    for k, p in encoder.named_parameters():
        if k in trunk:
            p.data = trunk[k]


def lw_new_parameters(encoder, trunk):
    load_encoder_weights(encoder, {k: v.clone() for k, v in trunk.items()})
    for k in list(trunk):
        if "." not in k:   # pos_embed, mask_token
            setattr(encoder, k, torch.nn.Parameter(trunk[k].clone()))


def lw_loads_projection_too(encoder, trunk):
    load_encoder_weights(encoder, trunk)
    torch.nn.init.zeros_(encoder.fc.bias)
    torch.nn.init.ones_(encoder.fc.weight)


CORRECT = {"check_mix_indices": [mix_indices, mi_rand_argsort, mi_multinomial, mi_half_up],
           "check_load_encoder_weights": [load_encoder_weights, lw_manual_copy, lw_merge_then_strict,
                                          lw_keys_then_torch]}
WRONG = [
    ("check_mix_indices", mi_int_truncation, "int(ratio * size) truncates"),
    ("check_mix_indices", mi_random_share, "ratio is the expert share"),
    ("check_mix_indices", mi_no_held_out, "from held-out episode(s)"),
    ("check_mix_indices", mi_first_held_out, "you left out the first"),
    ("check_mix_indices", mi_frame_level_split, "from held-out episode(s)"),
    ("check_mix_indices", mi_with_replacement, "drawn more than once"),
    ("check_mix_indices", mi_first_frames, "the mix sees only the first episodes"),
    ("check_mix_indices", mi_ignores_generator, "pass `generator`"),
    ("check_mix_indices", mi_no_error_when_too_few, "instead of raising"),
    ("check_load_encoder_weights", lw_strict_false, "not ignored silently"),
    ("check_load_encoder_weights", lw_strict_true, "Missing key(s)"),
    ("check_load_encoder_weights", lw_only_missing_checked, "unexpected: fc.weight, fc.bias"),
    ("check_load_encoder_weights", lw_unnamed_error, "which does not name"),
    ("check_load_encoder_weights", lw_alias_data, "shares memory"),
    ("check_load_encoder_weights", lw_new_parameters, "Parameter objects were replaced"),
    ("check_load_encoder_weights", lw_loads_projection_too, "the projection fc/ln changed"),
]
test_check_accepts_a_correct_function, test_check_rejects_a_wrong_function_and_names_the_mistake = \
    both_directions(CORRECT, WRONG)
