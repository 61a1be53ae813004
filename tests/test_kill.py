"""kill -9 at every moment of a run (issue 10): the folder is always restartable or resumable,
`make demo`'s rule (resume a resumable or done run folder, else train) always recovers, and the
recovered run is the uninterrupted one, row for row and weight for weight.

Each killed process is `python -m minivitrl train` with one function wrapped to SIGKILL the
process at a precise moment (driver below); one more run is killed from outside at an
arbitrary moment. The run: cartpole at action repeat 25 (40 agent steps per episode), 80
steps, evaluations and checkpoints at steps 0, 40 and 80, updates from step 61.
"""
import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

import minivitrl
from minivitrl.experiment.runfolder import RunFolder

PACKAGE_ROOT = str(Path(minivitrl.__file__).resolve().parents[1])
ARGS = ["--task", "cartpole-swingup", "--method", "rad", "--seed", "4", "--budget", "smoke",
        "--action-repeat", "25", "--steps", "80", "--init-steps", "60", "--eval-every", "40",
        "--eval-episodes", "1", "--batch-size", "8", "--hidden-dim", "32", "--feature-dim", "32",
        "--image-size", "48", "--crop-size", "40", "--replay-capacity", "300", "--device", "cpu"]
TIMING = ("wall_time", "steps_per_sec")

DRIVER = r'''
import importlib, io, os, signal, sys
import minivitrl, torch
from minivitrl import cli
from minivitrl.sac import SACAgent
T = importlib.import_module("minivitrl.experiment.train")
kind, _, n = sys.argv[1].partition("@")
n, calls = int(n or 0), [0]

def die():
    os.kill(os.getpid(), signal.SIGKILL)

def nth():
    calls[0] += 1
    return calls[0] == n

if kind == "build":         # while building env and agent: nothing written yet
    T.make_agent = lambda *a, **k: die()
elif kind == "start":       # after config.json, before the log exists
    T.MetricsLog.start = lambda self: die()
elif kind == "eval":        # inside the n-th evaluation of this process
    real_eval = T.evaluate
    T.evaluate = lambda *a, **k: die() if nth() else real_eval(*a, **k)
elif kind == "checkpoint":  # half-way through writing the n-th checkpoint of this process
    real_save = torch.save
    def save(obj, f, *a, **k):
        if not nth():
            return real_save(obj, f, *a, **k)
        buf = io.BytesIO()
        real_save(obj, buf)
        f.write(buf.getvalue()[: len(buf.getvalue()) // 2])
        f.flush()
        die()
    torch.save = save
elif kind == "update":      # inside the update of agent step n
    real_update = SACAgent.update
    SACAgent.update = lambda self, batch, step: die() if step == n else real_update(self, batch, step)
elif kind == "row":         # half-way through writing the n-th log row of this process
    real_write = T.MetricsLog.write
    def write(self, row):
        if not nth():
            return real_write(self, row)
        with open(self.path, "a") as f:
            f.write(f"{row['kind']},{row['step']},{row['frame']},")
        die()
    T.MetricsLog.write = write
raise SystemExit(cli.main(sys.argv[2:]))
'''


def env():
    # One thread everywhere: results may depend on the thread count, and these must match.
    return {**os.environ, "PYTHONPATH": PACKAGE_ROOT, "OMP_NUM_THREADS": "1", "MINIVITRL_BUDGET": "smoke"}


def launch(tmp, moment, argv):
    driver = tmp / "driver.py"
    driver.write_text(DRIVER)
    return subprocess.run([sys.executable, str(driver), moment, *argv], cwd=tmp, env=env(),
                          capture_output=True, text=True, timeout=600)


def start(out):
    return ["train", *ARGS, "--no-progress", "--out", str(out)]


def resume(out, *extra):
    return ["train", "--resume", "--out", str(out), "--no-progress", *extra]


def demo_rule(out):
    """What `make demo` runs: resume what RunFolder calls resumable or done, else (re)start."""
    return resume(out) if RunFolder(out).state().name in ("resumable", "done") else start(out)


def killed(tmp, moment, argv):
    p = launch(tmp, moment, argv)
    assert p.returncode == -signal.SIGKILL, (moment, p.returncode, p.stderr[-2000:])


def finished(tmp, argv):
    p = launch(tmp, "none", argv)
    assert p.returncode == 0, p.stderr[-3000:]


def rows(run):
    with open(run / "metrics.csv", newline="") as f:
        return [{k: v for k, v in r.items() if k not in TIMING} for r in csv.DictReader(f)]


def files(run):
    return {p.name for p in run.iterdir()}


def assert_same_run(run, ref):
    assert rows(run) == rows(ref)
    a = torch.load(run / "checkpoint.pt", weights_only=True)
    b = torch.load(ref / "checkpoint.pt", weights_only=True)
    assert a["step"] == b["step"] == 80 and a["log_offset"] == (run / "metrics.csv").stat().st_size
    for k, v in b["agent"].items():
        assert torch.equal(v, a["agent"][k]), k
    assert torch.equal(a["replay"]["frames"], b["replay"]["frames"])


