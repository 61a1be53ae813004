"""The frame-once replay buffer (minivitrl.replay): stacks rebuilt at sample time must be
exactly the env's stacks, never mix episodes (also after the ring wraps), and bootstrap
through truncations but not terminations."""
import re

import numpy as np
import pytest
import torch

from minivitrl import replay
from minivitrl.envs import make_env
from minivitrl.replay import ReplayBuffer

FRAME = (3, 2, 2)


def _frame(episode, t, counter):
    f = np.zeros(FRAME, np.uint8)
    f[0], f[1], f[2] = episode % 256, t, counter % 256
    return f


def _stack(frames, t, k=3):
    return np.concatenate([frames[max(0, t - i)] for i in range(k - 1, -1, -1)])


def play(buf, lengths, ends=None, frame_stack=3):
    """Feed synthetic episodes through `buf` exactly as the trainer does.

    Every frame encodes (episode, step in episode, global write counter); every transition
    has a unique action (its id). Returns the record of each transition and the write log
    (one entry per slot written: (episode, t, transition id or None for a reset frame)).
    """
    record, writes, counter, tid = {}, [], 0, 0
    for e, n in enumerate(lengths):
        end = "truncated" if ends is None else ends[e]
        frames = [_frame(e, 0, counter)]
        writes.append((e, 0, None))
        counter += 1
        for t in range(1, n + 1):
            frames.append(_frame(e, t, counter))
            counter += 1
            last = t == n
            terminated, truncated = last and end == "terminated", last and end == "truncated"
            obs, next_obs = _stack(frames, t - 1, frame_stack), _stack(frames, t, frame_stack)
            buf.add(obs, np.array([tid], np.float32), 0.5 * tid, next_obs, terminated, truncated)
            record[tid] = dict(obs=obs, next_obs=next_obs, reward=0.5 * tid,
                               not_done=0.0 if terminated else 1.0, episode=e, t=t)
            writes.append((e, t, tid))
            tid += 1
    return record, writes


def expected_ids(writes, capacity, frame_stack=3):
    """(ids whose frames are all still in the ring, ids that must be sampleable)."""
    kept = writes[-capacity:]
    kept_keys = {(e, t) for e, t, _ in kept}
    intact = {tid for e, t, tid in kept if tid is not None
              and all((e, max(0, t - k)) in kept_keys for k in range(frame_stack + 1))}
    # Once the ring has wrapped, the frame_stack oldest slots may be refused conservatively.
    oldest = {tid for _, _, tid in kept[:frame_stack]} if len(writes) >= capacity else set()
    return intact, intact - oldest


def sample_all(buf, n=4000, seed=0):
    g = torch.Generator().manual_seed(seed)
    return buf.sample(n, generator=g)


def check_batch(batch, record, frame_stack=3):
    """Every sampled item equals the recorded transition its action names; returns the ids."""
    assert (batch.action[:, 0] == batch.action[:, 0].round()).all()
    ids = batch.action[:, 0].long().tolist()
    recs = [record[tid] for tid in ids]
    np.testing.assert_array_equal(batch.obs.numpy(), np.stack([r["obs"] for r in recs]))
    np.testing.assert_array_equal(batch.next_obs.numpy(), np.stack([r["next_obs"] for r in recs]))
    np.testing.assert_array_equal(batch.reward[:, 0].numpy(), [r["reward"] for r in recs])
    np.testing.assert_array_equal(batch.not_done[:, 0].numpy(), [r["not_done"] for r in recs])
    if frame_stack > 1:
        # Never two episodes in one stack: channel 0 of every frame is the episode id.
        episodes = torch.cat([batch.obs[:, ::3, 0, 0], batch.next_obs[:, ::3, 0, 0]], dim=1)
        expected = torch.tensor([r["episode"] % 256 for r in recs], dtype=torch.uint8)
        assert (episodes == expected[:, None]).all()
    return set(ids)


def test_sampled_stacks_equal_the_recorded_stacks():
    buf = ReplayBuffer(FRAME, 1, capacity=200)
    record, writes = play(buf, [7, 1, 2, 5])
    assert len(buf) == len(record) == 15
    batch = sample_all(buf)
    assert batch.obs.dtype == torch.uint8 and batch.obs.shape == (4000, 9, 2, 2)
    assert batch.next_obs.shape == (4000, 9, 2, 2)
    assert batch.action.shape == (4000, 1) and batch.reward.shape == batch.not_done.shape == (4000, 1)
    assert batch.reward.dtype == batch.not_done.dtype == torch.float32
    assert check_batch(batch, record) == set(record)  # every transition, none missing


