"""Lesson 04's checks, both ways: tanh-Gaussian, critic target, actor and temperature losses,
the EMA of the target networks."""
import math

import torch
import torch.nn.functional as F
from torch import nn
from torch.distributions import Normal, TransformedDistribution
from torch.distributions.transforms import TanhTransform

from _checks import both_directions, never_says
from minivitrl.sac import actor_loss, alpha_loss, sac_target, tanh_gaussian
from minivitrl.utils import soft_update

LOG_2PI = math.log(2 * math.pi)


# ---------------------------------------------------------------- tanh-Gaussian

def tg_distributions(mu, log_std, noise):
    u = mu + noise * log_std.exp()
    normal = Normal(mu, log_std.exp())
    return torch.tanh(u), (normal.log_prob(u) - torch.log(1 - torch.tanh(u) ** 2 + 1e-6)).sum(-1, keepdim=True)


def tg_stable_softplus(mu, log_std, noise):
    """The exact correction in its stable form, 2 (log 2 - u - softplus(-2u)): no 1e-6."""
    u = mu + noise * log_std.exp()
    log_prob = -0.5 * noise ** 2 - log_std - 0.5 * LOG_2PI - 2 * (math.log(2) - u - F.softplus(-2 * u))
    return torch.tanh(u), log_prob.sum(-1, keepdim=True)


def tg_transformed(mu, log_std, noise):
    """torch.distributions' own tanh-transformed Normal, at the given noise."""
    u = mu + noise * log_std.exp()
    dist = TransformedDistribution(Normal(mu, log_std.exp()), [TanhTransform()])
    a = torch.tanh(u)
    log_prob = dist.base_dist.log_prob(u) - TanhTransform().log_abs_det_jacobian(u, a)
    return a, log_prob.sum(-1, keepdim=True)


def _normal(noise, log_std):
    return -0.5 * noise ** 2 - log_std - 0.5 * LOG_2PI


def tg_no_tanh_correction(mu, log_std, noise):
    return torch.tanh(mu + noise * log_std.exp()), _normal(noise, log_std).sum(-1, keepdim=True)


def tg_correction_added(mu, log_std, noise):
    a = torch.tanh(mu + noise * log_std.exp())
    return a, (_normal(noise, log_std) + torch.log(1 - a ** 2 + 1e-6)).sum(-1, keepdim=True)


def tg_not_summed(mu, log_std, noise):
    a = torch.tanh(mu + noise * log_std.exp())
    return a, _normal(noise, log_std) - torch.log(1 - a ** 2 + 1e-6)


def tg_summed_without_keepdim(mu, log_std, noise):
    a, lp = tanh_gaussian(mu, log_std, noise)
    return a, lp.squeeze(-1)


def tg_no_constant(mu, log_std, noise):
    a, lp = tanh_gaussian(mu, log_std, noise)
    return a, lp + 0.5 * LOG_2PI * mu.shape[1]


def tg_constant_once(mu, log_std, noise):
    a = torch.tanh(mu + noise * log_std.exp())
    per_dim = -0.5 * noise ** 2 - log_std - torch.log(1 - a ** 2 + 1e-6)
    return a, per_dim.sum(-1, keepdim=True) - 0.5 * LOG_2PI


def tg_mean_over_dims(mu, log_std, noise):
    a, lp = tanh_gaussian(mu, log_std, noise)
    return a, lp / mu.shape[1]


def tg_log_variance(mu, log_std, noise):
    a = torch.tanh(mu + noise * log_std.exp())
    return a, (-0.5 * noise ** 2 - 2 * log_std - 0.5 * LOG_2PI - torch.log(1 - a ** 2 + 1e-6)).sum(-1, keepdim=True)


def tg_std_is_log_std(mu, log_std, noise):
    return tanh_gaussian(mu, log_std.exp().log(), noise * log_std / log_std.exp())


def tg_exact_without_guard(mu, log_std, noise):
    """log(1 - tanh(u)^2) with no guard: -inf once tanh(u) rounds to 1."""
    u = mu + noise * log_std.exp()
    a = torch.tanh(u)
    return a, (_normal(noise, log_std) - torch.log(1 - a ** 2)).sum(-1, keepdim=True)


def tg_detached(mu, log_std, noise):
    return tanh_gaussian(mu.detach(), log_std.detach(), noise)


def tg_detached_correction(mu, log_std, noise):
    """Right values; the tanh correction's gradient is cut (u.detach())."""
    u = mu + noise * log_std.exp()
    a = torch.tanh(u)
    return a, (_normal(noise, log_std) - torch.log(1 - torch.tanh(u.detach()) ** 2 + 1e-6)).sum(-1, keepdim=True)


