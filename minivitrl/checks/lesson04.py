"""Checks for exercises 04: the tanh-Gaussian policy, the critic's target, the actor's and
the temperature's losses, and the EMA of the target networks."""
from __future__ import annotations

import copy
import math

import torch
from torch import nn

from ..sac import Actor, actor_loss, alpha_loss, sac_target, tanh_gaussian
from ..utils import soft_update
from ._data import built
from ._harness import (check, close, compare, fmt_pair, generator, gradients, same, scalar,
                       shape_of)

LOG_2PI = math.log(2 * math.pi)


def _leaf(x: torch.Tensor) -> torch.Tensor:
    return x.detach().clone().requires_grad_(True)


def _tanh_gaussian_cases(g):
    cases = [("B=4, one action dim, mu=0, log_std=0, noise=[-1, 0, 0.5, 2]",
              torch.zeros(4, 1), torch.zeros(4, 1), torch.tensor([[-1.0], [0.0], [0.5], [2.0]]))]
    cases.append(("B=256, 6 action dims (cheetah-run), mu in [-1, 1], log_std in [-1.5, 0]",
                  torch.rand(256, 6, generator=g) * 2 - 1, torch.rand(256, 6, generator=g) * 1.5 - 1.5,
                  torch.randn(256, 6, generator=g).clamp(-2.5, 2.5)))
    actor = Actor(8, 3, 32)
    with torch.no_grad():
        mu, log_std = actor.gaussian(torch.randn(64, 8, generator=g))
    cases.append(("the library's Actor: mu and log_std of 64 features, 3 action dims", mu, log_std,
                  torch.randn(64, 3, generator=g).clamp(-2.5, 2.5)))
    cases.append(("B=64, 2 action dims, saturated: |mu| = 3, log_std = 2, noise up to 3, so tanh(u) "
                  "rounds to +-1 in float32", 3 * torch.sign(torch.randn(64, 2, generator=g)),
                  torch.full((64, 2), 2.0), torch.randn(64, 2, generator=g).clamp(-3, 3)))
    return cases


def _tanh_gaussian_variants(mu, log_std, noise, want_lp) -> dict:
    u = mu + noise * log_std.exp()
    a = torch.tanh(u)
    gauss = (-0.5 * noise ** 2 - log_std - 0.5 * LOG_2PI)
    corr = torch.log(1 - a ** 2 + 1e-6)
    d = mu.shape[1]
    return {
        "log N(u) alone: subtract the tanh correction sum log(1 - tanh(u)^2), the change of variables "
        "a = tanh(u)": gauss.sum(-1, keepdim=True),
        "the tanh correction added: it is subtracted, log pi = log N(u) - log(1 - tanh(u)^2)":
            (gauss + corr).sum(-1, keepdim=True),
        "log pi without the constant -0.5 log(2 pi) per action dimension":
            want_lp + 0.5 * LOG_2PI * d,
        "the constant -0.5 log(2 pi) counted once, not once per action dimension":
            want_lp + 0.5 * LOG_2PI * (d - 1),
        "the mean over the action dimensions: log pi is their sum": want_lp / d,
        "-2 log_std (the log-variance) in log N: it is -log std": want_lp - log_std.sum(-1, keepdim=True),
        "the correction log(1 - u^2) of u itself: it is log(1 - tanh(u)^2)":
            (gauss - torch.log(1 - u ** 2 + 1e-6)).sum(-1, keepdim=True),
        "the squared error (u - mu)^2 not divided by the variance in log N: it is -0.5 ((u - mu) / std)^2 = "
        "-0.5 noise^2": want_lp - 0.5 * ((u - mu) ** 2 - noise ** 2).sum(-1, keepdim=True),
        "log N of u around 0, -0.5 (u / std)^2: the Gaussian is centred on mu, -0.5 ((u - mu) / std)^2":
            want_lp - 0.5 * ((u / log_std.exp()) ** 2 - noise ** 2).sum(-1, keepdim=True),
        "log N at the noise's own scale, -0.5 u^2: it is -0.5 ((u - mu) / std)^2 = -0.5 noise^2":
            want_lp - 0.5 * (u ** 2 - noise ** 2).sum(-1, keepdim=True),
        "+ log_std in log N: the density divides by std, so it is - log std":
            want_lp + 2 * log_std.sum(-1, keepdim=True),
    }


