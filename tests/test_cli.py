"""`python -m minivitrl` in a subprocess: help, one-line errors with exit code 2 that leave
nothing behind, a tiny training run and its plot."""
import csv
import os
import subprocess
import sys
from pathlib import Path

import pytest

import minivitrl

# The subprocess imports the same minivitrl as these tests do.
PACKAGE_ROOT = str(Path(minivitrl.__file__).resolve().parents[1])


def cli(*args, cwd, timeout=300):
    env = dict(os.environ)
    env.pop("MINIVITRL_BUDGET", None)
    env["PYTHONPATH"] = PACKAGE_ROOT + os.pathsep + env.get("PYTHONPATH", "")
    return subprocess.run([sys.executable, "-m", "minivitrl", *map(str, args)], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=timeout)


def test_help_lists_the_commands(tmp_path):
    p = cli("--help", cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    for command in ("train", "plot", "bench", "tasks"):
        assert command in p.stdout
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("args, must_name", [
    (["--task", "cartpole-nope"], ["unknown task", "'cartpole-nope'", "cartpole-swingup", "cup-catch"]),
    (["--method", "transformer"], ["unknown method", "'transformer'", "rad", "sac-state"]),
    (["--steps", "0"], ["steps", "positive", "0"]),
    (["--steps", "-3"], ["steps", "positive", "-3"]),
    (["--budget", "huge"], ["unknown budget", "'huge'", "smoke", "lesson", "cpu-100k", "paper"]),
    (["--device", "gpu"], ["unknown device", "'gpu'", "cpu", "cuda"]),
    (["--steps", "abc"], ["--steps", "invalid int value: 'abc'", "--help"]),  # no usage dump
    (["--lr", "nan"], ["lr", "nan", "finite"]),
], ids=["task", "method", "steps0", "steps-neg", "budget", "device", "int-text", "lr-nan"])
def test_bad_train_arguments_fail_in_one_line(tmp_path, args, must_name):
    out = tmp_path / "out"
    p = cli("train", *args, "--out", out, cwd=tmp_path)
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1, p.stderr
    assert lines[0].startswith("minivitrl: error:")
    for word in must_name:
        assert word in lines[0]
    assert "Traceback" not in p.stderr and p.stdout == ""
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []  # no runs/ folder either


def test_unknown_method_error_names_every_registered_method(tmp_path):
    from minivitrl.methods import METHODS

    p = cli("train", "--method", "nope", "--out", tmp_path / "o", cwd=tmp_path)
    assert p.returncode == 2
    for name in METHODS:
        assert name in p.stderr


def test_cuda_without_a_gpu_fails_in_one_line(tmp_path):
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has a CUDA GPU")
    p = cli("train", "--device", "cuda", "--out", tmp_path / "out", cwd=tmp_path)
    assert p.returncode == 2
    assert len(p.stderr.strip().splitlines()) == 1 and "no CUDA GPU" in p.stderr
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("args, must_name", [
    (["--resume"], "--out"),
    (["--resume", "--out", "missing"], "nothing to resume"),
])
def test_resume_errors(tmp_path, args, must_name):
    p = cli("train", *args, cwd=tmp_path)
    assert p.returncode == 2
    assert len(p.stderr.strip().splitlines()) == 1 and must_name in p.stderr
    assert list(tmp_path.iterdir()) == []


@pytest.fixture(scope="module")
def cli_run(tmp_path_factory):
    """A 10-step run through the CLI: it ends mid-episode, so its last evaluation is the
    end-of-run one."""
    cwd = tmp_path_factory.mktemp("cli")
    p = cli("train", "--task", "cartpole-swingup", "--method", "rad", "--seed", "2",
            "--budget", "smoke", "--steps", "10", "--init-steps", "5", "--batch-size", "8",
            "--hidden-dim", "32", "--feature-dim", "32", "--replay-capacity", "200",
            "--eval-episodes", "1", "--device", "cpu", "--out", "run", "--no-progress", cwd=cwd)
    return cwd, p


def test_cli_train_writes_a_run(cli_run):
    cwd, p = cli_run
    assert p.returncode == 0, p.stderr
    assert "run written to run" in p.stdout
    run = cwd / "run"
    assert {x.name for x in run.iterdir()} == {"config.json", "machine.jsonl", "metrics.csv",
                                               "checkpoint.pt"}
    with open(run / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [(r["kind"], r["step"], r["frame"]) for r in rows] == [("eval", "0", "0"), ("eval", "10", "80")]
    # A second `train` into the same folder is refused in one line, the log untouched.
    before = (run / "metrics.csv").read_bytes()
    again = cli("train", "--budget", "smoke", "--out", "run", cwd=cwd)
    assert again.returncode == 2 and len(again.stderr.strip().splitlines()) == 1
    assert "--resume" in again.stderr
    assert (run / "metrics.csv").read_bytes() == before


def test_plot_writes_a_png(cli_run):
    cwd, _ = cli_run
    p = cli("plot", "run", cwd=cwd)
    assert p.returncode == 0, p.stderr
    png = cwd / "run" / "curve.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 5000
    p = cli("plot", "run", "--out", "frames.png", "--x", "frame", cwd=cwd)
    assert p.returncode == 0, p.stderr
    assert (cwd / "frames.png").read_bytes()[:4] == b"\x89PNG"
    assert "frames.png" in p.stdout


def test_plot_of_a_folder_that_is_not_a_run(tmp_path):
    (tmp_path / "empty").mkdir()
    p = cli("plot", "empty", cwd=tmp_path)
    assert p.returncode == 2
    assert len(p.stderr.strip().splitlines()) == 1 and "not a run folder" in p.stderr
    assert list((tmp_path / "empty").iterdir()) == []


def test_tasks_lists_the_paper_tasks(tmp_path):
    p = cli("tasks", cwd=tmp_path)
    assert p.returncode == 0
    lines = p.stdout.splitlines()
    assert "cup-catch  (paper task, action repeat 4)" in lines
    assert "cartpole-swingup  (paper task, action repeat 8)" in lines
    assert "pendulum-swingup" in lines
