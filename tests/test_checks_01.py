"""Lesson 01's checks, both ways: frame stacking, action repeat, terminated vs truncated."""
from collections import deque

import numpy as np

from _checks import both_directions
from minivitrl.envs import done_flags, repeat_step


# ---------------------------------------------------------------- frame stacking

def fs_library(frames, k):
    """The env's own rule: a deque of k frames, filled with the reset frame at reset."""
    window, out = deque([frames[0]] * k, maxlen=k), []
    for t, f in enumerate(frames):
        if t:
            window.append(f)
        out.append(np.concatenate(list(window)))
    return out


def fs_clamped_indices(frames, k):
    return [np.concatenate([frames[max(i, 0)] for i in range(t - k + 1, t + 1)]) for t in range(len(frames))]


def fs_padded_array(frames, k):
    padded = np.stack([frames[0]] * (k - 1) + list(frames))          # (k - 1 + T, 3, H, W)
    return [padded[t: t + k].reshape(-1, *frames[0].shape[1:]) for t in range(len(frames))]


def fs_running_list(frames, k):
    window, out = [frames[0]] * k, []
    for t, f in enumerate(frames):
        if t:
            window = window[1:] + [f]
        out.append(np.concatenate(window))
    return out


def fs_newest_first(frames, k):
    return [np.concatenate([frames[max(i, 0)] for i in range(t, t - k, -1)]) for t in range(len(frames))]


def fs_zero_padding(frames, k):
    zero = np.zeros_like(frames[0])
    return [np.concatenate([frames[i] if i >= 0 else zero for i in range(t - k + 1, t + 1)])
            for t in range(len(frames))]


def fs_negative_index(frames, k):
    return [np.concatenate([frames[i] for i in range(t - k + 1, t + 1)]) for t in range(len(frames))]


def fs_window_one_early(frames, k):
    return [np.concatenate([frames[max(i, 0)] for i in range(t - k, t)]) for t in range(len(frames))]


def fs_new_axis(frames, k):
    return [np.stack([frames[max(i, 0)] for i in range(t - k + 1, t + 1)]) for t in range(len(frames))]


def fs_one_frame_too_many(frames, k):
    return [np.concatenate([frames[max(i, 0)] for i in range(t - k, t + 1)]) for t in range(len(frames))]


def fs_float(frames, k):
    return [o.astype(np.float32) for o in fs_clamped_indices(frames, k)]


# ---------------------------------------------------------------- action repeat

def rs_while_loop(env, action, repeat):
    total, frames, ts = 0.0, 0, None
    while frames < repeat and (ts is None or not ts.last()):
        ts = env.step(action)
        total += ts.reward
        frames += 1
    return total, ts, frames


def rs_float32_sum(env, action, repeat):
    """Sums the per-frame rewards in float32: right to ~1e-7, not to 1e-15."""
    rewards = []
    for _ in range(repeat):
        ts = env.step(action)
        rewards.append(ts.reward)
        if ts.last():
            break
    return np.float32(np.sum(np.array(rewards, dtype=np.float32))), ts, len(rewards)


def rs_list_then_sum(env, action, repeat):
    steps = []
    while len(steps) < repeat:
        steps.append(env.step(action))
        if steps[-1].last():
            break
    return sum(ts.reward for ts in steps), steps[-1], len(steps)


def rs_last_frame_reward(env, action, repeat):
    for frames in range(1, repeat + 1):
        ts = env.step(action)
        if ts.last():
            break
    return ts.reward, ts, frames


def rs_mean_reward(env, action, repeat):
    rewards = []
    for _ in range(repeat):
        ts = env.step(action)
        rewards.append(ts.reward)
        if ts.last():
            break
    return float(np.mean(rewards)), ts, len(rewards)


def rs_no_early_stop(env, action, repeat):
    reward = 0.0
    for _ in range(repeat):
        ts = env.step(action)
        reward += ts.reward or 0.0
    return reward, ts, repeat


def rs_no_early_stop_crashes(env, action, repeat):
    reward = 0.0
    for _ in range(repeat):
        ts = env.step(action)
        reward += ts.reward
    return reward, ts, repeat


def rs_break_before_adding(env, action, repeat):
    reward, frames = 0.0, 0
    for _ in range(repeat):
        ts = env.step(action)
        frames += 1
        if ts.last():
            break
        reward += ts.reward
    return reward, ts, frames


def rs_returns_first_time_step(env, action, repeat):
    reward, frames, first = 0.0, 0, None
    for _ in range(repeat):
        ts = env.step(action)
        first = first or ts
        reward += ts.reward
        frames += 1
        if ts.last():
            break
    return reward, first, frames


