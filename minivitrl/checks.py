"""Checks for the exercises (`exercises/`, completed in `solutions/`).

Each `check_*` runs the learner's function and the library's on the same real cases (real
dm_control episodes, real replay buffers, the real CNN and SAC agent), prints every case
that differs (the input, what was expected, what came back, and a hint where the mistake
is a common one) and raises `CheckFailed`; when everything agrees it prints
"All checks passed". A function that still raises NotImplementedError is reported as such.

  lesson 01  check_frame_stack, check_repeat_step, check_done_flags
  lesson 02  check_stack_indices, check_valid_slots
  lesson 03  check_random_crop, check_conv_sizes
  lesson 04  check_tanh_gaussian, check_sac_target
  lesson 06  check_patchify, check_random_masking
  lesson 07  check_mae_loss, check_info_nce
"""
from __future__ import annotations

import ast
import copy
import functools
import inspect
import math
import textwrap
from types import SimpleNamespace

import numpy as np
import torch
import torch.nn.functional as F

from .augment import center_crop, random_crop
from .envs import make_env

SEED = 1
TASK = ("cartpole", "swingup")  # dm_control names of the course's "cartpole-swingup"


class CheckFailed(AssertionError):
    """The learner's function disagreed with the library on at least one case."""


class _Checker:
    """Collects the cases of one check; `done()` prints them and raises on any failure."""

    def __init__(self, fn, what: str):
        self.fn, self.what = fn, what
        self.name = getattr(fn, "__name__", "your function")
        self.passed, self.failures = 0, []

    def call(self, case: str, *args):
        """-> (True, result), or (False, None) after recording the exception it raised."""
        try:
            return True, self.fn(*args)
        except NotImplementedError:
            msg = (f"{self.name} still raises NotImplementedError: replace the "
                   f"`raise NotImplementedError(...)` line with your code")
            print(msg)
            raise CheckFailed(msg) from None
        except Exception as exc:  # noqa: BLE001 - any exception is feedback for the learner
            self.fail(f"{case}: raised {type(exc).__name__}: {exc}")
            return False, None

    def ok(self) -> None:
        self.passed += 1

    def no_loops(self, advice: str) -> None:
        """Fail, saying `advice`, if the learner's function has a Python loop."""
        loops = _python_loops(self.fn)
        if loops:
            self.fail(f"the function uses {', '.join(loops)}: {advice}")
        else:
            self.ok()

    def fail(self, message: str) -> None:
        self.failures.append(message)

    def done(self) -> None:
        if self.failures:
            print(f"{len(self.failures)} problem(s) with {self.name} ({self.what}):")
            for message in self.failures:
                print(textwrap.fill(message, 100, initial_indent="- ", subsequent_indent="  "))
            raise CheckFailed(f"{self.name}: {len(self.failures)} check(s) failed; first: "
                              f"{self.failures[0]}")
        print(f"All checks passed: {self.name} agrees with the library on {self.passed} cases.")


def _fmt(x, digits: int = 4) -> str:
    """A short, readable rendering of a scalar, list or tensor for feedback messages."""
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    if isinstance(x, np.ndarray):
        x = x.tolist()
    if isinstance(x, float):
        return f"{x:.{digits}g}"
    if isinstance(x, (list, tuple)):
        inner = ", ".join(_fmt(v, digits) for v in x)
        return f"[{inner}]" if isinstance(x, list) else f"({inner})"
    return repr(x)


def _shape(x) -> str:
    """A tensor's shape, or the type of what came back instead (for feedback messages)."""
    return str(tuple(x.shape)) if isinstance(x, torch.Tensor) else type(x).__name__


def _looks_like(got, variants: dict, atol: float = 1e-5, rtol: float = 1e-5) -> str:
    """' (looks like DESCRIPTION)' for the first of the {description: tensor} variants of a
    common mistake that `got` equals, or ''."""
    for description, value in variants.items():
        if (isinstance(got, torch.Tensor) and got.shape == value.shape
                and torch.allclose(got.detach().double(), value.detach().double(), atol=atol, rtol=rtol)):
            return f" (looks like {description})"
    return ""


def _differs(chk, case: str, what: str, got, want: torch.Tensor, variants: dict | None = None,
             atol: float = 1e-5, rtol: float = 1e-5) -> bool:
    """Record on `chk` how `got` differs from `want` (shape, dtype, first differing value, and
    the common mistake it looks like); -> True when it differs."""
    hint = _looks_like(got, variants or {}, atol, rtol)
    if not isinstance(got, torch.Tensor) or got.shape != want.shape:
        chk.fail(f"{case}: {what} should be a tensor of shape {tuple(want.shape)}, got {_shape(got)}{hint}")
        return True
    if got.dtype != want.dtype and not (got.is_floating_point() and want.is_floating_point()):
        chk.fail(f"{case}: {what} should keep dtype {want.dtype}, got {got.dtype}")
        return True
    g, w = got.detach().double(), want.detach().double()
    bad = ((g - w).abs() > atol + rtol * w.abs()).flatten()
    if not bad.any():
        return False
    i = int(bad.nonzero()[0])
    at = tuple(int(v) for v in np.unravel_index(i, tuple(want.shape)))
    chk.fail(f"{case}: {what}: expected {_fmt(w.flatten()[i].item(), 6)}" + (f" at index {at}" if at else "")
             + f", got {_fmt(g.flatten()[i].item(), 6)}"
             + (f" ({int(bad.sum())} of {bad.numel()} values differ)" if at else "") + hint)
    return True


def _python_loops(fn) -> list[str]:
    """Descriptions of the Python loops (for/while/comprehensions) in `fn`'s source."""
    try:
        source = textwrap.dedent(inspect.getsource(fn))
    except (OSError, TypeError):
        return []
    kinds = {ast.For: "a for loop", ast.While: "a while loop", ast.ListComp: "a list comprehension",
             ast.GeneratorExp: "a generator expression", ast.SetComp: "a set comprehension",
             ast.DictComp: "a dict comprehension"}
    found = []
    for node in ast.walk(ast.parse(source)):
        for kind, label in kinds.items():
            if isinstance(node, kind):
                found.append(f"{label} (line {node.lineno} of the function)")
    return found


# --------------------------------------------------------------------------- lesson 01

def _cartpole_observations(frame_stack: int, n_steps: int = 5) -> list[np.ndarray]:
    """Observations of a real pixel episode (reset + `n_steps` strong pushes)."""
    env = make_env("cartpole-swingup", SEED, frame_stack=frame_stack)
    obs, _ = env.reset()
    observations = [obs]
    for i in range(n_steps):
        obs, *_ = env.step(np.array([1.0 if i % 2 == 0 else -0.7]))
        observations.append(obs)
    return observations


def _expected_stacks(frames, k):
    """The env's rule, written out: o_t = [f_max(t-k+1, 0), ..., f_t], oldest first."""
    return [np.concatenate([frames[max(i, 0)] for i in range(t - k + 1, t + 1)]) for t in range(len(frames))]


def _name_blocks(obs, frames, c=3) -> str:
    """Which frames (f0, f1, ...) a stacked observation holds, e.g. '[f0, f0, f1]'."""
    names = []
    for i in range(0, obs.shape[0], c):
        block = obs[i: i + c]
        match = [j for j, f in enumerate(frames) if f.shape == block.shape and np.array_equal(f, block)]
        names.append(f"f{match[0]}" if match else ("zeros" if not block.any() else "?"))
    return "[" + ", ".join(names) + "]"