def tg_log_normal_at_detached_u(mu, log_std, noise):
    """Right values; log N(u) evaluated at a detached u, so its gradient into mu is wrong."""
    u = mu + noise * log_std.exp()
    a = torch.tanh(u)
    log_normal = Normal(mu, log_std.exp()).log_prob(u.detach())
    return a, (log_normal - torch.log(1 - a ** 2 + 1e-6)).sum(-1, keepdim=True)


def tg_deterministic_action(mu, log_std, noise):
    _, lp = tanh_gaussian(mu, log_std, noise)
    return torch.tanh(mu), lp


def tg_fresh_noise(mu, log_std, noise):
    return tanh_gaussian(mu, log_std, torch.randn_like(mu))


# ---------------------------------------------------------------- critic target

def st_stack_min(r, nd, q1, q2, lp, alpha, gamma):
    v = torch.stack([q1, q2]).min(0).values - alpha * lp
    return r + gamma * nd * v


def st_no_grad(r, nd, q1, q2, lp, alpha, gamma):
    with torch.no_grad():
        return torch.addcmul(r, nd, torch.minimum(q1, q2) - alpha * lp, value=gamma)


def st_where_terminated(r, nd, q1, q2, lp, alpha, gamma):
    """Another reading of not_done: bootstrap where it is 1, the reward alone where it is 0."""
    return torch.where(nd > 0, r + gamma * (torch.min(q1, q2) - alpha * lp), r)


def st_max_of_critics(r, nd, q1, q2, lp, alpha, gamma):
    return r + gamma * nd * (torch.max(q1, q2) - alpha * lp)


def st_ignores_not_done(r, nd, q1, q2, lp, alpha, gamma):
    return r + gamma * (torch.min(q1, q2) - alpha * lp)


def st_done_instead_of_not_done(r, nd, q1, q2, lp, alpha, gamma):
    return r + gamma * (1 - nd) * (torch.min(q1, q2) - alpha * lp)


def st_entropy_sign(r, nd, q1, q2, lp, alpha, gamma):
    return r + gamma * nd * (torch.min(q1, q2) + alpha * lp)


def st_one_critic(r, nd, q1, q2, lp, alpha, gamma):
    return r + gamma * nd * (q1 - alpha * lp)


def st_mean_of_critics(r, nd, q1, q2, lp, alpha, gamma):
    return r + gamma * nd * ((q1 + q2) / 2 - alpha * lp)


def st_no_discount(r, nd, q1, q2, lp, alpha, gamma):
    return r + nd * (torch.min(q1, q2) - alpha * lp)


def st_entropy_outside(r, nd, q1, q2, lp, alpha, gamma):
    return r + gamma * nd * torch.min(q1, q2) - alpha * lp


def st_discounted_reward(r, nd, q1, q2, lp, alpha, gamma):
    return gamma * (r + nd * (torch.min(q1, q2) - alpha * lp))


def st_min_without_keepdim(r, nd, q1, q2, lp, alpha, gamma):
    return r + gamma * nd.squeeze(1) * (torch.cat([q1, q2], 1).min(1).values - alpha * lp.squeeze(1))


def st_batch_mean(r, nd, q1, q2, lp, alpha, gamma):
    return sac_target(r, nd, q1, q2, lp, alpha, gamma).mean()


# ---------------------------------------------------------------- actor loss

def al_minimum(log_prob, q1, q2, alpha):
    return torch.mean(alpha.detach() * log_prob - torch.minimum(q1, q2))


def al_expanded(log_prob, q1, q2, alpha):
    """The same loss as two means."""
    with torch.no_grad():
        a = alpha.clone()
    return a * log_prob.mean() - torch.stack([q1, q2]).amin(0).mean()


def al_float_alpha(log_prob, q1, q2, alpha):
    """alpha as a Python float: detached too."""
    return alpha.item() * log_prob.mean() - torch.min(q1, q2).mean()


def al_alpha_not_detached(log_prob, q1, q2, alpha):
    return (alpha * log_prob - torch.min(q1, q2)).mean()


def al_max(log_prob, q1, q2, alpha):
    return (alpha.detach() * log_prob - torch.max(q1, q2)).mean()


def al_sign_flipped(log_prob, q1, q2, alpha):
    return (torch.min(q1, q2) - alpha.detach() * log_prob).mean()


def al_entropy_sign(log_prob, q1, q2, alpha):
    return (-alpha.detach() * log_prob - torch.min(q1, q2)).mean()


def al_no_entropy(log_prob, q1, q2, alpha):
    return (-torch.min(q1, q2)).mean()


