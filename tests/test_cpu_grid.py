"""tools/cpu_grid.sh (issue 15): the CPU grid's driver lives in the repo, so a new machine needs
one command; `freeze` copies what a run needs and says which code it is."""
import os
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TOOL = ROOT / "tools" / "cpu_grid.sh"


def _run(*args, grid):
    return subprocess.run(["bash", str(TOOL), *args], capture_output=True, text=True,
                          env={**os.environ, "GRID": str(grid)}, timeout=120)


def test_freeze_copies_the_checkout_names_its_commit_and_shares_the_venv(tmp_path):
    done = _run("freeze", grid=tmp_path)
    assert done.returncode == 0, done.stderr
    code = tmp_path / "code"
    for rel in ("minivitrl/config.py", "minivitrl/experiment/train.py", "tools/cpu_grid.sh", "tools/rad_reference.py"):
        assert (code / rel).read_bytes() == (ROOT / rel).read_bytes(), rel   # the files as they are now
    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    assert (code / "VERSION").read_text().startswith(head)
    assert (code / ".venv").is_symlink() and (code / ".venv").resolve() == (ROOT / ".venv").resolve()


def test_an_unknown_command_says_what_is_valid(tmp_path):
    done = _run("start", grid=tmp_path)
    assert done.returncode == 2 and "freeze | run | checkpoint" in done.stderr
    assert not any(tmp_path.iterdir())                                      # nothing written


def test_run_without_the_venv_says_how_to_make_it(tmp_path):
    done = subprocess.run(["bash", str(TOOL), "run"], capture_output=True, text=True, timeout=60,
                          env={**os.environ, "GRID": str(tmp_path), "PY": str(tmp_path / "missing" / "python")})
    assert done.returncode == 1 and "make setup" in done.stderr and str(tmp_path / "missing") in done.stderr
    assert not any(tmp_path.iterdir())                                      # nothing started, nothing written
