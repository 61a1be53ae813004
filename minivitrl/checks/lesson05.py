"""Checks for exercises 05: who owns which parameters, and RAD's two independent crops."""
from __future__ import annotations

import torch

from ..sac import optimizer_params
from ._data import built, coordinate_batch
from ._harness import check, generator, independence_z
from .lesson03 import crop_offsets, offsets_problem


def _module_of(name: str) -> str:
    """'encoder.convs.0.weight' -> 'encoder.convs', 'encoder.pos_embed' -> itself,
    'critic.q1.2.bias' -> 'critic'."""
    parts = name.split(".")
    return ".".join(parts[:2]) if parts[0] == "encoder" else parts[0]


_WHY = {  # (group, module, 'missing' | 'extra') -> what it means
    ("critic", "encoder", "missing"): "the critic's loss is what trains the encoder, trunk and projection: "
                                      "without it in the critic's optimiser the encoder never learns",
    ("actor", "encoder", "extra"): "the actor reads the trunk detached, as in SAC-AE and RAD: only the "
                                   "critic's loss and an auxiliary loss train the encoder",
    ("actor", "encoder.fc/ln", "extra"): "encoder.fc and encoder.ln are the critic's projection; the actor "
                                         "has its own, agent.actor_projection",
    ("actor", "actor_projection", "missing"): "agent.actor_projection is the actor's own projection of the "
                                              "trunk: outside the actor's optimiser it never trains",
    ("critic", "actor_projection", "extra"): "agent.actor_projection belongs to the actor: the critic's loss "
                                             "sends it no gradient",
    ("actor", "actor", "missing"): "the policy MLP (agent.actor) is what the actor's loss trains",
    ("critic", "critic", "missing"): "the Q-networks (agent.critic) are what the critic's loss trains",
    ("actor", "critic", "extra"): "the actor's optimiser would move the critic to raise Q instead of the "
                                  "policy",
    ("critic", "actor", "extra"): "the critic's loss does not train the policy",
    ("alpha", "log_alpha", "missing"): "the temperature's optimiser owns agent.log_alpha, the parameter; "
                                       "agent.alpha = log_alpha.exp() is computed from it",
}


def _groups_problem(agent, got) -> str:
    """'' when `got` names the same parameters as the library for each optimiser, else what differs."""
    want = optimizer_params(agent)
    if not isinstance(got, dict) or set(got) != set(want):
        keys = sorted(got) if isinstance(got, dict) else type(got).__name__
        return f"expected a dict with the keys {sorted(want)}, one per optimiser, got {keys}"
    name_of = {id(p): n for n, p in agent.named_parameters()}
    problems = []
    for group, params in got.items():
        try:
            params = list(params)
        except TypeError:
            return f"{group}: expected a list of parameters, got {type(params).__name__}"
        if any(not isinstance(p, torch.Tensor) for p in params):
            return f"{group}: expected parameters (tensors), got {[type(p).__name__ for p in params][:3]}"
        ids = [id(p) for p in params]
        if len(ids) != len(set(ids)):
            twice = next(name_of.get(i, "?") for i in ids if ids.count(i) > 1)
            return f"{group}: {twice} appears twice; an optimiser must hold each parameter once"
        if any(p.grad_fn is not None for p in params):
            return (f"{group}: holds a computed tensor (e.g. agent.alpha = log_alpha.exp()), not a parameter: "
                    f"an optimiser steps leaf parameters, here agent.log_alpha")
        if any(i not in name_of for i in ids):
            return f"{group}: holds tensors that are not parameters of the agent"
        want_ids = {id(p) for p in want[group]}
        encoder = {id(p) for p in agent.encoder.parameters()}
        for kind, diff in (("missing", want_ids - set(ids)), ("extra", set(ids) - want_ids)):
            whole = bool(encoder) and encoder <= diff  # the whole encoder, named once
            modules = sorted({_module_of(name_of[i]) for i in diff - (encoder if whole else set())}
                             | ({"encoder"} if whole else set()))
            by_why = {}
            for m in modules:
                key = m
                if m.startswith("encoder.") and m.split(".")[1] in ("fc", "ln") and group == "actor":
                    key = "encoder.fc/ln"
                elif m.startswith("encoder."):
                    key = "encoder"
                why = _WHY.get((group, key, kind), "")
                if m.endswith("_target") and kind == "extra":
                    why = "the EMA targets are in no optimiser: they only follow by soft_update"
                elif m == "log_alpha" and kind == "extra":
                    why = "log_alpha has its own optimiser, with its own learning rate"
                if kind == "missing" and key == "encoder" and not whole:
                    why = "all of agent.encoder.parameters(), whatever the encoder's layers: " + why
                by_why.setdefault(why, []).append(f"agent.{m}")
            for why, names in by_why.items():
                problems.append(f"the {group} optimiser {'lacks' if kind == 'missing' else 'holds'} "
                                f"{', '.join(names)}" + (f" ({why})" if why else ""))
    return "; ".join(problems[:4])