def check_frame_stack(fn) -> None:
    """fn(frames, k) -> list of observations: o_t stacks frames t-k+1..t on channels,
    oldest first, repeating the episode's first frame where t-k+1 < 0.

    Compared with the observations the library's env (`mv.make_env`) returned on a real
    cartpole-swingup episode, for k = 3 and k = 2, plus k = 1 and a one-frame episode."""
    chk = _Checker(fn, "frame stacking")
    cases = []
    for k in (3, 2):
        observations = _cartpole_observations(k)
        frames = [o[-3:] for o in observations]
        cases.append((f"a real episode of {len(frames)} frames with k={k}", frames, k, observations))
    frames = cases[0][1]
    cases.append(("the same episode with k=1", frames, 1, _expected_stacks(frames, 1)))
    cases.append(("an episode holding only its reset frame, k=3", frames[:1], 3, _expected_stacks(frames[:1], 3)))
    for case, frames, k, expected in cases:
        ran, got = chk.call(case, [f.copy() for f in frames], k)
        if not ran:
            continue
        try:
            got = [np.asarray(o) for o in got]
        except TypeError:
            chk.fail(f"{case}: expected a list of arrays, got {type(got).__name__}")
            continue
        if len(got) != len(expected):
            chk.fail(f"{case}: expected {len(expected)} observations (one per frame), got {len(got)}")
            continue
        for t, (want, have) in enumerate(zip(expected, got)):
            if have.shape != want.shape:
                chk.fail(f"{case}: observation {t} should have shape {want.shape} "
                         f"(k frames of 3 channels on the channel axis), got {have.shape}")
                break
            if have.dtype != want.dtype:
                chk.fail(f"{case}: observation {t} should stay {want.dtype}, got {have.dtype}")
                break
            if not np.array_equal(have, want):
                hint = ""
                got_names, want_names = _name_blocks(have, frames), _name_blocks(want, frames)
                if got_names == "[" + ", ".join(reversed(want_names[1:-1].split(", "))) + "]":
                    hint = " (newest first: the stack must be oldest first, newest frame last)"
                elif "zeros" in got_names:
                    hint = " (zero padding: repeat the first frame instead, as the env does at reset)"
                chk.fail(f"{case}: observation {t} should hold frames {want_names}, got {got_names}{hint}")
                break
        else:
            chk.ok()
    chk.done()


def _per_frame_rewards(actions, repeat):
    """Rewards frame by frame of a hand-stepped dm_control cartpole, grouped per agent step."""
    from dm_control import suite

    raw = suite.load(*TASK, task_kwargs={"random": SEED})
    raw.reset()
    groups = []
    for a in actions:
        group = []
        for _ in range(repeat):
            ts = raw.step(a)
            group.append(ts.reward)
            if ts.last():
                break
        groups.append(group)
        if ts.last():
            break
    return groups


def check_repeat_step(fn) -> None:
    """fn(dm_env, action, repeat) -> (reward, time_step, frames): step a raw dm_control env
    up to `repeat` frames with the same action, summing rewards, stopping early at the
    episode's last frame; `frames` is how many frames were stepped.

    Compared step by step with the library's env (`mv.make_env(..., action_repeat=repeat)`)
    on real cartpole-swingup episodes: 20 agent steps at repeat 8, and a whole episode at
    repeat 3, whose last agent step has a single frame left (1000 = 333 x 3 + 1)."""
    from dm_control import suite

    chk = _Checker(fn, "action repeat")
    for repeat, n_steps in ((8, 20), (3, 334)):  # 334 agent steps = a whole episode at repeat 3
        rng = np.random.default_rng(repeat)
        actions = [rng.uniform(-1, 1, 1) for _ in range(n_steps)]
        ref = make_env("cartpole-swingup", SEED, pixels=False, action_repeat=repeat)
        ref.reset()
        raw = suite.load(*TASK, task_kwargs={"random": SEED})
        raw.reset()
        groups = _per_frame_rewards(actions, repeat)
        failed = False
        for step, a in enumerate(actions, start=1):
            _, want_r, term, trunc, info = ref.step(a)
            case = f"repeat={repeat}, agent step {step} (frames {(step - 1) * repeat + 1}..)"
            ran, got = chk.call(case, raw, a.copy(), repeat)
            if not ran:
                if info["frames"] < repeat:
                    chk.failures[-1] += (f"; this is the episode's last agent step: it ended after "
                                         f"{info['frames']} of {repeat} frames (time_step.last()); "
                                         f"stepping a finished dm_control env restarts it and returns "
                                         f"reward None, so stop the loop at time_step.last()")
                failed = True
                break
            if not (isinstance(got, tuple) and len(got) == 3):
                chk.fail(f"{case}: expected a tuple (reward, time_step, frames), got {type(got).__name__}")
                failed = True
                break
            got_r, got_ts, got_frames = got
            rewards = groups[step - 1]
            if got_r is None or not math.isclose(float(got_r), want_r, rel_tol=1e-9, abs_tol=1e-12):
                hint = ""
                if len(rewards) < repeat:
                    hint = (f" (the episode ended after {len(rewards)} of {repeat} frames: stop the loop at "
                            f"time_step.last(); stepping on restarts the episode)")
                elif got_r is not None and math.isclose(float(got_r), rewards[-1], rel_tol=1e-9):
                    hint = " (that is the last frame's reward alone: sum the rewards of all frames)"
                elif got_r is not None and math.isclose(float(got_r), float(np.mean(rewards)), rel_tol=1e-9):
                    hint = " (that is the mean: the agent's reward is the sum over the repeated frames)"
                chk.fail(f"{case}: per-frame rewards {_fmt(rewards, 3)} should sum to {want_r:.6g}, "
                         f"got {_fmt(got_r, 6) if got_r is not None else None}{hint}")
                failed = True
                break
            if got_frames != info["frames"]:
                chk.fail(f"{case}: expected frames={info['frames']}, got {got_frames}"
                         + (" (stop at time_step.last(): the episode has no frames left)"
                            if info["frames"] < repeat else ""))
                failed = True
                break
            if not hasattr(got_ts, "last") or got_ts.last() != (term or trunc):
                chk.fail(f"{case}: the returned time_step should be the last one stepped "
                         f"(last()={term or trunc}), got {got_ts!r:.80}")
                failed = True
                break
            if term or trunc:
                break
        if not failed:
            chk.ok()
    chk.done()