def al_q1_only(log_prob, q1, q2, alpha):
    return (alpha.detach() * log_prob - q1).mean()


def al_sum(log_prob, q1, q2, alpha):
    return (alpha.detach() * log_prob - torch.min(q1, q2)).sum()


def al_log_prob_detached(log_prob, q1, q2, alpha):
    return (alpha.detach() * log_prob.detach() - torch.min(q1, q2)).mean()


def al_q_detached(log_prob, q1, q2, alpha):
    return (alpha.detach() * log_prob - torch.min(q1, q2).detach()).mean()


def al_not_reduced(log_prob, q1, q2, alpha):
    return alpha.detach() * log_prob - torch.min(q1, q2)


# ---------------------------------------------------------------- temperature loss

def tl_negated(log_alpha, log_prob, target_entropy):
    return -(log_alpha.exp() * (log_prob + target_entropy).detach()).mean()


def tl_mean_first(log_alpha, log_prob, target_entropy):
    return log_alpha.exp() * (-log_prob.detach().mean() - target_entropy)


def tl_entropy_form(log_alpha, log_prob, target_entropy):
    entropy = -log_prob.detach()
    return (log_alpha.exp() * (entropy - target_entropy)).mean()


def tl_sign_flipped(log_alpha, log_prob, target_entropy):
    return (log_alpha.exp() * (log_prob + target_entropy).detach()).mean()


def tl_log_alpha(log_alpha, log_prob, target_entropy):
    return -(log_alpha * (log_prob + target_entropy).detach()).mean()


def tl_target_sign(log_alpha, log_prob, target_entropy):
    return (log_alpha.exp() * (-log_prob + target_entropy).detach()).mean()


def tl_no_target(log_alpha, log_prob, target_entropy):
    return (log_alpha.exp() * (-log_prob).detach()).mean()


def tl_sum(log_alpha, log_prob, target_entropy):
    return (log_alpha.exp() * (-log_prob - target_entropy).detach()).sum()


def tl_log_prob_not_detached(log_alpha, log_prob, target_entropy):
    return (log_alpha.exp() * (-log_prob - target_entropy)).mean()


def tl_alpha_detached(log_alpha, log_prob, target_entropy):
    return (log_alpha.exp().detach() * (-log_prob - target_entropy).detach()).mean()


# ---------------------------------------------------------------- EMA

def su_loop_lerp(net, target, tau):
    with torch.no_grad():
        for p, t in zip(net.parameters(), target.parameters()):
            t.lerp_(p, tau)


def su_state_dict(net, target, tau):
    online, old = net.state_dict(), target.state_dict()
    target.load_state_dict({k: tau * online[k] + (1 - tau) * v for k, v in old.items()})


def su_data_mul_add(net, target, tau):
    for p, t in zip(net.parameters(), target.parameters()):
        t.data.mul_(1 - tau).add_(tau * p.data)


def su_swapped(net, target, tau):
    with torch.no_grad():
        for p, t in zip(net.parameters(), target.parameters()):
            t.copy_((1 - tau) * p + tau * t)


def su_updates_online(net, target, tau):
    soft_update(target, net, tau)


def su_rebinds(net, target, tau):
    for p, t in zip(net.parameters(), target.parameters()):
        t = tau * p + (1 - tau) * t  # noqa: F841 - the mistake: a new tensor, the target untouched


def su_returns_copy(net, target, tau):
    import copy

    new = copy.deepcopy(target)
    soft_update(net, new, tau)
    return new


def su_weights_only(net, target, tau):
    with torch.no_grad():
        for (name, p), t in zip(net.named_parameters(), target.parameters()):
            if name.endswith("weight"):
                t.lerp_(p, tau)


def su_without_no_grad(net, target, tau):
    for p, t in zip(net.parameters(), target.parameters()):
        t.mul_(1 - tau).add_(tau * p)


def su_copy(net, target, tau):
    with torch.no_grad():
        for p, t in zip(net.parameters(), target.parameters()):
            t.copy_(p)


def su_tau_on_both(net, target, tau):
    with torch.no_grad():
        for p, t in zip(net.parameters(), target.parameters()):
            t.copy_(tau * (p + t))


CORRECT = {
    "check_tanh_gaussian": [tanh_gaussian, tg_distributions, tg_stable_softplus, tg_transformed],
    "check_sac_target": [sac_target, st_stack_min, st_no_grad, st_where_terminated],
    "check_actor_loss": [actor_loss, al_minimum, al_expanded, al_float_alpha],
    "check_alpha_loss": [alpha_loss, tl_negated, tl_mean_first, tl_entropy_form],
    "check_soft_update": [soft_update, su_loop_lerp, su_state_dict, su_data_mul_add],
}

