"""The training loop: act, store, update, evaluate, checkpoint (lesson 05).

A run folder holds `config.json`, `machine.jsonl` (per start: the machine, torch threads,
and the device and precision that `auto` resolved to), `metrics.csv` (one `train` row per
episode, one `eval` row per evaluation; `step` = agent steps, `frame` = env frames =
step x action repeat) and
`checkpoint.pt`, written after each evaluation at an episode boundary, so that `resume`
restarts exactly there: same weights, optimiser moments, replay contents, RNG states and
log length. A resumed run is the run that was never interrupted.
"""
from __future__ import annotations

import csv
import json
import math
import os
import time
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from .bench import machine_info
from .config import Config, make_config
from .envs import check_task, make_env
from .methods import check_method, make_agent, uses_pixels
from .replay import ReplayBuffer
from .utils import rng_states, set_rng_states, set_seed

COLUMNS = ["kind", "step", "frame", "episode", "episode_reward", "eval_mean", "eval_std",
           "critic_loss", "actor_loss", "alpha_loss", "aux_loss", "entropy", "q",
           "temperature", "wall_time", "steps_per_sec"]
LOSSES = ("critic_loss", "actor_loss", "alpha_loss", "aux_loss")


class TrainingDiverged(RuntimeError):
    """A loss became NaN or infinite; the last good checkpoint is left as it was."""


def evaluate(agent, env, episodes: int) -> list[float]:
    """Returns of `episodes` episodes with the deterministic (mean) action, centre crop."""
    returns = []
    for _ in range(episodes):
        obs, _ = env.reset()
        done, total = False, 0.0
        while not done:
            obs, reward, terminated, truncated, _ = env.step(agent.act(obs, deterministic=True))
            total += reward
            done = terminated or truncated
        returns.append(total)
    return returns


def _env_kwargs(cfg: Config) -> dict:
    return dict(action_repeat=cfg.resolved_action_repeat(), pixels=uses_pixels(cfg.method),
                image_size=cfg.image_size, frame_stack=cfg.frame_stack)


class _Log:
    """Append-only CSV whose byte length is saved in each checkpoint (resume truncates to it)."""

    def __init__(self, path: Path, offset: int | None):
        if offset is None:
            with open(path, "w", newline="") as f:
                csv.writer(f).writerow(COLUMNS)
        else:
            with open(path, "r+b") as f:
                f.truncate(offset)
        self.path = path

    def write(self, row: dict) -> None:
        with open(self.path, "a", newline="") as f:
            csv.writer(f).writerow(["" if row.get(c) is None else row.get(c) for c in COLUMNS])

    def offset(self) -> int:
        return self.path.stat().st_size


def _check_finite(metrics: dict, step: int, run_dir: Path) -> None:
    for name in LOSSES:
        value = metrics.get(name)
        if value is not None and not math.isfinite(value):
            raise TrainingDiverged(f"{name} became {value} at agent step {step}; the last good "
                                   f"checkpoint in {run_dir} is kept (lower the learning rate or "
                                   f"check the inputs, then resume or restart)")


def _save_checkpoint(path: Path, state: dict) -> None:
    tmp = path.with_suffix(".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)  # atomic: a crash mid-save leaves the previous checkpoint intact


def train(cfg: Config | None = None, resume: bool = False, progress: bool = True,
          callback=None) -> Path:
    """Train `cfg.method` on `cfg.task`; returns the run folder. See module docstring.

    `callback(row)`, if given, gets each evaluation's log row as it is written (the live
    learning curve of `widgets.train_live`)."""
    cfg = cfg or make_config()
    run_dir = Path(cfg.out)
    ckpt_path = run_dir / "checkpoint.pt"
    ckpt = None
    if resume:
        if not ckpt_path.exists():
            raise FileNotFoundError(f"nothing to resume: {ckpt_path} does not exist")
        cfg = Config(**json.loads((run_dir / "config.json").read_text()))
        ckpt = torch.load(ckpt_path, weights_only=False)
    else:
        check_task(cfg.task)
        check_method(cfg.method)
        if (run_dir / "metrics.csv").exists():
            raise FileExistsError(f"{run_dir} already holds a run; pass --resume to continue it "
                                  f"or choose another --out")
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "config.json").write_text(json.dumps(cfg.to_dict(), indent=2))

    set_seed(cfg.seed)
    env = make_env(cfg.task, cfg.seed, **_env_kwargs(cfg))
    eval_env = make_env(cfg.task, cfg.seed + 100_000, **_env_kwargs(cfg))
    agent = make_agent(cfg.method, env.observation_shape, env.action_dim, cfg)
    buffer = ReplayBuffer.for_env(env, cfg.replay_capacity)
    repeat = env.action_repeat
    step, episode, next_eval, elapsed = 0, 0, 0, 0.0
    if ckpt is not None:
        agent.load_state_dict(ckpt["agent"])
        for name, opt in agent.optimizers().items():
            opt.load_state_dict(ckpt["optimizers"][name])
        buffer.load_state_dict(ckpt["replay"])
        env.set_random_state(ckpt["env_random"])
        eval_env.set_random_state(ckpt["eval_env_random"])
        set_rng_states(ckpt["rng"])
        step, episode, next_eval, elapsed = ckpt["step"], ckpt["episode"], ckpt["next_eval"], ckpt["elapsed"]
    log = _Log(run_dir / "metrics.csv", None if ckpt is None else ckpt["log_offset"])
    with open(run_dir / "machine.jsonl", "a") as f:
        f.write(json.dumps({"from_step": step, "device": str(agent.device),
                            "precision": "bf16" if agent.bf16 else "fp32", **machine_info()}) + "\n")

    def checkpoint():
        _save_checkpoint(ckpt_path, {
            "agent": agent.state_dict(),
            "optimizers": {k: o.state_dict() for k, o in agent.optimizers().items()},
            "replay": buffer.state_dict(), "env_random": env.random_state(),
            "eval_env_random": eval_env.random_state(), "rng": rng_states(), "step": step,
            "episode": episode, "next_eval": next_eval, "elapsed": elapsed,
            "log_offset": log.offset()})

    def run_eval():
        nonlocal next_eval
        returns = evaluate(agent, eval_env, cfg.eval_episodes)
        row = {"kind": "eval", "step": step, "frame": step * repeat, "episode": episode,
               "eval_mean": float(np.mean(returns)), "eval_std": float(np.std(returns)),
               "wall_time": round(elapsed + time.perf_counter() - t0, 2)}
        log.write(row)
        if callback is not None:
            callback(row)
        next_eval = step + cfg.eval_every
        bar.set_postfix(eval=f"{np.mean(returns):.0f}", refresh=False)
        return returns

    bar = tqdm(total=cfg.steps, initial=step, disable=not progress, unit="step",
               desc=f"{cfg.method} {cfg.task} s{cfg.seed}")
    t0 = time.perf_counter()
    if step == 0 and ckpt is None:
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
            _check_finite(metrics, step, run_dir)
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
            if step >= next_eval:
                run_eval()
                elapsed, t0 = elapsed + time.perf_counter() - t0, time.perf_counter()
                checkpoint()
            obs, _ = env.reset()
            ep_reward, ep_metrics, ep_steps, ep_start = 0.0, [], 0, time.perf_counter()
    if next_eval - cfg.eval_every < step:  # the run ended between evaluations
        run_eval()
        elapsed, t0 = elapsed + time.perf_counter() - t0, time.perf_counter()
        checkpoint()
    bar.close()
    return run_dir
