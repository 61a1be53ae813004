"""Every hyperparameter of a run in one typed dataclass, plus named budgets (lesson 05).

Defaults are the paper's Table II (see docs/paper-notes.md; "NOTES n" below is its decision n).
A budget only says how long a run is and how big its batches are: `Config(budget="paper")`
has the paper's lengths, `Config()` the `lesson` budget's, and a length given explicitly
always wins. Unit: `steps`, `init_steps` and `eval_every` count *agent steps* (policy
decisions); one agent step = `action_repeat` env frames.

A Config is checked once, when it is made, and cannot be changed afterwards (`replace`
makes a new, checked one): a bad value fails at once, in one line naming it and what is
valid, before anything is built or written. `add_config_flags` turns every field into a
CLI flag (`--batch-size`), so a flag reaches the trainer as the same checked Config.
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import numbers
import os
from dataclasses import dataclass

from .envs import ACTION_REPEAT, check_task
from .errors import ConfigError, ConfigTypeError
from .methods import METHODS
from .replay import check_memory, slot_bytes
from .utils import PRECISIONS, pick_device

# Each budget says its unit: agent steps, except `frames` (env frames, divided by the
# task's action repeat: the PlaNet/CURL "100K" benchmark counts env frames).
BUDGETS: dict[str, dict] = {
    # a minute or two: CI and `make test`
    "smoke": dict(steps=200, init_steps=100, eval_every=100, eval_episodes=1,
                  batch_size=32, replay_capacity=10_000),
    # about 22 minutes for RAD on 2 idle AVX2-only cores: a real, short learning curve (batch 64: on
    # a CPU without AVX-512 an update at 128 costs 2.2x one at 64)
    "lesson": dict(steps=3_000, init_steps=1_000, eval_every=500, eval_episodes=5,
                   batch_size=64, replay_capacity=100_000),
    # the longest CPU budget measured: RAD on cartpole-swingup climbs from ~20 to ~150-190 in
    # it, not yet clear of random actions (results/cpu-10k/README.md); batch 64 because an
    # update at 128 costs 2.2x one at 64 on a CPU without AVX-512
    "cpu-10k": dict(steps=10_000, init_steps=1_000, eval_every=1_000, eval_episodes=10,
                    batch_size=64, replay_capacity=100_000),
    # 100 000 env frames per task, evaluated every 10 000 frames
    "cpu-100k": dict(frames=100_000, eval_every_frames=10_000, init_steps=1_000,
                     eval_episodes=10, batch_size=128, replay_capacity=100_000),
    # the reproduction grid's: cpu-100k run twice as long, because at 100 000 frames RAD
    # cleared the random bar on one seed of two (results/cpu-100k/README.md)
    "cpu-200k": dict(frames=200_000, eval_every_frames=10_000, init_steps=1_000,
                     eval_episodes=10, batch_size=128, replay_capacity=100_000),
    # Table II exactly: 500 000 agent steps, batch 512
    "paper": dict(steps=500_000, init_steps=1_000, eval_every=10_000, eval_episodes=10,
                  batch_size=512, replay_capacity=100_000),
}
BUDGET_FIELDS = ("steps", "init_steps", "eval_every", "eval_episodes", "batch_size", "replay_capacity")
# What `train --resume` may change mid-run (train.py records each change in machine.jsonl).
RESUMABLE_FIELDS = ("lr", "alpha_lr", "steps", "eval_every", "eval_episodes", "device", "precision", "video")
ENCODER_MODES = ("train", "frozen")
MAX_SEED = 2**31 - 1  # NumPy and dm_control take 32-bit seeds; the eval env uses seed + 100 000
# A run no machine finishes is refused: a year of agent steps at 1 000 per second, faster than
# SAC from states updates on any GPU we measured (pixels: ~30 per second on a 2-core CPU).
FASTEST_STEPS_PER_S = 1_000
MAX_STEPS = 365 * 24 * 3600 * FASTEST_STEPS_PER_S


@dataclass(frozen=True)
class Config:
    # what to run
    task: str = "cartpole-swingup"
    method: str = "rad"
    seed: int = 1
    budget: str = "lesson"           # sets the lengths below that are not given (BUDGETS)
    out: str = ""                    # run folder; empty = runs/{task}-{method}-s{seed}
    device: str = "auto"             # auto | cpu | cuda | cuda:N
    precision: str = "auto"          # auto | fp32 | bf16 (auto: bf16 where it is native and pays)
    video: bool = False              # each evaluation's first episode -> video/eval-{step}.gif (video.py)
    # environment (Table II)
    action_repeat: int = 0           # 0 = the paper's per-task value
    image_size: int = 100
    crop_size: int = 84
    frame_stack: int = 3
    # length of the run: None = the budget's
    steps: int = None
    init_steps: int = None           # uniform random actions, no updates, before learning
    eval_every: int = None
    eval_episodes: int = None
    batch_size: int = None
    replay_capacity: int = None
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
    # pre-training, then fine-tuning (lesson 10)
    init_encoder: str = ""           # a `pretrain` folder: the ViT's trunk starts from its weights
    encoder_mode: str = "train"      # train (fine-tune) | frozen: the trunk never moves in RL

    def resolved_action_repeat(self) -> int:
        """The one place `action_repeat = 0` becomes the paper's per-task value (2 elsewhere)."""
        return self.action_repeat or ACTION_REPEAT.get(self.task, 2)

    def env_kwargs(self) -> dict:
        """`make_env`'s arguments for this run (its seed aside)."""
        return dict(action_repeat=self.resolved_action_repeat(), pixels=METHODS[self.method].pixels,
                    image_size=self.image_size, frame_stack=self.frame_stack)

    @property
    def run_name(self) -> str:
        return run_name(self.task, self.method, self.seed)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def replace(self, **changes) -> "Config":
        """A new Config with `changes`, checked like any other."""
        return dataclasses.replace(self, **changes)

    def __post_init__(self) -> None:
        """Fill the lengths from the budget, then check every field: ConfigError (or
        NotEnoughMemory) naming the first bad value and what is valid."""
        self._check_type("budget", "str")
        if self.budget not in BUDGETS:
            raise ConfigError(f"unknown budget {self.budget!r}; valid: {', '.join(BUDGETS)}")
        self._apply_budget()
        for f in dataclasses.fields(self):
            self._check_type(f.name, f.type)
        for name, allowed in (("method", METHODS), ("precision", PRECISIONS), ("d2v_target", ("mean", "sum")),
                              ("encoder_mode", ENCODER_MODES)):
            if getattr(self, name) not in allowed:
                raise ConfigError(f"unknown {name} {getattr(self, name)!r}; valid: {', '.join(allowed)}")
        check_task(self.task)
        pick_device(self.device)
        for name, ok, valid in _RULES:
            if not ok(getattr(self, name)):
                raise ConfigError(f"{name} must be {valid}, got {getattr(self, name)!r}")
        if self.steps > MAX_STEPS:
            raise ConfigError(f"steps {self.steps:,} would take {self.steps / MAX_STEPS:,.3g} years even at "
                              f"{FASTEST_STEPS_PER_S:,} agent steps per second; valid: at most {MAX_STEPS:,}")
        self._check_together(METHODS[self.method].pixels)

    def _check_type(self, name: str, kind: str) -> None:
        value = getattr(self, name)
        ok = (isinstance(value, int) and not isinstance(value, bool) if kind == "int" else
              isinstance(value, (int, float)) and not isinstance(value, bool) if kind == "float" else
              isinstance(value, bool) if kind == "bool" else isinstance(value, str))
        if not ok:
            raise ConfigTypeError(f"{name} must be {_KIND[kind]}, got {value!r}")

    def _apply_budget(self) -> None:
        """The budget's value for every length left None; `frames` budgets count env frames,
        so they are divided by the task's action repeat (the PlaNet/CURL "100K")."""
        preset = dict(BUDGETS[self.budget])
        if "frames" in preset:
            self._check_type("action_repeat", "int")
            self._check_type("task", "str")
            repeat = max(self.resolved_action_repeat(), 1)
            preset["steps"] = preset.pop("frames") // repeat
            preset["eval_every"] = preset.pop("eval_every_frames") // repeat
        for name in BUDGET_FIELDS:
            if getattr(self, name) is None:
                object.__setattr__(self, name, preset[name])

    def _check_together(self, pixels: bool) -> None:
        """Rules between fields, then the memory the run will need."""
        def need(ok: bool, message: str) -> None:
            if not ok:
                raise ConfigError(message)

        need(self.log_std_min < self.log_std_max,
             f"log_std_min ({self.log_std_min}) must be below log_std_max ({self.log_std_max})")
        stack = self.frame_stack if pixels else 1
        need(self.replay_capacity > stack + 1, f"replay_capacity must exceed frame_stack + 1 = "
             f"{stack + 1}, got {self.replay_capacity}")
        need(self.batch_size <= self.replay_capacity, f"batch_size must be at most replay_capacity "
             f"({self.replay_capacity:,}), got {self.batch_size:,}")
        if pixels:
            need(self.crop_size <= self.image_size, f"crop_size must be at most image_size "
                 f"({self.image_size}), got {self.crop_size}")
        if self.method == "rad":  # 4 convolutions, the first of stride 2 (encoders.CNNEncoder)
            need(self.crop_size >= 15, f"crop_size must be at least 15 for the CNN's 4 convolutions, "
                 f"got {self.crop_size}")
        if self.method.startswith("vit"):
            need(self.crop_size % self.patch_size == 0, f"patch_size must divide crop_size "
                 f"({self.crop_size}), got {self.patch_size}; valid: "
                 f"{', '.join(str(p) for p in range(1, self.crop_size + 1) if self.crop_size % p == 0)}")
            need(self.vit_dim % self.vit_heads == 0, f"vit_heads must divide vit_dim ({self.vit_dim}), "
                 f"got {self.vit_heads}")
            tokens = (self.crop_size // self.patch_size) ** 2
            name = {"vit-mae": "mae_mask_ratio", "vit-data2vec": "d2v_mask_ratio"}.get(self.method)
            if name:  # vit.random_masking keeps int(N (1 - ratio)) tokens
                ratio = getattr(self, name)
                need(int(tokens * (1 - ratio) + 1e-9) >= 1, f"{name} {ratio} keeps none of the "
                     f"{tokens} tokens; valid: at most {1 - 1 / tokens:.3f}")
        if self.init_encoder or self.encoder_mode != "train":
            need(self.method.startswith("vit"), f"init_encoder and encoder_mode {self.encoder_mode} are for a "
                 f"ViT method (a pre-trained ViT trunk, lesson 10), got method {self.method}")
        if self.method == "vit-mae":
            need(self.mae_decoder_dim % self.mae_decoder_heads == 0, f"mae_decoder_heads must divide "
                 f"mae_decoder_dim ({self.mae_decoder_dim}), got {self.mae_decoder_heads}")
        if self.method == "vit-data2vec":
            top = self.d2v_top_k + (self.d2v_target == "sum")
            need(top <= self.vit_depth, f"d2v_top_k must be at most vit_depth ({self.vit_depth})"
                 f"{' - 1 with d2v_target sum' if self.d2v_target == 'sum' else ''}, got {self.d2v_top_k}")
        if pixels:  # a state buffer is a few MB; ReplayBuffer checks it when built
            self._check_memory()

    def _check_memory(self) -> None:
        """The replay buffer as the trainer sizes it, the checkpoint's copy of it, and one
        sampled batch (its uint8 stacks and float crops; the networks' activations come on
        top), against what this process may use (replay.available_memory: the cgroup limit
        where there is one)."""
        frame = (3, self.image_size, self.image_size)
        slot = slot_bytes(frame, action_dim=6)  # 6: the largest action of the paper's tasks
        per_sample = (self.frame_stack + 1) * slot + 2 * 3 * self.frame_stack * self.crop_size ** 2 * 5
        slots = replay_slots(self)
        check_memory(f"a replay buffer of {slots:,} frames ({self.image_size}x{self.image_size}) and "
                     f"its checkpoint copy", slots, 2 * slot, "replay_capacity")
        check_memory(f"a replay buffer of {slots:,} frames, its checkpoint copy and a batch of "
                     f"{self.batch_size:,}", self.batch_size, per_sample, "batch_size", fixed=2 * slots * slot)


def replay_slots(cfg: Config) -> int:
    """Slots the trainer's buffer gets: a run fills at most one per step and one per episode
    start (2 x steps), so a short run neither claims nor is refused memory it cannot use.
    Below that bound the ring never wraps, so the run is the same as with the full capacity."""
    return min(cfg.replay_capacity, 2 * cfg.steps + 1)


_KIND = {"int": "an integer", "float": "a number", "bool": "true or false", "str": "a string"}
_FINITE = math.isfinite


def _positive(x):
    return x > 0 and _FINITE(x)


def _unit_open_closed(x):  # (0, 1]
    return 0 < x <= 1


_RULES = [  # (field, test, what is valid)
    ("seed", lambda x: 0 <= x <= MAX_SEED, f"an integer in 0..{MAX_SEED}"),
    ("action_repeat", lambda x: 0 <= x <= 1000, "in 1..1000 env frames, or 0 for the task's own"),
    ("init_steps", lambda x: x >= 0, ">= 0"),
    *((name, _positive, "a positive integer") for name in (
        "image_size", "crop_size", "frame_stack", "steps", "eval_every", "eval_episodes",
        "batch_size", "replay_capacity", "hidden_dim", "feature_dim", "actor_update_every",
        "target_update_every", "patch_size", "vit_dim", "vit_depth", "vit_heads", "vit_mlp_dim",
        "mae_decoder_dim", "mae_decoder_depth", "mae_decoder_heads", "d2v_top_k", "contrastive_batch")),
    *((name, _positive, "a finite number > 0") for name in ("lr", "alpha_lr", "init_temperature", "d2v_beta")),
    ("alpha_beta", lambda x: 0 <= x < 1, "in [0, 1)"),
    ("discount", _unit_open_closed, "in (0, 1]"),
    ("critic_tau", _unit_open_closed, "in (0, 1]"),
    ("encoder_tau", _unit_open_closed, "in (0, 1]"),
    ("log_std_min", _FINITE, "a finite number"),
    ("log_std_max", _FINITE, "a finite number"),
    ("mae_mask_ratio", lambda x: 0 < x < 1, "in (0, 1)"),
    ("d2v_mask_ratio", lambda x: 0 < x < 1, "in (0, 1)"),
]


def _refusing_unknown_fields(init):
    """Config(**fields) with a misspelt field raises the library's ConfigTypeError (still a
    TypeError) naming the valid fields, as make_config does, not the dataclass's bare TypeError."""
    def __init__(self, *args, **fields):
        names = [f.name for f in dataclasses.fields(Config)]
        unknown = sorted(set(fields) - set(names))
        if unknown:
            raise ConfigTypeError(f"unknown config field(s) {', '.join(unknown)}; valid: {', '.join(names)}")
        init(self, *args, **fields)
    __init__.__doc__, __init__.__wrapped__ = init.__doc__, init
    return __init__


Config.__init__ = _refusing_unknown_fields(Config.__init__)


def default_budget() -> str:
    """MINIVITRL_BUDGET picks the default budget (CI sets `smoke`); otherwise `lesson`."""
    return os.environ.get("MINIVITRL_BUDGET", "lesson")


def run_name(task: str, method: str, seed: int) -> str:
    """A run folder's name, `{task}-{method}-s{seed}` (under runs/, or a sweep's folder)."""
    return f"{task}-{method}-s{seed}"


def make_config(budget: str | None = None, **overrides) -> Config:
    """The Config of `budget` (default: $MINIVITRL_BUDGET or lesson) with `overrides` (None
    means "not given") and its run folder under runs/ unless `out` is given."""
    given = {k: v for k, v in overrides.items() if v is not None}
    if not given.get("out"):
        named = {f.name: given.get(f.name, f.default) for f in dataclasses.fields(Config)}
        given["out"] = os.path.join("runs", run_name(named["task"], named["method"], named["seed"]))
    return Config(budget=budget or default_budget(), **given)


def check_action_dim(action_dim) -> None:
    if isinstance(action_dim, bool) or not isinstance(action_dim, numbers.Integral) or action_dim < 1:
        raise ConfigError(f"action_dim must be a positive integer (the env's action_dim), got {action_dim!r}")


_TYPES = {"int": int, "float": float, "str": str}


def add_config_flags(parser: argparse.ArgumentParser, exclude=()) -> None:
    """One flag per Config field (`--batch-size` for batch_size) but `exclude`; each defaults
    to None, so a command can tell the flags that were given from those that were not."""
    for f in dataclasses.fields(Config):
        if f.name in exclude:
            continue
        flag, default = "--" + f.name.replace("_", "-"), "from --budget" if f.name in BUDGET_FIELDS else repr(f.default)
        if f.name == "budget":
            default = "$MINIVITRL_BUDGET or lesson"
        if f.type == "bool":  # --video / --no-video
            parser.add_argument(flag, dest=f.name, default=None, action=argparse.BooleanOptionalAction,
                                help=f"default: {default}")
        else:
            parser.add_argument(flag, dest=f.name, type=_TYPES[f.type], default=None, help=f"default: {default}")


def config_overrides(args, exclude=(), given_only=False) -> dict:
    """The Config fields of parsed `args` (None = not given), but `exclude`; only those given
    on the command line when `given_only`."""
    return {f.name: getattr(args, f.name) for f in dataclasses.fields(Config)
            if f.name not in exclude and not (given_only and getattr(args, f.name) is None)}