@check("tanh-Gaussian log-prob")
def check_tanh_gaussian(chk) -> None:
    """fn(mu, log_std, noise) -> (action, log_prob): u = mu + exp(log_std) * noise,
    action = tanh(u), log_prob = sum over action dims of log N(u; mu, std) - log(1 - tanh(u)^2),
    shape (B, 1), differentiable in mu and log_std.

    Compared with `sac.tanh_gaussian` (values and gradients) on hand-made and random inputs,
    on the mean and log-std of the library's Actor, and where tanh saturates (log_prob must
    stay finite)."""
    g = generator()
    for case, mu, log_std, noise in _tanh_gaussian_cases(g):
        want_a, want_lp = tanh_gaussian(mu, log_std, noise)
        mu_, ls_ = _leaf(mu), _leaf(log_std)
        ran, got = chk.call(case, mu_, ls_, noise.clone())
        if not ran:
            continue
        got = chk.unpack(case, got, ("action", "log_prob"))
        if got is None:
            continue
        a, lp = got
        u = mu + noise * log_std.exp()
        if not compare(chk, case, "the action", a, want_a, {
                "u itself: the action is tanh(u)": u,
                "tanh(mu), the deterministic action: sample u = mu + exp(log_std) * noise": torch.tanh(mu),
                "tanh(mu + log_std * noise): the std is exp(log_std)": torch.tanh(mu + noise * log_std),
                "tanh((mu + noise) * std): only the noise is scaled, u = mu + std * noise":
                    torch.tanh((mu + noise) * log_std.exp())}, atol=1e-6, rtol=1e-5):
            if "looks like" not in chk.failures[-1] and isinstance(a, torch.Tensor) and a.shape == want_a.shape:
                chk.failures[-1] += "; is it u = mu + exp(log_std) * noise with the given noise (not a fresh draw)?"
            continue
        if not isinstance(lp, torch.Tensor) or lp.shape != want_lp.shape:
            hint = ""
            if isinstance(lp, torch.Tensor) and lp.shape == mu.shape:
                hint = ": sum over the action dims with keepdim=True"
            elif isinstance(lp, torch.Tensor) and lp.shape == mu.shape[:1]:
                hint = ": keep the summed dim, .sum(-1, keepdim=True)"
            chk.fail(case, f"log_prob should have shape {tuple(want_lp.shape)}, got {shape_of(lp)}{hint}")
            continue
        saturated = "saturated" in case
        # The 1e-6 guard and an exact formula part ways where tanh saturates: compare elsewhere,
        # first; only a formula right there and infinite where tanh(u) rounds to +-1 needs the guard.
        keep = ((1 - want_a ** 2) > 1e-3).all(-1)
        d = mu.shape[1]
        if not compare(chk, case, "log_prob" + (" (rows where tanh(u) is not saturated)" if saturated else ""),
                       lp[keep], want_lp[keep], {k: v[keep] for k, v in
                                                 _tanh_gaussian_variants(mu, log_std, noise, want_lp).items()},
                       atol=5e-4 * d, rtol=1e-4):
            continue
        if not bool(torch.isfinite(lp).all()):
            chk.fail(case, "log_prob is not finite where tanh(u) rounds to +-1 (right everywhere else): log(1 - "
                     "tanh(u)^2) is -inf there; add 1e-6 inside the log (SAC-AE) or use the stable 2 * (log 2 - u "
                     "- softplus(-2u))")
            continue
        if not lp.requires_grad:
            chk.fail(case, "log_prob is not differentiable in mu and log_std (no numpy, no .detach()): the "
                     "actor's loss backpropagates through it")
            continue
        wa, wl = torch.randn(a.shape, generator=g), torch.randn(lp.shape, generator=g)
        wl = wl * keep[:, None]
        got_g = gradients(torch.cat([a * wa, lp * wl], -1), {"mu": mu_, "log_std": ls_})
        m_, l_ = _leaf(mu), _leaf(log_std)
        ra, rl = tanh_gaussian(m_, l_, noise)
        want_g = gradients(torch.cat([ra * wa, rl * wl], -1), {"mu": m_, "log_std": l_})
        chk.grads_later(case, got_g, want_g, atol=1e-3 * d, rtol=1e-3, hints={
                ("mu", "differs"): ": part of the path from mu is detached (e.g. u.detach() in the tanh "
                                   "correction, or log N computed at a detached u)",
                ("log_std", "differs"): ": part of the path from log_std is detached (e.g. u.detach() in "
                                        "the tanh correction, or log N computed at a detached u)"})


