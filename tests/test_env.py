"""The DeepMind Control wrapper (minivitrl.envs): action repeat, frame stack, seeding,
time-limit truncation, task names."""
from pathlib import Path

import numpy as np
import pytest

from minivitrl import envs
from minivitrl.envs import ACTION_REPEAT, PAPER_TASKS, make_env, split_task, valid_tasks

SEED = 3
N_STEPS = 5


def _raw_frame(raw_env, size=100, camera_id=0):
    return np.ascontiguousarray(raw_env.physics.render(size, size, camera_id=camera_id).transpose(2, 0, 1))


@pytest.fixture(scope="module")
def trajectory():
    """The wrapper and a dm_control env stepped by hand, same seed and same actions."""
    from dm_control import suite

    env = make_env("cartpole-swingup", SEED)
    raw = suite.load("cartpole", "swingup", task_kwargs={"random": SEED})
    rng = np.random.default_rng(0)
    # Strong pushes so that consecutive frames visibly differ.
    actions = [np.array([1.0 if i % 2 == 0 else -0.7]) for i in range(N_STEPS)]
    actions[-1] = rng.uniform(-1, 1, 1)

    obs0, info0 = env.reset()
    raw.reset()
    out = {"env": env, "actions": actions, "obs": [obs0], "info0": info0,
           "raw_frames": [_raw_frame(raw)], "rewards": [], "raw_rewards": [], "infos": [],
           "last_frame_rewards": [], "flags": []}
    for a in actions:
        obs, r, term, trunc, info = env.step(a)
        total = 0.0
        for _ in range(8):
            ts = raw.step(a)
            total += ts.reward
        out["obs"].append(obs)
        out["rewards"].append(r)
        out["raw_rewards"].append(total)
        out["last_frame_rewards"].append(ts.reward)
        out["infos"].append(info)
        out["flags"].append((term, trunc))
        out["raw_frames"].append(_raw_frame(raw))
    return out


def test_observation_format(trajectory):
    env = trajectory["env"]
    assert env.observation_shape == (9, 100, 100)
    for obs in trajectory["obs"]:
        assert obs.shape == (9, 100, 100) and obs.dtype == np.uint8
    assert trajectory["info0"] == {"frame": 0}
    assert env.action_dim == 1 and env.action_repeat == 8


def test_reward_is_summed_over_action_repeat(trajectory):
    assert trajectory["rewards"] == pytest.approx(trajectory["raw_rewards"], rel=1e-12, abs=1e-12)
    # Not just the last frame's reward: the sum of 8 per-frame rewards is bigger.
    for summed, last in zip(trajectory["rewards"], trajectory["last_frame_rewards"]):
        assert summed > 1.5 * last > 0
    assert all(info == {"frames": 8} for info in trajectory["infos"])
    assert all(flags == (False, False) for flags in trajectory["flags"])


def test_rendered_frames_match_hand_stepped_dm_control(trajectory):
    for obs, raw in zip(trajectory["obs"], trajectory["raw_frames"]):
        np.testing.assert_array_equal(obs[-3:], raw)


def test_frame_stack_oldest_first(trajectory):
    f = trajectory["raw_frames"]
    obs = trajectory["obs"]
    # The frames really change from one agent step to the next (else the test proves nothing).
    for a, b in zip(f, f[1:]):
        assert not np.array_equal(a, b)
    # After reset all three frames are the reset frame.
    np.testing.assert_array_equal(obs[0], np.concatenate([f[0], f[0], f[0]]))
    # After one step: [f0, f0, f1]; then [f0, f1, f2]; then the oldest drops out.
    np.testing.assert_array_equal(obs[1], np.concatenate([f[0], f[0], f[1]]))
    np.testing.assert_array_equal(obs[2], np.concatenate([f[0], f[1], f[2]]))
    for t in range(3, len(obs)):
        np.testing.assert_array_equal(obs[t], np.concatenate([f[t - 2], f[t - 1], f[t]]))


def test_reset_after_an_episode_refills_the_stack():
    env = make_env("cartpole-swingup", 0, action_repeat=50)
    env.reset()
    for _ in range(3):
        env.step(np.ones(1))
    obs, _ = env.reset()
    np.testing.assert_array_equal(obs[:3], obs[3:6])
    np.testing.assert_array_equal(obs[3:6], obs[6:])
    np.testing.assert_array_equal(obs[6:], env.render())


def _rollout(env, seed, actions):
    obs, _ = env.reset(seed=seed)
    out = [obs]
    rewards = []
    for a in actions:
        obs, r, *_ = env.step(a)
        out.append(obs)
        rewards.append(r)
    return out, rewards


def test_reset_seed_is_reproducible():
    actions = [np.array([0.9]), np.array([-0.4]), np.array([0.2])]
    env = make_env("cartpole-swingup", 0, action_repeat=4)
    obs_a, rew_a = _rollout(env, 11, actions)
    obs_b, rew_b = _rollout(env, 11, actions)
    fresh = make_env("cartpole-swingup", 11, action_repeat=4)
    obs_c, rew_c = _rollout(fresh, None, actions)  # constructed with seed 11, no reseed
    for a, b, c in zip(obs_a, obs_b, obs_c):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(a, c)
    assert rew_a == rew_b == rew_c


