"""Ship a trained ViT trunk with the course (issue 18): lessons 06 and 07 show what a trained
encoder attends to and reconstructs, beside the untrained one.

    python tools/ship_encoder.py rl  RUN_DIR      minivitrl/data/vit-rl-cartpole-swingup
    python tools/ship_encoder.py mae PRETRAIN_DIR minivitrl/data/vit-mae-cartpole-swingup

`rl` takes the critic's encoder trunk (no projection head: it is most of the weights and
attention never reads it) from an RL run's last checkpoint; `mae` copies a `pretrain`
folder (trunk, MAE decoder, held-out crops). Both write pretrain's encoder.pt format
(format-tagged, read with a weights-only load by `pretrain.load_encoder` / `load_for_viewer`)
in half precision, after checking that half precision keeps what the lessons show: the
attention maps (and for `mae` the reconstructions) within a stated tolerance of fp32's.
"""
import argparse
import shutil
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import minivitrl as mv  # noqa: E402
from minivitrl import pretrain, widgets  # noqa: E402
from minivitrl.encoders import load_encoder_weights, trunk_state_dict  # noqa: E402
from minivitrl.experiment.runfolder import ENCODER_FIELDS, ENCODER_FORMAT, RunFolder, read_encoder  # noqa: E402

TOLERANCE = 2e-3  # largest change of an attention weight (uniform: 1/49 = 0.020) allowed by fp16


def half(weights: dict) -> dict:
    return {k: v.half() if v.is_floating_point() else v for k, v in weights.items()}


def check_attention(cfg, trunk: dict, frames: torch.Tensor) -> float:
    """The largest difference of any attention weight between the fp32 and the fp16 trunk."""
    fp32, _ = pretrain.build(cfg)
    fp16, _ = pretrain.build(cfg)
    load_encoder_weights(fp32, trunk)
    load_encoder_weights(fp16, {k: v.float() for k, v in half(trunk).items()})
    return max(float((a - b).abs().max()) for a, b in zip(widgets.attention_maps(fp32, frames),
                                                          widgets.attention_maps(fp16, frames)))


def probe_frames(task: str, cfg, seed: int = 7) -> torch.Tensor:
    """8 centre-cropped stacks of a random-action episode of `task` at `cfg`'s sizes: where
    the maps are compared."""
    env = mv.make_env(task, seed=seed, image_size=cfg.image_size, frame_stack=cfg.frame_stack)
    obs, _ = env.reset()
    stacks = []
    for t in range(40):
        obs, *_ = env.step(torch.empty(env.action_dim).uniform_(-1, 1).numpy())
        if t % 5 == 4:
            stacks.append(mv.center_crop(torch.as_tensor(obs), cfg.crop_size))
    return torch.stack(stacks)


def ship_rl(run_dir: Path, out: Path) -> None:
    folder = RunFolder(run_dir)
    cfg, ckpt, run = folder.config(), folder.checkpoint(), mv.load_run(run_dir)
    if not cfg.method.startswith("vit"):
        sys.exit(f"{run_dir} is a {cfg.method} run: ship a ViT's")
    vit, _ = pretrain.build(cfg)  # a strict load: the checkpoint's encoder is exactly this ViT
    vit.load_state_dict({k.removeprefix("encoder."): v for k, v in ckpt["agent"].items() if k.startswith("encoder.")})
    trunk = trunk_state_dict(vit)
    diff = check_attention(cfg, trunk, probe_frames(cfg.task, cfg))
    print(f"fp16 vs fp32 attention: largest difference {diff:.2e} (allowed {TOLERANCE})")
    if diff > TOLERANCE:
        sys.exit("half precision changes the maps: not shipped")
    last = run.eval[-1]
    info = {"trained_by": "rl", "run": run_dir.name, "task": cfg.task, "method": cfg.method, "budget": cfg.budget,
            "init_encoder": Path(cfg.init_encoder).name if cfg.init_encoder else "", "seed": cfg.seed,
            "step": ckpt["step"], "eval_mean": round(last["eval_mean"], 1), "eval_step": last["step"],
            "fp16_attention_error": diff}
    out.mkdir(parents=True, exist_ok=True)
    torch.save({"format": ENCODER_FORMAT, "config": {k: getattr(cfg, k) for k in ENCODER_FIELDS + ("image_size",)},
                "trunk": half(trunk), "info": info}, out / "encoder.pt")
    print(f"{out / 'encoder.pt'}: {(out / 'encoder.pt').stat().st_size / 1e6:.2f} MB; {info}")


def ship_mae(folder: Path, out: Path, task: str) -> None:
    data = read_encoder(folder)
    cfg = mv.Config(**{k: v for k, v in data["config"].items()})
    diff = check_attention(cfg, data["trunk"], probe_frames(task, cfg))
    encoder, mae, crops = pretrain.load_for_viewer(folder)
    before = pretrain.held_out_loss(encoder, mae, crops)
    print(f"fp16 vs fp32 attention: largest difference {diff:.2e} (allowed {TOLERANCE})")
    draft = out.with_name(out.name + ".draft")  # checked there first: `out` only ever holds a checked trunk
    shutil.rmtree(draft, ignore_errors=True)
    draft.mkdir(parents=True)
    torch.save({**data, "trunk": half(data["trunk"]), "mae": half(data["mae"]),
                "info": {**data["info"], "trained_by": "mae", "task": task, "fp16_attention_error": diff}},
               draft / "encoder.pt")
    shutil.copyfile(folder / "reconstructions.pt", draft / "reconstructions.pt")
    after = pretrain.held_out_loss(*pretrain.load_for_viewer(draft))
    print(f"MAE loss on the 8 kept crops: fp32 {before:.4f}, fp16 {after:.4f}")
    if diff > TOLERANCE or abs(after - before) > 0.01 * before:
        shutil.rmtree(draft)
        sys.exit("half precision changes the maps or the reconstructions: not shipped")
    shutil.rmtree(out, ignore_errors=True)
    draft.rename(out)
    print(f"{out}: {sum(p.stat().st_size for p in out.iterdir()) / 1e6:.2f} MB; {data['info']}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("kind", choices=("rl", "mae"))
    parser.add_argument("source", type=Path)
    parser.add_argument("out", type=Path)
    parser.add_argument("--task", default="cartpole-swingup", help="for mae: the task of its frames")
    args = parser.parse_args()
    ship_rl(args.source, args.out) if args.kind == "rl" else ship_mae(args.source, args.out, args.task)


if __name__ == "__main__":
    main()