def _target_variants(r, nd, q1, q2, lp, alpha, gamma) -> dict:
    q = torch.min(q1, q2)
    return {
        "max instead of min: clipped double Q takes the smaller estimate": r + gamma * nd * (torch.max(q1, q2) - alpha * lp),
        "+ alpha * log_prob: the entropy bonus is - alpha * log pi": r + gamma * nd * (q + alpha * lp),
        "no not_done factor: a terminated transition must not bootstrap": r + gamma * (q - alpha * lp),
        "(1 - not_done): not_done is already 1 where the episode goes on": r + gamma * (1 - nd) * (q - alpha * lp),
        "no discount": r + nd * (q - alpha * lp),
        "the entropy term outside the bootstrap: it belongs to V(s')": r + gamma * nd * q - alpha * lp,
        "next_q1 alone: take the min of both target critics": r + gamma * nd * (q1 - alpha * lp),
        "next_q2 alone: take the min of both target critics": r + gamma * nd * (q2 - alpha * lp),
        "the mean of the two critics: take their min": r + gamma * nd * ((q1 + q2) / 2 - alpha * lp),
        "the discount applied to the reward too: only the bootstrap is discounted":
            gamma * (r + nd * (q - alpha * lp)),
    }


@check("SAC critic target")
def check_sac_target(chk) -> None:
    """fn(reward, not_done, next_q1, next_q2, next_log_prob, alpha, discount) -> y, (B, 1):
    y = reward + discount * not_done * (min(next_q1, next_q2) - alpha * next_log_prob).

    Compared with `sac.sac_target` on a hand-made batch (with a terminated row), on random
    values with alpha a tensor, and on the target critics and next-action log-probs of a
    real sac-state agent (`SACAgent.update_critic` regresses onto this y)."""
    g = generator()
    cases = [("hand-made batch of 4 (row 2 terminated), alpha=0.1, discount=0.99",
              torch.tensor([[1.0], [0.0], [1.0], [0.5]]), torch.tensor([[1.0], [1.0], [0.0], [1.0]]),
              torch.tensor([[10.0], [5.0], [3.0], [-2.0]]), torch.tensor([[9.0], [6.0], [4.0], [-1.0]]),
              torch.tensor([[-1.0], [0.5], [0.0], [2.0]]), 0.1, 0.99)]
    nd = (torch.rand(64, 1, generator=g) > 0.2).float()
    cases.append(("B=64 random values (13 terminated rows), alpha = exp(log_alpha) = 0.37 a 0-d tensor, "
                  "discount=0.9", torch.rand(64, 1, generator=g), nd, torch.randn(64, 1, generator=g) * 5,
                  torch.randn(64, 1, generator=g) * 5, torch.randn(64, 1, generator=g), torch.tensor(0.37), 0.9))
    agent = built("sac-state")
    with torch.no_grad():
        agent.critic_target.q2[-1].bias.add_(0.3)  # two clearly different target critics
        next_obs = torch.randn(32, 5, generator=g)
        next_action, next_log_prob = agent.actor(next_obs)
        tq1, tq2 = agent.critic_target(next_obs, next_action)
    not_done = torch.ones(32, 1)
    not_done[::4] = 0.0
    cases.append(("a real sac-state agent: its target critics and log pi(a'|s') on 32 next states (8 "
                  "terminated), alpha = agent.alpha", torch.rand(32, 1, generator=g), not_done, tq1, tq2,
                  next_log_prob, agent.alpha.detach(), agent.cfg.discount))
    for case, r, nd, q1, q2, lp, alpha, gamma in cases:
        want = sac_target(r, nd, q1, q2, lp, alpha, gamma)
        ran, got = chk.call(case, r.clone(), nd.clone(), q1.clone(), q2.clone(), lp.clone(),
                            alpha.clone() if isinstance(alpha, torch.Tensor) else alpha, gamma)
        if not ran:
            continue
        variants = _target_variants(r, nd, q1, q2, lp, alpha, gamma)
        if isinstance(got, torch.Tensor) and got.shape == (len(r), len(r)):
            chk.fail(case, f"y should have shape {tuple(want.shape)}, got {tuple(got.shape)}: a (B,) tensor "
                     f"(e.g. a min over dim 1 without keepdim=True) broadcast against the (B, 1) reward")
            continue
        if isinstance(got, torch.Tensor) and got.numel() == 1 and want.numel() > 1:
            chk.fail(case, f"y should have shape {tuple(want.shape)}, one target per transition, got a scalar")
            continue
        if compare(chk, case, "y", got, want, variants, atol=1e-5, rtol=1e-5):
            chk.ok()


