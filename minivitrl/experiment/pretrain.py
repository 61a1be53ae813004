"""First pre-train, then fine-tune: the ViT encoder trained by MAE alone on a frame set (lesson 10).

The paper's closing question: ViTs are data-hungry, and vision's answer is to pre-train
them on images before the task. Here the encoder is pre-trained with the course's own MAE
(lesson 07) on a FrameSet (`frames.py`), with the RL update's augmentation: each stack is
randomly cropped to `crop_size`, so the encoder sees the inputs it will see in RL. A folder
written by `pretrain` holds
  encoder.pt          {"format", "config": the ViT's fields, "trunk": the trunk's weights,
                       "mae": the decoder's, "info"}; read with a weights-only load
  loss.csv            step, train loss (mean since the last row), held-out loss
  reconstructions.pt  uint8 centre crops of held-out stacks: `load_for_viewer` gives
                      (encoder, mae, crops) for lesson 07's `widgets.mae_viewer`
Only the trunk is saved and loaded: patch embedding, positional embedding, mask vector,
blocks, final norm. The projection `fc`/`ln` (the critic's head) is never trained by MAE,
so the RL run starts it fresh, as it does the actor's projection.

`train --init-encoder DIR` starts an RL run from such a trunk (`runfolder.pretrained_trunk`); with
`--encoder-mode frozen` the trunk never moves: it gets no gradient and no optimiser owns it,
and its EMA target, a copy of the same weights, stays equal to it (the EMA of a constant).
"""
from __future__ import annotations

import csv
import time
from pathlib import Path

import torch

from tqdm.auto import tqdm

from ..augment import center_crop, random_crop
from ..config import Config, make_config
from ..encoders import load_encoder_weights, trunk_state_dict  # noqa: F401  (lesson 10 reads them here)
from ..errors import ConfigError, RunFolderError
from ..sac import adam, make_encoder
from ..utils import set_seed
from .frames import make_frames
from .runfolder import ENCODER_FIELDS, ENCODER_FORMAT, pretrained_trunk, read_encoder  # noqa: F401  (lesson 10 reads them here)

MAE_FIELDS = ("mae_mask_ratio", "mae_decoder_dim", "mae_decoder_depth", "mae_decoder_heads")  # and the decoder's


def _positive(**values) -> None:
    for name, value in values.items():
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise ConfigError(f"{name} must be a positive integer, got {value!r}")


def build(cfg: Config):
    """The ViT and the MAE decoder of `cfg`, made as the agent of vit-mae makes them."""
    return make_encoder("vit-mae", cfg, (3 * cfg.frame_stack, cfg.image_size, cfg.image_size))


@torch.no_grad()
def held_out_loss(encoder, mae, crops: torch.Tensor, seed: int = 0) -> float:
    """MAE's loss on fixed held-out crops under fixed masks: comparable between steps."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return float(mae.loss(crops, crops, encoder, None)[0])


def pretrain(frames, out, steps: int = 1_000, batch_size: int = 64, lr: float | None = None,
             seed: int = 1, log_every: int = 50, cfg: Config | None = None, progress: bool = False) -> Path:
    """Pre-train `cfg`'s ViT (default: the paper's) with MAE on `frames` for `steps` Adam
    steps of `batch_size` random crops; writes encoder.pt, loss.csv, reconstructions.pt in
    `out` (see the module docstring) and returns it. lr defaults to the RL run's cfg.lr,
    the rate lesson 07's auxiliary optimiser trains the same MAE with."""
    cfg = cfg or make_config("lesson")
    _positive(steps=steps, batch_size=batch_size, log_every=log_every)
    if tuple(frames.frames.shape[1:]) != (3, cfg.image_size, cfg.image_size):
        raise ConfigError(f"the frames are {tuple(frames.frames.shape[1:])}, the config's image is "
                          f"(3, {cfg.image_size}, {cfg.image_size}); make them with image_size={cfg.image_size}")
    out = Path(out)
    if (out / "encoder.pt").exists():
        raise RunFolderError(f"{out} already holds a pre-trained encoder; choose another --out")
    set_seed(seed)
    encoder, mae = build(cfg)
    opt = adam([*encoder.parameters(), *mae.parameters()], lr or cfg.lr)
    crops = center_crop(frames.stacks(frames.held_out[torch.linspace(0, len(frames.held_out) - 1, 64).long()],
                                      cfg.frame_stack), cfg.crop_size)
    rows, since, start = [{"step": 0, "train_loss": "", "held_out_loss": held_out_loss(encoder, mae, crops)}], [], time.perf_counter()
    for step in tqdm(range(1, steps + 1), disable=not progress, desc=f"MAE on {frames.info.get('source')} frames"):
        slots = frames.slots[torch.randint(len(frames.slots), (batch_size,))]
        obs = random_crop(frames.stacks(slots, cfg.frame_stack), cfg.crop_size)
        loss, _ = mae.loss(obs, obs, encoder, None)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        since.append(loss.item())
        if step % log_every == 0 or step == steps:
            rows.append({"step": step, "train_loss": sum(since) / len(since),
                         "held_out_loss": held_out_loss(encoder, mae, crops)})
            since = []
    seconds = round(time.perf_counter() - start, 1)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "loss.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, ["step", "train_loss", "held_out_loss"])
        writer.writeheader()
        writer.writerows(rows)
    torch.save(crops[:8].clone(), out / "reconstructions.pt")
    info = {**{k: v for k, v in frames.info.items() if isinstance(v, (int, float, str))},
            "steps": steps, "batch_size": batch_size, "seed": seed, "seconds": seconds}
    torch.save({"format": ENCODER_FORMAT, "config": {k: getattr(cfg, k) for k in ENCODER_FIELDS + MAE_FIELDS + ("image_size",)},
                "trunk": trunk_state_dict(encoder), "mae": mae.state_dict(), "info": info}, out / "encoder.pt")
    return out


