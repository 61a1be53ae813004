"""The training loop: act, store, update, evaluate, checkpoint (lesson 05).

A run folder (default runs/{task}-{method}-s{seed}) is written and read only through
`runfolder.RunFolder`, whose docstring lists its files and its states (new, restartable,
resumable, done, foreign). Nothing is written until the config is validated, the folder's
state allows the run and env, buffer and agent are built; a run holds the folder's lock while
it writes, so a second writer is refused. A resume may change RESUMABLE_FIELDS (each change is
recorded in machine.jsonl and config.json) and refuses any other change. With --video,
video/eval-{step}.gif holds each evaluation's first episode (video.py).
"""
from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from ..config import Config, make_config, replay_slots
from ..envs import make_env
from ..errors import ConfigTypeError, MinivitrlError, RunFolderError
from ..replay import ReplayBuffer
from .runfolder import MetricsLog, RunFolder
from ..sac import make_agent
from ..utils import machine_info, numpy_state, numpy_state_tuple, rng_states, set_rng_states, set_seed
from .video import record_episode, save_episode

LOSSES = ("critic_loss", "actor_loss", "alpha_loss", "aux_loss")


class TrainingDiverged(MinivitrlError):
    """A loss became NaN or infinite; the last good checkpoint is left as it was."""


def evaluate(agent, env, episodes: int, video=None) -> list[float]:
    """Returns of `episodes` episodes with the deterministic (mean) action, centre crop;
    with `video` (a path), the first episode is also written there as a GIF (--video): the
    same episodes either way, so a run with --video is the run without it."""
    def policy(obs):
        return agent.act(obs, deterministic=True)

    returns = []
    for i in range(episodes):
        episode = record_episode(env, policy, frames=video is not None and i == 0)
        if episode.frames is not None:
            save_episode(episode, video)
        returns.append(episode.total)
    return returns


def _check_finite(metrics: dict, step: int, run_dir: Path, ckpt_step: int, lr: float) -> None:
    for name in LOSSES:
        value = metrics.get(name)
        if value is not None and not math.isfinite(value):
            raise TrainingDiverged(f"{name} became {value} at agent step {step}; the last good checkpoint "
                                   f"(step {ckpt_step}) in {run_dir} is kept: resume it with a lower "
                                   f"learning rate (python -m minivitrl train --resume --out {run_dir} "
                                   f"--lr {lr / 2:g}) or check the inputs")


