"""DeepMind Control from pixels, wrapped the way the paper uses it (lesson 01).

Each observation is a stack of the last 3 rendered 100x100 RGB frames, uint8, channels
first (9x100x100), oldest frame first. Each agent action is repeated `action_repeat`
times and the rewards are summed, so one agent step = `action_repeat` env frames.
The calling convention is Gymnasium's (`reset(seed) -> obs, info`,
`step(a) -> obs, reward, terminated, truncated, info`) without depending on gymnasium.
"""
from __future__ import annotations

import ctypes.util
import os
import sys
from collections import deque

import numpy as np

from .errors import ConfigError, MinivitrlError

# Paper Table II; keys are the course's task names.
ACTION_REPEAT = {
    "finger-spin": 2,
    "walker-walk": 2,
    "cartpole-swingup": 8,
    "reacher-easy": 4,
    "cheetah-run": 4,
    "cup-catch": 4,
}
PAPER_TASKS = tuple(ACTION_REPEAT)
RANDOM_EPISODES = 20  # the random-action level everywhere (lessons 05, 08, report): 20 episodes, seed 0
_DOMAIN_ALIAS = {"cup": "ball_in_cup"}  # the paper's "cup-catch" is ball_in_cup/catch


class RenderBackendError(MinivitrlError, RuntimeError):
    """No OpenGL backend that MuJoCo can render with headless."""


_INSTALL_HINT = (
    "install EGL (Debian/Ubuntu: `apt-get install libegl1 libegl-mesa0 libgl1`) or OSMesa "
    "(`apt-get install libosmesa6`), or set MUJOCO_GL=glfw on a machine with a display"
)


def choose_gl_backend() -> str:
    """Pick MUJOCO_GL before dm_control is imported: it is read once, at import time.

    Order: an explicit MUJOCO_GL wins; on Linux try EGL, then OSMesa (both headless);
    elsewhere leave dm_control's default (glfw, which needs a display: macOS, Windows).
    """
    if "MUJOCO_GL" in os.environ:
        return os.environ["MUJOCO_GL"]
    if not sys.platform.startswith("linux"):
        return "glfw"
    for backend, lib in (("egl", "EGL"), ("osmesa", "OSMesa")):
        if ctypes.util.find_library(lib):
            os.environ["MUJOCO_GL"] = backend
            return backend
    raise RenderBackendError(f"no headless OpenGL library found for MuJoCo: {_INSTALL_HINT}")


if "dm_control" in sys.modules and "MUJOCO_GL" not in os.environ:
    import warnings

    warnings.warn("dm_control was imported before minivitrl, so MUJOCO_GL could not be "
                  "chosen; import minivitrl first (or set MUJOCO_GL) if rendering fails")
GL_BACKEND = choose_gl_backend()
# What dm_control accepts in MUJOCO_GL (it raises at import for anything else); the last
# ones turn rendering off, which state-only methods can live with.
_GL_VALUES = ("egl", "osmesa", "glfw", "", "0", "1", "disable", "disabled", "enable", "enabled",
              "false", "off", "on", "true")


def check_gl_backend() -> None:
    """A one-line error for a MUJOCO_GL that dm_control would reject at its import."""
    value = os.environ.get("MUJOCO_GL", "")
    if "dm_control" not in sys.modules and value.lower() not in _GL_VALUES:
        raise RenderBackendError(f"MUJOCO_GL={value!r} is not a MuJoCo OpenGL backend; valid: egl, "
                                 f"osmesa, glfw (or leave it unset and minivitrl picks one)")


def split_task(task: str) -> tuple[str, str]:
    """'cup-catch' -> ('ball_in_cup', 'catch'); 'walker-walk' -> ('walker', 'walk')."""
    if task.count("-") != 1:
        raise ConfigError(f"task must look like 'domain-task' (e.g. cartpole-swingup), got {task!r}")
    domain, name = task.split("-")
    return _DOMAIN_ALIAS.get(domain, domain), name


def valid_tasks() -> list[str]:
    """Every `domain-task` name of the dm_control suite, in the course's spelling."""
    check_gl_backend()
    from dm_control import suite

    alias = {v: k for k, v in _DOMAIN_ALIAS.items()}
    return sorted(f"{alias.get(d, d)}-{t}" for d, t in suite.ALL_TASKS)


def check_task(task: str) -> None:
    """Raise ConfigError naming the valid tasks when `task` is not in the suite."""
    if task not in valid_tasks():
        raise ConfigError(f"unknown task {task!r}; valid: paper tasks {', '.join(PAPER_TASKS)} "
                          f"or any dm_control suite domain-task (see `python -m minivitrl tasks`)")


def repeat_step(env, action, repeat: int):
    """Step a raw dm_control env up to `repeat` frames with one action (lesson 01).

    -> (reward summed over the frames, the last time step, frames stepped). The loop stops at
    the episode's last frame: stepping a finished dm_control env silently starts a new
    episode, so the last agent step of an episode can hold fewer than `repeat` frames.
    """
    reward, frames = 0.0, 0
    for _ in range(repeat):
        time_step = env.step(action)
        reward += time_step.reward
        frames += 1
        if time_step.last():
            break
    return reward, time_step, frames


