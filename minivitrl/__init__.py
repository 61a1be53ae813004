"""minivitrl: Soft Actor-Critic from pixels with CNN and ViT encoders (see README)."""
from .envs import make_env  # first: chooses MUJOCO_GL before dm_control is imported
from .augment import center_crop, random_crop
from .config import BUDGETS, Config, make_config
from .methods import METHODS, make_agent
from .replay import ReplayBuffer
from .runs import load_run, plot_runs
from .train import train
from .vit import ViTEncoder, patchify, random_masking, unpatchify

__all__ = ["make_env", "ReplayBuffer", "random_crop", "center_crop", "make_agent", "train",
           "load_run", "plot_runs", "Config", "make_config", "BUDGETS", "METHODS",
           "ViTEncoder", "patchify", "unpatchify", "random_masking"]
