"""The training loop: act, store, update, evaluate, checkpoint (lesson 05).

A run folder (default runs/{task}-{method}-s{seed}) is written and read only through
`runfolder.RunFolder`, whose docstring lists its files and its states (new, restartable,
resumable, done, foreign). Nothing is written until the config is validated, the folder's
state allows the run and env, buffer and agent are built; a run holds the folder's lock while
it writes, so a second writer is refused. A resume may change RESUMABLE_FIELDS (each change is
recorded in machine.jsonl and config.json) and refuses any other change. With --video,
video/eval-{step}.gif (and .json, its traces) holds each evaluation's first episode (video.py). SIGUSR1 asks for a
checkpoint at the end of the current episode (`kill -USR1 PID`, or to a sweep, which passes it
on): a run about to be stopped, e.g. at the end of a machine's session, then resumes from
there instead of from its last evaluation. A checkpoint at an episode's end is the state the
loop would carry on from, so the resumed run is the uninterrupted one.
"""
from __future__ import annotations

import math
import signal
import threading
import time
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from ..config import Config, make_config, replay_slots
from ..envs import make_env
from ..errors import ConfigTypeError, MinivitrlError, RunFolderError
from ..replay import ReplayBuffer
from ..sac import make_agent
from ..utils import machine_info, numpy_state, numpy_state_tuple, rng_states, set_rng_states, set_seed
from .runfolder import MetricsLog, RunFolder, pretrained_trunk
from .video import record_episode, save_episode

LOSSES = ("critic_loss", "actor_loss", "alpha_loss", "aux_loss")
MEANS = LOSSES + ("entropy", "q", "temperature")  # a train row: their means over its episode's updates


CHECKPOINT_ASKED = threading.Event()  # set by SIGUSR1; the loop saves at the next episode end


def listen_for_checkpoint_requests() -> None:
    """SIGUSR1 sets CHECKPOINT_ASKED (signals reach only the main thread, so elsewhere: nothing)."""
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGUSR1, lambda *_: CHECKPOINT_ASKED.set())


class TrainingDiverged(MinivitrlError):
    """A loss became NaN or infinite; the last good checkpoint is left as it was."""


def evaluate(agent, env, episodes: int, video=None) -> list[float]:
    """Returns of `episodes` episodes with the deterministic (mean) action, centre crop;
    with `video` (a path), the first episode is also written there as a GIF (--video): the
    same episodes either way, so a run with --video is the run without it."""
    returns = []
    for i in range(episodes):
        episode = record_episode(env, lambda obs: agent.act(obs, deterministic=True),
                                 frames=video is not None and i == 0)
        if episode.frames is not None:
            save_episode(episode, video)
        returns.append(episode.total)
    return returns


def train(cfg: Config | None = None, resume: bool = False, progress: bool = True,
          callback=None) -> Path:
    """Train `cfg.method` on `cfg.task`; returns the run folder. See the module docstring.

    resume=True continues the run in `cfg.out` (a restartable one starts again); `cfg` must
    equal its config.json but for RESUMABLE_FIELDS. Raises a MinivitrlError for what a user
    can fix: a bad config or a foreign or damaged run folder before anything is written, a
    NaN loss (TrainingDiverged) with the last good checkpoint kept. `callback(row)`, if given,
    gets each evaluation's log row as it is written (the live curve of `widgets.train_live`).
    """
    if not isinstance(cfg, (Config, type(None))):
        raise ConfigTypeError(f"train takes a Config, got {type(cfg).__name__}: build one with "
                              f"mv.make_config(budget, **fields) or mv.Config(**fields)")
    trainer = Trainer(cfg or make_config(), resume, callback)
    listen_for_checkpoint_requests()
    with trainer.folder.lock():  # released when train returns or raises
        trainer.load()
        trainer.write_start()
        trainer.loop(progress)
    return trainer.run_dir