WRONG = [
    ("check_tanh_gaussian", tg_no_tanh_correction, "log N(u) alone"),
    ("check_tanh_gaussian", tg_correction_added, "the tanh correction added"),
    ("check_tanh_gaussian", tg_not_summed, "sum over the action dims with keepdim=True"),
    ("check_tanh_gaussian", tg_summed_without_keepdim, "keep the summed dim"),
    ("check_tanh_gaussian", tg_no_constant, "without the constant -0.5 log(2 pi)"),
    ("check_tanh_gaussian", tg_constant_once, "counted once, not once per action dimension"),
    ("check_tanh_gaussian", tg_mean_over_dims, "the mean over the action dimensions"),
    ("check_tanh_gaussian", tg_log_variance, "-2 log_std (the log-variance)"),
    ("check_tanh_gaussian", tg_std_is_log_std, "the std is exp(log_std)"),
    ("check_tanh_gaussian", tg_exact_without_guard, "log_prob is not finite"),
    ("check_tanh_gaussian", tg_detached, "not differentiable"),
    ("check_tanh_gaussian", tg_detached_correction, "the gradient with respect to mu differs"),
    ("check_tanh_gaussian", tg_log_normal_at_detached_u, "log N computed at a detached u"),
    ("check_tanh_gaussian", tg_deterministic_action, "the deterministic action"),
    ("check_tanh_gaussian", tg_fresh_noise, "with the given noise"),
    ("check_sac_target", st_max_of_critics, "max instead of min"),
    ("check_sac_target", st_ignores_not_done, "must not bootstrap"),
    ("check_sac_target", st_done_instead_of_not_done, "(1 - not_done)"),
    ("check_sac_target", st_entropy_sign, "- alpha * log pi"),
    ("check_sac_target", st_one_critic, "next_q1 alone"),
    ("check_sac_target", st_mean_of_critics, "the mean of the two critics"),
    ("check_sac_target", st_no_discount, "no discount"),
    ("check_sac_target", st_entropy_outside, "outside the bootstrap"),
    ("check_sac_target", st_discounted_reward, "the discount applied to the reward too"),
    ("check_sac_target", st_min_without_keepdim, "without keepdim=True"),
    ("check_sac_target", st_batch_mean, "one target per transition"),
    ("check_actor_loss", al_alpha_not_detached, "gradient flows into log_alpha"),
    ("check_actor_loss", al_max, "max instead of min"),
    ("check_actor_loss", al_sign_flipped, "the sign flipped"),
    ("check_actor_loss", al_entropy_sign, "- alpha * log pi: the entropy term"),
    ("check_actor_loss", al_no_entropy, "no entropy term"),
    ("check_actor_loss", al_q1_only, "q1 alone"),
    ("check_actor_loss", al_sum, "the sum over the batch"),
    ("check_actor_loss", al_log_prob_detached, "no gradient reaches log_prob"),
    ("check_actor_loss", al_q_detached, "no gradient reaches q1"),
    ("check_actor_loss", al_not_reduced, "take the mean over the batch"),
    ("check_alpha_loss", tl_sign_flipped, "the sign flipped"),
    ("check_alpha_loss", tl_log_alpha, "log_alpha in place of alpha"),
    ("check_alpha_loss", tl_target_sign, "target_entropy with the wrong sign"),
    ("check_alpha_loss", tl_no_target, "no target entropy"),
    ("check_alpha_loss", tl_sum, "the sum over the batch"),
    ("check_alpha_loss", tl_log_prob_not_detached, "must not train the policy"),
    ("check_alpha_loss", tl_alpha_detached, "not differentiable in log_alpha"),
    ("check_soft_update", su_swapped, "the paper's Eq. (EMA) as printed, with the weights swapped"),
    ("check_soft_update", su_updates_online, "net (the online network) was changed"),
    ("check_soft_update", su_rebinds, "rebinding a loop variable changes nothing"),
    ("check_soft_update", su_returns_copy, "returning a new module"),
    ("check_soft_update", su_weights_only, "parameters were not updated"),
    ("check_soft_update", su_without_no_grad, "under torch.no_grad()"),
    ("check_soft_update", su_copy, "a copy of net: tau is the fraction"),
    ("check_soft_update", su_tau_on_both, "tau * (net + target)"),
]


# ---------------------------------------------------------------- new slips and rewrites

