"""Watching the agent: one episode's frames, actions and rewards, kept as an animated GIF
(lesson 01; `train --video`, `python -m minivitrl watch`, `widgets.episode_player`).

The frames are the ones the agent sees: the newest frame of each pixel observation, which
the env has already rendered, so recording costs no extra render and shows exactly what
each decision was taken on. One GIF frame per agent step (the decision rate), each shown
for the simulated time that step covers (`env.step_seconds`: 80 ms on cartpole), so the
GIF plays in real time.

Why Pillow and a GIF: Pillow is installed with matplotlib, writes animated GIFs itself, and
every browser, notebook and GitHub page shows a GIF inline. An MP4 would need imageio and
an ffmpeg binary (a new dependency), and at 100x100 a GIF is already small enough to keep
with every run (measured: a 125-step cartpole episode is 76 kB, see `write_gif`).
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..envs import make_env
from ..errors import ConfigError, RunFolderError
from ..sac import make_agent
from .runfolder import RunFolder, read_json, write_atomic

# At most this many frames go into the one palette of a GIF (an even subsample of longer
# episodes): enough to see every colour a DMC scene has, a bounded cost for 1000-step ones.
_PALETTE_FRAMES = 64
# The shortest GIF frame: 12.5 frames a second, cartpole's and reacher's control rate. A task
# that decides faster keeps every k-th step (walker, finger, cheetah: every 2nd), which
# halves its file: a 500-step walker episode of random actions is 1.0 MB at every step,
# 0.53 MB at every 2nd (64 colours instead of 256 would save only 16 %).
MIN_FRAME_SECONDS = 0.08


@dataclass
class Episode:
    """One recorded episode of T agent steps (frames is None where they were not kept)."""
    frames: np.ndarray | None  # (T, H, W, 3) uint8: what the agent saw before each decision
    actions: np.ndarray        # (T, A) float32 in [-1, 1]: the decision taken on that frame
    rewards: np.ndarray        # (T,) the reward summed over the action repeat that followed
    total: float               # the return, summed in step order as `train.evaluate` sums it
    step_seconds: float        # simulated seconds per agent step (the GIF's frame duration)


def random_policy(action_dim: int, seed: int = 0):
    """Uniform random actions in [-1, 1]^A, seeded: the floor every curve is judged against."""
    rng = np.random.default_rng(seed)
    return lambda obs: rng.uniform(-1.0, 1.0, action_dim)


def record_episode(env, policy=None, seed: int = 0, frames: bool = True) -> Episode:
    """Play one episode of `policy(obs) -> action` (default: `random_policy(.., seed)`) in
    `env` from `env.reset()`. frames=False keeps only actions and rewards (an evaluation
    that writes no video). A state env (`pixels=False`) renders its frames for the recording."""
    policy = random_policy(env.action_dim, seed) if policy is None else policy
    obs, _ = env.reset()
    kept, actions, rewards, total, done = [], [], [], 0.0, False
    while not done:
        if frames:  # the render the env already made for this observation, channels last
            kept.append((obs[-3:] if env.pixels else env.render()).transpose(1, 2, 0))
        action = policy(obs)
        obs, reward, terminated, truncated, _ = env.step(action)
        actions.append(np.asarray(action, np.float32).reshape(-1))
        rewards.append(reward)
        total += reward
        done = terminated or truncated
    return Episode(np.stack(kept) if frames else None, np.stack(actions),
                   np.asarray(rewards, np.float64), total, env.step_seconds)


def check_frames(frames) -> np.ndarray:
    """frames as a (T, H, W, 3) uint8 array, or a ConfigError saying what was expected."""
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8 or len(frames) == 0:
        raise ConfigError(f"frames must be a uint8 array (T, H, W, 3) with T >= 1 (an Episode's "
                          f"frames), got {frames.dtype} {tuple(frames.shape)}")
    return frames


def gif_frames(frames):
    """(T, H, W, 3) uint8 -> T palette images sharing one 256-colour palette, no dithering.

    One palette for the episode keeps a pixel that does not move at the same index, so the
    encoder stores only the rectangle that changed in each frame (Pillow's default, a palette
    per frame, made the cartpole episode of `write_gif` 708 kB instead of 76 kB); dithering
    would add noise that defeats that and LZW both. The palette is an octree's: on that
    episode its error is 2.2 levels of 255 on average, at most 17, where median cut's, the
    other choice, reached 88 on the few pixels of the pole."""
    from PIL import Image

    frames = check_frames(frames)
    sample = frames[np.linspace(0, len(frames) - 1, min(len(frames), _PALETTE_FRAMES)).round().astype(int)]
    palette = Image.fromarray(np.concatenate(sample)).quantize(
        256, method=Image.Quantize.FASTOCTREE, dither=Image.Dither.NONE)
    return [Image.fromarray(f).quantize(palette=palette, dither=Image.Dither.NONE) for f in frames]


def gif_stride(step_seconds: float) -> int:
    """Agent steps per GIF frame: 1 where a step lasts at least MIN_FRAME_SECONDS."""
    return max(1, math.ceil(round(MIN_FRAME_SECONDS / step_seconds, 6)))


def write_gif(path, frames, step_seconds: float) -> Path:
    """An animated GIF of `frames`, one per agent step (every `gif_stride`-th on tasks faster
    than 12.5 steps a second), in real time, looping; written whole or not at all (temp file
    + rename). GIF times are whole centiseconds.

    Pillow merges a frame identical to the one before into one longer frame (a policy that
    holds still): the playing time stays the episode's. Measured on episodes of random
    actions: cartpole-swingup (125 steps) 76 kB, walker-walk (500 steps, every 2nd kept)
    0.53 MB, cheetah-run (250 steps) 350 kB before every 2nd was kept; raw, 30 kB a frame.
    """
    if not (np.isfinite(step_seconds) and step_seconds >= 0.01):
        raise ConfigError(f"step_seconds must be at least 0.01 (a GIF counts centiseconds), got {step_seconds!r}")
    stride = gif_stride(step_seconds)
    images = gif_frames(check_frames(frames)[::stride])
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        write_atomic(path, lambda f: images[0].save(f, format="GIF", save_all=True, append_images=images[1:],
                                                    duration=round(stride * step_seconds * 100) * 10,
                                                    loop=0, optimize=True))
    except OSError as exc:
        path.with_name(path.name + ".tmp").unlink(missing_ok=True)
        raise RunFolderError(f"cannot write the video {path}: {exc.strerror or exc}") from None
    return path


def save_episode(episode: Episode, path) -> Path:
    """`write_gif` of a recorded episode at its env's control rate, and beside it (same name,
    .json) its actions, rewards and return: the traces `episode_player` draws under the
    frames, a few kB, so a kept recording plays with them again (`load_episode`)."""
    path = write_gif(path, episode.frames, episode.step_seconds)
    traces = {"step_seconds": episode.step_seconds, "total": episode.total,
              "actions": np.round(episode.actions, 4).tolist(), "rewards": np.round(episode.rewards, 4).tolist()}
    write_atomic(path.with_suffix(".json"), json.dumps(traces).encode())
    return path


def load_episode(path) -> Episode:
    """The Episode `save_episode` kept at `path` (a GIF and its .json): each GIF frame is
    repeated by its duration in agent steps, undoing the merging of identical frames and the
    `gif_stride`, so frame t is again the one decided on at step t (within palette error)."""
    from PIL import Image, ImageSequence

    path = Path(path)
    traces = read_json(path.with_suffix(".json"), "an episode's traces (written by save_episode)")
    step_ms = traces["step_seconds"] * 1000
    frames = []
    try:
        with Image.open(path) as im:
            for frame in ImageSequence.Iterator(im):
                frames += [np.asarray(frame.convert("RGB"))] * max(1, round(frame.info["duration"] / step_ms))
    except OSError as exc:
        raise RunFolderError(f"{path} cannot be read as a GIF ({exc}); it is written by save_episode") from None
    rewards = np.asarray(traces["rewards"], np.float64)
    return Episode(np.stack(frames[:len(rewards)]), np.asarray(traces["actions"], np.float32), rewards,
                   traces["total"], traces["step_seconds"])




def load_policy(run_dir):
    """(agent, eval_env, cfg, step) of a run folder's latest checkpoint. The weights are
    loaded weights-only (no code from the file runs), on the CPU (watching needs no
    accelerator); the env is the run's evaluation env, freshly seeded (seed + 100 000).
    Raises RunFolderError naming what is missing or damaged."""
    path = Path(run_dir)
    if not path.is_dir():
        raise RunFolderError(f"{path} is not a folder; give a run folder written by `train` "
                             f"(it holds config.json and checkpoint.pt)")
    if not (path / "config.json").is_file():
        raise RunFolderError(f"{path} is not a run folder (no config.json); give one written by `train`")
    if not (path / "checkpoint.pt").is_file():
        raise RunFolderError(f"{path} holds no checkpoint.pt yet: a run writes it after its first "
                             f"evaluation; train the run, or wait for its first evaluation")
    folder = RunFolder(path)
    cfg = folder.config().replace(device="cpu")
    ckpt = folder.checkpoint(mmap=True)  # the replay is never read
    env = make_env(cfg.task, cfg.seed + 100_000, **cfg.env_kwargs())
    agent = make_agent(cfg.method, env.observation_shape, env.action_dim, cfg)
    try:
        agent.load_state_dict(ckpt["agent"])
    except (KeyError, RuntimeError) as exc:
        raise RunFolderError(f"{path / 'checkpoint.pt'} does not fit the run's config.json "
                             f"({str(exc).strip().splitlines()[0][:120]})") from None
    return agent, env, cfg, ckpt["step"]


def watch(run_dir, episodes: int = 1, out=None) -> tuple[Path, list[float], int]:
    """`python -m minivitrl watch`: `episodes` deterministic episodes of a run's latest
    policy (the mean action, as in its evaluations) into one GIF, default RUN_DIR/watch.gif
    (and its traces, watch.json: `save_episode`).
    -> (the GIF's path, each episode's return, the checkpoint's agent step)."""
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise ConfigError(f"episodes must be a positive integer, got {episodes!r}")
    out = Path(out) if out is not None else Path(run_dir) / "watch.gif"
    if out.suffix.lower() != ".gif":
        raise ConfigError(f"the video is an animated GIF: --out must end in .gif, got {str(out)!r}")
    agent, env, _, step = load_policy(run_dir)

    def policy(obs):
        return agent.act(obs, deterministic=True)

    played = [record_episode(env, policy) for _ in range(episodes)]
    save_episode(Episode(*(np.concatenate([getattr(e, k) for e in played]) for k in ("frames", "actions", "rewards")),
                         sum(e.total for e in played), env.step_seconds), out)
    return out, [e.total for e in played], step
