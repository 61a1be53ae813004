"""Checks for exercises 01: frame stacking, action repeat, terminated vs truncated."""
from __future__ import annotations

import functools
import math

import numpy as np

from ..envs import done_flags, repeat_step
from ._data import cartpole_observations
from ._harness import SEED, check, fmt, fmt_pair

TASK = ("cartpole", "swingup")  # dm_control's names of the course's "cartpole-swingup"


def _stacks(frames, k, pick):
    """o_t = [frames[pick(i)] for i = t-k+1..t], concatenated on channels."""
    return [np.concatenate([frames[pick(i, t)] for i in range(t - k + 1, t + 1)]) for t in range(len(frames))]


def _frame_stack_variants(frames, k) -> dict:
    zero = np.zeros_like(frames[0])
    n = len(frames)
    return {
        "newest first: the stack is oldest first, the newest frame last":
            [np.concatenate([frames[max(i, 0)] for i in range(t, t - k, -1)]) for t in range(n)],
        "zero padding at the start: repeat the episode's first frame instead, as the env does at reset":
            [np.concatenate([frames[i] if i >= 0 else zero for i in range(t - k + 1, t + 1)]) for t in range(n)],
        "frames[i] with a negative i, which Python reads from the end of the episode: clamp with max(i, 0)":
            _stacks(frames, k, lambda i, t: i % len(frames)),
        "the window one frame too early (frames t-k..t-1): the stack ends with frame t itself":
            _stacks(frames, k, lambda i, t: max(i - 1, 0)),
    }


def _names(obs, frames) -> str:
    """Which frames (f0, f1, ...) a stacked observation holds, e.g. '[f0, f0, f1]'."""
    names = []
    for i in range(0, obs.shape[0], 3):
        block = obs[i: i + 3]
        match = [j for j, f in enumerate(frames) if f.shape == block.shape and np.array_equal(f, block)]
        names.append(f"f{match[0]}" if match else ("zeros" if not block.any() else "?"))
    return "[" + ", ".join(names) + "]"


@check("frame stacking")
def check_frame_stack(chk) -> None:
    """fn(frames, k) -> list of observations: o_t stacks frames t-k+1..t on channels,
    oldest first, repeating the episode's first frame where t-k+1 < 0.

    Compared with the observations the library's env returned on real cartpole-swingup
    episodes for k = 4, 3, 2, plus k = 1 and a one-frame episode."""
    cases = []
    for k in (3, 2, 4):
        observations = cartpole_observations(k)
        frames = [o[-3:] for o in observations]
        cases.append((f"a real episode of {len(frames)} frames with k={k}", frames, k, list(observations)))
    frames = cases[0][1]
    cases.append(("the same episode with k=1", frames, 1, [f for f in frames]))
    cases.append(("an episode holding only its reset frame, k=3", frames[:1], 3, [np.concatenate([frames[0]] * 3)]))
    for case, frames, k, want in cases:
        ran, got = chk.call(case, [f.copy() for f in frames], k)
        if not ran:
            continue
        try:
            got = [np.asarray(o) for o in got]
        except TypeError:
            chk.fail(case, f"expected a list of arrays, got {type(got).__name__}")
            continue
        if len(got) != len(want):
            chk.fail(case, f"expected {len(want)} observations (one per frame), got {len(got)}")
            continue
        if all(g.shape == w.shape and g.dtype == w.dtype and np.array_equal(g, w) for w, g in zip(want, got)):
            chk.ok()
            continue
        hint = next((f"; it looks like {d}" for d, v in _frame_stack_variants(frames, k).items()
                     if all(a.shape == b.shape and np.array_equal(a, b) for a, b in zip(got, v))), "")
        for t, (w, g) in enumerate(zip(want, got)):
            if g.shape != w.shape:
                extra = ""
                if g.shape == (k, *frames[0].shape):
                    extra = " (np.stack adds an axis: concatenate the frames on the channel axis)"
                elif g.shape[1:] == w.shape[1:] and g.shape[0] % 3 == 0:
                    extra = f" ({g.shape[0] // 3} frames: the stack holds k = {k})"
                chk.fail(case, f"observation {t} should have shape {w.shape} (k frames of 3 channels on "
                         f"the channel axis), got {g.shape}{extra}")
                break
            if g.dtype != w.dtype:
                chk.fail(case, f"observation {t} should stay {w.dtype}, got {g.dtype}")
                break
            if not np.array_equal(g, w):
                chk.fail(case, f"observation {t} should hold frames {_names(w, frames)}, got "
                         f"{_names(g, frames)}{hint}")
                break