def test_first_transitions_of_an_episode_repeat_the_reset_frame():
    buf = ReplayBuffer(FRAME, 1, capacity=50)
    record, _ = play(buf, [4])
    f0, f1, f2 = (_frame(0, t, t) for t in range(3))
    np.testing.assert_array_equal(record[0]["obs"], np.concatenate([f0, f0, f0]))
    np.testing.assert_array_equal(record[0]["next_obs"], np.concatenate([f0, f0, f1]))
    np.testing.assert_array_equal(record[1]["next_obs"], np.concatenate([f0, f1, f2]))
    check_batch(sample_all(buf), record)


@pytest.mark.parametrize("capacity", [5, 6, 9, 13, 17])
@pytest.mark.parametrize("lengths", [[6, 3, 8, 1, 5, 4], [2, 2, 2, 2, 2, 2, 2], [20, 3]])
def test_wrap_around_never_mixes_episodes(capacity, lengths):
    buf = ReplayBuffer(FRAME, 1, capacity=capacity)
    record, writes = play(buf, lengths)
    assert len(writes) > capacity  # the ring wrapped
    intact, required = expected_ids(writes, capacity)
    assert len(required) <= len(buf) <= len(intact)
    seen = check_batch(sample_all(buf), record)
    assert required <= seen <= intact


def test_wrap_around_part_way_through_an_episode():
    buf = ReplayBuffer(FRAME, 1, capacity=10)
    record, writes = play(buf, [30])
    intact, required = expected_ids(writes, 10)
    seen = check_batch(sample_all(buf), record)
    assert required <= seen <= intact
    assert max(seen) == 29 and min(seen) >= 21  # only the newest transitions survive


def test_truncated_bootstraps_terminated_does_not():
    buf = ReplayBuffer(FRAME, 1, capacity=100)
    record, _ = play(buf, [3, 4, 2], ends=["terminated", "truncated", "terminated"])
    batch = sample_all(buf)
    check_batch(batch, record)
    not_done = {int(a): nd for a, nd in zip(batch.action[:, 0].tolist(), batch.not_done[:, 0].tolist())}
    assert not_done[2] == 0.0          # episode 0 ended by termination
    assert not_done[6] == 1.0          # episode 1 ended by the time limit
    assert not_done[8] == 0.0
    assert all(not_done[i] == 1.0 for i in (0, 1, 3, 4, 5, 7))


def test_sampling_an_empty_buffer_and_tiny_capacities_fail_clearly():
    buf = ReplayBuffer(FRAME, 1, capacity=10)
    with pytest.raises(ValueError, match="no transition"):
        buf.sample(4)
    with pytest.raises(ValueError, match="capacity"):
        ReplayBuffer(FRAME, 1, capacity=4)  # must exceed frame_stack + 1


def test_state_dict_round_trip_samples_identically():
    buf = ReplayBuffer(FRAME, 1, capacity=12)
    record, _ = play(buf, [5, 9])
    other = ReplayBuffer(FRAME, 1, capacity=12)
    other.load_state_dict(buf.state_dict())
    a, b = sample_all(buf, 500, seed=3), sample_all(other, 500, seed=3)
    for x, y in zip((a.obs, a.action, a.reward, a.next_obs, a.not_done),
                    (b.obs, b.action, b.reward, b.next_obs, b.not_done)):
        assert torch.equal(x, y)
    # Both continue the same way: the next episode goes to the same slots.
    record2, _ = play(buf, [3])
    play(other, [3])
    assert torch.equal(buf.frames, other.frames) and torch.equal(buf.step_in_episode, other.step_in_episode)


# --- a real environment -----------------------------------------------------------------

def _real_episodes(env, buf, episodes, rng):
    record = {}
    for _ in range(episodes):
        obs, _ = env.reset()
        done = False
        while not done:
            a = rng.uniform(-1, 1, env.action_dim).astype(np.float32)
            next_obs, r, term, trunc, _ = env.step(a)
            buf.add(obs, a, r, next_obs, term, trunc)
            key = tuple(a.tolist())
            assert key not in record
            record[key] = dict(obs=obs.copy(), next_obs=next_obs.copy(), reward=np.float32(r),
                               not_done=0.0 if term else 1.0, last=term or trunc)
            obs, done = next_obs, term or trunc
    return record