def check_done_flags(fn) -> None:
    """fn(time_step) -> (terminated, truncated) for a dm_control TimeStep.

    terminated: the episode ended in a terminal state (last step, discount 0): no bootstrap.
    truncated: it ended for another reason, here the 1000-frame time limit (last step,
    discount > 0): the target still bootstraps. Compared with the library's env on a real
    cartpole-swingup episode, and on a terminal and a truncated step built with dm_env."""
    import dm_env
    from dm_control import suite

    chk = _Checker(fn, "terminated vs truncated")
    raw = suite.load(*TASK, task_kwargs={"random": SEED})
    ref = make_env("cartpole-swingup", SEED, pixels=False, action_repeat=1)
    first = raw.reset()
    ref.reset()
    cases = [("the first time step after reset (StepType.FIRST)", first, (False, False))]
    a = np.zeros(1)
    for frame in range(1, 1001):
        ts = raw.step(a)
        _, _, term, trunc, _ = ref.step(a)
        if frame == 500:
            cases.append(("frame 500 of a real episode (StepType.MID)", ts, (term, trunc)))
    cases.append(("frame 1000 of a real episode: the time limit (StepType.LAST, discount 1.0)",
                  ts, (term, trunc)))
    cases.append(("a terminal step, dm_env.termination (StepType.LAST, discount 0.0)",
                  dm_env.termination(0.0, first.observation), (True, False)))
    cases.append(("a truncated step, dm_env.truncation (StepType.LAST, discount 1.0)",
                  dm_env.truncation(1.0, first.observation), (False, True)))
    for case, ts, want in cases:
        ran, got = chk.call(case, ts)
        if not ran:
            continue
        try:
            got = tuple(bool(v) for v in got)
        except TypeError:
            chk.fail(f"{case}: expected a pair (terminated, truncated), got {got!r}")
            continue
        if got != want:
            hint = ""
            if want == (False, True) and got == (True, False):
                hint = (" (a time limit is not a terminal state: the task would go on, so the "
                        "critic must bootstrap; only discount == 0 means terminated)")
            chk.fail(f"{case}: expected (terminated, truncated) = {want}, got {got}{hint}")
        else:
            chk.ok()
    chk.done()


# --------------------------------------------------------------------------- lesson 02

def _frame(episode: int, t: int, shape=(3, 4, 4)) -> torch.Tensor:
    """A tiny synthetic frame that says which episode and step it is (channels 0 and 1)."""
    f = torch.zeros(shape, dtype=torch.uint8)
    f[0], f[1] = episode % 256, t % 256
    return f


def _synthetic_buffer(capacity, frame_stack, episode_lengths, last_open=False):
    """A real ReplayBuffer filled with short synthetic episodes (it may wrap around)."""
    from .replay import ReplayBuffer

    buf = ReplayBuffer((3, 4, 4), 1, capacity, frame_stack)
    for ep, length in enumerate(episode_lengths):
        for t in range(1, length + 1):
            end = t == length and not (last_open and ep == len(episode_lengths) - 1)
            buf.add(_frame(ep, t - 1), np.zeros(1), 0.0, _frame(ep, t), False, end)
    return buf


def _origin(buf, slot: int) -> tuple[int, int]:
    """(episode, step) of the frame stored in `slot`."""
    f = buf.frames[slot]
    return int(f[0, 0, 0]), int(f[1, 0, 0])


_BUFFERS_02 = [  # (what, capacity, frame_stack, episode lengths, last episode still open)
    ("capacity 64, frame_stack 3, episodes of 5, 1, 2, 9 steps (not full)", 64, 3, [5, 1, 2, 9], True),
    ("capacity 40, frame_stack 3, episodes of 5, 1, 2, 9, 30 steps (full, wrapped)", 40, 3, [5, 1, 2, 9, 30], True),
    ("capacity 25, frame_stack 1 (states), episodes of 4, 7, 20 steps (full, wrapped)", 25, 1, [4, 7, 20], False),
    ("capacity 30, frame_stack 4, episodes of 2, 3, 30 steps (full, wrapped)", 30, 4, [2, 3, 30], False),
]


def check_stack_indices(fn) -> None:
    """fn(slots, step_in_episode, frame_stack, capacity) -> (B, frame_stack + 1) LongTensor:
    for each slot j at step t of its episode, the slots of frames t-frame_stack..t, i.e.
    j - min(b, t) for b = frame_stack..0, wrapped around the ring (mod capacity).

    Compared with `ReplayBuffer.stack_indices` for every sampleable slot (in random order)
    of real buffers filled with short episodes, full and not full, frame_stack 1, 3 and 4."""
    chk = _Checker(fn, "stack indices")
    gen = torch.Generator().manual_seed(0)
    for what, capacity, stack, lengths, open_ in _BUFFERS_02:
        buf = _synthetic_buffer(capacity, stack, lengths, open_)
        slots = buf._valid_slots()
        slots = slots[torch.randperm(slots.numel(), generator=gen)]
        want = buf.stack_indices(slots)
        ran, got = chk.call(what, slots.clone(), buf.step_in_episode.clone(), stack, capacity)
        if not ran:
            continue
        got = torch.as_tensor(got)
        if got.shape != want.shape:
            chk.fail(f"{what}: expected shape {tuple(want.shape)} (one row of frame_stack+1 = "
                     f"{stack + 1} slots per sampled slot), got {tuple(got.shape)}")
            continue
        bad = torch.nonzero((got != want).any(1)).squeeze(1)
        if bad.numel() == 0:
            chk.ok()
            continue
        i = int(bad[0])
        j, t = int(slots[i]), int(buf.step_in_episode[slots[i]])
        row = [int(v) for v in got[i]]
        hint = ""
        if any(v < 0 or v >= capacity for v in row):
            hint = f" (an index outside 0..{capacity - 1}: wrap around the ring with % capacity)"
        else:
            eps = {_origin(buf, v)[0] for v in row}
            if len(eps) > 1:
                hint = (f" (frames of episodes {sorted(eps)} in one stack: clamp how far back "
                        f"you go at step_in_episode[slot])")
            elif row == [int(v) for v in want[i]][::-1]:
                hint = " (reversed: oldest first, the slot itself last)"
        chk.fail(f"{what}: slot {j} (step {t} of its episode): expected slots "
                 f"{[int(v) for v in want[i]]} = (episode, step) {[_origin(buf, int(v)) for v in want[i]]}, "
                 f"got {row}{hint}; {bad.numel()} of {slots.numel()} rows differ")
    chk.done()


def check_valid_slots(fn) -> None:
    """fn(step_in_episode, size, ptr, capacity, frame_stack) -> 1-D LongTensor of the slots
    that end a transition (in any order): slots below `size` whose step_in_episode > 0,
    and, once the ring is full, not the `frame_stack` oldest slots ptr, ptr+1, ... (their
    stacks would reach back into slots already overwritten by the newest data).

    Compared with `ReplayBuffer._valid_slots` on real buffers, full and not full."""
    chk = _Checker(fn, "valid slots")
    cases = [*_BUFFERS_02, ("capacity 20, frame_stack 3, one episode of exactly 19 steps (full, ptr=0)",
                            20, 3, [19], False)]
    for what, capacity, stack, lengths, open_ in cases:
        buf = _synthetic_buffer(capacity, stack, lengths, open_)
        want = set(buf._valid_slots().tolist())
        ran, got = chk.call(what, buf.step_in_episode.clone(), buf.size, buf.ptr, capacity, stack)
        if not ran:
            continue
        try:
            got_list = [int(v) for v in torch.as_tensor(got).flatten()]
        except (TypeError, ValueError, RuntimeError):
            chk.fail(f"{what}: expected a 1-D tensor of slot indices, got {type(got).__name__}")
            continue
        if len(got_list) != len(set(got_list)):
            chk.fail(f"{what}: some slots appear twice in {got_list}")
            continue
        extra, missing = sorted(set(got_list) - want), sorted(want - set(got_list))
        if not extra and not missing:
            chk.ok()
            continue
        oldest = {(buf.ptr + i) % capacity for i in range(stack)} if buf.size == capacity else set()
        reasons = []
        for j in extra[:3]:
            if j >= buf.size:
                reasons.append(f"slot {j} is beyond size={buf.size}: nothing was written there")
            elif int(buf.step_in_episode[j]) == 0:
                reasons.append(f"slot {j} holds a reset frame (step_in_episode 0): no transition ends there")
            elif j in oldest:
                reasons.append(f"slot {j} is among the {stack} oldest of the full ring (ptr={buf.ptr}): "
                               f"its stack would reach back into slots now holding the newest data")
            else:
                reasons.append(f"slot {j} should not be sampled")
        for j in missing[:3]:
            reasons.append(f"slot {j} (step {int(buf.step_in_episode[j])}) ends a transition but is missing")
        chk.fail(f"{what} (size={buf.size}, ptr={buf.ptr}): expected {len(want)} slots, got "
                 f"{len(got_list)}; " + "; ".join(reasons))
    chk.done()