def test_reset_seed_changes_the_initial_state():
    env = make_env("cartpole-swingup", 0, pixels=False)
    s1, _ = env.reset(seed=1)
    s1_again, _ = env.reset(seed=1)
    s2, _ = env.reset(seed=2)
    np.testing.assert_array_equal(s1, s1_again)
    assert not np.array_equal(s1, s2)
    # Without a seed, the next episode draws a new initial state from the task's RNG.
    s_next, _ = env.reset()
    assert not np.array_equal(s1, s_next)


def _run_to_time_limit(env, max_steps=2000):
    env.reset()
    flags, infos = [], []
    for _ in range(max_steps):
        _, _, term, trunc, info = env.step(np.zeros(env.action_dim))
        flags.append((term, trunc))
        infos.append(info)
        if term or trunc:
            break
    return flags, infos


def test_truncation_at_1000_frames_cartpole():
    env = make_env("cartpole-swingup", 0, pixels=False)
    flags, infos = _run_to_time_limit(env)
    assert len(flags) == 125  # 1000 frames / action repeat 8
    assert flags[-1] == (False, True)  # a time limit: truncated, never terminated
    assert all(f == (False, False) for f in flags[:-1])
    assert sum(i["frames"] for i in infos) == 1000
    # The next episode starts afresh and runs its full 125 steps again.
    flags2, _ = _run_to_time_limit(env)
    assert len(flags2) == 125 and flags2[-1] == (False, True)


def test_truncation_with_pixels_and_a_repeat_that_does_not_divide_1000():
    env = make_env("cartpole-swingup", 0, action_repeat=300)  # pixels, 4 agent steps
    flags, infos = _run_to_time_limit(env)
    assert flags == [(False, False)] * 3 + [(False, True)]
    # The last agent step stops at the time limit: 1000 - 3 * 300 = 100 frames.
    assert [i["frames"] for i in infos] == [300, 300, 300, 100]


def test_action_repeat_override():
    env = make_env("cartpole-swingup", 0, action_repeat=3, pixels=False)
    assert env.action_repeat == 3
    env.reset()
    dt = env._env.control_timestep()
    _, _, _, _, info = env.step(np.zeros(1))
    assert info["frames"] == 3
    assert env.physics.data.time == pytest.approx(3 * dt)
    flags, _ = _run_to_time_limit(env)
    assert len(flags) == 334  # ceil(1000 / 3)
    with pytest.raises(ValueError, match="action_repeat"):
        make_env("cartpole-swingup", 0, action_repeat=-1)


def test_default_action_repeats_are_the_papers():
    assert ACTION_REPEAT == {"finger-spin": 2, "walker-walk": 2, "cartpole-swingup": 8,
                             "reacher-easy": 4, "cheetah-run": 4, "cup-catch": 4}
    assert make_env("walker-walk", 0, pixels=False).action_repeat == 2
    assert make_env("cheetah-run", 0, pixels=False).action_repeat == 4
    # A suite task outside the paper gets 2.
    assert make_env("pendulum-swingup", 0, pixels=False).action_repeat == 2


def test_cup_catch_is_ball_in_cup_catch():
    from dm_control.suite import ball_in_cup

    assert split_task("cup-catch") == ("ball_in_cup", "catch")
    assert split_task("walker-walk") == ("walker", "walk")
    env = make_env("cup-catch", 0, pixels=False)
    assert (env.domain, env.task_name) == ("ball_in_cup", "catch")
    assert isinstance(env._env.task, ball_in_cup.BallInCup)
    assert env.action_repeat == 4 and env.action_dim == 2
    assert "cup-catch" in valid_tasks()
    assert set(PAPER_TASKS) <= set(valid_tasks())


def test_state_observations_are_float_vectors():
    from dm_control import suite

    env = make_env("cartpole-swingup", 5, pixels=False)
    raw = suite.load("cartpole", "swingup", task_kwargs={"random": 5})
    obs, _ = env.reset()
    ts = raw.reset()
    assert obs.dtype == np.float32 and obs.ndim == 1
    assert env.observation_shape == obs.shape == (5,)  # cart position (3) + velocity (2)
    expected = np.concatenate([np.asarray(v, np.float32).ravel() for v in ts.observation.values()])
    np.testing.assert_array_equal(obs, expected)
    a = np.array([0.5])
    obs, r, *_ = env.step(a)
    total = 0.0
    for _ in range(8):
        ts = raw.step(a)
        total += ts.reward
    expected = np.concatenate([np.asarray(v, np.float32).ravel() for v in ts.observation.values()])
    np.testing.assert_array_equal(obs, expected)
    assert r == pytest.approx(total)
    assert np.all(np.isfinite(obs))


