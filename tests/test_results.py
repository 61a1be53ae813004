"""results/ and minivitrl/data (issues 15, 18): what a clone carries stays small, every shipped run of a
reproduction grid that finished carries a recording of its final policy that plays back in
the episode player with its traces, and the shipped trained ViT trunks show what lessons 06-07 say."""
from pathlib import Path

import numpy as np
import pytest

from minivitrl import video
from minivitrl.experiment.runfolder import RunFolder

RESULTS = Path(__file__).resolve().parents[1] / "results"
# kilobytes, not megabytes: a 125-step cartpole GIF is ~80 kB, its traces ~3 kB
LIMITS = {".gif": 200_000, ".json": 20_000, ".png": 250_000, ".csv": 200_000, ".jsonl": 20_000}
FILES = sorted(p for p in RESULTS.rglob("*") if p.is_file())
# a run is shipped once its folder holds metrics.csv; the grids that record their final policy
RECORDED_GRIDS = ("cpu-100k", "cpu-200k")


def test_results_holds_no_checkpoints_and_every_file_is_small():
    assert FILES, "results/ is empty"
    for path in FILES:
        assert path.suffix not in (".pt", ".pth", ".npz", ".tmp"), f"{path}: checkpoints and temp files stay out"
        limit = LIMITS.get(path.suffix, 20_000)
        assert path.stat().st_size < limit, f"{path}: {path.stat().st_size:,} bytes (limit {limit:,})"


SHIPPED = sorted(p.parent for grid in RECORDED_GRIDS for p in (RESULTS / grid).glob("*/metrics.csv"))


@pytest.mark.parametrize("run", SHIPPED, ids=[p.name for p in SHIPPED])
def test_a_finished_shipped_run_carries_a_recording_of_its_final_policy(run):
    folder = RunFolder(run)
    if folder.state().name != "done":
        pytest.skip(f"{run.name} is shipped part-way (its grid is still running)")
    episode = video.load_episode(run / "watch.gif")
    cfg = folder.config()
    steps_per_episode = 1000 // cfg.env_kwargs()["action_repeat"]
    assert episode.frames.shape == (steps_per_episode, cfg.image_size, cfg.image_size, 3)
    assert episode.actions.shape == (steps_per_episode, 1) and np.abs(episode.actions).max() <= 1
    assert episode.total == pytest.approx(episode.rewards.sum(), abs=0.01)
    assert len({f.tobytes() for f in episode.frames}) > steps_per_episode // 2  # the cart moves


# ------------------------------------------------------------------ the shipped trained trunks (issue 18)

def test_the_shipped_rl_trunk_attends_selectively_and_says_where_it_came_from():
    import math

    import torch

    import minivitrl as mv
    from minivitrl import pretrain, widgets

    folder = pretrain.SHIPPED / "vit-rl-cartpole-swingup"
    assert (folder / "encoder.pt").stat().st_size < 2_000_000
    trained, info = pretrain.load_encoder(folder)          # a weights-only, format-checked load
    assert {"run", "method", "task", "step", "eval_mean", "fp16_attention_error"} <= set(info)
    assert info["method"] == "vit" and info["task"] == "cartpole-swingup" and info["step"] > 0
    env = mv.make_env("cartpole-swingup", seed=1)
    obs, _ = env.reset()
    rng = np.random.default_rng(0)
    for _ in range(30):
        obs, *_ = env.step(rng.uniform(-1, 1, env.action_dim))
    x = mv.center_crop(torch.as_tensor(obs), 84)[None]
    torch.manual_seed(1)
    entropy = {name: [float(-(a * a.clamp_min(1e-12).log()).sum(-1).mean()) for a in widgets.attention_maps(enc, x)]
               for name, enc in (("untrained", mv.ViTEncoder()), ("trained", trained))}
    assert min(entropy["untrained"]) > math.log(49) - 0.05                 # nearly uniform
    assert min(entropy["trained"]) < math.log(49) - 1.0                    # what lesson 06 shows


def test_the_shipped_mae_pair_reconstructs_held_out_stacks():
    import torch

    import minivitrl as mv
    from minivitrl import pretrain

    folder = pretrain.SHIPPED / "vit-mae-cartpole-swingup"
    assert sum(p.stat().st_size for p in folder.iterdir()) < 3_000_000
    encoder, mae, crops = pretrain.load_for_viewer(folder)
    info = pretrain.read_encoder(folder)["info"]
    assert info["trained_by"] == "mae" and info["steps"] >= 1000 and crops.dtype == torch.uint8
    torch.manual_seed(1)
    fresh = pretrain.build(mv.make_config("lesson", method="vit-mae"))
    assert pretrain.held_out_loss(encoder, mae, crops) < 0.5 * pretrain.held_out_loss(*fresh, crops)