# --------------------------------------------------------------------------- lesson 03

def _coordinate_batch(b: int, c: int, hw: int, obs: np.ndarray) -> torch.Tensor:
    """(b, c, hw, hw) uint8: channel 0 = row, 1 = column, 2 = sample index, the others
    the first channels of the real observation `obs`."""
    x = torch.zeros((b, c, hw, hw), dtype=torch.uint8)
    x[:, 0] = torch.arange(hw, dtype=torch.uint8)[:, None]
    x[:, 1] = torch.arange(hw, dtype=torch.uint8)[None, :]
    x[:, 2] = (torch.arange(b) % 256).to(torch.uint8)[:, None, None]
    x[:, 3:] = torch.as_tensor(obs[: c - 3, :hw, :hw])
    return x


def check_random_crop(fn) -> None:
    """fn(obs, size, generator) -> (B, C, size, size): an independent uniform offset per
    sample, 0..H-size inclusive on each axis, drawn from `generator`; no Python loop.

    Checks on uint8 batches whose pixels encode their own coordinates (so each crop's offset
    can be read back): shape and dtype, that each crop is a real window of its own sample,
    that offsets differ per sample and per axis and cover all H-size+1 values, that the
    generator makes it reproducible, and that the input is left untouched."""
    chk = _Checker(fn, "random crop")
    real = _cartpole_observations(3, n_steps=1)[-1]
    chk.no_loops("crop the whole batch at once (one offset tensor per axis, then unfold + "
                 "advanced indexing or gather)")
    for b, c, hw, size in ((2048, 3, 100, 84), (256, 9, 100, 84), (512, 3, 88, 84), (256, 9, 100, 64),
                           (1, 9, 100, 84)):
        case = f"a (B={b}, C={c}, {hw}x{hw}) uint8 batch cropped to {size}x{size}"
        obs = _coordinate_batch(b, c, hw, real)
        before = obs.clone()
        ran, got = chk.call(case, obs, size, torch.Generator().manual_seed(0))
        if not ran:
            continue
        if not torch.equal(obs, before):
            chk.fail(f"{case}: the input batch was modified in place; return a new tensor")
            continue
        if not isinstance(got, torch.Tensor) or tuple(got.shape) != (b, c, size, size):
            chk.fail(f"{case}: expected a tensor of shape {(b, c, size, size)}, got {_shape(got)}")
            continue
        if got.dtype != torch.uint8:
            chk.fail(f"{case}: expected dtype torch.uint8 (crop before converting to float), got {got.dtype}")
            continue
        # Read each crop's offset off its top-left pixel, then compare with that window.
        dy = got[:, 0, 0, 0].long().clamp(max=hw - size)
        dx = got[:, 1, 0, 0].long().clamp(max=hw - size)
        windows = obs.unfold(2, size, 1).unfold(3, size, 1)[torch.arange(b), :, dy, dx]
        wrong = torch.nonzero((got != windows).flatten(1).any(1)).squeeze(1)
        if wrong.numel():
            i = int(wrong[0])
            src = int(got[i, 2, 0, 0])
            chk.fail(f"{case}: {wrong.numel()} crops are not a {size}x{size} window of their own "
                     f"image, e.g. sample {i} (top-left pixel says offset ({int(dy[i])}, {int(dx[i])}))"
                     + (f"; it holds pixels of sample {src}" if src != i % 256 else ""))
            continue
        n = hw - size + 1
        if b >= 256:
            if (dy == dy[0]).all() and (dx == dx[0]).all():
                chk.fail(f"{case}: every sample got the same offset ({int(dy[0])}, {int(dx[0])}): "
                         f"draw one offset per sample, a tensor of B values per axis")
                continue
            if (dy == dx).float().mean() > 0.5:
                chk.fail(f"{case}: dy == dx in {int((dy == dx).sum())} of {b} samples: draw the row "
                         f"and column offsets separately")
                continue
            if b >= 2048:
                for axis, d in (("row", dy), ("column", dx)):
                    counts = torch.bincount(d, minlength=n)
                    if len(counts) > n or counts.min() < 0.35 * b / n:
                        chk.fail(f"{case}: {axis} offsets should be uniform on 0..{n - 1} ({n} values, "
                                 f"about {b // n} each over {b} samples); counts were {counts.tolist()}"
                                 + (f" (offset {n - 1} never drawn: randint's high end is exclusive, use "
                                    f"H - size + 1)" if counts[n - 1] == 0 else ""))
                        break
                else:
                    chk.ok()
                continue
        chk.ok()
    case = "two calls on the same batch with generators seeded alike (and one seeded differently)"
    obs = _coordinate_batch(64, 9, 100, real)
    ran1, a = chk.call(case, obs, 84, torch.Generator().manual_seed(7))
    ran2, b = chk.call(case, obs, 84, torch.Generator().manual_seed(7))
    ran3, c = chk.call(case, obs, 84, torch.Generator().manual_seed(8))
    if ran1 and ran2 and ran3 and all(isinstance(v, torch.Tensor) for v in (a, b, c)):
        if a.shape != b.shape or not torch.equal(a, b):
            chk.fail(f"{case}: the same seed gave different crops: draw the offsets with "
                     f"torch.randint(..., generator=generator)")
        elif torch.equal(a, c):
            chk.fail(f"{case}: different seeds gave identical crops: the offsets must be random")
        else:
            chk.ok()
    chk.done()


def check_conv_sizes(fn) -> None:
    """fn(image_size, layers) -> [side after conv 1, ..., side after conv `layers`] for the
    SAC-AE/RAD CNN: 3x3 convolutions, no padding, the first with stride 2, the others 1.

    Compared with the shapes the library's `CNNEncoder` really produces (forward hooks on a
    batch of one), for even and odd image sizes."""
    from .encoders import CNNEncoder

    chk = _Checker(fn, "CNN output sizes")
    for size, layers in ((84, 4), (100, 4), (85, 4), (64, 2), (99, 6)):
        with torch.device("meta"):  # shapes only: no weights, no initialisation, no compute
            enc = CNNEncoder(9, size, 8, layers=layers)
            sides = []
            for conv in enc.convs:
                conv.register_forward_hook(lambda m, i, o: sides.append(o.shape[-1]))
            enc(torch.zeros(1, 9, size, size, dtype=torch.uint8))
        case = f"image_size={size}, layers={layers}"
        ran, got = chk.call(case, size, layers)
        if not ran:
            continue
        try:
            got = [int(v) for v in got]
        except (TypeError, ValueError):
            chk.fail(f"{case}: expected a list of {layers} ints, got {got!r}")
            continue
        if got != sides:
            hint = " (use floor((n - kernel) / stride) + 1, with integer division)" if len(got) == len(sides) else ""
            chk.fail(f"{case}: CNNEncoder's convolutions give sides {sides}, got {got}{hint}")
        else:
            chk.ok()
    chk.done()


