"""Every hyperparameter of a run in one typed dataclass, plus named budgets (lesson 05).

Defaults are the paper's Table II (see docs/paper-notes.md; "NOTES n" below is its decision n). Budgets only change how
long a run is and how big its batches are; a field given explicitly always wins.
Unit: `steps`, `init_steps` and `eval_every` count *agent steps* (policy decisions);
one agent step = `action_repeat` env frames.
"""
from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass

from .envs import ACTION_REPEAT
from .utils import PRECISIONS


@dataclass
class Config:
    # what to run
    task: str = "cartpole-swingup"
    method: str = "rad"
    seed: int = 1
    budget: str = "lesson"
    out: str = ""                    # run folder; empty = runs/{task}-{method}-s{seed}
    device: str = "auto"             # auto | cpu | cuda
    precision: str = "auto"          # auto | fp32 | bf16 (auto: bf16 where it is native and pays)
    # environment (Table II)
    action_repeat: int = 0           # 0 = the paper's per-task value
    image_size: int = 100
    crop_size: int = 84
    frame_stack: int = 3
    # length of the run (set by the budget unless given)
    steps: int = 0
    init_steps: int = 0              # uniform random actions, no updates, before learning
    eval_every: int = 0
    eval_episodes: int = 0
    batch_size: int = 0
    replay_capacity: int = 0
    # SAC (Table II and the SAC-AE conventions in NOTES)
    hidden_dim: int = 1024
    feature_dim: int = 128
    lr: float = 1e-3                 # encoder, actor, critic
    alpha_lr: float = 1e-4
    alpha_beta: float = 0.5
    discount: float = 0.99
    init_temperature: float = 0.1
    critic_tau: float = 0.01
    encoder_tau: float = 0.05
    actor_update_every: int = 2
    target_update_every: int = 2
    log_std_min: float = -10.0
    log_std_max: float = 2.0
    # ViT encoder (Table II; lesson 06)
    patch_size: int = 12             # 84 / 12 = 7 -> 49 tokens
    vit_dim: int = 128
    vit_depth: int = 4
    vit_heads: int = 8
    vit_mlp_dim: int = 128
    # auxiliary tasks (Table II and appendix; lesson 07)
    mae_mask_ratio: float = 0.75
    mae_decoder_dim: int = 64
    mae_decoder_depth: int = 2
    mae_decoder_heads: int = 4
    d2v_mask_ratio: float = 0.4
    d2v_top_k: int = 2
    d2v_beta: float = 2.0
    d2v_target: str = "mean"         # mean of top K (Data2Vec) | sum: the paper's sum over K+1 (NOTES 2)
    contrastive_batch: int = 128

    def resolved_action_repeat(self) -> int:
        return self.action_repeat or ACTION_REPEAT.get(self.task, 2)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


# Each budget says its unit: agent steps, except `frames` (env frames, divided by the
# task's action repeat: the PlaNet/CURL "100K" benchmark counts env frames).
BUDGETS: dict[str, dict] = {
    # a minute or two: CI and `make test`
    "smoke": dict(steps=200, init_steps=100, eval_every=100, eval_episodes=1,
                  batch_size=32, replay_capacity=10_000),
    # about 10-15 minutes for RAD on a 2-core CPU: a real, short learning curve
    "lesson": dict(steps=3_000, init_steps=1_000, eval_every=500, eval_episodes=5,
                   batch_size=128, replay_capacity=100_000),
    # 100 000 env frames per task, evaluated every 10 000 frames
    "cpu-100k": dict(frames=100_000, eval_every_frames=10_000, init_steps=1_000,
                     eval_episodes=10, batch_size=128, replay_capacity=100_000),
    # Table II exactly: 500 000 agent steps, batch 512
    "paper": dict(steps=500_000, init_steps=1_000, eval_every=10_000, eval_episodes=10,
                  batch_size=512, replay_capacity=100_000),
}
BUDGET_FIELDS = ("steps", "init_steps", "eval_every", "eval_episodes", "batch_size", "replay_capacity")


def default_budget() -> str:
    """MINIVITRL_BUDGET picks the default budget (CI sets `smoke`); otherwise `lesson`."""
    return os.environ.get("MINIVITRL_BUDGET", "lesson")


def make_config(budget: str | None = None, **overrides) -> Config:
    """A Config for `budget` (default: $MINIVITRL_BUDGET or lesson); overrides win.

    Raises ValueError naming the valid choices for a bad budget, field or step count.
    """
    budget = budget or default_budget()
    if budget not in BUDGETS:
        raise ValueError(f"unknown budget {budget!r}; valid: {', '.join(BUDGETS)}")
    names = {f.name for f in dataclasses.fields(Config)}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise ValueError(f"unknown config field(s) {', '.join(unknown)}; valid: {', '.join(sorted(names))}")
    cfg = Config(budget=budget, **{k: v for k, v in overrides.items() if v is not None})
    preset = dict(BUDGETS[budget])
    repeat = cfg.resolved_action_repeat()
    if "frames" in preset:
        preset["steps"] = preset.pop("frames") // repeat
        preset["eval_every"] = preset.pop("eval_every_frames") // repeat
    for name in BUDGET_FIELDS:
        if overrides.get(name) is None:
            setattr(cfg, name, preset[name])
    for name in ("steps", "eval_every", "eval_episodes", "batch_size", "replay_capacity"):
        if getattr(cfg, name) <= 0:
            raise ValueError(f"{name} must be a positive number, got {getattr(cfg, name)}")
    if cfg.precision not in PRECISIONS:
        raise ValueError(f"unknown precision {cfg.precision!r}; valid: {', '.join(PRECISIONS)}")
    if cfg.init_steps < 0:
        raise ValueError(f"init_steps must be >= 0, got {cfg.init_steps}")
    if not cfg.out:
        cfg.out = os.path.join("runs", f"{cfg.task}-{cfg.method}-s{cfg.seed}")
    return cfg
