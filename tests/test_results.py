"""results/ (issues 15, 18): what a clone carries stays small, and every shipped run of a
reproduction grid that finished carries a recording of its final policy that plays back in
the episode player with its traces."""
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
RECORDED_GRIDS = ("cpu-100k",)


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