@check("which optimiser owns which parameters")
def check_optimizer_params(chk) -> None:
    """fn(agent) -> {"critic": [...], "actor": [...], "alpha": [...]}: the parameters of each
    of the agent's three optimisers. critic: the Q-networks and the whole encoder (trunk and
    its projection); actor: the policy MLP and the actor's own projection (it reads the
    trunk detached); alpha: log_alpha. The EMA targets are in none.

    Compared with `sac.optimizer_params` (parameter by parameter) on real agents: RAD (CNN),
    sac-state (no encoder weights) and ViT (its encoder has more than convolutions)."""
    for name, what in (("rad", "a real RAD agent (CNN encoder, 9x100x100 pixels)"),
                       ("sac-state", "a real sac-state agent (identity encoder: no encoder weights)"),
                       ("vit", "a real ViT agent (patch embedding, positional embedding, blocks, projection)")):
        agent = built(name)
        ran, got = chk.call(what, agent)
        if not ran:
            continue
        problem = _groups_problem(agent, got)
        if problem:
            chk.fail(what, problem)
        else:
            chk.ok()


@check("RAD's crops of obs and next_obs")
def check_crop_pair(chk) -> None:
    """fn(obs, next_obs, size, generator) -> (obs cropped, next_obs cropped): each a random
    crop (random_crop) with offsets drawn from `generator`, independently per sample and
    independently for obs and next_obs.

    Checked on uint8 batches whose pixels say where they come from: each crop a window of its
    own sample of its own batch, offsets uniform over every position, the two crops of a
    sample independent of each other (chi-square tests on 4096 pairs), reproducible with the
    generator, the inputs untouched; and called as `SACAgent.update` calls it, without a
    generator: then the crops must still be random, drawn from torch's global RNG (which
    torch.manual_seed makes reproducible), or training would never augment."""
    for b, c, h, size in ((4096, 4, 60, 44), (256, 9, 100, 84), (64, 9, 100, 64)):
        case = f"obs and next_obs: (B={b}, C={c}, {h}x{h}) uint8 batches cropped to {size}x{size}"
        obs0, next0 = coordinate_batch(b, c, h, h, 0), coordinate_batch(b, c, h, h, 1)
        obs, next_obs = obs0.clone(), next0.clone()
        ran, got = chk.call(case, obs, next_obs, size, generator(0))
        if not ran:
            continue
        if not torch.equal(obs, obs0) or not torch.equal(next_obs, next0):
            chk.fail(case, "an input batch was modified in place; return new tensors")
            continue
        got = chk.unpack(case, got, ("obs cropped", "next_obs cropped"))
        if got is None:
            continue
        a, n = got
        if isinstance(n, torch.Tensor) and n.shape[-1] == h and h != size:
            chk.fail(case, f"next_obs came back {h}x{h}: crop it too; the target's Q'(f'(s'), a') sees an "
                     f"{size}x{size} crop, like Q(f(s), a)")
            continue
        tags = [int(x[0, 3, 0, 0]) if isinstance(x, torch.Tensor) and x.dim() == 4 else None for x in (a, n)]
        if tags == [1, 0]:
            chk.fail(case, "the crops come back swapped: return (obs cropped, next_obs cropped)")
            continue
        if tags[0] == tags[1] is not None:
            chk.fail(case, f"both crops come from {'obs' if tags[0] == 0 else 'next_obs'}: crop each batch once")
            continue
        off_a = crop_offsets(chk, case, obs, a, size, "obs: ")
        off_n = off_a and crop_offsets(chk, case, next_obs, n, size, "next_obs: ")
        if off_a is None or off_n is None:
            continue
        problem = next((f"{which}: {p}" for which, off in (("obs", off_a), ("next_obs", off_n))
                        if (p := offsets_problem(*off, h, h, size))), "")
        if problem:
            if "next_obs" in problem and (off_n[0] == (h - size) // 2).all() and (off_n[1] == (h - size) // 2).all():
                problem = ("next_obs has the centre crop: at training time both are random crops; the centre "
                           "crop is for evaluation")
            chk.fail(case, problem)
            continue
        same_window = (off_a[0] == off_n[0]) & (off_a[1] == off_n[1])
        if b > 1 and bool(same_window.all()):
            chk.fail(case, "obs and next_obs got the same window in every sample (e.g. cropped together, "
                     "stacked on channels): RAD crops them independently, two random_crop calls")
            continue
        k = h - size + 1
        if b >= 2048 and max(independence_z(off_a[0], off_n[0], k, k), independence_z(off_a[1], off_n[1], k, k)) > 5:
            chk.fail(case, "the offsets of obs and next_obs depend on each other: draw them independently")
            continue
        chk.ok()
    case = "three calls on the same batches, generators seeded 7, 7 and 8"
    obs, next_obs = coordinate_batch(64, 9, 100, 100, 0), coordinate_batch(64, 9, 100, 100, 1)
    runs = [chk.call(case, obs.clone(), next_obs.clone(), 84, generator(seed)) for seed in (7, 7, 8)]
    if all(ran and isinstance(v, (tuple, list)) and len(v) == 2
           and all(isinstance(t, torch.Tensor) for t in v) for ran, v in runs):
        (a1, n1), (a2, n2), (a3, n3) = (v for _, v in runs)
        if not (torch.equal(a1, a2) and torch.equal(n1, n2)):
            chk.fail(case, "the same seed gave different crops: draw every offset from `generator` "
                     "(pass it to both random_crop calls)")
        elif torch.equal(a1, a3) and torch.equal(n1, n3):
            chk.fail(case, "different seeds gave identical crops: the offsets must be random")
        else:
            chk.ok()
    case = ("called as SACAgent.update calls it, crop_pair(obs, next_obs, 84) without a generator: after "
            "torch.manual_seed(3), again after torch.manual_seed(3), after torch.manual_seed(4)")
    obs, next_obs = coordinate_batch(256, 9, 100, 100, 0), coordinate_batch(256, 9, 100, 100, 1)
    runs = []
    for seed in (3, 3, 4):
        torch.manual_seed(seed)  # inside the check's own RNG state: the learner's is restored after
        try:
            runs.append(chk.fn(obs.clone(), next_obs.clone(), 84))
        except TypeError as exc:
            chk.fail(case, f"raised TypeError: {exc}: SACAgent.update calls crop_pair(obs, next_obs, size), so "
                     f"give generator the default None (then draw from torch's global RNG)")
            return
        except Exception as exc:  # noqa: BLE001 - any exception is feedback for the learner
            chk.fail(case, f"raised {type(exc).__name__}: {exc}{chk._where(exc)}")
            return
    if not all(isinstance(v, (tuple, list)) and len(v) == 2 and all(isinstance(t, torch.Tensor) for t in v)
               for v in runs):
        chk.fail(case, f"expected a pair (obs cropped, next_obs cropped), got {type(runs[0]).__name__}")
        return
    offsets = [crop_offsets(chk, case, x, v, 84, f"{name}: ") for x, v, name in zip((obs, next_obs), runs[0], ("obs", "next_obs"))]
    if any(o is None for o in offsets):
        return
    centre = (100 - 84) // 2
    centred = [name for name, (dy, dx) in zip(("obs", "next_obs"), offsets) if (dy == centre).all() and (dx == centre).all()]
    if centred:
        chk.fail(case, f"{' and '.join(centred)} got the centre crop: without a generator the crops must still be "
                 f"random (random_crop(x, size, None) draws from torch's global RNG); the agent's update passes "
                 f"none, so with a centre-crop fallback training never augments")
        return
    problem = next((f"{name}: {p}" for name, off in zip(("obs", "next_obs"), offsets)
                    if (p := offsets_problem(*off, 100, 100, 84))), "")
    if problem:
        chk.fail(case, problem)
    elif not all(torch.equal(a, b) for a, b in zip(runs[0], runs[1])):
        chk.fail(case, "the same torch.manual_seed gave different crops: without a generator draw from torch's "
                 "global RNG (torch.randint, random_crop(x, size, None)), not NumPy's or Python's")
    elif all(torch.equal(a, b) for a, b in zip(runs[0], runs[2])):
        chk.fail(case, "different torch.manual_seed values gave identical crops: without a generator the offsets "
                 "must still be random")
    else:
        chk.ok()