def _actor_variants(lp, q1, q2, alpha) -> dict:
    q = torch.min(q1, q2)
    return {
        "max instead of min: the actor maximises the pessimistic estimate min(Q1, Q2)":
            (alpha * lp - torch.max(q1, q2)).mean(),
        "the sign flipped: minimise alpha * log pi - min Q (high Q, high entropy)": (q - alpha * lp).mean(),
        "- alpha * log pi: the entropy term is + alpha * log pi in the loss (minimising it raises the "
        "entropy)": (-alpha * lp - q).mean(),
        "+ min Q: the loss subtracts Q, so that minimising it raises Q": (alpha * lp + q).mean(),
        "no entropy term: the loss is alpha * log pi - min Q": (-q).mean(),
        "q1 alone: take the min of both critics": (alpha * lp - q1).mean(),
        "the mean of the two critics: take their min": (alpha * lp - (q1 + q2) / 2).mean(),
        "the sum over the batch: take the mean": (alpha * lp - q).sum(),
    }


@check("actor loss")
def check_actor_loss(chk) -> None:
    """fn(log_prob, q1, q2, alpha) -> scalar: mean over the batch of
    alpha * log_prob - min(q1, q2), with alpha (exp(log_alpha), still attached to it)
    detached: this loss trains the policy, never the temperature.

    Compared with `sac.actor_loss` (value, and the gradients into log_prob, q1 and q2) on
    hand-made and random batches and through a real actor and critic (into the actor's mean
    and log-std, via the action Q is evaluated at); no gradient may reach log_alpha."""
    g = generator()
    agent = built("sac-state")
    mu, log_std = (x.detach() for x in agent.actor.gaussian(torch.randn(128, 5, generator=g)))
    noise, states = torch.randn(128, 2, generator=g), torch.randn(128, 5, generator=g)
    agent.critic.requires_grad_(False)
    cases = [("hand-made batch of 4, alpha = 0.1", 0.1, (torch.tensor([[-1.0], [0.5], [2.0], [-3.0]]),
                                                        torch.tensor([[10.0], [5.0], [-3.0], [0.0]]),
                                                        torch.tensor([[9.0], [6.0], [-4.0], [1.0]]))),
             ("B=256 random log pi and Q values, alpha = 0.37", 0.37,
              (torch.randn(256, 1, generator=g) * 2, *(torch.randn(256, 1, generator=g) * 5 for _ in range(2)))),
             ("a real sac-state actor and critic on 128 states (gradients into the actor's mean and log-std "
              "through the action), alpha = 0.1", 0.1, None)]

    def through_the_actor(m, s):  # log pi and Q as functions of the actor's (mu, log_std)
        action, log_prob = tanh_gaussian(m, s, noise)
        return (log_prob, *agent.critic(states, action))
    for case, alpha_value, values in cases:
        log_alpha = torch.tensor(math.log(alpha_value), requires_grad=True)
        names = ("log_prob", "q1", "q2") if values else ("the actor's mean mu", "the actor's log_std")
        leaves, ref_leaves = ({n: _leaf(x) for n, x in zip(names, values or (mu, log_std))} for _ in range(2))
        args, ref_args = ((tuple(d.values()) if values else through_the_actor(*d.values()))
                          for d in (leaves, ref_leaves))
        ran, got = chk.call(case, *args, log_alpha.exp())
        if not ran or (loss := scalar(chk, case, "the loss", got)) is None:
            continue
        ref_alpha = torch.tensor(math.log(alpha_value), requires_grad=True)
        want = actor_loss(*ref_args, ref_alpha.exp())
        plain = tuple(x.detach() for x in ref_args)
        if not compare(chk, case, "the loss", loss, want.detach(), _actor_variants(*plain, alpha_value),
                       atol=1e-5, rtol=1e-5):
            continue
        if not loss.requires_grad:
            chk.fail(case, "the loss is not differentiable (no .detach(), .item() or numpy): the actor "
                     "learns through it")
            continue
        got_g = gradients(loss, {**leaves, "log_alpha": log_alpha})
        want_g = gradients(want, {**ref_leaves, "log_alpha": ref_alpha})
        chk.grads_later(case, got_g, want_g, hints={
                ("log_alpha", "leak"): ": detach alpha (alpha.detach()): the actor's loss must not train "
                                       "the temperature, whose own loss does",
                ("log_prob", "none"): ": the entropy term must train the policy (do not detach log_prob)",
                ("q1", "none"): ": the policy learns by raising Q through the action (do not detach Q)",
                ("q2", "none"): ": the policy learns by raising Q through the action (do not detach Q)",
                ("the actor's mean mu", "none"): ": do not detach log_prob or Q: the policy learns through both",
                ("the actor's log_std", "none"): ": do not detach log_prob or Q: the policy learns through both"})