# --- the loop ----------------------------------------------------------------------------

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
    cfg = (cfg or make_config()).validate()
    run_dir = Path(cfg.out or Path("runs") / cfg.run_name)
    folder = RunFolder(run_dir)
    state = folder.state()
    ckpt, changes = None, {}
    if state.name == "foreign":
        raise RunFolderError(state.detail)
    if state.name == "done" and not folder.checkpoint_path.exists():
        raise RunFolderError(f"{run_dir} holds a finished run (last evaluation at step {state.step}) and no "
                             f"checkpoint.pt (as in results/): there is nothing to continue; choose another --out")
    if resume and state.name == "new":
        raise RunFolderError(f"nothing to resume: {run_dir} holds no run")
    if not resume and state.name in ("resumable", "done"):
        raise RunFolderError(f"{run_dir} already holds a run; pass --resume to continue it or choose another --out")
    if state.name in ("resumable", "done"):
        changes = folder.changes(cfg)
        ckpt = folder.checkpoint()

    set_seed(cfg.seed)
    env = make_env(cfg.task, cfg.seed, **cfg.env_kwargs())
    eval_env = make_env(cfg.task, cfg.seed + 100_000, **cfg.env_kwargs())
    agent = make_agent(cfg.method, env.observation_shape, env.action_dim, cfg)
    slots = replay_slots(cfg) if ckpt is None else max(replay_slots(cfg), ckpt["replay"].get("size", 0))
    buffer = ReplayBuffer.for_env(env, slots)
    repeat = env.action_repeat
    step, episode, last_eval, elapsed = 0, 0, 0, 0.0
    log = MetricsLog(folder.log_path)
    fresh = ckpt is None
    with folder.lock():  # released when train returns or raises
        if not fresh:
            try:
                agent.load_state_dict(ckpt["agent"])
                for name, opt in agent.optimizers().items():
                    opt.load_state_dict(ckpt["optimizers"][name])
                    for group in opt.param_groups:  # the config's rates, which a resume may change
                        group["lr"] = cfg.alpha_lr if name == "alpha" else cfg.lr
                buffer.load_state_dict(ckpt["replay"])
                env.set_random_state(numpy_state_tuple(ckpt["env_random"]))
                eval_env.set_random_state(numpy_state_tuple(ckpt["eval_env_random"]))
                set_rng_states(ckpt["rng"])
                step, episode, last_eval, elapsed = ckpt["step"], ckpt["episode"], ckpt["last_eval"], ckpt["elapsed"]
                offset = ckpt["log_offset"]
            except (KeyError, RuntimeError, ValueError, TypeError) as exc:
                raise RunFolderError(f"{folder.checkpoint_path} does not fit this run's config "
                                     f"({str(exc).strip().splitlines()[0][:120]}); restore it from a copy, "
                                     f"or start the run again in a new --out") from None
            ckpt = None
            log.reopen(offset, step)

        # Inputs known good: now write.
        try:
            if fresh or changes:
                folder.write_config(cfg)
            if fresh:
                log.start()
            folder.add_start({"from_step": step, "device": str(agent.device),
                              "precision": "bf16" if agent.bf16 else "fp32", "changes": changes,
                              **machine_info()}, first=fresh)
        except OSError as exc:
            raise RunFolderError(f"cannot write the run folder {run_dir}: {exc.strerror or exc}") from None
        ckpt_step = step

        def checkpoint():
            nonlocal ckpt_step
            folder.save_checkpoint({
                "config": cfg.to_dict(), "agent": agent.state_dict(),
                "optimizers": {k: o.state_dict() for k, o in agent.optimizers().items()},
                "replay": buffer.state_dict(), "env_random": numpy_state(env.random_state()),
                "eval_env_random": numpy_state(eval_env.random_state()), "rng": rng_states(),
                "step": step, "episode": episode, "last_eval": last_eval, "elapsed": elapsed,
                "log_offset": log.offset()})
            ckpt_step = step

        def run_eval():
            nonlocal last_eval
            returns = evaluate(agent, eval_env, cfg.eval_episodes,
                               run_dir / "video" / f"eval-{step}.gif" if cfg.video else None)
            row = {"kind": "eval", "step": step, "frame": step * repeat, "episode": episode,
                   "eval_mean": float(np.mean(returns)), "eval_std": float(np.std(returns)),
                   "wall_time": round(elapsed + time.perf_counter() - t0, 2)}
            log.write(row)
            if callback is not None:
                callback(row)
            last_eval = step
            bar.set_postfix(eval=f"{np.mean(returns):.0f}", refresh=False)
            return returns

        bar = tqdm(total=cfg.steps, initial=step, disable=not progress, unit="step",
                   desc=f"{cfg.method} {cfg.task} s{cfg.seed}")
        t0 = time.perf_counter()
        if fresh:
            run_eval()
            checkpoint()
        obs, _ = env.reset()
        ep_reward, ep_metrics, ep_steps, ep_start = 0.0, [], 0, time.perf_counter()
        while step < cfg.steps:
            if step < cfg.init_steps:
                action = np.random.uniform(-1.0, 1.0, env.action_dim).astype(np.float32)
            else:
                action = agent.act(obs)
            next_obs, reward, terminated, truncated, _ = env.step(action)
            buffer.add(obs, action, reward, next_obs, terminated, truncated)
            obs, ep_reward, step, ep_steps = next_obs, ep_reward + reward, step + 1, ep_steps + 1
            if step > cfg.init_steps:
                metrics = agent.update(buffer.sample(cfg.batch_size, device=agent.device), step)
                _check_finite(metrics, step, run_dir, ckpt_step, cfg.lr)
                ep_metrics.append(metrics)
            bar.update(1)
            if terminated or truncated:
                episode += 1
                now = time.perf_counter()
                row = {k: float(np.mean([m[k] for m in ep_metrics if k in m]))
                       for k in ("critic_loss", "actor_loss", "alpha_loss", "aux_loss", "entropy",
                                 "q", "temperature") if any(k in m for m in ep_metrics)}
                log.write({"kind": "train", "step": step, "frame": step * repeat, "episode": episode,
                           "episode_reward": ep_reward, "wall_time": round(elapsed + now - t0, 2),
                           "steps_per_sec": round(ep_steps / (now - ep_start), 2), **row})
                if step >= last_eval + cfg.eval_every:
                    run_eval()
                    elapsed, t0 = elapsed + time.perf_counter() - t0, time.perf_counter()
                    checkpoint()
                obs, _ = env.reset()
                ep_reward, ep_metrics, ep_steps, ep_start = 0.0, [], 0, time.perf_counter()
        if last_eval < step:  # the run ended between evaluations
            run_eval()
            elapsed, t0 = elapsed + time.perf_counter() - t0, time.perf_counter()
            checkpoint()
        bar.close()
    return run_dir
