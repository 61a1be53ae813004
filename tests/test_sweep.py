"""minivitrl.sweep: the grid, what each run folder's own files say (done / resume / new /
blocked), skip-resume-retry in spawned workers, the Ray launcher, --dry-run, and errors.
The end-to-end runs use sac-state at the smoke budget (states: seconds, not minutes)."""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

import minivitrl
from minivitrl import sweep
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


def write_run(cfg, evals=(), checkpoint=False, **config_changes):
    d = Path(cfg.out)
    d.mkdir(parents=True, exist_ok=True)
    (d / "config.json").write_text(json.dumps({**cfg.to_dict(), **config_changes}))
    rows = ["kind,step,frame"] + [f"eval,{s},{s * 8}" for s in evals]
    (d / "metrics.csv").write_text("\n".join(rows) + "\n")
    if checkpoint:
        (d / "checkpoint.pt").write_bytes(b"x")
    return d


def test_run_state_reads_the_run_folder(tmp_path):
    cfg = make_config("smoke", task=TASK, method="sac-state", seed=1, out=str(tmp_path / "r"))
    assert sweep.run_state(cfg) == ("new", "")
    write_run(cfg, evals=[0])  # killed before its first checkpoint: restarted
    assert sweep.run_state(cfg)[0] == "new"
    write_run(cfg, evals=[0, 125], checkpoint=True)
    assert sweep.run_state(cfg) == ("resume", "from step 125")
    write_run(cfg, evals=[0, 125, cfg.steps], checkpoint=True, device="cpu", budget="other", out="/x")
    assert sweep.run_state(cfg) == ("done", f"step {cfg.steps}")  # device, budget name, out: ignored
    d = write_run(cfg, evals=[0, 125, cfg.steps], checkpoint=True)
    config = json.loads((d / "config.json").read_text())
    del config["d2v_target"]  # a field added to Config after the run started: its default
    (d / "config.json").write_text(json.dumps(config))
    assert sweep.run_state(cfg)[0] == "done"
    write_run(cfg, evals=[0, 125, cfg.steps], checkpoint=True, steps=cfg.steps + 1)
    state, detail = sweep.run_state(cfg)
    assert state == "blocked" and f"steps={cfg.steps + 1} there, {cfg.steps} asked" in detail
    (Path(cfg.out) / "checkpoint.pt").unlink()
    write_run(cfg, evals=[0, 125])  # a real log without a checkpoint is never thrown away
    assert sweep.run_state(cfg)[0] == "blocked" and "no checkpoint.pt" in sweep.run_state(cfg)[1]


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
    write_run(cfgs[1], evals=[0], checkpoint=True)  # a corrupt checkpoint: this run fails
    runs = sweep.run_sweep(cfgs, workers=2, threads=1, progress=False)
    assert runs[s1.name]["state"] == "done" and runs[s2.name]["state"] == "failed"
    assert "RunFolderError" in runs[s2.name]["error"] and "checkpoint.pt is not a readable" in runs[s2.name]["error"]
    assert "Traceback" in (s2 / "error.txt").read_text()
    assert entries(out)[s2.name]["state"] == "failed"
    assert {p.name for p in s1.iterdir()} >= {"config.json", "metrics.csv", "machine.jsonl", "checkpoint.pt"}
    assert sweep.eval_steps(s1)[-1] == cfgs[0].steps

    # Rerun after the cause is gone: the finished run is skipped, the failed one retried.
    (s2 / "checkpoint.pt").unlink()
    (s2 / "metrics.csv").unlink()
    before = (s1 / "metrics.csv").read_bytes()
    runs = sweep.run_sweep(cfgs, workers=2, threads=1, progress=False)
    assert [r["state"] for r in runs.values()] == ["done", "done"]
    assert (s1 / "metrics.csv").read_bytes() == before and not (s2 / "error.txt").exists()
    assert len((s1 / "machine.jsonl").read_text().splitlines()) == 1  # never restarted

    # A run interrupted after a checkpoint resumes from it: pretend s1 was asked for 325 steps.
    config = json.loads((s1 / "config.json").read_text())
    (s1 / "config.json").write_text(json.dumps({**config, "steps": 325}))
    longer = sweep.make_grid(["sac-state"], [TASK], [1], "smoke", str(out), steps=325)
    assert sweep.run_state(longer[0]) == ("resume", f"from step {cfgs[0].steps}")
    assert sweep.run_sweep(longer, progress=False)[s1.name]["state"] == "done"
    assert (s1 / "metrics.csv").read_bytes().startswith(before)
    assert sweep.eval_steps(s1)[-1] >= 325
    starts = [json.loads(l)["from_step"] for l in (s1 / "machine.jsonl").read_text().splitlines()]
    assert starts == [0, cfgs[0].steps]

    # A sweep asking for other settings than a run folder holds leaves it alone, as failed.
    runs = sweep.run_sweep(cfgs[:1], progress=False)
    assert runs[s1.name]["state"] == "failed" and "steps=325 there, 200 asked" in runs[s1.name]["error"]
    assert sweep.eval_steps(s1)[-1] >= 325


def test_ray_launcher_writes_the_same_run_folders(tmp_path):
    pytest.importorskip("ray")
    out = tmp_path / "ray"
    cfgs = sweep.make_grid(["sac-state"], [TASK], [1, 2], "smoke", str(out))
    runs = sweep.run_sweep(cfgs, threads=1, launcher="ray", progress=False)
    assert [r["state"] for r in runs.values()] == ["done", "done"]
    for c in cfgs:
        d = Path(c.out)
        assert {p.name for p in d.iterdir()} == {"config.json", "metrics.csv", "machine.jsonl", "checkpoint.pt"}
        assert sweep.run_state(c)[0] == "done"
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