def _alpha_variants(log_alpha, lp, target) -> dict:
    alpha = log_alpha.exp()
    return {
        "the sign flipped: the loss is -alpha * (log pi + target_entropy), which raises alpha while the "
        "entropy -log pi is below the target": (alpha * (lp + target)).mean(),
        "log_alpha in place of alpha: the library's loss (SAC-AE, RAD) is -exp(log_alpha) * (log pi + "
        "target_entropy)": (-log_alpha * (lp + target)).mean(),
        "target_entropy with the wrong sign: -alpha * (log pi + target_entropy)": (-alpha * (lp - target)).mean(),
        "the sum over the batch: take the mean": (-alpha * (lp + target)).sum(),
        "no target entropy: -alpha * (log pi + target_entropy)": (-alpha * lp).mean(),
    }


@check("temperature loss")
def check_alpha_loss(chk) -> None:
    """fn(log_alpha, log_prob, target_entropy) -> scalar: the mean over the batch of
    -alpha * (log_prob + target_entropy), alpha = exp(log_alpha), with log_prob detached:
    this loss trains the temperature, never the policy.

    Compared with `sac.alpha_loss` (value, and the gradient into log_alpha) on hand-made and
    random batches and on the log-probs of a real actor; no gradient may reach log_prob."""
    g = generator()
    actor = Actor(5, 6, 64)
    mu, log_std = (x.detach() for x in actor.gaussian(torch.randn(128, 5, generator=g)))
    noise = torch.randn(128, 6, generator=g)
    cases = [("hand-made batch of 4, alpha=0.1, target_entropy=-1 (1 action dim)",
              math.log(0.1), torch.tensor([[-1.5], [0.5], [2.0], [-3.0]]), -1.0),
             ("B=256 random log pi, alpha=1.5, target_entropy=-6", math.log(1.5),
              torch.randn(256, 1, generator=g) * 3, -6.0),
             ("the log pi of a real actor (6 action dims, B=128), alpha=0.1, target_entropy=-6",
              math.log(0.1), None, -6.0)]
    for case, la, lp, target in cases:
        name = "log_prob" if lp is not None else "the actor's mean mu"
        leaf, ref_leaf = _leaf(lp if lp is not None else mu), _leaf(lp if lp is not None else mu)
        leaves, ref_leaves = {name: leaf}, {name: ref_leaf}
        arg, ref_arg = ((x if lp is not None else tanh_gaussian(x, log_std, noise)[1]) for x in (leaf, ref_leaf))
        log_alpha, ref_log_alpha = torch.tensor(la, requires_grad=True), torch.tensor(la, requires_grad=True)
        ran, got = chk.call(case, log_alpha, arg, target)
        if not ran or (loss := scalar(chk, case, "the loss", got)) is None:
            continue
        want = alpha_loss(ref_log_alpha, ref_arg, target)
        if not compare(chk, case, "the loss", loss, want.detach(),
                       _alpha_variants(torch.tensor(la), ref_arg.detach(), target), atol=1e-6, rtol=1e-5):
            continue
        if not loss.requires_grad:
            chk.fail(case, "the loss is not differentiable in log_alpha: alpha = log_alpha.exp() must carry "
                     "its gradient (no .detach(), .item() or numpy on alpha)")
            continue
        got_g = gradients(loss, {"log_alpha": log_alpha, **leaves})
        want_g = gradients(want, {"log_alpha": ref_log_alpha, **ref_leaves})
        leak = (": detach log_prob, (log_prob + target_entropy).detach(): the temperature's loss must not "
                "train the policy")
        chk.grads_later(case, got_g, want_g, hints={
                ("log_alpha", "none"): ": alpha = log_alpha.exp() must carry the gradient (do not detach it)",
                (name, "leak"): leak})


