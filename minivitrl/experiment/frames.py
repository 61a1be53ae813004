"""Frame sets to pre-train an encoder on, made on the learner's machine (lesson 10).

The paper's closing question (Discussion and Future Work): which data serves best to
pre-train a control encoder? It names (i) a large general image set such as ImageNet,
(ii) frames of an expert policy, (iii) frames of a random policy, (iv) a mix of both.
This module makes (ii)-(iv) from the task itself:
  random  uniform random actions in the task's pixel env (the trainer's first init_steps);
  expert  the deterministic policy of a `sac-state` run (lesson 04), which acts on the
          state vector while the same physics is rendered to pixels: an expert's frames
          without a pixel agent;
  mix     `ratio` of expert frames and the rest random ones, drawn from both sets.
(i) is out of reach offline: no ImageNet ships with the course. A learner who has an image
set plugs it in as a FrameSet whose every frame is its own episode (step_in_episode 0, so
a stack repeats the image as the env's reset stack does), resized to image_size; the rest
of `pretrain` is unchanged.

A FrameSet is stored the way the replay buffer stores pixels (lesson 02): one 3xHxW uint8
frame per env reset or agent step, with its step in the episode; stacks are rebuilt on read
(`replay.stack_indices`), so a set costs a third of its stacks' bytes. The last
`held_out` episodes of each set are never trained on: they measure the pre-training loss
on frames it has not seen. Held out by whole episodes, not by frames: a stack reaches two
frames back, so a frame-level split would leak held-out frames into training stacks.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..config import make_config
from ..envs import make_env
from ..errors import ConfigError, RunFolderError
from ..replay import stack_indices
from ..sac import make_agent
from .runfolder import RunFolder, write_atomic
from .runs import load_run
from .train import train

FRAMES_FORMAT = "minivitrl-frames-1"
SOURCES = ("random", "expert", "mix")
FRAMES_SEED_OFFSET = 200_000


@dataclass
class FrameSet:
    """Frames (N, 3, H, W) uint8, one per env reset or agent step, and where each sits.

    `slots` are the frames a training stack may end at, `held_out` those of the held-out
    episodes; `info` says how the set was made (task, source, count, seconds, returns)."""
    frames: torch.Tensor
    step_in_episode: torch.Tensor   # (N,) int64: 0 = the episode's reset frame
    episode: torch.Tensor           # (N,) int64: episode number, 0.. within the set
    slots: torch.Tensor             # (M,) int64: training frames
    held_out: torch.Tensor          # (K,) int64: frames of the held-out episodes
    info: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.frames)

    @property
    def held_out_episodes(self) -> int:
        return int(self.episode[self.held_out].unique().numel())

    def stacks(self, slots: torch.Tensor, frame_stack: int = 3) -> torch.Tensor:
        """(B, 3 * frame_stack, H, W) uint8: the stack ending at each slot, oldest frame
        first, clamped at its episode's reset frame (as the env and the replay buffer do)."""
        idx = stack_indices(slots, self.step_in_episode, frame_stack - 1, len(self.frames))
        return self.frames[idx].flatten(1, 2)

    def save(self, path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        write_atomic(path, lambda f: torch.save({
            "format": FRAMES_FORMAT, "frames": self.frames, "step_in_episode": self.step_in_episode,
            "episode": self.episode, "slots": self.slots, "held_out": self.held_out, "info": self.info}, f))
        return path


def load_frames(path) -> FrameSet:
    """A FrameSet written by `FrameSet.save`; a weights-only load (it runs no code)."""
    path = Path(path)
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is the same user error
        raise RunFolderError(f"{path} is not a readable frame set ({type(exc).__name__}); make it "
                             f"again with frames.make_frames") from None
    if not isinstance(data, dict) or data.get("format") != FRAMES_FORMAT:
        raise RunFolderError(f"{path} is not a minivitrl frame set (format {FRAMES_FORMAT} expected)")
    return FrameSet(data["frames"], data["step_in_episode"], data["episode"], data["slots"],
                    data["held_out"], data["info"])


def split_episodes(episode: torch.Tensor, held_out: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(training frames, held-out frames): the last `held_out` episodes are held out."""
    last = int(episode.max()) + 1 if len(episode) else 0
    if not 0 <= held_out < last:
        raise ConfigError(f"held_out must be in 0..{last - 1} (the set has {last} episodes), got {held_out}")
    keep = episode < last - held_out
    return torch.nonzero(keep).squeeze(1), torch.nonzero(~keep).squeeze(1)


def collect(task: str, policy, episodes: int, seed: int = 0, image_size: int = 100,
            held_out: int = 1, action_repeat: int | None = None, info=None) -> FrameSet:
    """Roll out `policy(state) -> action in [-1, 1]^A` for `episodes` episodes of `task`,
    rendering one frame per reset and agent step. The env runs on states (the policy's
    input) and `render()` draws the same physics: what a pixel env would have shown."""
    if not isinstance(episodes, int) or episodes < 2:
        raise ConfigError(f"episodes must be an integer >= 2 (at least one to train on and one held out), "
                          f"got {episodes!r}")
    env = make_env(task, seed, pixels=False, image_size=image_size, action_repeat=action_repeat)
    frames, steps, numbers, returns = [], [], [], []
    start, cpu = time.perf_counter(), time.process_time()
    for number in range(episodes):
        state, _ = env.reset()
        frames.append(env.render())
        steps.append(0)
        t, total, done = 0, 0.0, False
        while not done:
            state, reward, terminated, truncated, _ = env.step(policy(state))
            t, total, done = t + 1, total + reward, terminated or truncated
            frames.append(env.render())
            steps.append(t)
        numbers += [number] * (t + 1)
        returns.append(round(float(total), 1))
    episode = torch.tensor(numbers)
    slots, held = split_episodes(episode, held_out)
    info = {**(info or {}), "task": task, "episodes": episodes, "held_out_episodes": held_out,
            "frames": len(frames), "seconds": round(time.perf_counter() - start, 1),
            "cpu_seconds": round(time.process_time() - cpu, 1), "returns": returns,
            "action_repeat": env.action_repeat}
    return FrameSet(torch.from_numpy(np.stack(frames)), torch.tensor(steps), episode, slots, held, info)


def random_policy(action_dim: int, seed: int = 0):
    """Uniform random actions in [-1, 1]^A, as the trainer's first `init_steps`."""
    rng = np.random.default_rng(seed)
    return lambda state: rng.uniform(-1.0, 1.0, action_dim)


def expert_policy(run_dir):
    """The deterministic (mean) action of a finished `sac-state` run's final checkpoint."""
    folder = RunFolder(run_dir)
    cfg = folder.config().replace(device="cpu")
    if cfg.method != "sac-state":
        raise ConfigError(f"{run_dir} is a {cfg.method} run; an expert for frame collection is a sac-state run")
    ckpt = folder.checkpoint()  # weights only, format checked
    env = make_env(cfg.task, cfg.seed, pixels=False, action_repeat=cfg.resolved_action_repeat())
    agent = make_agent("sac-state", env.observation_shape, env.action_dim, cfg)
    agent.load_state_dict(ckpt["agent"])
    return lambda state: agent.act(np.asarray(state, np.float32), deterministic=True)


def mix_indices(expert_episode: torch.Tensor, random_episode: torch.Tensor, ratio: float, size: int,
                held_out: int = 1, generator: torch.Generator | None = None):
    """The frames of a mix of `size` training frames, a share `ratio` of them expert ones.

    -> (expert frames, random frames), sorted LongTensors of indices into each set, of
    round(ratio * size) and size - round(ratio * size) distinct frames drawn uniformly from
    each set's training episodes: never from its last `held_out` episodes, which measure
    the loss on unseen frames. Raises ConfigError when a set has too few training frames.
    """
    if not 0 <= ratio <= 1:
        raise ConfigError(f"ratio is the expert share of the mix, in [0, 1], got {ratio!r}")
    n_expert = round(ratio * size)
    picks = []
    for name, episode, n in (("expert", expert_episode, n_expert), ("random", random_episode, size - n_expert)):
        train, _ = split_episodes(episode, held_out)
        if n > len(train):
            raise ConfigError(f"a mix of {size} frames at ratio {ratio} needs {n} {name} training frames; "
                              f"the {name} set has {len(train)}")
        picks.append(train[torch.randperm(len(train), generator=generator)[:n]].sort().values)
    return tuple(picks)


def mix(expert: FrameSet, random: FrameSet, ratio: float = 0.5, size: int | None = None,
        seed: int = 0) -> FrameSet:
    """Both sets' frames in one FrameSet (episodes renumbered), training on the `mix_indices`
    frames; size defaults to one set's training frames, so the mix is as big as each source."""
    size = min(len(expert.slots), len(random.slots)) if size is None else size
    held = expert.held_out_episodes
    if random.held_out_episodes != held:
        raise ConfigError(f"the expert set holds out {held} episodes, the random set {random.held_out_episodes}; "
                          f"make both with the same held_out")
    e, r = mix_indices(expert.episode, random.episode, ratio, size, held,
                       torch.Generator().manual_seed(seed))
    shift = len(expert)
    episode = torch.cat([expert.episode, random.episode + int(expert.episode.max()) + 1])
    info = {"task": expert.info["task"], "source": "mix", "ratio": ratio, "expert_frames": len(e),
            "random_frames": len(r), "frames": shift + len(random), "seconds": 0.0,
            "held_out_episodes": 2 * held}
    return FrameSet(torch.cat([expert.frames, random.frames]),
                    torch.cat([expert.step_in_episode, random.step_in_episode]), episode,
                    torch.cat([e, r + shift]), torch.cat([expert.held_out, random.held_out + shift]), info)


def make_frames(task: str, source: str, folder, episodes: int = 10, expert_steps: int = 3_000,
                seed: int = 1, ratio: float = 0.5, image_size: int = 100, progress: bool = False) -> FrameSet:
    """The `source` set of `task` in `folder` (made once, then read back): FOLDER/random.pt,
    FOLDER/expert.pt (after training FOLDER/expert-sac-state, `expert_steps` agent steps of
    sac-state at the default budget's other lengths), FOLDER/mix.pt. The seed is the env's and
    the expert run's: the same arguments give the same frames."""
    if source not in SOURCES:
        raise ConfigError(f"unknown frame source {source!r}; valid: {', '.join(SOURCES)}")
    folder = Path(folder)
    path = folder / f"{source}.pt"
    if path.exists():
        return load_frames(path)
    if source == "mix":
        expert = make_frames(task, "expert", folder, episodes, expert_steps, seed, image_size=image_size,
                             progress=progress)
        frames = mix(expert, make_frames(task, "random", folder, episodes, expert_steps, seed,
                                         image_size=image_size), ratio, seed=seed)
        frames.save(path)
        return frames
    info = {"source": source}
    if source == "random":
        policy = random_policy(make_env(task, seed, pixels=False).action_dim, seed)
    else:
        run_dir = train_expert(task, folder / "expert-sac-state", expert_steps, seed, progress)
        info.update(expert_run=str(run_dir), expert_steps=expert_steps,
                    expert_eval_return=load_run(run_dir).eval[-1]["eval_mean"])
        policy = expert_policy(run_dir)
    # Evaluation-mode episodes (the expert's mean action) on env seeds of their own: neither
    # the RL run's training env (seed) nor its evaluation env (seed + 100 000, train.py).
    frames = collect(task, policy, episodes, seed + FRAMES_SEED_OFFSET, image_size, info=info)
    frames.save(path)
    return frames


def train_expert(task: str, out, steps: int, seed: int = 1, progress: bool = False) -> Path:
    """A `sac-state` run of `steps` agent steps in `out` (lesson 04), or the finished one there."""
    init = min(1_000, steps // 3)
    cfg = make_config(None, task=task, method="sac-state", seed=seed, steps=steps, init_steps=init,
                      eval_every=max(1, steps // 3), out=str(out), device="cpu")
    state = RunFolder(out).state(cfg)
    if state.name == "done":
        return Path(out)
    if state.name == "foreign":
        raise RunFolderError(state.detail)
    return train(cfg, resume=state.name in ("resumable", "restartable"), progress=progress)
