"""minivitrl.experiment.video, `train --video`, `watch` and the episode player (issue 18): a GIF holds
one frame per agent step of what the agent saw, at the control rate, within palette error;
a run with --video is the run without it; `watch` replays a checkpoint reproducibly and
says in one line what is wrong with a bad RUN_DIR."""
import base64
import csv
import io

import numpy as np
import pytest
import torch
from PIL import Image, ImageSequence

import minivitrl as mv
from minivitrl import cli, video
from minivitrl.errors import ConfigError, RunFolderError

# An action repeat of 50 makes a 1000-frame cartpole episode 20 agent steps: 20 renders.
REPEAT, STEPS_PER_EPISODE = 50, 20
STEP_MS = REPEAT * 10  # cartpole's control timestep is 0.01 s


def gif_timeline(path):
    """The GIF decoded to RGB, each frame repeated by its duration in agent steps."""
    frames, durations = [], []
    with Image.open(path) as im:
        assert im.info["loop"] == 0 and im.size == (100, 100)
        for frame in ImageSequence.Iterator(im):
            durations.append(frame.info["duration"])
            frames += [np.asarray(frame.convert("RGB"))] * (frame.info["duration"] // STEP_MS)
    return np.stack(frames), durations


@pytest.fixture(scope="module")
def episode():
    env = mv.make_env("cartpole-swingup", seed=3, action_repeat=REPEAT)
    return video.record_episode(env, seed=4)


def test_a_recording_is_what_the_agent_saw_before_each_decision(episode):
    assert episode.frames.shape == (STEPS_PER_EPISODE, 100, 100, 3) and episode.frames.dtype == np.uint8
    assert episode.actions.shape == (STEPS_PER_EPISODE, 1) and np.abs(episode.actions).max() <= 1
    assert episode.step_seconds == pytest.approx(0.5)
    # The same seeds by hand: frame t is the newest frame of observation t, the action taken on
    # it is the seeded uniform draw, the reward the one that followed; the return sums them.
    env = mv.make_env("cartpole-swingup", seed=3, action_repeat=REPEAT)
    rng = np.random.default_rng(4)
    obs, _ = env.reset()
    for t in range(STEPS_PER_EPISODE):
        assert np.array_equal(episode.frames[t], obs[-3:].transpose(1, 2, 0))
        action = rng.uniform(-1, 1, 1)
        assert np.allclose(episode.actions[t], action)
        obs, reward, *_ = env.step(action)
        assert episode.rewards[t] == reward
    assert episode.total == sum(episode.rewards.tolist())
    assert len({f.tobytes() for f in episode.frames}) > STEPS_PER_EPISODE // 2  # the cart moved


def test_the_gif_has_one_frame_per_agent_step_at_the_control_rate(episode, tmp_path):
    path = video.save_episode(episode, tmp_path / "deep" / "ep.gif")
    decoded, durations = gif_timeline(path)
    assert not (tmp_path / "deep" / "ep.gif.tmp").exists()
    # Pillow merges a frame identical to the one before into one longer frame; every other
    # step is a frame of STEP_MS.
    repeats = sum(np.array_equal(a, b) for a, b in zip(episode.frames, episode.frames[1:]))
    assert len(durations) == STEPS_PER_EPISODE - repeats
    assert all(d % STEP_MS == 0 for d in durations) and sum(durations) == STEPS_PER_EPISODE * STEP_MS
    assert decoded.shape == episode.frames.shape
    err = np.abs(decoded.astype(int) - episode.frames.astype(int))
    assert err.mean() < 3 and err.max() <= 40, (err.mean(), err.max())  # 256 colours, no dithering
    assert path.stat().st_size < 40_000


def test_a_kept_episode_loads_back_with_its_traces_step_for_step(episode, tmp_path):
    path = video.save_episode(episode, tmp_path / "ep.gif")
    traces = path.with_suffix(".json")
    assert traces.stat().st_size < 5_000
    back = video.load_episode(path)
    assert back.frames.shape == episode.frames.shape  # merged identical frames are expanded again
    assert np.abs(back.frames.astype(int) - episode.frames.astype(int)).mean() < 3
    assert np.allclose(back.actions, episode.actions, atol=1e-4) and back.actions.dtype == np.float32
    assert np.allclose(back.rewards, episode.rewards, atol=1e-4)
    assert back.total == episode.total and back.step_seconds == episode.step_seconds
    # a task faster than the GIF rate: each kept frame stands for `gif_stride` steps again
    fast = video.Episode(episode.frames, episode.actions, episode.rewards, episode.total, 0.04)
    back = video.load_episode(video.save_episode(fast, tmp_path / "fast.gif"))
    assert len(back.frames) == len(fast.frames)
    assert np.abs(back.frames[1::2].astype(int) - fast.frames[0::2].astype(int)).mean() < 3
    traces.unlink()
    with pytest.raises(RunFolderError, match="ep.json does not exist"):
        video.load_episode(path)


def test_a_task_faster_than_the_gif_rate_keeps_every_kth_step_in_real_time(tmp_path):
    frames = np.repeat(np.arange(0, 200, 20, dtype=np.uint8), 8 * 8 * 3).reshape(10, 8, 8, 3)
    path = video.write_gif(tmp_path / "fast.gif", frames, 0.04)  # finger, cheetah: 2 steps a frame
    with Image.open(path) as im:
        decoded = [np.asarray(f.convert("RGB")) for f in ImageSequence.Iterator(im)]
        durations = [f.info["duration"] for f in ImageSequence.Iterator(im)]
    assert np.array_equal(np.stack(decoded), frames[::2]) and durations == [80] * 5
    assert [video.gif_stride(s) for s in (0.5, 0.08, 0.05, 0.04, 0.02)] == [1, 1, 2, 2, 4]


def test_gif_inputs_are_checked_in_one_line(tmp_path):
    with pytest.raises(ConfigError, match=r"uint8 array \(T, H, W, 3\).*float32 \(2, 3, 100, 100\)"):
        video.write_gif(tmp_path / "x.gif", np.zeros((2, 3, 100, 100), np.float32), 0.08)
    with pytest.raises(ConfigError, match="step_seconds must be at least 0.01.*got 0.001"):
        video.write_gif(tmp_path / "x.gif", np.zeros((2, 8, 8, 3), np.uint8), 0.001)
    assert list(tmp_path.iterdir()) == []


def test_video_is_a_flag_and_a_run_from_before_the_field_still_loads(tmp_path):
    import argparse
    import json

    from minivitrl.experiment.runfolder import RunFolder

    parser = argparse.ArgumentParser()
    mv.config.add_config_flags(parser)
    assert [parser.parse_args(a).video for a in ([], ["--video"], ["--no-video"])] == [None, True, False]
    with pytest.raises(ConfigError, match="video must be true or false, got 'yes'"):
        mv.Config(video="yes")
    data = mv.make_config("smoke", out=str(tmp_path)).to_dict()
    del data["video"]                                         # a config.json written before it
    (tmp_path / "config.json").write_text(json.dumps(data))
    assert RunFolder(tmp_path).config().video is False


# --- train --video and watch, on one tiny RAD run --------------------------------------

TINY = ["--task", "cartpole-swingup", "--method", "rad", "--seed", "2", "--budget", "smoke",
        "--steps", "20", "--init-steps", "10", "--eval-every", "10", "--action-repeat", str(REPEAT),
        "--batch-size", "8", "--hidden-dim", "32", "--feature-dim", "32", "--device", "cpu", "--no-progress"]


def metrics(run, columns=("kind", "step", "episode_reward", "eval_mean", "critic_loss")):
    with open(run / "metrics.csv", newline="") as f:
        return [tuple(row[c] for c in columns) for row in csv.DictReader(f)]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The same run with and without --video: 10 updates, evaluations at steps 0 and 20
    (the end of the first episode)."""
    root = tmp_path_factory.mktemp("video")
    for name, flags in (("with", ["--video"]), ("without", [])):
        assert cli.main(["train", *TINY, "--out", str(root / name), *flags]) == 0
    return root / "with", root / "without"


def test_train_video_writes_one_gif_per_evaluation_and_changes_nothing_else(runs):
    with_video, without = runs
    evals = [int(r[1]) for r in metrics(with_video) if r[0] == "eval"]
    assert evals == [0, 20]
    assert sorted(p.name for p in (with_video / "video").iterdir()) == sorted(
        f"eval-{s}.{ext}" for s in evals for ext in ("gif", "json"))
    for step in evals:
        decoded, durations = gif_timeline(with_video / "video" / f"eval-{step}.gif")
        assert len(decoded) == STEPS_PER_EPISODE and sum(durations) == STEPS_PER_EPISODE * STEP_MS
    assert not (without / "video").exists()
    assert metrics(with_video) == metrics(without)  # the same evaluations, the same training


def test_watch_replays_the_checkpoint_reproducibly(runs, capsys):
    run = runs[0]
    assert cli.main(["watch", str(run), "--episodes", "2"]) == 0
    printed = capsys.readouterr().out.splitlines()
    assert printed[2].startswith("2 episode(s) of the policy at agent step 20 written to")
    returns = [float(line.split("return ")[1]) for line in printed[:2]]
    decoded, _ = gif_timeline(run / "watch.gif")
    assert len(decoded) == 2 * STEPS_PER_EPISODE
    # The same policy and env, rebuilt by hand, evaluated as train evaluates.
    agent, env, cfg, step = video.load_policy(run)
    assert step == 20 and cfg.device == "cpu"
    ckpt = torch.load(run / "checkpoint.pt", weights_only=True)
    assert all(torch.equal(v, ckpt["agent"][k]) for k, v in agent.state_dict().items())
    env = mv.make_env("cartpole-swingup", 2 + 100_000, action_repeat=REPEAT)  # the run's eval env
    again = []
    for _ in range(2):
        obs, _ = env.reset()
        total, done = 0.0, False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(agent.act(obs, deterministic=True))
            total, done = total + reward, terminated or truncated
        again.append(total)
    assert returns == [round(r, 1) for r in again]


def _config_only(run, tmp_path):
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "config.json").write_bytes((run / "config.json").read_bytes())
    return bad


def _garbage_checkpoint(run, tmp_path):
    bad = _config_only(run, tmp_path)
    (bad / "checkpoint.pt").write_bytes(b"garbage" * 100)
    return bad


@pytest.mark.parametrize("make, args, must_name", [
    (lambda run, tmp: tmp / "missing", [], ["missing is not a folder", "config.json and checkpoint.pt"]),
    (lambda run, tmp: tmp, [], ["is not a run folder (no config.json)"]),
    (_config_only, [], ["holds no checkpoint.pt yet", "first evaluation"]),
    (_garbage_checkpoint, [], ["checkpoint.pt is not a readable minivitrl checkpoint", "cut short"]),
    (lambda run, tmp: run, ["--out", "x.mp4"], ["animated GIF", "must end in .gif", "'x.mp4'"]),
    (lambda run, tmp: run, ["--episodes", "0"], ["episodes must be a positive integer, got 0"]),
], ids=["missing", "not-a-run", "no-checkpoint", "damaged", "not-gif", "episodes"])
def test_watch_says_what_is_wrong_in_one_line(runs, tmp_path, capsys, make, args, must_name):
    target = make(runs[0], tmp_path)
    before = sorted(p.name for p in tmp_path.rglob("*"))
    assert cli.main(["watch", str(target), *args]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and err.startswith("minivitrl: error:")
    for words in must_name:
        assert words in err, err
    assert sorted(p.name for p in tmp_path.rglob("*")) == before  # nothing written


# --- the player widget -----------------------------------------------------------------

def test_the_player_moves_its_frame_and_cursor_with_play_and_the_slider():
    pytest.importorskip("ipywidgets")
    from minivitrl import widgets

    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (12, 100, 100, 3), dtype=np.uint8)
    player = widgets.episode_player(frames, rewards=rng.random(12), actions=rng.uniform(-1, 1, (12, 2)),
                                    step_seconds=0.08)
    bundle = player._repr_mimebundle_()
    first = base64.b64decode(bundle["image/png"])            # the fallback: step 0
    assert "application/vnd.jupyter.widget-view+json" in bundle and first == player.image.value
    assert player.play.interval == 80 and player.play.max == 11
    player.controls["step"].value = 5                        # scrubbing
    at5 = player.image.value
    assert at5 != first and "step 5 of 12" in player.label.value
    shown = np.asarray(Image.open(io.BytesIO(at5)).convert("RGB"))
    rows, cols = player.frame_at                  # frame 5, scaled up: the centre of each block
    ys = rows.start + ((np.arange(100) + 0.5) * (rows.stop - rows.start) / 100).astype(int)
    xs = cols.start + ((np.arange(100) + 0.5) * (cols.stop - cols.start) / 100).astype(int)
    assert np.array_equal(shown[ys][:, xs], frames[5])
    for r in player.cursor_rows:                  # the red cursor at step 5 on both traces
        assert (shown[r, player.cursor_x[5] - 1] == (214, 39, 40)).all()
        assert not (shown[r, player.cursor_x[0] - 1] == (214, 39, 40)).all()
    player.play.value = 7                                    # the Play button drives the slider
    assert player.controls["step"].value == 7 and player.image.value not in (first, at5)
    player.controls["step"].value = 0
    assert player.image.value == first
    with pytest.raises(ConfigError, match="one entry per agent step, got 12, 11 and 12"):
        widgets.episode_player(frames, rewards=np.zeros(11), actions=np.zeros((12, 1)))


def test_the_player_takes_a_recorded_episode(episode):
    pytest.importorskip("ipywidgets")
    from minivitrl import widgets

    player = widgets.episode_player(episode, title="random")
    assert player.play.interval == 500 and player.play.max == STEPS_PER_EPISODE - 1
    assert f"return so far {episode.rewards[0]:.1f}" in player.label.value


def test_the_player_takes_a_kept_recording_and_players_sit_side_by_side(episode, tmp_path):
    pytest.importorskip("ipywidgets")
    from minivitrl import widgets

    path = video.save_episode(episode, tmp_path / "kept.gif")
    kept = widgets.episode_player(path, title="kept")
    assert kept.play.max == STEPS_PER_EPISODE - 1 and np.allclose(kept.rewards, episode.rewards, atol=1e-4)
    fresh = widgets.episode_player(episode, title="fresh")
    row = widgets.Row(kept, fresh)
    bundle = row._repr_mimebundle_()
    assert "application/vnd.jupyter.widget-view+json" in bundle
    both = np.asarray(Image.open(io.BytesIO(base64.b64decode(bundle["image/png"]))).convert("RGB"))
    one = [np.asarray(Image.open(io.BytesIO(p.image.value)).convert("RGB")) for p in (kept, fresh)]
    assert both.shape[1] == one[0].shape[1] + one[1].shape[1]          # side by side, first frames
    assert np.array_equal(both[:, one[0].shape[1]:], one[1])
    first, fresh_first = kept.image.value, fresh.image.value
    kept.controls["step"].value = 3                                     # each still plays on its own
    assert kept.image.value != first and fresh.image.value == fresh_first
    assert fresh.controls["step"].value == 0