def test_actions_are_clipped_and_rescaled_to_the_spec(monkeypatch):
    """Agent actions live in [-1, 1]: clipped there, then mapped affinely onto the spec."""
    env = make_env("cartpole-swingup", 0, pixels=False, action_repeat=2)
    env.reset()
    sent = []
    real_step = env._env.step
    monkeypatch.setattr(env._env, "step", lambda a: sent.append(np.array(a)) or real_step(a))
    env.step(np.array([5.0]))
    env.step(np.array([-0.5]))
    assert [s.tolist() for s in sent] == [[1.0], [1.0], [-0.5], [-0.5]]
    # A spec other than [-1, 1] (suite tasks all use [-1, 1]; the mapping must still hold).
    env._low, env._high = np.array([0.0]), np.array([2.0])
    sent.clear()
    env.step(np.array([-1.0]))
    env.step(np.array([0.0]))
    env.step(np.array([0.5]))
    assert [s.tolist() for s in sent[::2]] == [[0.0], [1.0], [1.5]]


@pytest.mark.parametrize("task", ["cartpole-nope", "nonsense", "cup-catch-extra", "ball-catch"])
def test_unknown_task_raises_listing_valid_names(task):
    with pytest.raises(ValueError) as err:
        make_env(task)
    message = str(err.value)
    assert repr(task) in message
    for name in PAPER_TASKS:
        assert name in message


def test_valid_tasks_cover_the_suite():
    from dm_control import suite

    names = valid_tasks()
    assert len(names) == len(suite.ALL_TASKS)
    assert "cartpole-swingup" in names and "ball_in_cup-catch" not in names
    for name in names:
        envs.check_task(name)  # must not raise


def test_gl_backend_is_headless():
    import os

    assert envs.GL_BACKEND == os.environ["MUJOCO_GL"]
    assert envs.GL_BACKEND in {"egl", "osmesa", "glfw"}


def test_random_returns_are_seeded_and_use_the_tasks_action_repeat():
    from minivitrl.envs import random_returns
    from minivitrl.experiment.runs import random_level

    a = random_returns("cartpole-swingup", 3, seed=0)
    assert a == random_returns("cartpole-swingup", 3, seed=0)  # reproducible
    assert a != random_returns("cartpole-swingup", 3, seed=1)
    # Held for 8 frames (the paper's repeat) random actions swing the cart far more than
    # fresh ones each frame: returns differ, so the repeat is really applied.
    assert a != random_returns("cartpole-swingup", 3, seed=0, action_repeat=1)
    assert all(0 <= r <= 1000 for r in a)
    mean, std = random_level("cartpole-swingup", episodes=3)
    assert mean == pytest.approx(np.mean(a)) and std == pytest.approx(np.std(a))
    with pytest.raises(ValueError, match="episodes must be >= 1"):
        random_returns("cartpole-swingup", 0)


def test_plot_runs_draws_the_random_band(tmp_path):
    import json

    from minivitrl.experiment.runs import plot_runs, random_level
    from minivitrl.experiment.runfolder import COLUMNS

    run = tmp_path / "run"
    run.mkdir()
    from minivitrl import Config

    (run / "config.json").write_text(json.dumps(Config(task="cartpole-swingup").to_dict()))
    rows = [",".join(COLUMNS)] + [",".join({"kind": "eval", "step": str(s), "frame": str(8 * s), "episode": "0",
                                            "eval_mean": "100", "eval_std": "5"}.get(c, "") for c in COLUMNS)
                                  for s in (0, 100)]
    (run / "metrics.csv").write_text("\n".join(rows) + "\n")
    fig = plot_runs([run], random_band=True)
    mean, _ = random_level("cartpole-swingup")
    lines = {l.get_label(): l for l in fig.axes[0].get_lines()}
    band = [l for name, l in lines.items() if name.startswith("random actions")]
    assert len(band) == 1 and band[0].get_ydata()[0] == pytest.approx(mean)
    assert not [l for l in plot_runs([run], random_band=False).axes[0].get_lines() if l.get_label().startswith("random")]


def test_plot_runs_draws_reference_runs_under_the_run(tmp_path):
    """`make demo`: the shipped runs are drawn dashed beside the demo, labelled as shipped,
    and their own values (not the demo's) are what their lines carry."""
    from minivitrl.experiment.runs import plot_runs

    ref = Path(__file__).parent.parent / "results" / "cpu-10k" / "cartpole-swingup-rad-s1"
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text((ref / "config.json").read_text())
    lines = (ref / "metrics.csv").read_text().splitlines()
    (run / "metrics.csv").write_text("\n".join(lines[:3]) + "\n")  # a short run: its first rows
    fig = plot_runs([run], reference=[ref], random_band=False)
    drawn = {l.get_label(): l for l in fig.axes[0].get_lines()}
    shipped = [l for name, l in drawn.items() if name.startswith("shipped: rad cartpole-swingup s1 (cpu-10k)")]
    assert len(shipped) == 1 and shipped[0].get_linestyle() == "--"
    assert list(shipped[0].get_xdata())[-1] == 10_000  # the whole shipped curve, to its last evaluation
    assert shipped[0].get_ydata()[-1] == pytest.approx(188.0, abs=1)
    own = [l for name, l in drawn.items() if not name.startswith("shipped")]
    assert len(own) == 1 and max(own[0].get_xdata()) < 10_000
