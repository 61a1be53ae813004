"""RAD's own published agent on minivitrl's environment: the reference for the RAD column (issue 15).

    git clone https://github.com/MishaLaskin/rad /path/to/rad
    python tools/rad_reference.py --rad-dir /path/to/rad --seed 1 --out results/cpu-100k-rad-reference

Why: lesson 05 and results/ compare `minivitrl`'s RAD with the authors' code. This tool runs
the authors' `RadSacAgent` (curl_sac.py: its update, actor/critic/encoder, optimisers), its
`utils.ReplayBuffer` (which stores obs and next_obs) and its `data_augs.random_crop` — imported
from --rad-dir, nothing of them copied here — inside the loop of RAD's train.py: evaluate at
step 0 and every --eval-every agent steps on the training env (deterministic action, centre
crop), random actions for --init-steps steps, then one `agent.update` per step *before* the
env step, time-limit ends stored as not-done. Only the environment is ours:
`minivitrl.envs.make_env` (dm_control, 100x100 frames, the task's action repeat, 3 stacked
frames), so the two codes see the same pixels; RAD's dmc2gym wrapper and its FrameStack
are not used.

Settings default to `cpu-100k`'s (12 500 agent steps on cartpole-swingup, batch 128, 1 000
random steps, 10 evaluation episodes every 1 250 agent steps) and the agent's to the
paper's Table II as `minivitrl.make_config` holds them (feature dim 128, lr 1e-3, ...), with
RAD's own values where our Config has no such field (Adam beta1 0.9 for actor and critic,
4 conv layers of 32 filters). RAD's `--data_augs crop`.

The run folder is laid out as `train` writes it: config.json (the settings, as a valid `rad`
Config: what the two codes share), reference.json (which code ran them; `plot` labels the run
"RAD's code" and `report` never counts it as our `rad`), metrics.csv in
`minivitrl.experiment.runs.COLUMNS` (one train row per episode with that episode's mean losses, one
eval row per evaluation), machine.jsonl, and checkpoint.pt after each evaluation (the agent,
its optimisers, the buffer's filled part, every RNG, the log's length), so a killed run
continues with `--resume` exactly where it was: `python -m minivitrl plot OUT/* runs/...`.
SIGUSR1 asks for a checkpoint at the end of the current episode, as it does of `train` (a
session about to end sends it, and loses nothing); the run goes on.

Stubs (RAD's modules import these at import time, but nothing on this path uses them):
  gym       utils.py subclasses gym.Wrapper for its FrameStack; gym.spaces is used only
            inside that wrapper, which we do not build
  skimage   utils.py imports skimage.util.shape.view_as_windows for a crop we do not call
Each stub is put in place only when the real package is missing. RAD's logger (tensorboard,
termcolor, torchvision) and video (imageio) are never imported: the agent's `L` is the
`Losses` recorder below, which keeps the scalars and drops histograms.
"""
from __future__ import annotations

import argparse
import importlib
import json
import os
import random
import re
import signal
import subprocess
import sys
import time
import types
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from minivitrl.config import make_config  # noqa: E402
from minivitrl.envs import make_env  # noqa: E402
from minivitrl.experiment.runfolder import MetricsLog, RunFolder, write_atomic  # noqa: E402
from minivitrl.utils import machine_info  # noqa: E402

FORMAT = "minivitrl-rad-reference-1"
LOSS_KEYS = {"train_critic/loss": "critic_loss", "train_actor/loss": "actor_loss",
             "train_alpha/loss": "alpha_loss", "train_actor/entropy": "entropy",
             "train_alpha/value": "temperature"}


def stub_missing() -> list[str]:
    """Module stubs for what RAD imports but this path never calls (see the docstring)."""
    stubbed = []
    try:
        import gym  # noqa: F401
    except ImportError:
        gym = types.ModuleType("gym")
        gym.Wrapper = type("Wrapper", (), {"__init__": lambda self, env: setattr(self, "env", env)})
        gym.spaces = types.ModuleType("gym.spaces")
        sys.modules.update({"gym": gym, "gym.spaces": gym.spaces})
        stubbed.append("gym")
    try:
        from skimage.util.shape import view_as_windows  # noqa: F401
    except ImportError:
        def view_as_windows(*_, **__):
            raise NotImplementedError("stub: RAD's fast_random_crop is not on the RAD path")

        names = ("skimage", "skimage.util", "skimage.util.shape")
        mods = {n: types.ModuleType(n) for n in names}
        mods["skimage.util.shape"].view_as_windows = view_as_windows
        sys.modules.update(mods)
        stubbed.append("skimage")
    return stubbed


