"""tools/gpu_grid.py (issue 15, part 4): a grid run in time-limited slices resumes where the last
slice stopped and ships results/gpu-STAGE/ as results/cpu-10k is laid out, on the CPU at `smoke`.

The slice's stop is made deterministic: the first call's `wait` asks for the stop as soon as RAD
has checkpointed past step 0 (what the time limit does at an unknown moment on a real machine),
so the test asserts exact steps, not timings. At `smoke` an evaluation is due every 100 steps
and happens at the next episode end (125 agent steps at action repeat 8): evaluations and
checkpoints fall at steps 0, 125 and 200.
"""
import csv
import importlib.util
import json
import tarfile
import time
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parent.parent
spec = importlib.util.spec_from_file_location("gpu_grid", ROOT / "tools" / "gpu_grid.py")
gpu_grid = importlib.util.module_from_spec(spec)
spec.loader.exec_module(gpu_grid)

RAD, STATES = "cartpole-swingup-rad-s1", "cartpole-swingup-sac-state-s1"


def checkpoint_step(run_dir: Path) -> int:
    try:
        return torch.load(run_dir / "checkpoint.pt", map_location="cpu", weights_only=True, mmap=True)["step"]
    except Exception:  # absent, or being replaced
        return -1


def journal(results: Path) -> list[dict]:
    return [json.loads(line) for line in (results / "gpu-smoke" / "gpu_grid.jsonl").read_text().splitlines()]


def test_bad_limits_are_refused(capsys):
    with pytest.raises(SystemExit) as exc:
        gpu_grid.main(["--time-limit", "60", "--reserve", "75"])
    assert exc.value.code == 2
    assert "--time-limit above --reserve (75 s)" in capsys.readouterr().err


def test_two_slices_resume_and_ship(tmp_path, monkeypatch):
    runs, results, pack = tmp_path / "runs", tmp_path / "results", tmp_path / "out" / "gpu.tar.gz"
    argv = ["--stages", "smoke", "--methods", "rad", "sac-state", "--seeds", "1", "--device", "cpu",
            "--workers", "2", "--threads", "1", "--reserve", "5", "--runs", str(runs), "--results", str(results),
            "--pack", str(pack)]
    real_wait = gpu_grid.wait

    def stop_after_first_checkpoint(sweep, stop_at):
        while sweep.poll() is None:
            if checkpoint_step(runs / "smoke" / RAD) >= 100:  # smoke evaluates every 100 steps
                return False
            time.sleep(0.2)
        return True

    monkeypatch.setattr(gpu_grid, "wait", stop_after_first_checkpoint)
    assert gpu_grid.main(argv + ["--time-limit", "600"]) == 3  # stopped: run again to continue
    first = journal(results)[-1]
    assert first["ended_by"] == "time limit"
    assert first["runs"][RAD]["before"] == ["new", 0]
    state, step, lost = first["runs"][RAD]["after"]
    assert (state, step) == ("resumable", 125) and lost >= 0
    assert not (results / "gpu-smoke" / RAD).exists()  # only finished runs are shipped

    monkeypatch.setattr(gpu_grid, "wait", real_wait)
    assert gpu_grid.main(argv + ["--time-limit", "600"]) == 0
    second = journal(results)[-1]
    assert second["ended_by"] == "finished"
    assert second["runs"][RAD]["before"] == ["resumable", 125]  # exactly where the first slice stopped
    assert {n: r["after"] for n, r in second["runs"].items()} == {RAD: ["done", 200], STATES: ["done", 200]}
    starts = [json.loads(line) for line in (results / "gpu-smoke" / RAD / "machine.jsonl").read_text().splitlines()]
    assert [s["from_step"] for s in starts] == [0, 125]  # resumed from its checkpoint, not restarted
    for name in (RAD, STATES):
        shipped = results / "gpu-smoke" / name
        assert sorted(p.name for p in shipped.iterdir()) == ["config.json", "machine.jsonl", "metrics.csv"]
        evals = [line for line in (shipped / "metrics.csv").read_text().splitlines() if line.startswith("eval,")]
        assert [int(e.split(",")[1]) for e in evals] == [0, 125, 200]  # one row per evaluation, none repeated
        assert not (runs / "smoke" / name / "checkpoint.pt").exists()  # a done run's replay is deleted
    for name in gpu_grid.REPORT_FILES + ("sweep.json",):
        assert (results / "gpu-smoke" / name).stat().st_size > 0
    with open(results / "gpu-smoke" / "table.csv", newline="") as f:  # the report read the shipped run
        row = next(csv.DictReader(f))
    rad_evals = [line.split(",") for line in (results / "gpu-smoke" / RAD / "metrics.csv").read_text().splitlines()
                 if line.startswith("eval,")]
    assert row["rad_n"] == "1" and float(row["rad_mean"]) == pytest.approx(float(rad_evals[-1][5]), abs=0.01)
    with tarfile.open(pack) as tar:
        names = set(tar.getnames())
    assert {f"gpu-smoke/{RAD}/metrics.csv", "gpu-smoke/table.md", "gpu-smoke/gpu_grid.jsonl"} <= names
    assert not any(n.endswith(".pt") for n in names)

    # A fresh machine (no run folders, no checkpoints): the shipped runs count as done.
    import shutil
    shutil.rmtree(runs)
    assert gpu_grid.main(argv + ["--time-limit", "600"]) == 0
    assert len(journal(results)) == 2  # nothing ran, nothing was rewritten
    assert (runs / "smoke" / RAD / "metrics.csv").read_text() == (results / "gpu-smoke" / RAD / "metrics.csv").read_text()


def test_the_stages_are_the_cpu_grids_budgets_and_the_papers_100k_column():
    import minivitrl as mv
    steps = {stage: mv.make_config(budget, task="cartpole-swingup", **overrides).steps
             for stage, (budget, overrides) in gpu_grid.STAGES.items()}
    assert steps == {"cpu-100k": 12_500, "cpu-200k": 25_000, "paper-100k": 100_000, "smoke": 200}
    assert mv.make_config(gpu_grid.STAGES["paper-100k"][0], task="cartpole-swingup").batch_size == 512