def _close_reward(got, want) -> bool:
    """Float64 sums agree to ~1e-15; a float32 sum to ~1e-7 of the total."""
    return math.isclose(float(got), want, rel_tol=1e-5, abs_tol=1e-9)


def _same_time_step(a, b) -> bool:
    return (a.step_type == b.step_type and a.reward == b.reward and a.discount == b.discount
            and all(np.array_equal(a.observation[k], b.observation[k]) for k in b.observation))


@check("action repeat")
def check_repeat_step(chk) -> None:
    """fn(dm_env, action, repeat) -> (reward, time_step, frames): step a raw dm_control env
    up to `repeat` frames with the same action, summing rewards, stopping early at the
    episode's last frame; time_step is the last one stepped, frames how many were stepped.

    Compared step by step with `envs.repeat_step` on copies of a real cartpole-swingup task:
    20 agent steps at repeat 8, 5 at repeat 1, and a whole episode at repeat 3, whose last
    agent step has a single frame left (1000 = 333 x 3 + 1)."""
    for repeat, n_steps in ((8, 20), (1, 5), (3, 334)):
        if _repeat_case(chk, repeat, n_steps):
            chk.ok()


@functools.lru_cache(maxsize=None)
def _raw_envs():
    """Three raw dm_control cartpole-swingup tasks (loading one takes ~0.25 s) and the state
    of their task RNG, which sets the initial state of the next episode."""
    from dm_control import suite

    envs = tuple(suite.load(*TASK, task_kwargs={"random": SEED}) for _ in range(3))
    return envs, envs[0].task.random.get_state()


def _repeat_case(chk, repeat: int, n_steps: int) -> bool:
    rng = np.random.default_rng(repeat)
    # The library's env, the learner's, and one stepped frame by frame to name mistakes,
    # each at the start of the same episode.
    (ref, env, frames), state = _raw_envs()
    for e in (ref, env, frames):
        e.task.random.set_state(state)
        e.reset()
    for step in range(1, n_steps + 1):
        a = rng.uniform(-1, 1, 1)
        want_r, want_ts, want_frames = repeat_step(ref, a, repeat)
        per_frame = [frames.step(a) for _ in range(want_frames)]
        rewards = [ts.reward for ts in per_frame]
        case = f"repeat={repeat}, agent step {step}" + (
            f" (the episode's last: {want_frames} frame(s) left)" if want_ts.last() else "")
        ran, got = chk.call(case, env, a.copy(), repeat)
        if not ran:
            if want_ts.last():
                chk.failures[-1] += ("; stop the loop at time_step.last(): stepping a finished "
                                     "dm_control env restarts it, with reward None")
            return False
        got = chk.unpack(case, got, ("reward", "time_step", "frames"))
        if got is None:
            return False
        got_r, got_ts, got_frames = got
        if hasattr(got_frames, "step_type") or hasattr(got_r, "step_type"):
            chk.fail(case, "the tuple is (reward, time_step, frames), in that order")
            return False
        if isinstance(got_frames, bool) or got_frames != want_frames:
            hint = ""
            if want_ts.last() and got_frames == repeat:
                hint = ("; the episode ended after fewer frames: count the frames actually stepped and "
                        "stop at time_step.last()")
            elif got_frames == want_frames + 1:
                hint = f"; one frame too many: step exactly `repeat` frames, range({repeat})"
            chk.fail(case, f"expected frames={want_frames}, got {got_frames!r:.40}{hint}")
            return False
        if not isinstance(got_r, (int, float, np.floating, np.integer)) or not _close_reward(got_r, want_r):
            hint = ""
            if isinstance(got_r, (int, float, np.floating, np.integer)):
                for value, why in ((rewards[-1], "the last frame's reward alone: sum the rewards of all frames"),
                                   (rewards[0], "the first frame's reward alone: sum the rewards of all frames"),
                                   (float(np.mean(rewards)), "the mean: the agent's reward is the sum over the "
                                                             "repeated frames"),
                                   (sum(rewards[:-1]), "the sum without the last frame's reward: add it "
                                                       "before breaking out of the loop")):
                    if _close_reward(got_r, value):
                        hint = f"; that is {why}"
                        break
            w, g = fmt_pair(want_r, float(got_r)) if isinstance(got_r, (int, float, np.floating, np.integer)) \
                else (f"{want_r:.6g}", repr(got_r))
            chk.fail(case, f"per-frame rewards {fmt(rewards, 3)} should sum to {w}, got {g}{hint}")
            return False
        if not hasattr(got_ts, "step_type") or not _same_time_step(got_ts, want_ts):
            which = [i for i, ts in enumerate(per_frame, 1) if hasattr(got_ts, "step_type")
                     and _same_time_step(got_ts, ts)]
            hint = f"; it is the time step of frame {which[0]} of {want_frames}: return the last one" if which else ""
            chk.fail(case, f"the returned time_step should be the last one stepped (step_type "
                     f"{want_ts.step_type.name}, reward {want_ts.reward:.6g}), got {str(got_ts):.60}{hint}")
            return False
        if not np.array_equal(env.physics.get_state(), ref.physics.get_state()):
            chk.fail(case, f"after the call the env is not where {want_frames} frame(s) of stepping leave it: "
                     f"step it exactly once per frame you count")
            return False
        if want_ts.last():
            return True
    return True