def import_rad(rad_dir: Path):
    if not (rad_dir / "curl_sac.py").is_file():
        sys.exit(f"rad_reference: {rad_dir} has no curl_sac.py; give --rad-dir a clone of "
                 f"https://github.com/MishaLaskin/rad")
    stubbed = stub_missing()
    sys.path.insert(0, str(rad_dir))
    return importlib.import_module("curl_sac"), importlib.import_module("utils"), stubbed


def rad_commit(rad_dir: Path) -> str:
    """The clone's commit (git, or a VERSION file beside it), or "unknown"."""
    try:
        return subprocess.run(["git", "-C", str(rad_dir), "rev-parse", "HEAD"], capture_output=True, text=True,
                              check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        found = re.search(r"\b[0-9a-f]{40}\b", (rad_dir / "VERSION").read_text()) if (rad_dir / "VERSION").exists() else None
        return found.group(0) if found else "unknown"


class Losses:
    """RAD's logger interface (`L.log`, `log_histogram`, `log_param`, `log_image`): keeps the scalars."""

    def __init__(self):
        self.values: dict[str, list[float]] = {}

    def log(self, key, value, step):
        if key in LOSS_KEYS:
            self.values.setdefault(LOSS_KEYS[key], []).append(float(torch.as_tensor(value).detach()))

    def log_histogram(self, *_):
        pass

    def log_param(self, *_):
        pass

    def log_image(self, *_):
        pass

    def episode_means(self) -> dict:
        means = {k: float(np.mean(v)) for k, v in self.values.items() if v}
        self.values = {}
        return means


def evaluate(agent, env, episodes: int, image_size: int, rad_utils) -> list[float]:
    """RAD's train.evaluate: deterministic action on the centre crop, on the training env."""
    returns = []
    for _ in range(episodes):
        obs, _ = env.reset()
        done, total = False, 0.0
        while not done:
            with rad_utils.eval_mode(agent):
                action = agent.select_action(rad_utils.center_crop_image(obs, image_size) / 255.0)
            obs, reward, terminated, truncated, _ = env.step(action)
            total += reward
            done = terminated or truncated
        returns.append(total)
    return returns


def nets(agent) -> dict:
    return {"actor": agent.actor, "critic": agent.critic, "critic_target": agent.critic_target}


def optimizers(agent) -> dict:
    return {"actor": agent.actor_optimizer, "critic": agent.critic_optimizer, "alpha": agent.log_alpha_optimizer}


def save(path: Path, agent, buf, env, loop: dict, log_offset: int) -> None:
    n = buf.capacity if buf.full else buf.idx
    state = {"format": FORMAT, **loop, "log_offset": log_offset,
             "nets": {k: m.state_dict() for k, m in nets(agent).items()}, "log_alpha": agent.log_alpha.detach().cpu(),
             "optimizers": {k: o.state_dict() for k, o in optimizers(agent).items()},
             "buffer": {"idx": buf.idx, "full": buf.full, **{k: torch.from_numpy(getattr(buf, k)[:n].copy())
                        for k in ("obses", "next_obses", "actions", "rewards", "not_dones")}},
             "rng": {"numpy": np.random.get_state(), "python": random.getstate(), "torch": torch.get_rng_state(),
                     "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
                     "env": env.random_state()}}
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def load(path: Path, agent, buf, env) -> dict:
    state = torch.load(path, map_location="cpu", weights_only=False)  # our own file: numpy RNG tuples
    if state.get("format") != FORMAT:
        sys.exit(f"rad_reference: {path} is not this tool's checkpoint")
    state.setdefault("evaluated", True)  # False: written at an episode's end, before that step's evaluation
    for k, m in nets(agent).items():
        m.load_state_dict(state["nets"][k])
    with torch.no_grad():
        agent.log_alpha.copy_(state["log_alpha"])
    for k, o in optimizers(agent).items():
        o.load_state_dict(state["optimizers"][k])
    b = state["buffer"]
    for k in ("obses", "next_obses", "actions", "rewards", "not_dones"):
        getattr(buf, k)[:len(b[k])] = b[k].numpy()
    buf.idx, buf.full = b["idx"], b["full"]
    rng = state["rng"]
    np.random.set_state(rng["numpy"])
    random.setstate(rng["python"])
    torch.set_rng_state(rng["torch"])
    if rng["cuda"] is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(rng["cuda"])
    env.set_random_state(rng["env"])
    return state


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description="RAD's own agent (MishaLaskin/rad) on minivitrl's env, logged as ours")
    p.add_argument("--rad-dir", type=Path, required=True, help="a clone of MishaLaskin/rad")
    p.add_argument("--task", default="cartpole-swingup")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--budget", default="cpu-100k", help="minivitrl budget for the lengths (default cpu-100k)")
    p.add_argument("--steps", type=int, help="agent steps (default: the budget's)")
    p.add_argument("--init-steps", type=int, help="random-action steps (default: the budget's)")
    p.add_argument("--batch-size", type=int, help="default: the budget's")
    p.add_argument("--eval-every", type=int, help="agent steps between evaluations (default: the budget's)")
    p.add_argument("--eval-episodes", type=int, help="default: the budget's")
    p.add_argument("--device", default="auto", help="auto (cuda if available, as RAD's train.py) | cpu | cuda")
    p.add_argument("--out", type=Path, default=ROOT / "results" / "cpu-100k-rad-reference",
                   help="the folder that gets TASK-rad-reference-sSEED/")
    p.add_argument("--resume", action="store_true", help="continue the run from its checkpoint.pt")
    args = p.parse_args(argv)
    asked = []  # SIGUSR1: a checkpoint at this episode's end
    signal.signal(signal.SIGUSR1, lambda *_: asked.append(True))

    cfg = make_config(args.budget, task=args.task, method="rad", seed=args.seed, steps=args.steps,
                      init_steps=args.init_steps, batch_size=args.batch_size, eval_every=args.eval_every,
                      eval_episodes=args.eval_episodes, device="cpu")
    run_dir = args.out / f"{cfg.task}-rad-reference-s{cfg.seed}"
    folder = RunFolder(run_dir)
    ckpt_path, log = folder.checkpoint_path, MetricsLog(folder.log_path)
    if ckpt_path.exists() != args.resume:
        sys.exit(f"rad_reference: {run_dir} " + ("already holds a run: pass --resume or choose another --out"
                                                  if ckpt_path.exists() else "holds no checkpoint to resume"))
    device = torch.device(("cuda" if torch.cuda.is_available() else "cpu") if args.device == "auto" else args.device)
    curl_sac, rad_utils, stubbed = import_rad(args.rad_dir)

    rad_utils.set_seed_everywhere(cfg.seed)
    repeat = cfg.resolved_action_repeat()
    env = make_env(cfg.task, cfg.seed, action_repeat=repeat, pixels=True, image_size=cfg.image_size,
                   frame_stack=cfg.frame_stack)
    obs_shape = (3 * cfg.frame_stack, cfg.crop_size, cfg.crop_size)
    buf = rad_utils.ReplayBuffer(obs_shape=env.observation_shape, action_shape=(env.action_dim,),
                                 capacity=min(cfg.replay_capacity, cfg.steps), batch_size=cfg.batch_size,
                                 device=device, image_size=cfg.crop_size, pre_image_size=cfg.image_size)
    agent = curl_sac.RadSacAgent(
        obs_shape=obs_shape, action_shape=(env.action_dim,), device=device, hidden_dim=cfg.hidden_dim,
        discount=cfg.discount, init_temperature=cfg.init_temperature, alpha_lr=cfg.alpha_lr,
        alpha_beta=cfg.alpha_beta, actor_lr=cfg.lr, actor_beta=0.9, actor_log_std_min=cfg.log_std_min,
        actor_log_std_max=cfg.log_std_max, actor_update_freq=cfg.actor_update_every, critic_lr=cfg.lr,
        critic_beta=0.9, critic_tau=cfg.critic_tau, critic_target_update_freq=cfg.target_update_every,
        encoder_type="pixel", encoder_feature_dim=cfg.feature_dim, encoder_lr=cfg.lr, encoder_tau=cfg.encoder_tau,
        num_layers=4, num_filters=32, log_interval=1, detach_encoder=False, latent_dim=128, data_augs="crop")
    L = Losses()

    run_dir.mkdir(parents=True, exist_ok=True)
    step, episode, elapsed = 0, 0, 0.0
    if args.resume:
        state = load(ckpt_path, agent, buf, env)
        step, episode, elapsed = state["step"], state["episode"], state["elapsed"]
        log.reopen(state["log_offset"], step)  # cut the rows written after the checkpoint (made again)
    else:
        folder.write_config(cfg.replace(out=str(run_dir), device=device.type))
        reference = {"label": "RAD's code", "code": "MishaLaskin/rad", "commit": rad_commit(args.rad_dir),
                     "agent": "curl_sac.RadSacAgent", "data_augs": "crop", "num_layers": 4, "num_filters": 32,
                     "actor_beta": 0.9, "critic_beta": 0.9, "loop": "train.py's, in this tool"}
        write_atomic(folder.reference_path, json.dumps(reference, indent=2).encode())
        log.start()
    folder.add_start({"from_step": step, "device": str(device), "precision": "fp32", "stubbed": stubbed,
                      **machine_info()}, first=not args.resume)

    t0, resumed = time.perf_counter(), args.resume and state["evaluated"]

    def checkpoint(evaluated: bool) -> None:
        """Save at `step`; `evaluated`: after that step's evaluation (else the resume makes it)."""
        nonlocal elapsed, t0
        elapsed, t0 = elapsed + time.perf_counter() - t0, time.perf_counter()
        save(ckpt_path, agent, buf, env, {"step": step, "episode": episode, "elapsed": elapsed,
                                          "evaluated": evaluated}, log.offset())

    done, ep_reward, ep_steps, ep_start = True, 0.0, 0, time.perf_counter()
    while step <= cfg.steps:
        if step % cfg.eval_every == 0 or step == cfg.steps:  # RAD's train.py: evaluate, then go on
            if not resumed:  # the checkpoint was written just after this evaluation
                returns = evaluate(agent, env, cfg.eval_episodes, cfg.crop_size, rad_utils)
                log.write({"kind": "eval", "step": step, "frame": step * repeat, "episode": episode,
                       "eval_mean": float(np.mean(returns)), "eval_std": float(np.std(returns)),
                       "wall_time": round(elapsed + time.perf_counter() - t0, 2)})
                print(f"step {step}: eval {np.mean(returns):.1f} ± {np.std(returns):.1f}", flush=True)
                checkpoint(evaluated=True)
                done = True  # the evaluation played on this env: the next step starts an episode
            resumed = False
            if step == cfg.steps:
                break
        if done:
            obs, _ = env.reset()
            done, ep_reward, ep_steps, ep_start = False, 0.0, 0, time.perf_counter()
        if step < cfg.init_steps:
            action = np.random.uniform(-1.0, 1.0, env.action_dim).astype(np.float32)
        else:
            with rad_utils.eval_mode(agent):
                action = agent.sample_action(obs / 255.0)
            agent.update(buf, L, step)  # RAD updates before the env step, from step init_steps on
        next_obs, reward, terminated, truncated, _ = env.step(action)
        buf.add(obs, action, reward, next_obs, float(terminated))  # a time-limit end is not a done
        obs, ep_reward, ep_steps, step = next_obs, ep_reward + reward, ep_steps + 1, step + 1
        done = terminated or truncated
        if done:
            episode += 1
            now = time.perf_counter()
            log.write({"kind": "train", "step": step, "frame": step * repeat, "episode": episode,
                   "episode_reward": ep_reward, "wall_time": round(elapsed + now - t0, 2),
                   "steps_per_sec": round(ep_steps / (now - ep_start), 2), **L.episode_means()})
            if asked:  # before this step's evaluation, if one is due
                checkpoint(evaluated=False)
                print(f"checkpoint at step {step} (SIGUSR1)", flush=True)
                asked.clear()
    print(f"done: {run_dir}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