def rs_counts_repeat(env, action, repeat):
    reward, _, frames = repeat_step(env, action, repeat)
    return reward, _, repeat


def rs_one_frame_too_many(env, action, repeat):
    reward, frames = 0.0, 0
    for _ in range(repeat + 1):
        ts = env.step(action)
        reward += ts.reward
        frames += 1
        if ts.last():
            break
    return reward, ts, frames


def rs_order(env, action, repeat):
    reward, ts, frames = repeat_step(env, action, repeat)
    return reward, frames, ts


# ---------------------------------------------------------------- terminated / truncated

def df_step_type(ts):
    import dm_env

    last = ts.step_type == dm_env.StepType.LAST
    return last and ts.discount == 0, last and ts.discount != 0


def df_numpy_flags(ts):
    return np.bool_(ts.last() and ts.discount == 0.0), np.bool_(ts.last() and ts.discount > 0.0)


def df_list_from_step_type(ts):
    last = ts.step_type.last()
    return [last and float(ts.discount) == 0.0, last and float(ts.discount) != 0.0]


def df_time_limit_terminates(ts):
    return ts.last(), False


def df_truncated_any_last(ts):
    return bool(ts.last() and ts.discount == 0.0), ts.last()


def df_swapped(ts):
    return tuple(reversed(done_flags(ts)))


def df_truncated_whenever_not_terminated(ts):
    terminated = bool(ts.last() and ts.discount == 0.0)
    return terminated, not terminated


def df_discount_below_one(ts):
    return bool(ts.last() and ts.discount < 1.0), bool(ts.last() and ts.discount == 1.0)


def df_discount_not_flags(ts):
    return (ts.discount == 0.0 if ts.last() else 0.0), ts.last() and ts.discount != 0.0


CORRECT = {
    "check_frame_stack": [fs_library, fs_clamped_indices, fs_padded_array, fs_running_list],
    "check_repeat_step": [repeat_step, rs_while_loop, rs_float32_sum, rs_list_then_sum],
    "check_done_flags": [done_flags, df_step_type, df_numpy_flags, df_list_from_step_type],
}

WRONG = [
    ("check_frame_stack", fs_newest_first, "newest first"),
    ("check_frame_stack", fs_zero_padding, "zero padding"),
    ("check_frame_stack", fs_negative_index, "negative i"),
    ("check_frame_stack", fs_window_one_early, "one frame too early"),
    ("check_frame_stack", fs_new_axis, "np.stack adds an axis"),
    ("check_frame_stack", fs_float, "should stay uint8"),
    ("check_frame_stack", fs_one_frame_too_many, "the stack holds k ="),
    ("check_repeat_step", rs_last_frame_reward, "the last frame's reward alone"),
    ("check_repeat_step", rs_mean_reward, "that is the mean"),
    ("check_repeat_step", rs_no_early_stop, "count the frames actually stepped and stop at time_step.last()"),
    ("check_repeat_step", rs_no_early_stop_crashes, "stepping a finished dm_control env restarts it"),
    ("check_repeat_step", rs_break_before_adding, "without the last frame's reward"),
    ("check_repeat_step", rs_returns_first_time_step, "it is the time step of frame 1 of 8: return the last one"),
    ("check_repeat_step", rs_counts_repeat, "count the frames actually stepped"),
    ("check_repeat_step", rs_one_frame_too_many, "one frame too many"),
    ("check_repeat_step", rs_order, "(reward, time_step, frames), in that order"),
    ("check_done_flags", df_time_limit_terminates, "a time limit (or any last step with discount > 0) is not"),
    ("check_done_flags", df_truncated_any_last, "never both"),
    ("check_done_flags", df_swapped, "(terminated, truncated), in that order"),
    ("check_done_flags", df_truncated_whenever_not_terminated, "only the last step of an episode"),
    ("check_done_flags", df_discount_below_one, "only discount == 0 is a terminal state"),
    ("check_done_flags", df_discount_not_flags, "a pair of booleans"),
]


# a function that returns too few values is told which ones were asked for

def rs_no_frame_count(env, action, repeat):
    reward, time_step, _ = repeat_step(env, action, repeat)
    return reward, time_step


def rs_list(env, action, repeat):
    return list(repeat_step(env, action, repeat))


CORRECT["check_repeat_step"] += [rs_list]
WRONG += [("check_repeat_step", rs_no_frame_count,
           "expected three values (reward, time_step, frames), got 2 value(s)")]

test_accepts, test_rejects = both_directions(CORRECT, WRONG)