def tg_unscaled_square(mu, log_std, noise):
    """log N with (u - mu)^2 not divided by the variance: right at log_std = 0 (the first case)."""
    u = mu + noise * log_std.exp()
    a = torch.tanh(u)
    gauss = -0.5 * (u - mu) ** 2 - log_std - 0.5 * LOG_2PI
    return a, (gauss - torch.log(1 - a ** 2 + 1e-6)).sum(-1, keepdim=True)


def tg_centred_on_zero(mu, log_std, noise):
    """log N around 0 instead of mu: right at mu = 0 (the first case)."""
    u = mu + noise * log_std.exp()
    a = torch.tanh(u)
    gauss = -0.5 * (u / log_std.exp()) ** 2 - log_std - 0.5 * LOG_2PI
    return a, (gauss - torch.log(1 - a ** 2 + 1e-6)).sum(-1, keepdim=True)


def tg_plus_log_std(mu, log_std, noise):
    a = torch.tanh(mu + noise * log_std.exp())
    return a, (-0.5 * noise ** 2 + log_std - 0.5 * LOG_2PI - torch.log(1 - a ** 2 + 1e-6)).sum(-1, keepdim=True)


def tg_correction_of_u_unguarded(mu, log_std, noise):
    """log(1 - u^2): NaN wherever |u| > 1, a wrong formula (no epsilon would fix it)."""
    u = mu + noise * log_std.exp()
    return torch.tanh(u), (_normal(noise, log_std) - torch.log(1 - u ** 2)).sum(-1, keepdim=True)


def tg_normal_log_prob_of_u(mu, log_std, noise):
    """Correct: Normal(mu, std).log_prob(u) of the attached u, the correction in the stable form."""
    u = mu + noise * log_std.exp()
    correction = 2 * (math.log(2) - u - F.softplus(-2 * u))
    return torch.tanh(u), (Normal(mu, log_std.exp()).log_prob(u) - correction).sum(-1, keepdim=True)


def tg_variance_form(mu, log_std, noise):
    """Correct: written with the variance, -0.5 (u - mu)^2 / var - 0.5 log var."""
    u = mu + noise * log_std.exp()
    a = torch.tanh(u)
    var = torch.exp(2 * log_std)
    gauss = -0.5 * (u - mu) ** 2 / var - 0.5 * torch.log(var) - 0.5 * LOG_2PI
    return a, (gauss - torch.log((1 - a.pow(2)).clamp(min=0) + 1e-6)).sum(-1, keepdim=True)


CORRECT["check_tanh_gaussian"] += [tg_normal_log_prob_of_u, tg_variance_form]

WRONG += [
    ("check_tanh_gaussian", tg_unscaled_square, "not divided by the variance in log N"),
    ("check_tanh_gaussian", tg_centred_on_zero, "log N of u around 0"),
    ("check_tanh_gaussian", tg_plus_log_std, "+ log_std in log N"),
    ("check_tanh_gaussian", tg_correction_of_u_unguarded, "the correction log(1 - u^2) of u itself"),
]

# Once: "part of the path is detached" (case 1 hides them), or "add 1e-6" for a wrong formula.
MISLEADING = [
    ("check_tanh_gaussian", tg_unscaled_square, "not divided by the variance", ["detached"]),
    ("check_tanh_gaussian", tg_centred_on_zero, "around 0", ["detached"]),
    ("check_tanh_gaussian", tg_log_variance, "-2 log_std", ["detached"]),
    ("check_tanh_gaussian", tg_correction_of_u_unguarded, "of u itself", ["add 1e-6"]),
]


def tg_action_only(mu, log_std, noise):
    return tanh_gaussian(mu, log_std, noise)[0]


WRONG += [("check_tanh_gaussian", tg_action_only,
           "expected a pair (action, log_prob), got one Tensor; return action, log_prob")]

test_accepts, test_rejects = both_directions(CORRECT, WRONG)
test_not_misleading = never_says(MISLEADING)


def test_the_saturated_case_really_saturates():
    """The check's saturated case reaches |u| where tanh(u) == 1 in float32."""
    from minivitrl.checks.lesson04 import _tanh_gaussian_cases
    from minivitrl.checks._harness import generator

    *_, (case, mu, log_std, noise) = _tanh_gaussian_cases(generator())
    assert "saturated" in case and (torch.tanh(mu + noise * log_std.exp()).abs() == 1).any()


def test_ema_pairs_differ_before_the_update():
    from minivitrl.checks.lesson04 import _ema_pairs
    from minivitrl.checks._harness import generator

    for case, net, target, tau in _ema_pairs(generator()):
        assert isinstance(net, nn.Module)
        assert all(not torch.equal(p, t) for p, t in zip(net.parameters(), target.parameters())), case
