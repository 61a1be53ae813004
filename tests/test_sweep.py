"""minivitrl.experiment.sweep: the grid, what each run folder's own files say (RunFolder.state: new /
restartable / resumable / done / foreign), skip-resume-retry in spawned workers, folders a
sweep must not touch, workers that die with the sweep, the Ray launcher, --dry-run, errors.
The end-to-end runs use sac-state at the smoke budget (states: seconds, not minutes)."""
import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

import minivitrl
from minivitrl import sweep
from minivitrl.experiment.runfolder import CHECKPOINT_FIELDS, CHECKPOINT_FORMAT, COLUMNS, RunFolder
from minivitrl.cli import main
from minivitrl.config import BUDGETS, make_config
from minivitrl.envs import PAPER_TASKS

TASK = "cartpole-swingup"  # 125 agent steps per episode
ENV = dict(os.environ, PYTHONPATH=str(Path(minivitrl.__file__).resolve().parents[1]))


def cli(*args, cwd):
    return subprocess.run([sys.executable, "-m", "minivitrl", *map(str, args)], cwd=cwd, env=ENV,
                          capture_output=True, text=True, timeout=300)


def test_grid_is_seed_major_with_one_train_folder_per_run(tmp_path):
    budget = next(iter(BUDGETS))
    cfgs = sweep.make_grid(["all"], ["all"], [1, 2], budget, str(tmp_path), lr=3e-4)
    assert len(cfgs) == len(sweep.PAPER_METHODS) * len(PAPER_TASKS) * 2
    assert [c.seed for c in cfgs[:30]] == [1] * 30  # all of seed 1 first
    c = cfgs[1]
    assert (c.task, c.method) == (PAPER_TASKS[0], "vit")
    assert c.out == os.path.join(str(tmp_path), f"{PAPER_TASKS[0]}-vit-s1") and c.lr == 3e-4
    expected = make_config(budget, task=c.task, method="vit", seed=1, lr=3e-4, out=c.out)
    assert c == expected  # the budget's numbers come from config.BUDGETS, as for train
    for bad, words in [((["transformer"], [TASK]), "unknown method"), ((["rad"], ["cartpole-nope"]), "unknown task")]:
        with pytest.raises(ValueError, match=words):
            sweep.make_grid(*bad, [1], budget, str(tmp_path))
    with pytest.raises(ValueError, match="unknown budget 'huge'"):
        sweep.make_grid(["rad"], [TASK], [1], "huge", str(tmp_path))


def write_run(cfg, evals=(), checkpoint=None, **config_changes):
    """A run folder by hand: its config (with changes), eval rows, and a checkpoint of step
    `checkpoint` that holds every field but no real weights (state() reads only its step)."""
    d = Path(cfg.out)
    d.mkdir(parents=True, exist_ok=True)
    (d / "config.json").write_text(json.dumps({**cfg.to_dict(), **config_changes}))
    rows = [",".join(COLUMNS)] + [f"eval,{s},{s * 8},0,,1.0,0.0,,,,,,,,1.0," for s in evals]
    (d / "metrics.csv").write_text("\n".join(rows) + "\n")
    if checkpoint is not None:
        fields = {k: {} if kind is dict else 0 for k, kind in CHECKPOINT_FIELDS.items()}
        torch.save({**fields, "format": CHECKPOINT_FORMAT, "step": checkpoint}, d / "checkpoint.pt")
    return d


def state(cfg):
    return tuple(RunFolder(cfg.out).state(cfg)[:2])


def test_run_state_reads_the_run_folder(tmp_path):
    cfg = make_config("smoke", task=TASK, method="sac-state", seed=1, out=str(tmp_path / "r"))
    assert state(cfg) == ("new", "")
    write_run(cfg, evals=[0])  # killed before its first checkpoint: restarted
    assert state(cfg) == ("restartable", "")
    write_run(cfg, evals=[0, 125], checkpoint=125)
    assert state(cfg) == ("resumable", "from step 125")
    write_run(cfg, evals=[0, 125, cfg.steps], checkpoint=cfg.steps, device="cpu", budget="lesson", out="/x")
    assert state(cfg) == ("done", f"step {cfg.steps}")  # device, budget name, out: not compared
    d = write_run(cfg, evals=[0, 125, cfg.steps], checkpoint=cfg.steps)
    config = json.loads((d / "config.json").read_text())
    del config["d2v_target"]  # a field added to Config after the run started: its default
    (d / "config.json").write_text(json.dumps(config))
    assert state(cfg)[0] == "done"
    # The resume policy of `train --resume`: more steps are a resume, fewer than done or a
    # changed batch size leave the folder alone.
    write_run(cfg, evals=[0, 125], checkpoint=125, steps=150)
    assert state(cfg) == ("resumable", "from step 125")
    write_run(cfg, evals=[0, 125, 325], checkpoint=325, steps=325)
    name, detail = state(cfg)
    assert name == "foreign" and f"steps must be at least the 325 this run has done, got {cfg.steps}" in detail
    write_run(cfg, evals=[0, 125], checkpoint=125, batch_size=16)
    name, detail = state(cfg)
    assert name == "foreign" and "cannot change batch_size (16 -> 32)" in detail
    (Path(cfg.out) / "checkpoint.pt").unlink()
    write_run(cfg, evals=[0, 125])  # a real log without a checkpoint is never thrown away
    assert state(cfg)[0] == "foreign" and "no checkpoint.pt" in state(cfg)[1]
    (Path(cfg.out) / "config.json").unlink()  # a finished run that lost its config.json
    assert state(cfg)[0] == "foreign" and "not a minivitrl run folder" in state(cfg)[1]


