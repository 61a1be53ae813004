"""Shared fixtures. Importing minivitrl first lets it choose MUJOCO_GL (egl/osmesa) before
any test imports dm_control: the GL backend is read once, at dm_control's import."""
import minivitrl  # noqa: F401  (must precede dm_control)
import pytest


@pytest.fixture(autouse=True)
def _seeded():
    """Every test starts from the same global RNG state, so failures reproduce."""
    from minivitrl.utils import set_seed

    set_seed(0)
    yield