@functools.lru_cache(maxsize=None)
def _episode_steps():
    """The first, 500th and 1000th (last) time steps of a real cartpole-swingup episode."""
    (raw, *_), state = _raw_envs()
    raw.task.random.set_state(state)
    steps = [raw.reset()] + [raw.step(np.zeros(1)) for _ in range(1000)]
    return steps[0], steps[500], steps[1000]


@check("terminated vs truncated")
def check_done_flags(chk) -> None:
    """fn(time_step) -> (terminated, truncated) for a dm_control TimeStep.

    terminated: the last step of an episode that reached a terminal state (discount 0): no
    bootstrap. truncated: the last step for any other reason, in DMC the 1000-frame time
    limit (discount > 0): the target still bootstraps. Compared with `envs.done_flags` on a
    real cartpole-swingup episode and on last steps built with dm_env."""
    import dm_env

    first, mid, last = _episode_steps()
    cases = [("the first time step after reset (StepType.FIRST)", first),
             ("frame 500 of a real episode (StepType.MID)", mid),
             ("frame 1000 of a real episode: the time limit (StepType.LAST, discount 1.0)", last),
              ("a terminal step, dm_env.termination (StepType.LAST, discount 0.0)",
               dm_env.termination(0.0, first.observation)),
              ("a truncated step, dm_env.truncation (StepType.LAST, discount 1.0)",
               dm_env.truncation(1.0, first.observation)),
              ("a last step with discount 0.5 (StepType.LAST): the task ended but not in a terminal state",
               dm_env.truncation(1.0, first.observation, discount=0.5))]
    results = []
    for case, ts in cases:
        ran, got = chk.call(case, ts)
        if not ran:
            continue
        if not (isinstance(got, (tuple, list)) and len(got) == 2
                and all(isinstance(v, (bool, np.bool_)) for v in got)):
            chk.fail(case, f"expected a pair of booleans (terminated, truncated), got {got!r}")
            continue
        results.append((case, ts, done_flags(ts), tuple(bool(v) for v in got)))
    swapped = all(got == want[::-1] for *_, want, got in results) and any(got != want for *_, want, got in results)
    for case, ts, want, got in results:
        if got == want:
            chk.ok()
            continue
        hint = ""
        if swapped:
            hint = "; the pair is (terminated, truncated), in that order"
        elif got == (True, True):
            hint = "; a step is terminated or truncated, never both"
        elif not ts.last() and any(got):
            hint = "; only the last step of an episode (time_step.last()) ends it"
        elif want == (False, True) and got[0]:
            hint = ("; only discount == 0 is a terminal state: a time limit (or any last step with "
                    "discount > 0) is not, so the critic's target must still bootstrap")
        elif want == (True, False) and not got[0]:
            hint = "; a last step with discount 0 is a terminal state: terminated"
        elif want[1] and not got[1]:
            hint = "; a last step that is not terminated is truncated"
        chk.fail(case, f"expected (terminated, truncated) = {want}, got {got}{hint}")