def test_the_grid_lists_each_run_once():
    cfgs = sweep.make_grid(["rad", "rad"], [TASK, TASK], [1, 1, 2], "smoke", "sw")
    assert [(c.method, c.task, c.seed) for c in cfgs] == [("rad", TASK, 1), ("rad", TASK, 2)]


def test_estimate_seconds():
    cfg = make_config("smoke", task=TASK, method="rad", steps=1000, init_steps=200, eval_every=500,
                      eval_episodes=2)
    # 1000 renders, 800 updates+actions, evaluations at 0, 500, 1000 of 2 x 125 steps each
    expected = 3 + 1000 * 0.02 + 800 * (0.1 + 0.01) + 3 * 2 * 125 * (0.02 + 0.01)
    assert sweep.estimate_seconds(cfg, 0.02, 0.1, 0.01, startup_s=3) == pytest.approx(expected)
    # resumed at step 500: 500 steps left, all learning, evaluations at 1000 only
    assert sweep.estimate_seconds(cfg, 0.02, 0.1, 0.01, from_step=500) == pytest.approx(
        500 * 0.02 + 500 * 0.11 + 1 * 2 * 125 * 0.03)


def entries(out):
    return json.loads((Path(out) / "sweep.json").read_text())["runs"]


def test_local_sweep_skips_resumes_records_failures_and_retries(tmp_path):
    out = tmp_path / "sw"
    cfgs = sweep.make_grid(["sac-state"], [TASK], [1, 2], "smoke", str(out))
    s1, s2 = (Path(c.out) for c in cfgs)
    write_run(cfgs[1], evals=[0], checkpoint=0)  # a checkpoint without weights: this run fails in train
    runs = sweep.run_sweep(cfgs, workers=2, threads=1, progress=False)
    assert runs[s1.name]["state"] == "done" and runs[s2.name]["state"] == "failed"
    assert "RunFolderError" in runs[s2.name]["error"] and "does not fit this run's config" in runs[s2.name]["error"]
    assert "Traceback" in (s2 / "error.txt").read_text()
    assert entries(out)[s2.name]["state"] == "failed"
    assert {p.name for p in s1.iterdir()} >= {"config.json", "metrics.csv", "machine.jsonl", "checkpoint.pt"}
    assert RunFolder(s1).eval_steps()[-1] == cfgs[0].steps

    # Rerun after the cause is gone: the finished run is skipped, the failed one retried.
    (s2 / "checkpoint.pt").unlink()
    (s2 / "metrics.csv").unlink()
    before = (s1 / "metrics.csv").read_bytes()
    runs = sweep.run_sweep(cfgs, workers=2, threads=1, progress=False)
    assert [r["state"] for r in runs.values()] == ["done", "done"]
    assert (s1 / "metrics.csv").read_bytes() == before and not (s2 / "error.txt").exists()
    assert len((s1 / "machine.jsonl").read_text().splitlines()) == 1  # never restarted

    # A sweep asking for more steps resumes a finished run from its checkpoint, as
    # `train --resume --steps` does.
    longer = sweep.make_grid(["sac-state"], [TASK], [1], "smoke", str(out), steps=325)
    assert state(longer[0]) == ("resumable", f"from step {cfgs[0].steps}")
    assert sweep.run_sweep(longer, progress=False)[s1.name]["state"] == "done"
    assert (s1 / "metrics.csv").read_bytes().startswith(before)
    assert RunFolder(s1).eval_steps()[-1] >= 325
    starts = [json.loads(l) for l in (s1 / "machine.jsonl").read_text().splitlines()]
    assert [s["from_step"] for s in starts] == [0, cfgs[0].steps] and starts[1]["changes"] == {"steps": [200, 325]}

    # Fewer steps than the run has done: left alone, as failed.
    runs = sweep.run_sweep(cfgs[:1], progress=False)
    assert runs[s1.name]["state"] == "failed" and "at least the 325 this run has done" in runs[s1.name]["error"]
    assert RunFolder(s1).eval_steps()[-1] >= 325