class Trainer:
    """One run, as DrQ-v2's Workspace: a method per stage of lesson 05's loop. What a resume
    needs is in its attributes and `save` writes them all: a resumed run is the uninterrupted one."""

    def __init__(self, cfg: Config, resume: bool, callback=None):
        self.cfg, self.callback, self.changes, ckpt = cfg, callback, {}, None
        run_dir = self.run_dir = Path(cfg.out or Path("runs") / cfg.run_name)
        self.folder = RunFolder(run_dir)
        state = self.folder.state()
        if state.name == "foreign":
            raise RunFolderError(state.detail)
        if state.name == "done" and not self.folder.checkpoint_path.exists():
            raise RunFolderError(f"{run_dir} holds a finished run (last evaluation at step {state.step}) and no "
                                 f"checkpoint.pt (as in results/): there is nothing to continue; choose another --out")
        if resume and state.name == "new":
            raise RunFolderError(f"nothing to resume: {run_dir} holds no run")
        if not resume and state.name in ("resumable", "done"):
            raise RunFolderError(f"{run_dir} already holds a run; pass --resume to continue it or choose another --out")
        if state.name in ("resumable", "done"):
            self.changes, ckpt = self.folder.changes(cfg), self.folder.checkpoint()
        self.fresh, self._ckpt = ckpt is None, ckpt  # `load` takes it (and frees its replay copy)
        set_seed(cfg.seed)  # and from here every draw, in this order, is part of the run
        self.env = make_env(cfg.task, cfg.seed, **cfg.env_kwargs())
        self.eval_env = make_env(cfg.task, cfg.seed + 100_000, **cfg.env_kwargs())
        self.agent = make_agent(cfg.method, self.env.observation_shape, self.env.action_dim, cfg,
                                trunk=pretrained_trunk(cfg))  # lesson 10: --init-encoder
        slots = replay_slots(cfg) if ckpt is None else max(replay_slots(cfg), ckpt["replay"].get("size", 0))
        self.buffer = ReplayBuffer.for_env(self.env, slots)
        self.log = MetricsLog(self.folder.log_path)
        self.step = self.episode = self.last_eval = self.ckpt_step = 0
        self.elapsed = 0.0  # seconds trained by earlier processes: wall_time goes on from them

    def load(self) -> None:
        """A resume's learning rates are the config's (the advice of TrainingDiverged)."""
        ckpt, self._ckpt = self._ckpt, None
        if ckpt is None:
            return
        try:
            self.agent.load_state_dict(ckpt["agent"])
            for name, opt in self.agent.optimizers().items():
                opt.load_state_dict(ckpt["optimizers"][name])
                for group in opt.param_groups:
                    group["lr"] = self.cfg.alpha_lr if name == "alpha" else self.cfg.lr
            self.buffer.load_state_dict(ckpt["replay"])
            self.env.set_random_state(numpy_state_tuple(ckpt["env_random"]))
            self.eval_env.set_random_state(numpy_state_tuple(ckpt["eval_env_random"]))
            set_rng_states(ckpt["rng"])
            self.step, self.episode, self.last_eval = ckpt["step"], ckpt["episode"], ckpt["last_eval"]
            self.elapsed, offset = ckpt["elapsed"], ckpt["log_offset"]
        except (KeyError, RuntimeError, ValueError, TypeError) as exc:
            raise RunFolderError(f"{self.folder.checkpoint_path} does not fit this run's config "
                                 f"({str(exc).strip().splitlines()[0][:120]}); restore it from a copy, "
                                 f"or start the run again in a new --out") from None
        self.ckpt_step = self.step
        self.log.reopen(offset, self.step)

    def write_start(self) -> None:
        """The first writes, once every input is known good (module docstring)."""
        try:
            if self.fresh or self.changes:
                self.folder.write_config(self.cfg)
            if self.fresh:
                self.log.start()
            self.folder.add_start({"from_step": self.step, "device": str(self.agent.device),
                                   "precision": "bf16" if self.agent.bf16 else "fp32", "changes": self.changes,
                                   **machine_info()}, first=self.fresh)
        except OSError as exc:
            raise RunFolderError(f"cannot write the run folder {self.run_dir}: {exc.strerror or exc}") from None

    def loop(self, progress: bool) -> None:
        cfg = self.cfg
        self.bar = tqdm(total=cfg.steps, initial=self.step, disable=not progress, unit="step",
                        desc=f"{cfg.method} {cfg.task} s{cfg.seed}")
        self.t0 = time.perf_counter()
        if self.fresh:  # the curve starts at the untrained policy
            self.log_eval()
            self.save()
        self.new_episode()
        while self.step < cfg.steps:
            if self.act_and_update():
                self.log_episode()
                if self.step >= self.last_eval + cfg.eval_every:
                    self.eval_and_save()
                elif CHECKPOINT_ASKED.is_set():
                    self.checkpoint()
                    self.bar.write(f"checkpoint at step {self.step} (SIGUSR1)")
                CHECKPOINT_ASKED.clear()
                self.new_episode()
        if self.last_eval < self.step:  # the run ended between evaluations
            self.eval_and_save()
        self.bar.close()

    def new_episode(self) -> None:
        self.obs, _ = self.env.reset()
        self.ep_reward, self.ep_metrics, self.ep_steps, self.ep_start = 0.0, [], 0, time.perf_counter()

    def act_and_update(self) -> bool:
        """One agent step; True if it ended the episode. Random actions for the first
        init_steps fill the replay (the paper's Table II), then one update per step."""
        cfg, agent = self.cfg, self.agent
        if self.step < cfg.init_steps:
            action = np.random.uniform(-1.0, 1.0, self.env.action_dim).astype(np.float32)
        else:
            action = agent.act(self.obs)
        next_obs, reward, terminated, truncated, _ = self.env.step(action)
        self.buffer.add(self.obs, action, reward, next_obs, terminated, truncated)
        self.obs, self.ep_reward, self.ep_steps = next_obs, self.ep_reward + reward, self.ep_steps + 1
        self.step += 1
        if self.step > cfg.init_steps:
            metrics = agent.update(self.buffer.sample(cfg.batch_size, device=agent.device), self.step)
            self.check_finite(metrics)
            self.ep_metrics.append(metrics)
        self.bar.update(1)
        return terminated or truncated

    def check_finite(self, metrics: dict) -> None:
        for name in LOSSES:
            value = metrics.get(name)
            if value is not None and not math.isfinite(value):
                raise TrainingDiverged(f"{name} became {value} at agent step {self.step}; the last good "
                                       f"checkpoint (step {self.ckpt_step}) in {self.run_dir} is kept: resume it "
                                       f"with a lower learning rate (python -m minivitrl train --resume --out "
                                       f"{self.run_dir} --lr {self.cfg.lr / 2:g}) or check the inputs")

    def log_episode(self) -> None:
        self.episode += 1
        now, ms = time.perf_counter(), self.ep_metrics
        self.log.write({"kind": "train", "step": self.step, "frame": self.step * self.env.action_repeat,
                        "episode": self.episode, "episode_reward": self.ep_reward,
                        "wall_time": round(self.elapsed + now - self.t0, 2),
                        "steps_per_sec": round(self.ep_steps / (now - self.ep_start), 2),
                        **{k: float(np.mean([m[k] for m in ms if k in m])) for k in MEANS
                           if any(k in m for m in ms)}})

    def log_eval(self) -> None:
        returns = evaluate(self.agent, self.eval_env, self.cfg.eval_episodes,
                           self.run_dir / "video" / f"eval-{self.step}.gif" if self.cfg.video else None)
        row = {"kind": "eval", "step": self.step, "frame": self.step * self.env.action_repeat,
               "episode": self.episode, "eval_mean": float(np.mean(returns)), "eval_std": float(np.std(returns)),
               "wall_time": round(self.elapsed + time.perf_counter() - self.t0, 2)}
        self.log.write(row)
        if self.callback is not None:
            self.callback(row)
        self.last_eval = self.step
        self.bar.set_postfix(eval=f"{np.mean(returns):.0f}", refresh=False)

    def eval_and_save(self) -> None:
        """A checkpoint follows each evaluation, and its elapsed includes it (wall_time goes on)."""
        self.log_eval()
        self.checkpoint()

    def checkpoint(self) -> None:
        """`save`, with elapsed up to now (so wall_time goes on from it after a resume)."""
        self.elapsed, self.t0 = self.elapsed + time.perf_counter() - self.t0, time.perf_counter()
        self.save()

    def save(self) -> None:
        """All a resume needs to go on bit for bit: weights, optimizer moments, replay, every
        RNG, counters, and the log's length (rows a crashed run wrote after it are dropped)."""
        agent = self.agent
        self.folder.save_checkpoint({
            "config": self.cfg.to_dict(), "agent": agent.state_dict(),
            "optimizers": {k: o.state_dict() for k, o in agent.optimizers().items()},
            "replay": self.buffer.state_dict(), "env_random": numpy_state(self.env.random_state()),
            "eval_env_random": numpy_state(self.eval_env.random_state()), "rng": rng_states(),
            "step": self.step, "episode": self.episode, "last_eval": self.last_eval, "elapsed": self.elapsed,
            "log_offset": self.log.offset()})
        self.ckpt_step = self.step
