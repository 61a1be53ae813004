"""Lesson 05's checks, both ways: who owns which parameters, and RAD's two crops."""
import torch

from _checks import both_directions, never_says
from minivitrl import random_crop
from minivitrl.augment import center_crop
from minivitrl.sac import crop_pair, optimizer_params


# ---------------------------------------------------------------- optimiser ownership

def op_named(agent):
    """By name: everything of the critic and the encoder, then the actor's."""
    groups = {"critic": [], "actor": [], "alpha": []}
    for name, p in agent.named_parameters():
        owner = name.split(".")[0]
        if owner in ("critic", "encoder"):
            groups["critic"].append(p)
        elif owner in ("actor", "actor_projection"):
            groups["actor"].append(p)
        elif owner == "log_alpha":
            groups["alpha"].append(p)
    return groups


def op_generators(agent):
    import itertools

    return {"alpha": (agent.log_alpha,),
            "actor": itertools.chain(agent.actor_projection.parameters(), agent.actor.parameters()),
            "critic": itertools.chain(agent.encoder.parameters(), agent.critic.parameters())}


def op_from_the_agents_optimisers(agent):
    """Read off the optimisers the agent built (from the library's own optimizer_params)."""
    opts = agent.optimizers()
    return {name: [p for g in opts[name].param_groups for p in g["params"]] for name in ("critic", "actor", "alpha")}


def op_encoder_in_actor(agent):
    return {"critic": [*agent.critic.parameters(), *agent.encoder.parameters()],
            "actor": [*agent.actor.parameters(), *agent.actor_projection.parameters(), *agent.encoder.parameters()],
            "alpha": [agent.log_alpha]}


def op_encoder_nowhere(agent):
    return {"critic": list(agent.critic.parameters()),
            "actor": [*agent.actor.parameters(), *agent.actor_projection.parameters()],
            "alpha": [agent.log_alpha]}


def op_no_actor_projection(agent):
    return {"critic": [*agent.critic.parameters(), *agent.encoder.parameters()],
            "actor": list(agent.actor.parameters()), "alpha": [agent.log_alpha]}


def op_critics_projection_for_actor(agent):
    return {"critic": [*agent.critic.parameters(), *agent.encoder.parameters()],
            "actor": [*agent.actor.parameters(), *agent.encoder.fc.parameters(), *agent.encoder.ln.parameters()],
            "alpha": [agent.log_alpha]}


def op_actor_projection_in_critic(agent):
    return {"critic": [*agent.critic.parameters(), *agent.encoder.parameters(), *agent.actor_projection.parameters()],
            "actor": [*agent.actor.parameters(), *agent.actor_projection.parameters()], "alpha": [agent.log_alpha]}


def op_critic_in_actor(agent):
    groups = optimizer_params(agent)
    groups["actor"] += list(agent.critic.parameters())
    return groups


def op_targets_in_critic(agent):
    groups = optimizer_params(agent)
    groups["critic"] += [*agent.critic_target.parameters(), *agent.encoder_target.parameters()]
    return groups


def op_alpha_tensor(agent):
    groups = optimizer_params(agent)
    groups["alpha"] = [agent.alpha]
    return groups


def op_log_alpha_in_actor(agent):
    groups = optimizer_params(agent)
    groups["actor"].append(agent.log_alpha)
    return groups


def op_encoder_twice(agent):
    groups = optimizer_params(agent)
    groups["critic"] += list(agent.encoder.fc.parameters()) if hasattr(agent.encoder, "fc") and \
        list(agent.encoder.fc.parameters()) else list(agent.critic.q1.parameters())
    return groups


def op_cnn_only(agent):
    """Names the CNN's layers one by one: right for RAD, not for every encoder."""
    enc = agent.encoder
    parts = [getattr(enc, n) for n in ("convs", "fc", "ln") if hasattr(enc, n)]
    return {"critic": [*agent.critic.parameters(), *(p for m in parts for p in m.parameters())],
            "actor": [*agent.actor.parameters(), *agent.actor_projection.parameters()], "alpha": [agent.log_alpha]}


def op_list_of_lists(agent):
    return [list(agent.critic.parameters()), list(agent.actor.parameters()), [agent.log_alpha]]