def snapshot(root: Path) -> dict:
    return {str(p.relative_to(root)): p.read_bytes() if p.is_file() else "dir" for p in sorted(root.rglob("*"))}


def test_a_sweep_never_touches_a_folder_it_did_not_write(tmp_path, monkeypatch, capsys):
    """Issue 17: a finished run that lost its config.json, another tool's folder under a run's
    name, a run folder whose config.json is garbage: each is named, left byte for byte as it
    was, and the rest of the grid runs."""
    monkeypatch.chdir(tmp_path)
    name = lambda seed: f"{TASK}-sac-state-s{seed}"  # noqa: E731
    lost = tmp_path / "sw" / name(1)
    lost.mkdir(parents=True)
    (lost / "metrics.csv").write_text(",".join(COLUMNS) + "\neval,0,0,0,,1.0,0.0,,,,,,,,1.0,\n")
    (lost / "checkpoint.pt").write_bytes(b"weights of a finished run")
    (tmp_path / "sw" / name(2)).mkdir()
    (tmp_path / "sw" / name(2) / "notes.txt").write_text("someone else's")
    (tmp_path / "sw" / name(3)).mkdir()
    (tmp_path / "sw" / name(3) / "config.json").write_text("{garbage")
    before = {s: snapshot(tmp_path / "sw" / name(s)) for s in (1, 2, 3)}
    code = main(["sweep", "--methods", "sac-state", "--tasks", TASK, "--seeds", "1", "2", "3", "4",
                 "--budget", "smoke", "--threads", "1", "--out", "sw", "--no-progress"])
    out = capsys.readouterr().out
    assert code == 1
    assert {s: snapshot(tmp_path / "sw" / name(s)) for s in (1, 2, 3)} == before
    runs = entries(tmp_path / "sw")
    assert runs[name(4)]["state"] == "done" and RunFolder(tmp_path / "sw" / name(4)).state().name == "done"
    for seed, words in ((1, "not a minivitrl run folder"), (2, "not a minivitrl run folder"), (3, "config.json")):
        assert runs[name(seed)]["state"] == "failed" and words in runs[name(seed)]["error"], runs[name(seed)]
        assert "left alone" in runs[name(seed)]["error"]
    assert f"failed: {name(1)}, {name(2)}, {name(3)}" in out


def test_ray_launcher_writes_the_same_run_folders(tmp_path):
    pytest.importorskip("ray")
    out = tmp_path / "ray"
    cfgs = sweep.make_grid(["sac-state"], [TASK], [1, 2], "smoke", str(out))
    runs = sweep.run_sweep(cfgs, threads=1, launcher="ray", progress=False)
    assert [r["state"] for r in runs.values()] == ["done", "done"]
    for c in cfgs:
        d = Path(c.out)
        assert {p.name for p in d.iterdir()} == {"config.json", "metrics.csv", "machine.jsonl", "checkpoint.pt"}
        assert RunFolder(c.out).state(c).name == "done"
    # `train --resume` accepts a Ray-written run folder (here: finished, nothing left to do)
    p = cli("train", "--resume", "--out", cfgs[0].out, "--no-progress", cwd=tmp_path)
    assert p.returncode == 0, p.stderr


def test_a_pixel_run_in_a_spawned_worker_renders(tmp_path):
    """EGL in a `spawn` child (fork would hang: docs/pitfalls.md), at a tiny image size."""
    cfgs = sweep.make_grid(["rad"], [TASK], [1], "smoke", str(tmp_path), steps=130, init_steps=120,
                           batch_size=8, image_size=64, crop_size=56, hidden_dim=32, replay_capacity=500)
    assert sweep.run_sweep(cfgs, threads=1, progress=False)[f"{TASK}-rad-s1"]["state"] == "done"