# --------------------------------------------------------------------------- lesson 04

def _reference_tanh_gaussian(mu, log_std, noise):
    """log N(u; mu, std) - log|d tanh(u)/du| with torch.distributions' stable log-Jacobian."""
    from torch.distributions import Normal
    from torch.distributions.transforms import TanhTransform

    u = mu + noise * log_std.exp()
    log_prob = Normal(mu, log_std.exp()).log_prob(u) - TanhTransform().log_abs_det_jacobian(u, torch.tanh(u))
    return torch.tanh(u), log_prob.sum(-1, keepdim=True)


def check_tanh_gaussian(fn) -> None:
    """fn(mu, log_std, noise) -> (action, log_prob): u = mu + exp(log_std) * noise,
    action = tanh(u), log_prob = sum over action dims of log N(u; mu, std) - log(1 - tanh(u)^2),
    shape (B, 1), differentiable in mu and log_std.

    Compared with torch.distributions' tanh-transformed Normal and with the library's
    `Actor` (same noise), on hand-made and random inputs."""
    from .sac import Actor

    chk = _Checker(fn, "tanh-Gaussian log-prob")
    g = torch.Generator().manual_seed(0)
    cases = [("B=4, one action dim, mu=0, log_std=0, noise=[-1, 0, 0.5, 2]",
              torch.zeros(4, 1), torch.zeros(4, 1), torch.tensor([[-1.0], [0.0], [0.5], [2.0]]))]
    mu = torch.rand(256, 6, generator=g) * 2 - 1
    log_std = torch.rand(256, 6, generator=g) * 1.5 - 1.5
    noise = torch.randn(256, 6, generator=g).clamp(-2.5, 2.5)
    cases.append(("B=256, 6 action dims (cheetah-run), mu in [-1, 1], log_std in [-1.5, 0]", mu, log_std, noise))
    for case, mu, log_std, noise in cases:
        want_a, want_lp = _reference_tanh_gaussian(mu, log_std, noise)
        mu_, ls_ = mu.clone().requires_grad_(True), log_std.clone().requires_grad_(True)
        ran, got = chk.call(case, mu_, ls_, noise.clone())
        if not ran:
            continue
        if not (isinstance(got, tuple) and len(got) == 2):
            chk.fail(f"{case}: expected a pair (action, log_prob), got {type(got).__name__}")
            continue
        a, lp = got
        if not isinstance(a, torch.Tensor) or a.shape != want_a.shape or not torch.allclose(a, want_a, atol=1e-6):
            chk.fail(f"{case}: action should be tanh(mu + exp(log_std) * noise) = "
                     f"{_fmt(want_a[:4].flatten())}..., got "
                     f"{_fmt(a[:4].flatten()) if isinstance(a, torch.Tensor) else a!r}")
            continue
        if not isinstance(lp, torch.Tensor) or lp.shape != want_lp.shape:
            chk.fail(f"{case}: log_prob should have shape {tuple(want_lp.shape)} (summed over the "
                     f"action dims, keepdim=True), got {_shape(lp)}")
            continue
        tol = 1e-3 * mu.shape[1]
        if not torch.allclose(lp.detach().float(), want_lp, atol=tol, rtol=1e-4):
            u = mu + noise * log_std.exp()
            gauss = torch.distributions.Normal(mu, log_std.exp()).log_prob(u).sum(-1, keepdim=True)
            correction = torch.log(1 - torch.tanh(u) ** 2).sum(-1, keepdim=True)
            lpd = lp.detach().float()
            hint = _looks_like(lpd, {
                "log N(u) alone: subtract the tanh correction sum log(1 - tanh(u)^2), the change of "
                "variables a = tanh(u)": gauss,
                "the tanh correction with the wrong sign: it is subtracted": gauss + correction,
                "log pi missing the constant -0.5 log(2 pi) per action dimension":
                    want_lp + 0.5 * math.log(2 * math.pi) * mu.shape[1]}, atol=tol)
            chk.fail(f"{case}: log_prob rows 0..3 should be {_fmt(want_lp[:4].flatten())}, got "
                     f"{_fmt(lpd[:4].flatten())}{hint}")
            continue
        if not lp.requires_grad:
            chk.fail(f"{case}: log_prob is not differentiable in mu and log_std (no numpy, no "
                     f".detach()): the actor's loss backpropagates through it")
            continue
        lp.sum().backward()
        if mu_.grad is None or ls_.grad is None:
            chk.fail(f"{case}: no gradient reached mu or log_std: compute u from them with torch ops")
            continue
        chk.ok()
    # The library's actor: same features, same noise (re-seeding torch's global RNG).
    case = "the library's Actor (feature dim 8, 3 action dims, B=64), same noise"
    torch.manual_seed(0)
    actor = Actor(8, 3, 32)
    h = torch.randn(64, 8)
    with torch.no_grad():
        mu, ls = actor.trunk(h).chunk(2, dim=-1)
        ls = torch.tanh(ls)
        log_std = actor.log_std_min + 0.5 * (actor.log_std_max - actor.log_std_min) * (ls + 1)
        torch.manual_seed(1)
        lib_a, lib_lp = actor(h)
        torch.manual_seed(1)
        noise = torch.randn_like(mu)
    ran, got = chk.call(case, mu.clone(), log_std.clone(), noise)
    if ran and isinstance(got, tuple) and len(got) == 2 and all(isinstance(v, torch.Tensor) for v in got):
        a, lp = got
        # Where tanh saturates the library's log(1 - a^2 + 1e-6) and an exact formula part ways.
        keep = ((1 - lib_a ** 2) > 1e-3).all(-1)
        if a.shape != lib_a.shape or not torch.allclose(a.detach(), lib_a, atol=1e-5):
            chk.fail(f"{case}: actions differ from the Actor's: expected {_fmt(lib_a[0])}, got {_fmt(a[0])}")
        elif lp.shape != lib_lp.shape:
            chk.fail(f"{case}: log_prob should have shape {tuple(lib_lp.shape)}, got {tuple(lp.shape)}")
        elif not torch.allclose(lp.detach()[keep], lib_lp[keep], atol=3e-3, rtol=1e-4):
            chk.fail(f"{case}: log_prob differs from the Actor's: expected {_fmt(lib_lp[keep][:3].flatten())}, "
                     f"got {_fmt(lp.detach()[keep][:3].flatten())}")
        else:
            chk.ok()
    elif ran:
        chk.fail(f"{case}: expected a pair of tensors (action, log_prob)")
    chk.done()