def _ema_pairs(g):
    """(case, net, target, tau): real online/target pairs of the library, made to differ."""
    agent, rad = built("sac-state"), built("rad")
    cfg = agent.cfg
    pairs = [(f"a real sac-state critic and its target critic, tau={cfg.critic_tau} (critic_tau)",
              agent.critic, agent.critic_target, cfg.critic_tau),
             (f"a real RAD CNN encoder and its momentum encoder, tau={cfg.encoder_tau} (encoder_tau)",
              rad.encoder, rad.encoder_target, cfg.encoder_tau)]
    small = nn.Sequential(nn.Linear(6, 8), nn.LayerNorm(8), nn.ReLU(), nn.Linear(8, 3))
    for tau in (0.3, 1.0, 0.0):
        twin = copy.deepcopy(small).requires_grad_(False)
        pairs.append((f"a small MLP with a LayerNorm and its target copy, tau={tau}", copy.deepcopy(small), twin, tau))
    with torch.no_grad():
        for _, net, target, _ in pairs:
            for p in net.parameters():
                p.add_(torch.randn(p.shape, generator=g) * 0.1)
    return pairs


@check("EMA of the target networks")
def check_soft_update(chk) -> None:
    """fn(net, target, tau) -> None: in place, every parameter of `target` becomes
    tau * (net's) + (1 - tau) * (its own), under no gradient; `net` is left as it is.

    Compared with `utils.soft_update` on a real critic / target critic pair (tau 0.01), a
    real RAD encoder / momentum encoder (tau 0.05), and a small MLP with a LayerNorm at tau
    0.3, 1 and 0. The paper's Eq. (EMA) swaps the two weights (docs/paper-notes.md, NOTES 3)."""
    wrong = []  # (case, message, the mistakes it matches): named once all cases have run
    for case, net, target, tau in _ema_pairs(generator()):
        want = copy.deepcopy(target)
        soft_update(net, want, tau)
        online = [p.detach().clone() for p in net.parameters()]
        old = [p.detach().clone() for p in target.parameters()]
        flags = [p.requires_grad for p in target.parameters()]
        ran, got = chk.call(case, net, target, tau)
        if not ran:
            continue
        if any(not torch.equal(p, o) for p, o in zip(net.parameters(), online)):
            chk.fail(case, "net (the online network) was changed: only target moves, towards net")
            continue
        names = [n for n, _ in target.named_parameters()]
        now = list(target.parameters())
        leaked = [n for n, p, f in zip(names, now, flags) if p.requires_grad != f or p.grad_fn is not None]
        if leaked:
            chk.fail(case, f"after the update {leaked[0]} of target requires grad or is part of the autograd "
                     f"graph (a gradient leak, and a graph that grows with every update): do the update "
                     f"under torch.no_grad()")
            continue
        wants = list(want.parameters())
        bad = [i for i, (p, w) in enumerate(zip(now, wants)) if not same(p, w.detach(), 1e-6, 1e-5)]
        if not bad:
            chk.ok()
            continue
        unchanged = [i for i in bad if torch.equal(now[i], old[i])]
        matches = {name for name, value in (
            ("swapped", lambda o, t: (1 - tau) * o + tau * t), ("both", lambda o, t: tau * (o + t)),
            ("copy", lambda o, t: o), ("no rest", lambda o, t: tau * o))
            if all(same(now[i], value(online[i], old[i]), 1e-6, 1e-5) for i in range(len(now)))}
        if len(unchanged) == len(now):
            matches.add("unchanged")
        elif unchanged:
            matches.add(f"partly: {len(unchanged)} of {len(now)} parameters were not updated, e.g. "
                        f"{names[unchanged[0]]}: update every tensor of target.parameters()")
        i = bad[0]
        w, got_v = wants[i].detach().flatten(), now[i].detach().flatten()
        j = int((~close(got_v, w, 1e-6, 1e-5)).nonzero()[0])
        expected, got_s = fmt_pair(w[j].item(), got_v[j].item())
        wrong.append((case, f"{names[i]} of target: expected {expected} = {tau} * "
                            f"{online[i].flatten()[j].item():.6g} + {1 - tau:g} * {old[i].flatten()[j].item():.6g}, "
                            f"got {got_s}; {len(bad)} of {len(now)} tensors differ", matches,
                      isinstance(got, nn.Module)))
    # One mistake explains every failing case (at tau = 1 the swapped form leaves target as it was).
    common = set.intersection(*(m for _, _, m, _ in wrong)) if wrong else set()
    why = {
        "swapped": "(1 - tau) * net + tau * target: the paper's Eq. (EMA) as printed, with the weights swapped "
                   "(NOTES 3); the target keeps 1 - tau of itself",
        "both": "tau * (net + target): the target keeps (1 - tau) of itself",
        "copy": "a copy of net: tau is the fraction of net, the rest stays target",
        "no rest": "tau * net alone: add (1 - tau) * target",
        "unchanged": "target did not change: update its tensors in place (p_target.lerp_(p, tau), or "
                     "p_target.copy_(...) under torch.no_grad()); rebinding a loop variable changes nothing"}
    for case, message, matches, returned_module in wrong:
        name = next((n for n in why if n in common), None) or next((n for n in why if n in matches), None)
        hint = f"; it looks like {why[name]}" if name else next((f"; {m[8:]}" for m in matches if m.startswith("partly")), "")
        if name == "unchanged" and returned_module:
            hint += ", and returning a new module leaves the agent's target as it was"
        chk.fail(case, message + hint)