def test_dry_run_prints_the_grid_and_writes_nothing(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["sweep", "--methods", "sac-state", "--tasks", TASK, "--seeds", "1", "2", "--budget",
                 "smoke", "--out", "sw", "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert f"{TASK}-sac-state-s1" in out and f"{TASK}-sac-state-s2" in out
    assert "ms per update" in out and "total: 2 runs" in out
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("args, words", [
    (["--methods", "nope", "--tasks", TASK], "unknown method 'nope'"),
    (["--tasks", "cartpole-nope"], "unknown task 'cartpole-nope'"),
    (["--tasks", TASK, "--workers", "0"], "at least 1"),
    (["--tasks", TASK, "--budget", "huge"], "unknown budget 'huge'"),
])
def test_bad_sweep_arguments_fail_in_one_line(tmp_path, monkeypatch, capsys, args, words):
    monkeypatch.chdir(tmp_path)
    assert main(["sweep", *args, "--out", "sw"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("minivitrl: error:") and words in err, err
    assert list(tmp_path.iterdir()) == []


def _children(pid: int) -> list[int]:
    kids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rpartition(")")[2].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            kids.append(int(stat.parent.name))
    return kids


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_a_killed_sweep_takes_its_worker_with_it(tmp_path):
    """kill -9 of the sweep process: its spawned worker dies too, instead of writing on into
    the run folder beside the sweep the user starts again (seen: interleaved metrics rows)."""
    sweep_proc = subprocess.Popen(
        [sys.executable, "-m", "minivitrl", "sweep", "--methods", "sac-state", "--tasks", TASK, "--seeds", "1",
         "--budget", "smoke", "--steps", "100000", "--threads", "1", "--out", "sw", "--no-progress"],
        cwd=tmp_path, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    log, workers = tmp_path / "sw" / f"{TASK}-sac-state-s1" / "metrics.csv", []
    try:
        deadline = time.time() + 300
        while time.time() < deadline and not (log.exists() and workers):  # the worker is training
            workers = [p for p in _children(sweep_proc.pid)
                       if b"spawn_main" in Path(f"/proc/{p}/cmdline").read_bytes()]
            time.sleep(0.2)
        assert workers and log.exists(), "the sweep's worker never started"
    finally:
        sweep_proc.kill()
        sweep_proc.wait()
    deadline = time.time() + 30
    while time.time() < deadline and any(_alive(p) for p in workers):
        time.sleep(0.1)
    assert not any(_alive(p) for p in workers), "the worker outlived the sweep"


def test_sigusr1_to_a_sweep_reaches_its_worker_which_checkpoints_and_goes_on(tmp_path):
    """What a machine whose session is ending needs: the running run saves at its episode's
    end (sac-state: a 125-step episode in a second), then trains on. Evaluations only at 0."""
    sweep_proc = subprocess.Popen(
        [sys.executable, "-m", "minivitrl", "sweep", "--methods", "sac-state", "--tasks", TASK, "--seeds", "1",
         "--budget", "smoke", "--steps", "100000", "--eval-every", "100000", "--threads", "1", "--out", "sw",
         "--no-progress"], cwd=tmp_path, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    run = RunFolder(tmp_path / "sw" / f"{TASK}-sac-state-s1")
    try:
        deadline = time.time() + 300
        while time.time() < deadline and run.last_step() < 125:  # the worker trains, past its handler
            time.sleep(0.2)
        assert run.last_step() >= 125, "the sweep's worker never started"
        sweep_proc.send_signal(signal.SIGUSR1)
        while time.time() < deadline and "(SIGUSR1)" not in (run.path / "sweep.log").read_text():
            time.sleep(0.2)
        saved = run.checkpoint(mmap=True)["step"]
        assert saved >= 125 and saved % 125 == 0  # an episode's end, not the step-0 checkpoint
        while time.time() < deadline and run.last_step() <= saved:
            time.sleep(0.2)
        assert run.last_step() > saved and sweep_proc.poll() is None  # and it went on
    finally:
        sweep_proc.kill()
        sweep_proc.wait()


def test_a_finished_run_without_its_checkpoint_is_done_and_not_continued(tmp_path):
    """results/ ships finished runs without checkpoint.pt: a sweep counts such a folder done
    (never rewrites it), a longer sweep or `train --resume` refuses it instead of restarting."""
    import shutil

    from minivitrl.errors import RunFolderError
    from minivitrl.experiment.runfolder import RunFolder
    from minivitrl.experiment.train import train

    shipped = Path(__file__).parent.parent / "results" / "cpu-10k" / "cartpole-swingup-rad-s1"
    run = tmp_path / "cartpole-swingup-rad-s1"
    shutil.copytree(shipped, run)
    cfg = RunFolder(run).config()
    assert RunFolder(run).state().name == "done" and RunFolder(run).state(cfg).step == 10_000
    longer = dataclasses.replace(cfg, steps=20_000, out=str(run))
    assert RunFolder(run).state(longer).name == "foreign"
    before = {p.name: p.read_bytes() for p in run.iterdir()}
    with pytest.raises(RunFolderError, match="finished run .* and no checkpoint.pt"):
        train(dataclasses.replace(cfg, out=str(run)), resume=True, progress=False)
    assert {p.name: p.read_bytes() for p in run.iterdir()} == before