def check_sac_target(fn) -> None:
    """fn(reward, not_done, next_q1, next_q2, next_log_prob, alpha, discount) -> y, (B, 1):
    y = reward + discount * not_done * (min(next_q1, next_q2) - alpha * next_log_prob).

    Checked on a hand-made batch (including a terminated row), then inside the library's
    SAC update: the critic loss built from your target must equal `update_critic`'s on a
    real `sac-state` agent and a batch with terminated and truncated transitions."""
    from .config import make_config
    from .methods import make_agent

    chk = _Checker(fn, "SAC critic target")
    r = torch.tensor([[1.0], [0.0], [1.0], [0.5]])
    nd = torch.tensor([[1.0], [1.0], [0.0], [1.0]])
    q1 = torch.tensor([[10.0], [5.0], [3.0], [-2.0]])
    q2 = torch.tensor([[9.0], [6.0], [4.0], [-1.0]])
    lp = torch.tensor([[-1.0], [0.5], [0.0], [2.0]])
    alpha, gamma = 0.1, 0.99
    want = r + gamma * nd * (torch.min(q1, q2) - alpha * lp)
    case = "hand-made batch of 4 (row 2 terminated), alpha=0.1, discount=0.99"
    ran, got = chk.call(case, r.clone(), nd.clone(), q1.clone(), q2.clone(), lp.clone(), alpha, gamma)
    if ran:
        if not isinstance(got, torch.Tensor) or got.shape != want.shape:
            chk.fail(f"{case}: expected a tensor of shape {tuple(want.shape)}, got {_shape(got)}")
        elif not torch.allclose(got, want, atol=1e-5):
            i = int(torch.nonzero((got - want).abs() > 1e-5)[0, 0])
            variants = {
                "max instead of min (clipped double Q takes the smaller estimate)":
                    r + gamma * nd * (torch.max(q1, q2) - alpha * lp),
                "+ alpha * log_prob (the entropy bonus is - alpha * log pi)":
                    r + gamma * nd * (torch.min(q1, q2) + alpha * lp),
                "no not_done factor (a terminated transition must not bootstrap)":
                    r + gamma * (torch.min(q1, q2) - alpha * lp),
                "no discount": r + nd * (torch.min(q1, q2) - alpha * lp),
                "the entropy term outside the bootstrap": r + gamma * nd * torch.min(q1, q2) - alpha * lp,
            }
            hint = _looks_like(got, variants)
            chk.fail(f"{case}: row {i} (reward {r[i, 0]:g}, not_done {nd[i, 0]:g}, next_q1 {q1[i, 0]:g}, "
                     f"next_q2 {q2[i, 0]:g}, next_log_prob {lp[i, 0]:g}): expected y = {want[i, 0]:.5g}, "
                     f"got {got[i, 0]:.5g}{hint}")
        else:
            chk.ok()
    # Inside the library's update: same networks, same actor noise (re-seeded RNG).
    case = "the library's sac-state update (state dim 5, 1 action, B=32, 8 terminated rows)"
    torch.manual_seed(0)
    cfg = make_config("smoke", method="sac-state", hidden_dim=64, device="cpu")
    agent = make_agent("sac-state", (5,), 1, cfg)
    obs, next_obs = torch.randn(32, 5), torch.randn(32, 5)
    action = torch.rand(32, 1) * 2 - 1
    reward = torch.rand(32, 1)
    not_done = torch.ones(32, 1)
    not_done[::4] = 0.0
    lib = copy.deepcopy(agent)
    torch.manual_seed(3)
    *_, info = lib.update_critic(obs, action, reward, next_obs, not_done)
    torch.manual_seed(3)
    with torch.no_grad():
        next_action, next_log_prob = agent.actor(agent.encoder(next_obs))
        tq1, tq2 = agent.critic_target(agent.encoder_target(next_obs), next_action)
    ran, y = chk.call(case, reward.clone(), not_done.clone(), tq1, tq2, next_log_prob,
                      agent.alpha.detach(), cfg.discount)
    if ran:
        if not isinstance(y, torch.Tensor) or y.shape != (32, 1):
            chk.fail(f"{case}: expected a (32, 1) tensor, got {_shape(y)}")
        else:
            with torch.no_grad():
                q1, q2 = agent.critic(agent.encoder(obs), action)
                loss = (F.mse_loss(q1, y) + F.mse_loss(q2, y)).item()
            if not math.isclose(loss, info["critic_loss"], rel_tol=1e-4, abs_tol=1e-6):
                chk.fail(f"{case}: the critic loss from your target is {loss:.6g}, the library's "
                         f"update_critic computed {info['critic_loss']:.6g}")
            else:
                chk.ok()
    chk.done()


# --------------------------------------------------------------------------- lesson 06

@functools.lru_cache(maxsize=None)
def _walker_stacks(n: int = 12) -> torch.Tensor:
    """uint8 (n, 9, 100, 100): the observations of a real walker-walk episode (random actions).
    Cached and shared: pass clones to the learner's function."""
    env = make_env("walker-walk", SEED)
    obs, _ = env.reset()
    rng = np.random.default_rng(SEED)
    stacks = [obs]
    for _ in range(n - 1):
        obs, *_ = env.step(rng.uniform(-1, 1, env.action_dim))
        stacks.append(obs)
    return torch.as_tensor(np.stack(stacks))