def done_flags(time_step) -> tuple[bool, bool]:
    """(terminated, truncated) of a dm_control time step (lesson 01).

    terminated: the last step of an episode that reached a terminal state (discount 0): the
    critic's target must not bootstrap. truncated: the last step for any other reason, in DMC
    the 1000-frame time limit (discount 1): the task would go on, so the target bootstraps.
    """
    terminated = bool(time_step.last() and time_step.discount == 0.0)
    return terminated, bool(time_step.last() and not terminated)


class DMCEnv:
    """A dm_control suite task as a pixel (or state) environment with action repeat.

    Episodes end only by dm_control's 1000-frame time limit, so `terminated` is False and
    `truncated` True at the end: such a transition must still bootstrap (NOTES, paper sec. IV).
    """

    def __init__(self, task: str, seed: int = 0, *, action_repeat: int | None = None,
                 pixels: bool = True, image_size: int = 100, frame_stack: int = 3,
                 camera_id: int | None = None):
        check_task(task)
        self.task, self.pixels = task, pixels
        self.domain, self.task_name = split_task(task)
        self.action_repeat = action_repeat or ACTION_REPEAT.get(task, 2)
        if self.action_repeat < 1:
            raise ConfigError(f"action_repeat must be >= 1, got {self.action_repeat}")
        self.image_size, self.frame_stack = image_size, frame_stack
        self.camera_id = (2 if self.domain == "quadruped" else 0) if camera_id is None else camera_id
        self._frames: deque = deque(maxlen=frame_stack)
        self._load(seed)
        spec = self._env.action_spec()
        self._low, self._high = spec.minimum.astype(np.float64), spec.maximum.astype(np.float64)
        self.action_dim = int(spec.shape[0])
        if pixels:
            self.observation_shape = (3 * frame_stack, image_size, image_size)
        else:
            size = sum(int(np.prod(v.shape)) for v in self._env.observation_spec().values())
            self.observation_shape = (size,)

    def _load(self, seed: int) -> None:
        from dm_control import suite

        self._env = suite.load(self.domain, self.task_name, task_kwargs={"random": seed})

    @property
    def physics(self):
        return self._env.physics

    @property
    def step_seconds(self) -> float:
        """Simulated seconds one agent step covers: action repeat x the task's control
        timestep (cartpole: 8 x 0.01 s). A recording shown at this rate plays in real time."""
        return self.action_repeat * float(self._env.control_timestep())

    def render(self) -> np.ndarray:
        """One RGB frame, channels first (3, H, W), uint8."""
        try:
            img = self._env.physics.render(self.image_size, self.image_size, camera_id=self.camera_id)
        except Exception as exc:  # dm_control raises several types for a missing GL
            raise RenderBackendError(f"rendering with MUJOCO_GL={os.environ.get('MUJOCO_GL')} "
                                     f"failed ({exc}); {_INSTALL_HINT}") from exc
        return np.ascontiguousarray(img.transpose(2, 0, 1))

    def _observe(self, time_step) -> np.ndarray:
        if not self.pixels:
            return np.concatenate([np.asarray(v, np.float32).ravel()
                                   for v in time_step.observation.values()])
        self._frames.append(self.render())
        return np.concatenate(list(self._frames), axis=0)

    def reset(self, seed: int | None = None):
        """Start an episode; a `seed` reseeds the task's initial-state randomness."""
        if seed is not None:
            self._load(seed)
        time_step = self._env.reset()
        if self.pixels:
            frame = self.render()
            for _ in range(self.frame_stack):
                self._frames.append(frame)
            obs = np.concatenate(list(self._frames), axis=0)
        else:
            obs = self._observe(time_step)
        return obs, {"frame": 0}

    def step(self, action):
        """Apply `action` (in [-1, 1]^A) for `action_repeat` frames; rewards are summed."""
        action = np.clip(np.asarray(action, np.float64), -1.0, 1.0)
        action = self._low + (action + 1.0) * 0.5 * (self._high - self._low)
        reward, time_step, frames = repeat_step(self._env, action, self.action_repeat)
        terminated, truncated = done_flags(time_step)
        return self._observe(time_step), reward, terminated, truncated, {"frames": frames}

    def random_state(self):
        """The task's RNG state (initial states of later episodes), for checkpoints."""
        return self._env.task.random.get_state()

    def set_random_state(self, state) -> None:
        self._env.task.random.set_state(state)


def make_env(task: str, seed: int = 0, **kwargs) -> DMCEnv:
    """A paper task ('cartpole-swingup', 'cup-catch', ...) or any suite 'domain-task'."""
    return DMCEnv(task, seed, **kwargs)


def random_returns(task: str, episodes: int = RANDOM_EPISODES, seed: int = 0,
                   action_repeat: int | None = None) -> list[float]:
    """Episode returns of uniformly random actions in [-1, 1]^A, each held for the task's
    action repeat as in the trainer's first `init_steps`: the floor every learning curve is
    judged against (lessons 05, 08). States only: the return does not depend on pixels."""
    if episodes < 1:
        raise ConfigError(f"episodes must be >= 1, got {episodes}")
    env = make_env(task, seed, pixels=False, action_repeat=action_repeat)
    rng = np.random.default_rng(seed)
    returns = []
    for _ in range(episodes):
        env.reset()
        done, total = False, 0.0
        while not done:
            _, reward, terminated, truncated, _ = env.step(rng.uniform(-1.0, 1.0, env.action_dim))
            total += reward
            done = terminated or truncated
        returns.append(total)
    return returns