# ---------------------------------------------------------------- RAD's two crops

def cp_one_batch(obs, next_obs, size=84, generator=None):
    """Both batches cropped in one call, stacked on the batch axis: independent offsets too."""
    both = random_crop(torch.cat([obs, next_obs]), size, generator)
    return both[: len(obs)], both[len(obs):]


def cp_own_gather(obs, next_obs, size=84, generator=None):
    def crop(x):
        b, _, h, w = x.shape
        dy = torch.randint(0, h - size + 1, (b,), generator=generator)
        dx = torch.randint(0, w - size + 1, (b,), generator=generator)
        return x.unfold(2, size, 1).unfold(3, size, 1)[torch.arange(b), :, dy, dx]
    return crop(obs), crop(next_obs)


def cp_next_first(obs, next_obs, size=84, generator=None):
    """Draws next_obs's crop first: another order of the same independent draws."""
    n = random_crop(next_obs, size, generator)
    return random_crop(obs, size, generator), n


def cp_only_obs(obs, next_obs, size=84, generator=None):
    return random_crop(obs, size, generator), next_obs


def cp_centre_next(obs, next_obs, size=84, generator=None):
    return random_crop(obs, size, generator), center_crop(next_obs, size)


def cp_same_window(obs, next_obs, size=84, generator=None):
    both = random_crop(torch.cat([obs, next_obs], 1), size, generator)
    return both[:, : obs.shape[1]], both[:, obs.shape[1]:]


def cp_swapped(obs, next_obs, size=84, generator=None):
    a, n = crop_pair(obs, next_obs, size, generator)
    return n, a


def cp_obs_twice(obs, next_obs, size=84, generator=None):
    return random_crop(obs, size, generator), random_crop(obs, size, generator)


def cp_ignores_generator(obs, next_obs, size=84, generator=None):
    return random_crop(obs, size), random_crop(next_obs, size)


def cp_reused_state(obs, next_obs, size=84, generator=None):
    """The generator's state reset between the two crops: the same offsets twice."""
    state = generator.get_state()
    a = random_crop(obs, size, generator)
    generator.set_state(state)
    return a, random_crop(next_obs, size, generator)


def cp_float(obs, next_obs, size=84, generator=None):
    return tuple(x.float() for x in crop_pair(obs, next_obs, size, generator))


def cp_shifted_next(obs, next_obs, size=84, generator=None):
    """next_obs's offsets follow obs's: each uniform, not independent."""
    b, _, h, w = obs.shape
    dy = torch.randint(0, h - size + 1, (b,), generator=generator)
    dx = torch.randint(0, w - size + 1, (b,), generator=generator)
    n = h - size + 1

    def take(x, y, z):
        return x.unfold(2, size, 1).unfold(3, size, 1)[torch.arange(b), :, y, z]
    return take(obs, dy, dx), take(next_obs, (dy + 1) % n, dx)


CORRECT = {
    "check_optimizer_params": [optimizer_params, op_named, op_generators, op_from_the_agents_optimisers],
    "check_crop_pair": [crop_pair, cp_one_batch, cp_own_gather, cp_next_first],
}