def check_patchify(fn) -> None:
    """fn(images, patch) -> (B, N, patch*patch*C): the non-overlapping patch x patch windows of
    each image, numbered row-major over the grid, each flattened in (row, column, channel)
    order, channel fastest (MAE's order), dtype kept.

    Compared with `mv.patchify` on real walker-walk stacks: 84x84 crops cut into the paper's
    12x12 patches (uint8 and float), 100x100 newest frames into 10x10, a non-square window."""
    from .vit import patchify

    chk = _Checker(fn, "patchify")
    crops = center_crop(_walker_stacks(), 84)
    for case, images, p in (
            ("8 real walker-walk stacks, 84x84 uint8 crops, patch 12 (the paper's 49 tokens)", crops[:8], 12),
            ("the same crops as floats in [0, 1] (the encoder's input), patch 12", crops[:8].float() / 255, 12),
            ("the newest frames of 4 stacks (3 channels, 100x100), patch 10", _walker_stacks()[:4, -3:], 10),
            ("a non-square 84x48 window of 4 stacks (7 x 4 = 28 patches), patch 12", crops[:4, :, :, 18:66], 12)):
        want = patchify(images, p)
        ran, got = chk.call(case, images.clone(), p)
        if not ran:
            continue
        b, c, h, w = images.shape
        x = images.reshape(b, c, h // p, p, w // p, p)  # (B, C, grid row, row, grid column, column)
        variants = {
            "channel-first order inside a patch (channel, row, column); the library's is (row, column, "
            "channel), channel fastest": x.permute(0, 2, 4, 1, 3, 5).reshape(want.shape),
            "the column before the row inside a patch; the order is (row, column, channel)":
                x.permute(0, 2, 4, 5, 3, 1).reshape(want.shape),
            "patches numbered column-major; patch k sits at grid row k // (W / patch), column k % (W / patch)":
                x.permute(0, 4, 2, 3, 5, 1).reshape(want.shape),
            "a plain reshape of the image, which does not cut it into square windows: split H and W into "
            "(grid, patch) axes and permute": images.reshape(want.shape),
            "the transpose (B, patch*patch*C, N): the tokens go on dim 1": want.transpose(1, 2)}
        if not _differs(chk, case, "the patches", got, want, variants, atol=1e-6):
            chk.ok()
    chk.done()


def check_random_masking(fn) -> None:
    """fn(batch_size, num_tokens, ratio) -> (ids_keep, mask, ids_restore): per sample an
    independent, uniformly random set of exactly N_keep = int(N * (1 - ratio)) visible tokens
    (MAE's count), drawn from torch's generator; ids_keep (B, N_keep) the visible tokens, mask (B, N) bool
    (True = masked), ids_restore (B, N) the permutation that puts [visible, masked] back in
    place. No Python loop.

    Checked as MAE uses it (gathering the visible tokens with ids_keep, un-shuffling with
    ids_restore), for several sizes and ratios; 4096 masks must hide every position equally
    often; torch.manual_seed must make it reproducible."""
    chk = _Checker(fn, "random masking")
    chk.no_loops("mask the whole batch at once (argsort of a (batch_size, num_tokens) noise "
                 "tensor), no per-sample loop")
    for b, n, ratio in ((256, 49, 0.75), (256, 49, 0.4), (64, 49, 0.5), (64, 49, 0.6), (64, 49, 0.0),
                        (128, 16, 0.9), (1, 49, 0.75),
                        (4096, 49, 0.75)):
        case, m = f"batch_size={b}, num_tokens={n}, ratio={ratio}", n - int(n * (1 - ratio) + 1e-9)
        torch.manual_seed(SEED)
        ran, got = chk.call(case, b, n, ratio)
        if not ran:
            continue
        if not (isinstance(got, tuple) and len(got) == 3 and all(isinstance(t, torch.Tensor) for t in got)):
            chk.fail(f"{case}: expected three tensors (ids_keep, mask, ids_restore), got {type(got).__name__}")
            continue
        ids_keep, mask, ids_restore = got
        if mask.shape != (b, n) or mask.dtype != torch.bool:
            chk.fail(f"{case}: mask should be a ({b}, {n}) bool tensor (True = masked), got {_shape(mask)} {mask.dtype}")
            continue
        counts = mask.sum(1)
        if (counts != m).any():
            hint = ""
            if counts.min() != counts.max():
                hint = (" (the count varies across samples, as with a coin flip per token: sort noise and "
                        "keep the first int(N * (1 - ratio)) tokens of each permutation)")
            elif counts[0] == n - m:
                hint = " (the mask is inverted: True means masked)"
            elif counts[0] in (round(ratio * n), int(ratio * n)):
                hint = (f" (count the kept tokens as MAE does, num_keep = int({n} * (1 - {ratio})) = {n - m}, "
                        f"and mask the rest)")
            chk.fail(f"{case}: every sample should have exactly {n} - int({n} * (1 - {ratio})) = {m} masked tokens, "
                     f"got {int(counts.min())}..{int(counts.max())}{hint}")
            continue
        if ids_keep.shape != (b, n - m) or ids_restore.shape != (b, n):
            chk.fail(f"{case}: ids_keep should be ({b}, {n - m}) and ids_restore ({b}, {n}), got "
                     f"{_shape(ids_keep)} and {_shape(ids_restore)}")
            continue
        tokens = torch.arange(n).expand(b, n)
        try:
            visible = tokens.gather(1, ids_keep.long())
            restored = torch.cat([visible, torch.full((b, m), -1)], 1).gather(1, ids_restore.long())
        except RuntimeError as exc:
            chk.fail(f"{case}: indexing tokens with ids_keep / ids_restore failed ({exc})")
            continue
        if mask.gather(1, visible).any() or (visible.sort(1).values.diff(dim=1) == 0).any():
            chk.fail(f"{case}: ids_keep should list each sample's {n - m} visible (unmasked) tokens, each once")
        elif not torch.equal(restored, torch.where(mask, -1, tokens)):
            hint = (" (it looks like the shuffle itself: ids_restore is its argsort, the inverse permutation)"
                    if torch.equal(ids_restore[:, : n - m], ids_keep) else "")
            chk.fail(f"{case}: gathering [visible tokens in ids_keep's order, then {m} mask tokens] with "
                     f"ids_restore should put every visible token back at its own index and a mask token "
                     f"at each masked one{hint}")
        elif math.comb(n, m) > 100 * b and len(set(map(tuple, mask.tolist()))) < 0.9 * b:
            distinct = len(set(map(tuple, mask.tolist())))
            chk.fail(f"{case}: only {distinct} distinct mask(s) among {b} samples"
                     + (": the same mask in every sample" if distinct == 1 else "")
                     + "; draw noise of shape (batch_size, num_tokens), one independent row per sample")
        elif b >= 4096 and ((freq := mask.float().mean(0)) - m / n).abs().max() > 6 * (m / n * (1 - m / n) / b) ** 0.5:
            k = int((freq - m / n).abs().argmax())
            chk.fail(f"{case}: position {k} is masked in {freq[k]:.1%} of the samples, {m / n:.1%} expected for "
                     f"every position: each sample's masked set must be uniformly random (argsort of uniform noise)")
        else:
            chk.ok()
    case = "three calls of (32, 49, 0.75): after torch.manual_seed(0), again after torch.manual_seed(0), after torch.manual_seed(1)"
    masks = []
    for seed in (0, 0, 1):
        torch.manual_seed(seed)
        ran, got = chk.call(case, 32, 49, 0.75)
        if not (ran and isinstance(got, tuple) and len(got) == 3):
            break
        masks.append(torch.as_tensor(got[1]))
    if len(masks) == 3:
        if not torch.equal(masks[0], masks[1]):
            chk.fail(f"{case}: the same seed gave different masks: draw the noise with torch.rand (torch's "
                     f"generator), so that torch.manual_seed makes the masks reproducible")
        elif torch.equal(masks[0], masks[2]):
            chk.fail(f"{case}: different seeds gave the same masks: the mask must be random")
        else:
            chk.ok()
    chk.done()


# --------------------------------------------------------------------------- lesson 07

def _scalar(chk, case: str, what: str, got):
    """A 0-d view of a one-element tensor, or None after recording what came back instead."""
    if isinstance(got, torch.Tensor) and got.numel() == 1:
        return got.reshape(())
    chk.fail(f"{case}: {what} should be a scalar tensor (the mean over the batch), got {_shape(got)}")
    return None


def _norm_last(x: torch.Tensor) -> torch.Tensor:
    """Normalise over the last axis by its own mean and (biased) variance, eps 1e-6."""
    return (x - x.mean(-1, keepdim=True)) / (x.var(-1, keepdim=True, correction=0) + 1e-6).sqrt()


def check_mae_loss(fn) -> None:
    """fn(obs, pred, mask, patch_size) -> scalar: the squared error between the predictions
    pred (B, N, p*p*C) and each patch of obs / 255 normalised by its own mean and variance,
    averaged over a patch's values and over the masked patches only (mask True).

    Compared with `MAE.forward_loss` on real walker-walk crops with the predictions of a real
    (untrained) ViT + MAE decoder, with random ones, with perfect ones, and with 10x10 patches
    of 3-channel frames; the gradient must reach the masked patches' predictions only.
    (The unbiased variance of MAE's own code is accepted: it changes the loss by ~0.1 %.)"""
    from .auxiliary import MAE
    from .vit import ViTEncoder, patchify, random_masking

    chk = _Checker(fn, "MAE loss")
    crops, frames = center_crop(_walker_stacks(), 84)[:8], _walker_stacks()[:4, -3:]
    torch.manual_seed(SEED)
    encoder, mae = ViTEncoder(), MAE(49, 12, 9)
    ids_keep, mask75, ids_restore = random_masking(8, 49, 0.75)
    with torch.no_grad():
        decoded = mae.forward_decoder(encoder.forward_tokens(crops, ids_keep=ids_keep)[0], ids_restore)
    target = mae.target(crops)
    for case, obs, pred, mask, p in (
            ("8 real walker-walk crops, the predictions of an untrained ViT + MAE decoder, 75 % masked",
             crops, decoded, mask75, 12),
            ("the same crops, random predictions N(0, 1), 40 % masked", crops, torch.randn(8, 49, 1296),
             random_masking(8, 49, 0.4)[1], 12),
            ("the same crops, predictions equal to the target on the masked patches and noise on the "
             "visible ones: the loss is 0", crops, torch.where(mask75[..., None], target, torch.randn_like(target)),
             mask75, 12),
            ("the newest frames of 4 stacks (3 channels, 100x100), patch 10, random predictions, 75 % masked",
             frames, torch.randn(4, 100, 300), random_masking(4, 100, 0.75)[1], 10)):
        want = MAE(mask.shape[1], p, obs.shape[1]).forward_loss(obs, pred, mask)
        pred = pred.clone().requires_grad_(True)
        ran, got = chk.call(case, obs.clone(), pred, mask.clone(), p)
        if not ran or (loss := _scalar(chk, case, "the loss", got)) is None:
            continue
        x, e = patchify(obs.float() / 255, p), pred.detach()
        err = (e - _norm_last(x)).pow(2)
        whole = (x - x.mean((1, 2), keepdim=True)) / x.std((1, 2), keepdim=True, correction=0)
        variants = {
            "the mean over all patches, visible ones included: average over the masked patches only": err.mean(),
            "the mean over the visible patches (mask is True where a patch is masked)": err.mean(-1)[~mask].mean(),
            "a target of pixels / 255 without the per-patch normalisation": (e - x).pow(2).mean(-1)[mask].mean(),
            "a target of raw 0..255 pixels": (e - 255 * x).pow(2).mean(-1)[mask].mean(),
            "a target normalised over the whole image, not per patch": (e - whole).pow(2).mean(-1)[mask].mean(),
            "the squared errors summed over a patch's values: take their mean": err.sum(-1)[mask].mean()}
        if _differs(chk, case, "the loss", loss, want.detach(), variants, atol=1e-6, rtol=3e-3):
            continue
        if not loss.requires_grad:
            chk.fail(f"{case}: the loss is not differentiable in pred (no .detach(), no numpy): the "
                     f"decoder and the encoder learn through it")
            continue
        loss.backward()
        if pred.grad is None or (want > 0 and not pred.grad[mask].abs().sum() > 0):
            chk.fail(f"{case}: no gradient reached the masked patches' predictions")
        elif pred.grad[~mask].abs().sum() > 0:
            chk.fail(f"{case}: the visible patches' predictions receive gradient: only masked patches may "
                     f"enter the loss")
        else:
            chk.ok()
    chk.done()


def check_info_nce(fn) -> None:
    """fn(q, k, W) -> (logits, loss): logits (B, B) = q W k^T minus each row's max, and loss =
    the mean over rows i of -log softmax_j(logits[i, j]) at j = i (positives on the diagonal).

    Compared with `Contrastive.logits` and the cross-entropy of `Contrastive.loss` on a
    hand-made batch, on the queries and keys of a real ViT + contrastive head for two random
    crops of walker-walk stacks with a non-symmetric W, and on logits in the thousands (a W
    that has grown), where exp() overflows unless the row max is subtracted first."""
    from .auxiliary import Contrastive, info_nce
    from .vit import ViTEncoder

    chk = _Checker(fn, "contrastive logits and InfoNCE")
    stacks, g = _walker_stacks(), torch.Generator().manual_seed(SEED)
    torch.manual_seed(SEED)
    encoder, task = ViTEncoder(), Contrastive(batch_size=len(stacks))
    with torch.no_grad():
        real_q = task.project(encoder, random_crop(stacks, 84, g))
        real_k = task.project(encoder, random_crop(stacks, 84, g))
    hand_q = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.5, 0.5, 0.5]])
    hand_k = torch.tensor([[0.9, 0.1, 0.0], [0.0, 0.8, 0.3], [0.2, 0.0, 1.0], [0.4, 0.6, 0.5]])
    hand_w = torch.tensor([[1.0, 0.5, 0.0], [0.0, 1.0, 0.2], [0.3, 0.0, 1.0]])
    for case, q, k, W in (
            ("hand-made: B=4, 3-d queries and keys, a non-symmetric 3x3 W", hand_q, hand_k, hand_w),
            (f"{len(stacks)} real walker-walk stacks: q and k from a ViT + contrastive head on two random "
             f"crops, W = I + 0.1 N(0, 1)", real_q, real_k, torch.eye(128) + 0.1 * torch.randn(128, 128, generator=g)),
            ("the same queries, keys = queries + small noise, W = 40 I: logits in the thousands",
             real_q, real_q + 0.01 * torch.randn(real_q.shape, generator=g), 40 * torch.eye(128))):
        labels = torch.arange(len(q))
        want_logits, want_loss = info_nce(q, k, W)
        q_, w_ = q.clone().requires_grad_(True), W.clone().requires_grad_(True)
        ran, got = chk.call(case, q_, k.clone(), w_)
        if not ran:
            continue
        if not (isinstance(got, tuple) and len(got) == 2):
            chk.fail(f"{case}: expected a pair (logits, loss), got {type(got).__name__}")
            continue
        logits, loss = got
        raw = q @ W @ k.T

        def shifted(s):
            return s - s.max(dim=1, keepdim=True).values
        variants = {
            "q W k^T without subtracting each row's max (logits.max(dim=1, keepdim=True)): the softmax is "
            "the same, but exp() overflows once W grows": raw,
            "each column's max subtracted (dim=0): subtract each row's max": raw - raw.max(0, keepdim=True).values,
            "the overall max subtracted: subtract each row's own max": raw - raw.max(),
            "k W q^T: row i holds query i against every key j": shifted(k @ W @ q.T),
            "q W^T k^T: the similarity is q_i^T W k_j": shifted(q @ W.T @ k.T),
            "q k^T without W": shifted(q @ k.T)}
        atol = 1e-5 * max(1.0, raw.abs().max().item())
        if _differs(chk, case, "the logits", logits, want_logits, variants, atol=atol):
            continue
        if (loss := _scalar(chk, case, "the loss", loss)) is None:
            continue
        if not torch.isfinite(loss):
            chk.fail(f"{case}: the loss is {loss.item()}: exp() overflowed; compute it from the shifted logits "
                     f"(F.cross_entropy or logsumexp), not as log(exp(.) / sum(exp(.))) of q W k^T")
            continue
        variants = {
            "the paper's Eq. 3 as printed, without its minus sign (NOTES 4): the loss is -log softmax, "
            "whose minimum makes each positive the most likely key": -want_loss,
            "the sum over the batch: take the mean over the B rows": want_loss * len(q),
            "a softmax over each column (the queries) instead of each row (the keys)":
                F.cross_entropy(want_logits.T, labels)}
        if _differs(chk, case, "the loss", loss, want_loss, variants, atol=1e-5, rtol=1e-4):
            continue
        if not loss.requires_grad:
            chk.fail(f"{case}: the loss is not differentiable in q and W (no .detach(), no numpy)")
            continue
        loss.backward()
        if q_.grad is None or w_.grad is None or not (q_.grad.abs().sum() > 0 and w_.grad.abs().sum() > 0):
            chk.fail(f"{case}: no gradient reached q or W: both learn through this loss")
        else:
            chk.ok()
    chk.done()