@pytest.fixture(scope="module")
def ref(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ref")
    finished(tmp, start(tmp / "run"))
    kinds = [(r["kind"], r["step"]) for r in rows(tmp / "run")]
    assert kinds == [("eval", "0"), ("train", "40"), ("eval", "40"), ("train", "80"), ("eval", "80")]
    return tmp / "run"


def test_kills_before_the_first_checkpoint_leave_a_restartable_folder(ref, tmp_path):
    run = tmp_path / "run"
    killed(tmp_path, "build", start(run))
    assert not run.exists()  # nothing is written before env and agent are built
    assert RunFolder(run).state().name == "new"

    killed(tmp_path, "start", demo_rule(run))
    assert files(run) == {"config.json"}
    assert RunFolder(run).state().name == "restartable"

    killed(tmp_path, "eval@1", demo_rule(run))  # the first evaluation
    assert files(run) == {"config.json", "machine.jsonl", "metrics.csv"}
    assert rows(run) == [] and RunFolder(run).state().name == "restartable"

    # `train --resume` starts a restartable folder again too; killed mid-way through the
    # first checkpoint, it leaves the temp file beside the log.
    killed(tmp_path, "checkpoint@1", resume(run))
    assert files(run) == {"config.json", "machine.jsonl", "metrics.csv", "checkpoint.pt.tmp"}
    assert [r["step"] for r in rows(run)] == ["0"] and RunFolder(run).state().name == "restartable"

    finished(tmp_path, demo_rule(run))
    assert_same_run(run, ref)
    assert files(run) == {"config.json", "machine.jsonl", "metrics.csv", "checkpoint.pt"}
    assert [json.loads(x)["from_step"] for x in (run / "machine.jsonl").read_text().splitlines()] == [0]


def test_kills_after_the_first_checkpoint_resume_to_the_same_run(ref, tmp_path, capsys):
    run = tmp_path / "run"
    killed(tmp_path, "checkpoint@2", start(run))  # mid-way through the step-40 checkpoint
    assert torch.load(run / "checkpoint.pt", weights_only=True)["step"] == 0
    assert [r["step"] for r in rows(run)] == ["0", "40", "40"]  # rows past the checkpoint
    assert RunFolder(run).state().name == "resumable"

    killed(tmp_path, "update@70", demo_rule(run))  # mid-training
    assert torch.load(run / "checkpoint.pt", weights_only=True)["step"] == 40
    shutil.copytree(run, tmp_path / "lr")

    killed(tmp_path, "row@1", demo_rule(run))  # half-way through the train row of step 80
    assert (run / "metrics.csv").read_text().endswith("train,80,2000,")
    # The cut row makes the log unreadable until the resume repairs it, and load_run says so.
    with pytest.raises(minivitrl.errors.RunFolderError, match="line 5"):
        minivitrl.load_run(run)

    killed(tmp_path, "eval@1", demo_rule(run))  # the final evaluation, after the train row
    assert [r["step"] for r in rows(run)] == ["0", "40", "40", "80"]

    killed(tmp_path, "checkpoint@1", demo_rule(run))  # mid-way through the final checkpoint
    assert torch.load(run / "checkpoint.pt", weights_only=True)["step"] == 40
    assert RunFolder(run).state().name == "resumable"

    finished(tmp_path, demo_rule(run))
    assert_same_run(run, ref)
    assert RunFolder(run).state().name == "done"
    starts = [json.loads(x) for x in (run / "machine.jsonl").read_text().splitlines()]
    assert [s["from_step"] for s in starts] == [0, 0, 40, 40, 40, 40]
    assert all(s["changes"] == {} for s in starts)

    # A resume with a lower learning rate continues from the same checkpoint and logs it.
    lr = tmp_path / "lr"
    finished(tmp_path, resume(lr, "--lr", "0.0005"))
    assert rows(lr)[:3] == rows(ref)[:3]  # the part before the change is the same run
    assert [r["step"] for r in rows(lr)] == ["0", "40", "40", "80", "80"] and rows(lr)[3] != rows(ref)[3]
    last = json.loads((lr / "machine.jsonl").read_text().splitlines()[-1])
    assert last["from_step"] == 40 and last["changes"] == {"lr": [0.001, 0.0005]}
    ckpt = torch.load(lr / "checkpoint.pt", weights_only=True)
    assert ckpt["optimizers"]["critic"]["param_groups"][0]["lr"] == 0.0005
    assert json.loads((lr / "config.json").read_text())["lr"] == 0.0005
    # (A field that may not change is refused: tests/test_validation.py, resume-change-*.)


def test_a_kill_from_outside_at_any_moment_recovers(ref, tmp_path):
    """An outside `kill -9` once the log exists (in the first evaluation or later): the
    folder is restartable or resumable, and make demo's rule finishes the same run."""
    run = tmp_path / "run"
    driver = tmp_path / "driver.py"
    driver.write_text(DRIVER)
    proc = subprocess.Popen([sys.executable, str(driver), "none", *start(run)], cwd=tmp_path, env=env(),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None:
        log = run / "metrics.csv"
        if log.exists() and log.read_text().count("\n") >= 3:  # header, eval 0, train 40
            break
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    assert RunFolder(run).state().name in ("restartable", "resumable", "done")
    finished(tmp_path, demo_rule(run))
    assert_same_run(run, ref)