WRONG = [
    ("check_optimizer_params", op_encoder_in_actor, "the actor optimiser holds agent.encoder (the actor reads "
                                                    "the trunk detached"),
    ("check_optimizer_params", op_encoder_nowhere, "the critic optimiser lacks agent.encoder (the critic's loss is what "
                                                   "trains the encoder"),
    ("check_optimizer_params", op_no_actor_projection, "the actor optimiser lacks agent.actor_projection"),
    ("check_optimizer_params", op_critics_projection_for_actor, "encoder.fc and encoder.ln are the critic's "
                                                                "projection"),
    ("check_optimizer_params", op_actor_projection_in_critic, "the critic optimiser holds agent.actor_projection"),
    ("check_optimizer_params", op_critic_in_actor, "the actor optimiser holds agent.critic"),
    ("check_optimizer_params", op_targets_in_critic, "the EMA targets are in no optimiser"),
    ("check_optimizer_params", op_alpha_tensor, "agent.alpha = log_alpha.exp()"),
    ("check_optimizer_params", op_log_alpha_in_actor, "log_alpha has its own optimiser"),
    ("check_optimizer_params", op_encoder_twice, "appears twice"),
    ("check_optimizer_params", op_cnn_only, "all of agent.encoder.parameters(), whatever the encoder's layers"),
    ("check_optimizer_params", op_list_of_lists, "expected a dict with the keys ['actor', 'alpha', 'critic']"),
    ("check_crop_pair", cp_only_obs, "next_obs came back 100x100: crop it too"),
    ("check_crop_pair", cp_centre_next, "next_obs has the centre crop"),
    ("check_crop_pair", cp_same_window, "the same window in every sample"),
    ("check_crop_pair", cp_reused_state, "the same window in every sample"),
    ("check_crop_pair", cp_swapped, "the crops come back swapped"),
    ("check_crop_pair", cp_obs_twice, "both crops come from obs"),
    ("check_crop_pair", cp_ignores_generator, "pass it to both random_crop calls"),
    ("check_crop_pair", cp_float, "expected dtype torch.uint8"),
    ("check_crop_pair", cp_shifted_next, "the offsets of obs and next_obs depend on each other"),
]


# ---------------------------------------------------------------- called without a generator

def cp_centre_without_generator(obs, next_obs, size=84, generator=None):
    """Random crops only when a generator is given: the agent's update passes none."""
    if generator is None:
        return center_crop(obs, size), center_crop(next_obs, size)
    return random_crop(obs, size, generator), random_crop(next_obs, size, generator)


def cp_numpy_without_generator(obs, next_obs, size=84, generator=None):
    """Without a generator, offsets from NumPy: random, but torch.manual_seed does not fix them."""
    import numpy as np
    if generator is None:
        generator = torch.Generator().manual_seed(int(np.random.default_rng().integers(2 ** 31)))
    return random_crop(obs, size, generator), random_crop(next_obs, size, generator)


def cp_generator_required(obs, next_obs, size, generator):
    return random_crop(obs, size, generator), random_crop(next_obs, size, generator)


def cp_fixed_generator_without_one(obs, next_obs, size=84, generator=None):
    """Without a generator, a fresh one seeded 0 every call: the same crops at every update."""
    generator = generator or torch.Generator().manual_seed(0)
    return random_crop(obs, size, generator), random_crop(next_obs, size, generator)


def cp_default_generator(obs, next_obs, size=84, generator=None):
    """Correct: torch's global generator spelt out."""
    generator = torch.default_generator if generator is None else generator
    return random_crop(obs, size, generator), random_crop(next_obs, size, generator)


def cp_windows(obs, next_obs, size=84, generator=None):
    """Correct: one offset draw per batch and axis, windows by unfold."""
    def crop(x):
        b, _, h, w = x.shape
        dy = torch.randint(0, h - size + 1, (b,), generator=generator)
        dx = torch.randint(0, w - size + 1, (b,), generator=generator)
        return x.unfold(2, size, 1).unfold(3, size, 1)[torch.arange(b), :, dy, dx]
    return crop(obs), crop(next_obs)


CORRECT["check_crop_pair"] += [cp_default_generator, cp_windows]

WRONG += [
    ("check_crop_pair", cp_centre_without_generator, "got the centre crop: without a generator the crops must still "
                                                     "be random"),
    ("check_crop_pair", cp_numpy_without_generator, "not NumPy's or Python's"),
    ("check_crop_pair", cp_generator_required, "give generator the default None"),
    ("check_crop_pair", cp_fixed_generator_without_one, "different torch.manual_seed values gave identical crops"),
]

MISLEADING = [("check_crop_pair", cp_centre_without_generator, "training never augments", ["next_obs has the centre"])]


def cp_obs_only(obs, next_obs, size=84, generator=None):
    return crop_pair(obs, next_obs, size, generator)[0]


WRONG += [("check_crop_pair", cp_obs_only,
           "expected a pair (obs cropped, next_obs cropped), got one Tensor")]

test_accepts, test_rejects = both_directions(CORRECT, WRONG)
test_not_misleading = never_says(MISLEADING)
