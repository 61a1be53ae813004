"""minivitrl: Soft Actor-Critic from pixels with CNN and ViT encoders (see README).

Two halves (docs/architecture.md): the RL core, flat and named after the lessons (envs,
replay, augment, encoders, sac, vit, auxiliary, with config and the methods registry), and
`experiment/` (run folder, trainer, sweep, report) that runs it; `learner/` holds the
lessons' widgets and benchmark, `checks/` the exercises' checks.
"""
import importlib

from .envs import make_env  # first: chooses MUJOCO_GL before dm_control is imported
from .augment import center_crop, random_crop
from .config import BUDGETS, Config, make_config
from .experiment.runfolder import RunFolder
from .experiment.runs import load_run, plot_runs
from .experiment.train import train
from .methods import METHODS
from .replay import ReplayBuffer
from .sac import make_agent
from .vit import ViTEncoder, patchify, random_masking, unpatchify

__all__ = ["make_env", "ReplayBuffer", "random_crop", "center_crop", "make_agent", "train",
           "load_run", "plot_runs", "Config", "make_config", "BUDGETS", "METHODS", "RunFolder",
           "ViTEncoder", "patchify", "unpatchify", "random_masking"]

# `mv.report`, `from minivitrl import widgets`: the modules of the two rooms by their short
# names, imported when first asked for (matplotlib and ipywidgets stay out of a worker).
_ROOMS = {**{m: "experiment" for m in ("frames", "pretrain", "report", "runfolder", "runs", "stats",
                                        "sweep", "video")},
          "bench": "learner", "widgets": "learner"}


def __getattr__(name):
    if name in _ROOMS:
        return importlib.import_module(f".{_ROOMS[name]}.{name}", __name__)
    raise AttributeError(f"module 'minivitrl' has no attribute {name!r}")