# Trained trunks shipped with the course (tools/ship_encoder.py, in pretrain's format, half
# precision): `vit-rl-<task>` from an RL run's checkpoint (lesson 06's attention),
# `vit-mae-<task>` a pre-training folder with its decoder (lesson 07's reconstructions).
SHIPPED = Path(__file__).resolve().parents[1] / "data"


def load_encoder(folder):
    """(encoder, info) of a `pretrain` folder or a SHIPPED one: a fresh ViT of the folder's
    fields with its trunk (fp32; the projection head stays fresh), in eval mode, and where the
    weights came from (lesson 06: what a trained encoder attends to)."""
    data = read_encoder(folder)
    encoder, _ = build(Config(**data["config"]))
    return load_encoder_weights(encoder, data["trunk"]).eval(), data["info"]


def load_for_viewer(folder):
    """(encoder, mae, crops) of a `pretrain` folder, for `widgets.mae_viewer(*...)`."""
    data = read_encoder(folder)
    cfg = Config(**data["config"])
    encoder, mae = build(cfg)
    load_encoder_weights(encoder, data["trunk"])
    mae.load_state_dict(data["mae"])
    crops = torch.load(Path(folder) / "reconstructions.pt", map_location="cpu", weights_only=True)
    return encoder.eval(), mae.eval(), crops


def read_loss(folder) -> list[dict]:
    """loss.csv as rows of floats (train_loss None on the step-0 row)."""
    with open(Path(folder) / "loss.csv", newline="") as f:
        return [{k: float(v) if v else None for k, v in row.items()} for row in csv.DictReader(f)]


def add_pretrain_parser(sub) -> None:
    p = sub.add_parser("pretrain", help="pre-train the ViT encoder with MAE on frames of a task (lesson 10)",
                       description="Make (or reuse) a frame set of TASK in --frames and pre-train the paper's "
                                   "ViT on it with MAE; writes encoder.pt, loss.csv, reconstructions.pt in --out. "
                                   "Use it with: train --method vit --init-encoder OUT.")
    p.add_argument("--task", required=True)
    p.add_argument("--data", required=True, choices=("random", "expert", "mix"))
    p.add_argument("--steps", type=int, required=True, help="Adam steps of MAE")
    p.add_argument("--out", required=True, help="folder for the pre-trained encoder")
    p.add_argument("--frames", help="folder of the frame sets (default runs/frames-TASK); made once, reused")
    p.add_argument("--episodes", type=int, default=10, help="episodes per frame set, one held out (default 10)")
    p.add_argument("--expert-steps", type=int, default=3_000, help="agent steps of the sac-state expert")
    p.add_argument("--ratio", type=float, default=0.5, help="expert share of the mix (default 0.5)")
    p.add_argument("--batch-size", type=int, default=64)
    p.add_argument("--seed", type=int, default=1)
    p.set_defaults(func=pretrain_command)


def pretrain_command(args) -> int:
    cfg = make_config("lesson", task=args.task)
    _positive(steps=args.steps, batch_size=args.batch_size, expert_steps=args.expert_steps)
    if args.episodes < 2:
        raise ConfigError(f"episodes must be at least 2 (one to train on, one held out), got {args.episodes}")
    if not 0 <= args.ratio <= 1:
        raise ConfigError(f"ratio is the expert share of the mix, in [0, 1], got {args.ratio}")
    folder = args.frames or f"runs/frames-{args.task}"
    if Path(args.out, "encoder.pt").exists():  # before any frame is made
        raise RunFolderError(f"{args.out} already holds a pre-trained encoder; choose another --out")
    frames = make_frames(args.task, args.data, folder, args.episodes, args.expert_steps, args.seed,
                         args.ratio, cfg.image_size, progress=True)
    out = pretrain(frames, args.out, args.steps, args.batch_size, seed=args.seed, cfg=cfg, progress=True)
    rows = read_loss(out)
    print(f"{len(frames.slots):,} {args.data} training frames; held-out MAE loss {rows[0]['held_out_loss']:.3f} -> "
          f"{rows[-1]['held_out_loss']:.3f} in {args.steps} steps; written to {out}")
    return 0
