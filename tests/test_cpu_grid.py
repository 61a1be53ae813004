"""tools/cpu_grid.sh (issue 15): the CPU grid's driver lives in the repo, so a new machine needs
one command; `freeze` copies what a run needs and says which code it is."""
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TOOL = ROOT / "tools" / "cpu_grid.sh"


def _driver(command, grid, timeout=120, **env):
    """`cpu_grid.sh command` with $GRID (and any other of its variables) set, as a user runs it."""
    return subprocess.run(["bash", str(TOOL), command], capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, "GRID": str(grid), **env})


def _short_copy(run, to):
    """A copy of `run` that is still going: its log stops before the last evaluation."""
    to.mkdir(parents=True)
    (to / "config.json").write_bytes((run / "config.json").read_bytes())
    lines = (run / "metrics.csv").read_text().splitlines(keepends=True)
    (to / "metrics.csv").write_text("".join(l for l in lines if not l.startswith("eval,200,")))


def _small_copy(run, to):
    """`run`'s small files, as `ship` leaves them in results/ (no checkpoint)."""
    to.mkdir(parents=True)
    for f in ("config.json", "metrics.csv", "machine.jsonl"):
        (to / f).write_bytes((run / f).read_bytes())


def _reference_copy(run, to):
    """`run`'s small files as a run of RAD's own code would leave them (no checkpoint of ours)."""
    _small_copy(run, to)
    (to / "reference.json").write_text('{"label": "RAD\'s code"}')


def _smoke_driver(command, grid, results, timeout):
    """The driver at the `smoke` budget in this interpreter, writing to `results`; it must succeed."""
    done = _driver(command, grid, timeout, BUDGET="smoke", RESULTS=str(results), PY=sys.executable)
    assert done.returncode == 0, done.stderr
    return done.stdout


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    """One finished `smoke` RAD run (with its checkpoint), trained once for this module."""
    import minivitrl as mv

    run = tmp_path_factory.mktemp("trained") / "cartpole-swingup-rad-s1"
    mv.train(mv.make_config("smoke", task="cartpole-swingup", method="rad", seed=1, out=str(run)))
    return run


def test_freeze_copies_the_checkout_names_its_commit_and_shares_the_venv(tmp_path):
    done = _driver("freeze", tmp_path)
    assert done.returncode == 0, done.stderr
    code = tmp_path / "code"
    for rel in ("minivitrl/config.py", "minivitrl/experiment/train.py", "tools/cpu_grid.sh", "tools/rad_reference.py"):
        assert (code / rel).read_bytes() == (ROOT / rel).read_bytes(), rel   # the files as they are now
    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    assert (code / "VERSION").read_text().startswith(head)
    assert (code / ".venv").is_symlink() and (code / ".venv").resolve() == (ROOT / ".venv").resolve()


def test_an_unknown_command_says_what_is_valid(tmp_path):
    done = _driver("start", tmp_path)
    assert done.returncode == 2 and "freeze | run | ship | checkpoint | adopt" in done.stderr
    assert not any(tmp_path.iterdir())                                      # nothing written


def test_run_without_the_venv_says_how_to_make_it(tmp_path):
    done = _driver("run", tmp_path, 60, PY=str(tmp_path / "missing" / "python"))
    assert done.returncode == 1 and "make setup" in done.stderr and str(tmp_path / "missing") in done.stderr
    assert not any(tmp_path.iterdir())                                      # nothing started, nothing written


def test_ship_copies_each_finished_run_once_records_ours_and_reports(tmp_path, smoke_run):
    from minivitrl import video

    grid, results = tmp_path / "grid", tmp_path / "results"
    run = grid / "smoke" / "cartpole-swingup-rad-s1"
    shutil.copytree(smoke_run, run)
    _short_copy(run, grid / "smoke" / "cartpole-swingup-vit-s1")           # a run still going
    _reference_copy(run, grid / "smoke-rad-reference" / "cartpole-swingup-rad-reference-s1")

    def ship():
        return _smoke_driver("ship", grid, results, timeout=600)

    out = ship()
    shipped = results / "smoke" / "cartpole-swingup-rad-s1"
    assert sorted(p.name for p in shipped.iterdir()) == ["config.json", "machine.jsonl", "metrics.csv",
                                                         "watch.gif", "watch.json"]
    assert (shipped / "metrics.csv").read_bytes() == (run / "metrics.csv").read_bytes()
    assert video.load_episode(shipped / "watch.gif").frames.shape[0] == 125   # the final policy, one episode
    assert not (results / "smoke" / "cartpole-swingup-vit-s1").exists()    # unfinished: left for later
    shipped_ref = results / "smoke-rad-reference" / "cartpole-swingup-rad-reference-s1"
    assert sorted(p.name for p in shipped_ref.iterdir()) == ["config.json", "machine.jsonl", "metrics.csv",
                                                             "reference.json"]
    assert (results / "smoke" / "table.md").is_file() and "cartpole-swingup" in (results / "smoke" / "table.md").read_text()
    assert "shipped cartpole-swingup-rad-s1" in out
    before = {p: p.stat().st_mtime_ns for p in results.rglob("*")}
    assert "nothing new to ship" in ship()                                   # a second call changes nothing
    assert {p: p.stat().st_mtime_ns for p in results.rglob("*")} == before


def test_adopt_puts_shipped_runs_back_as_done_and_leaves_the_grids_own_alone(tmp_path, smoke_run):
    """A new machine starts with an empty grid folder; without `adopt` the sweep would train a run
    already in results/ again from step 0 (it did, on 2026-12-22: docs/pitfalls.md)."""
    import minivitrl as mv
    from minivitrl.experiment.runfolder import RunFolder

    grid, results = tmp_path / "grid", tmp_path / "results"
    shipped = results / "smoke" / "cartpole-swingup-rad-s1"
    _small_copy(smoke_run, shipped)
    _short_copy(smoke_run, results / "smoke" / "cartpole-swingup-vit-s1")   # not finished: never adopted
    _reference_copy(smoke_run, results / "smoke-rad-reference" / "cartpole-swingup-rad-reference-s1")
    own = grid / "smoke" / "cartpole-swingup-rad-s2"                       # the grid's own run, going on
    own.mkdir(parents=True)
    (own / "metrics.csv").write_text("kind,step\n")

    def adopt():
        return _smoke_driver("adopt", grid, results, timeout=120)

    out = adopt()
    back = grid / "smoke" / "cartpole-swingup-rad-s1"
    assert sorted(p.name for p in back.iterdir()) == ["config.json", "machine.jsonl", "metrics.csv"]
    assert (back / "metrics.csv").read_bytes() == (shipped / "metrics.csv").read_bytes()
    cfg = mv.make_config("smoke", task="cartpole-swingup", method="rad", seed=1, out=str(back))
    assert RunFolder(back).state(cfg).name == "done"                        # the sweep skips it
    assert (grid / "smoke-rad-reference" / "cartpole-swingup-rad-reference-s1" / "reference.json").is_file()
    assert not (grid / "smoke" / "cartpole-swingup-vit-s1").exists()
    assert (own / "metrics.csv").read_text() == "kind,step\n"             # untouched
    assert out.count("adopted") == 2
    assert adopt() == ""                                                    # a second call changes nothing