@pytest.mark.parametrize("capacity", [100, 16])
def test_real_env_stacks_match_exactly(capacity):
    env = make_env("cartpole-swingup", 0, action_repeat=100)  # 10 agent steps per episode
    buf = ReplayBuffer.for_env(env, capacity)
    assert buf.frame_shape == (3, 100, 100) and buf.frame_stack == 3
    record = _real_episodes(env, buf, 3, np.random.default_rng(1))
    assert len(record) == 30
    batch = sample_all(buf, 500)
    keys = [tuple(a) for a in batch.action.tolist()]
    assert (batch.not_done == 1.0).all()  # the time limit truncates: always bootstrap
    seen = {}
    for i, key in enumerate(keys):
        seen.setdefault(key, i)
    for key, i in seen.items():  # every distinct transition sampled, compared in full
        rec = record[key]
        np.testing.assert_array_equal(batch.obs[i].numpy(), rec["obs"])
        np.testing.assert_array_equal(batch.next_obs[i].numpy(), rec["next_obs"])
        assert batch.reward[i, 0].item() == rec["reward"]
    # Items of the same transition are identical wherever they were drawn.
    first = torch.tensor([seen[k] for k in keys])
    assert torch.equal(batch.obs, batch.obs[first]) and torch.equal(batch.next_obs, batch.next_obs[first])
    if capacity == 100:
        assert len(seen) == 30 == len(buf)
    else:
        # 33 slots written into 16: the newest 12..16 transitions survive, the last episode's
        # final transition (the truncation) among them.
        assert 12 <= len(seen) <= 16
        last_key = [k for k, r in record.items() if r["last"]][-1]
        assert last_key in seen


def test_state_buffer_gives_obs_and_next_obs():
    env = make_env("cartpole-swingup", 0, pixels=False, action_repeat=100)
    buf = ReplayBuffer.for_env(env, 25)
    assert buf.frame_stack == 1 and buf.frames.dtype == torch.float32
    assert buf.frames.shape == (25, 5)
    record = _real_episodes(env, buf, 3, np.random.default_rng(2))  # 33 writes: wraps
    batch = sample_all(buf, 2000)
    assert batch.obs.shape == (2000, 5) and batch.obs.dtype == torch.float32
    seen = set()
    for i in range(batch.obs.shape[0]):
        key = tuple(batch.action[i].tolist())
        seen.add(key)
        np.testing.assert_array_equal(batch.obs[i].numpy(), record[key]["obs"])
        np.testing.assert_array_equal(batch.next_obs[i].numpy(), record[key]["next_obs"])
    assert len(seen) >= 20


# --- memory -----------------------------------------------------------------------------

def test_one_frame_per_slot():
    buf = ReplayBuffer((3, 100, 100), 6, capacity=1000)
    assert buf.frames.dtype == torch.uint8
    assert tuple(buf.frames.shape) == (1000, 3, 100, 100)
    assert buf.frames.element_size() * buf.frames.nelement() == 1000 * 30_000
    per_slot = buf.nbytes / 1000
    assert 30_000 <= per_slot < 30_100  # the frame plus action, reward, flags
    gb_100k = per_slot * 100_000 / 1e9
    rad_gb = 100_000 * 2 * 9 * 100 * 100 / 1e9  # RAD: obs + next_obs stacks
    assert gb_100k == pytest.approx(3.0, abs=0.01)
    assert rad_gb == pytest.approx(18.0) and rad_gb / gb_100k > 5.9


def test_refuses_a_capacity_that_does_not_fit(monkeypatch):
    monkeypatch.setattr(replay, "available_memory", lambda: 10 * 2**20)  # 10 MiB free
    with pytest.raises(MemoryError) as err:
        ReplayBuffer((3, 100, 100), 1, capacity=1000)  # ~29 MiB
    message = str(err.value)
    assert "1,000" in message and "GiB" in message
    suggested = int(re.search(r"at most ([\d,]+)", message).group(1).replace(",", ""))
    assert 0 < suggested < 1000
    buf = ReplayBuffer((3, 100, 100), 1, capacity=suggested)  # the suggestion does fit
    assert buf.nbytes <= 10 * 2**20
    with pytest.raises(MemoryError):
        ReplayBuffer((3, 100, 100), 1, capacity=suggested + 20)


def test_unknown_free_memory_does_not_block(monkeypatch):
    monkeypatch.setattr(replay, "available_memory", lambda: None)
    assert ReplayBuffer((3, 10, 10), 1, capacity=10).capacity == 10


def test_available_memory_reads_the_os():
    free = replay.available_memory()
    assert free is None or free > 0
