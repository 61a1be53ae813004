"""minivitrl.experiment.report on synthetic run folders with known numbers: Table I cells, the
bold/italic choice, missing and short runs, IQM arithmetic, and the claims' verdicts."""
import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import minivitrl
from minivitrl import report
from minivitrl.config import make_config
from minivitrl.experiment.runfolder import COLUMNS

METHODS = report.PAPER_METHODS
TASK = "cartpole-swingup"  # action repeat 8
RANDOM = {TASK: [100.0]}     # injected random-policy returns: no env needed


def fake_run(root, method, seed, evals, task=TASK, steps=200):
    """A run folder as `train` writes it, whose evaluations return `evals` {step: mean}."""
    d = Path(root) / f"{task}-{method}-s{seed}"
    d.mkdir(parents=True)
    cfg = make_config("smoke", task=task, method=method, seed=seed, steps=steps, out=str(d))
    (d / "config.json").write_text(json.dumps(cfg.to_dict()))
    with open(d / "metrics.csv", "w", newline="") as f:
        w = csv.DictWriter(f, COLUMNS)
        w.writeheader()
        for step, mean in evals.items():
            w.writerow({"kind": "eval", "step": step, "frame": step * 8, "episode": 0, "eval_mean": mean,
                        "eval_std": 0})
    return d


def grid(root, finals: dict, steps=(0, 100, 200)):
    """finals: {method: [score of seed 1, seed 2, ...]} at the last step; 0 before."""
    for m, values in finals.items():
        for seed, v in enumerate(values, 1):
            fake_run(root, m, seed, {s: (v if s == steps[-1] else 0.0) for s in steps})


def test_paper_table_is_loaded_exactly():
    table = report.paper_table()
    assert len(table) == 60
    assert {b for b, _, _ in table} == {"100k", "500k"}
    assert {m for _, _, m in table} == set(METHODS)
    assert {t for _, t, _ in table} == set(minivitrl.envs.PAPER_TASKS)
    assert table[("100k", "finger-spin", "vit")] == (293.06, 260.74)
    assert table[("100k", "cartpole-swingup", "rad")] == (871.50, 9.87)
    assert table[("500k", "cup-catch", "vit-mae")] == (973.64, 5.78)
    assert table[("500k", "walker-walk", "rad")] == (970.20, 7.08)
    raw = (Path(minivitrl.__file__).parent / "data" / "table1.csv").read_text().splitlines()
    assert raw[0] == "budget,task,method,mean,std" and len(raw) == 61
    for line in raw[1:]:  # every number as written in the file
        b, t, m, mean, std = line.split(",")
        assert table[(b, t, m)] == (float(mean), float(std))


def test_cells_are_mean_and_sample_std_with_bold_and_italic(tmp_path):
    grid(tmp_path, {"rad": [100, 200], "vit": [300, 500], "vit-mae": [50, 50],
                    "vit-data2vec": [390, 390], "vit-contrastive": [10, 20]})
    data = report.make_report(tmp_path, reps=500, random=RANDOM)
    cell = data["tables"][None][TASK]
    assert report.mean_std(cell["rad"]) == pytest.approx((150.0, np.std([100, 200], ddof=1)))
    assert report.best(cell, 2) == ("vit", "vit")  # a ViT is best: bold and italic
    md = (tmp_path / "table.md").read_text()
    assert "***400 ± 141*** [853 / 862]" in md and "150 ± 71 [872 / 872]" in md
    assert "2 seeds (1, 2)" in md and "budget smoke" in md and "agent steps" in md
    assert "\\textit{\\textbf{400 $\\pm$ 141}}" in (tmp_path / "table.tex").read_text()
    row = next(csv.DictReader(open(tmp_path / "table.csv")))
    assert (row["at"], row["rad_mean"], row["rad_std"], row["rad_n"]) == ("200", "150.0", "70.71", "2")
    assert row["vit_paper_100k"] == "852.73" and row["vit_paper_500k"] == "861.76"


def test_rad_best_is_bold_and_best_vit_italic(tmp_path):
    grid(tmp_path, {"rad": [900, 1000], "vit": [300, 500], "vit-mae": [450, 450],
                    "vit-data2vec": [390, 390], "vit-contrastive": [10, 20]})
    report.make_report(tmp_path, reps=500, random=RANDOM)
    md = (tmp_path / "table.md").read_text()
    assert "**950 ± 71**" in md and "*450 ± 0*" in md and "**450" not in md and "*400" not in md


def test_missing_and_short_runs_are_shown_and_never_averaged(tmp_path):
    grid(tmp_path, {"rad": [100, 200], "vit": [300, 500], "vit-data2vec": [390, 390],
                    "vit-contrastive": [10, 20]})
    fake_run(tmp_path, "vit-mae", 1, {0: 0.0, 100: 0.0, 200: 990.0})
    fake_run(tmp_path, "vit-mae", 2, {0: 0.0, 100: 999.0})  # stopped before step 200
    data = report.make_report(tmp_path, reps=500, random=RANDOM)
    cell = data["tables"][None][TASK]["vit-mae"]
    assert cell["scores"] == {1: 990.0} and cell["absent"] == {2: "short: step 100"}
    assert report.best(data["tables"][None][TASK], 2) == ("vit", "vit")  # 990 is not a full cell
    md = (tmp_path / "table.md").read_text()
    assert "990 (1 of 2 seeds: s2 short: step 100)" in md
    agg = data["aggregates"][None]
    assert agg["tasks"] == [] and agg["left_out"] == [TASK] and agg["claims"] == []
    assert "nothing to aggregate" in (tmp_path / "claims.md").read_text()
    # At step 100 both vit-mae seeds are there; a run nobody started is "missing".
    (tmp_path / "sweep.json").write_text(json.dumps({"runs": {f"{TASK}-vit-s3": {
        "task": TASK, "method": "vit", "seed": 3, "state": "left"}}}))
    data = report.make_report(tmp_path, ats=[100], reps=500, random=RANDOM)
    assert data["seeds"] == [1, 2, 3]
    assert data["tables"][100][TASK]["vit"]["absent"] == {3: "missing"}
    assert data["tables"][100][TASK]["rad"]["absent"] == {3: "missing"}


def test_at_takes_the_first_evaluation_at_or_after_it_in_either_unit(tmp_path):
    fake_run(tmp_path, "rad", 1, {0: 1.0, 100: 2.0, 200: 3.0})
    data = report.collect(tmp_path, [150, 100], unit="step")
    assert data["tables"][150][TASK]["rad"]["scores"] == {1: 3.0}
    assert data["tables"][100][TASK]["rad"]["scores"] == {1: 2.0}
    data = report.collect(tmp_path, [800, None], unit="frame")  # frame = step x 8
    assert data["tables"][800][TASK]["rad"]["scores"] == {1: 2.0}
    assert data["tables"][None][TASK]["rad"]["at"] == 1600
    assert report.collect(tmp_path, [201], "step")["tables"][201][TASK]["rad"]["absent"] == {1: "short: step 200"}


def test_iqm_of_min_max_normalised_scores(tmp_path):
    finals = {"rad": [100, 200, 300, 400], "vit": [871.5, 871.5, 871.5, 871.5], "vit-mae": [100, 100, 100, 100],
              "vit-data2vec": [1, 2, 3, 1000], "vit-contrastive": [5, 6, 7, 8]}
    grid(tmp_path, finals)
    agg = report.make_report(tmp_path, reps=1000, random=RANDOM)["aggregates"][None]
    assert agg["norm"][TASK] == (100.0, 871.5, "100k")  # random -> 0, the paper's best (RAD) -> 1
    norm = lambda xs: (np.array(xs) - 100.0) / 771.5  # noqa: E731
    assert agg["iqm"]["rad"][0] == pytest.approx(norm([200, 300]).mean())  # middle two of four
    assert agg["iqm"]["vit"] == pytest.approx((1.0, 1.0, 1.0))
    assert agg["iqm"]["vit-mae"] == pytest.approx((0.0, 0.0, 0.0))
    assert agg["iqm"]["vit-data2vec"][0] == pytest.approx(norm([2, 3]).mean())  # the outlier is trimmed
    assert agg["poi"][("vit", "rad")] == (1.0, 1.0, 1.0)
    text = (tmp_path / "aggregates.md").read_text()
    assert "uniformly random actions -> 0" in text and "| rad | 0.19 [" in text
    # the same seed gives the same intervals
    again = report.make_report(tmp_path, out=tmp_path / "again", reps=1000, random=RANDOM)["aggregates"][None]
    assert again["iqm"] == agg["iqm"] and again["poi"] == agg["poi"]


@pytest.mark.parametrize("intervals, expected", [
    ([(0.9, 0.6, 1.0), (0.8, 0.51, 1.0)], "supported"),
    ([(0.9, 0.6, 1.0), (0.7, 0.49, 1.0)], "cannot decide"),   # one interval crosses 1/2
    ([(0.9, 0.6, 1.0), (0.2, 0.0, 0.49)], "contradicted"),    # one wholly below
    ([(0.9, 0.6, 1.0), (0.5, 0.5, 0.5)], "cannot decide"),
])
def test_verdict(intervals, expected):
    assert report.verdict(intervals) == expected
    assert report.verdict(intervals, too_few=True) == "cannot decide"


def test_a_claim_flips_when_its_interval_crosses(tmp_path):
    """4 seeds on one task (enough: separation by chance 1/70). RAD above every ViT method
    supports claim 1; moving one ViT method into RAD's range opens its interval across 1/2."""
    vit = {m: [100, 110, 120, 130] for m in METHODS[1:]}
    grid(tmp_path / "a", {"rad": [900, 910, 920, 930], **vit})
    claims = report.make_report(tmp_path / "a", reps=2000, random=RANDOM)["aggregates"][None]["claims"]
    assert claims[0]["verdict"] == "supported"
    assert claims[0]["evidence"][0] == ("rad", "vit", (1.0, 1.0, 1.0))
    grid(tmp_path / "b", {"rad": [900, 910, 920, 930], **vit, "vit-mae": [890, 905, 915, 940]})
    claims = report.make_report(tmp_path / "b", reps=2000, random=RANDOM)["aggregates"][None]["claims"]
    assert claims[0]["verdict"] == "cannot decide"
    _, _, (p, lo, hi) = claims[0]["evidence"][1]
    assert lo < 0.5 < hi
    grid(tmp_path / "c", {"rad": [900, 910, 920, 930], **vit, "vit-mae": [990, 991, 992, 993]})
    claims = report.make_report(tmp_path / "c", reps=2000, random=RANDOM)["aggregates"][None]["claims"]
    assert claims[0]["verdict"] == "contradicted"
    assert "**contradicted**: RAD is ahead" in (tmp_path / "c" / "claims.md").read_text()


def test_two_seeds_on_one_task_cannot_decide_even_when_separated(tmp_path):
    grid(tmp_path, {"rad": [900, 910], **{m: [100, 110] for m in METHODS[1:]}})
    agg = report.make_report(tmp_path, reps=500, random=RANDOM)["aggregates"][None]
    assert agg["poi"][("rad", "vit")] == (1.0, 1.0, 1.0) and agg["too_few"]
    assert [c["verdict"] for c in agg["claims"]] == ["cannot decide"] * 3
    assert "Too few runs" in (tmp_path / "claims.md").read_text()


def test_methods_never_run_are_left_out_and_their_claims_undecided(tmp_path):
    grid(tmp_path, {"rad": [900, 910, 920, 930], "vit": [100, 110, 120, 130]})
    agg = report.make_report(tmp_path, reps=500, random=RANDOM)["aggregates"][None]
    assert agg["methods"] == ["rad", "vit"] and agg["tasks"] == [TASK] and not agg["too_few"]
    assert agg["poi"][("rad", "vit")] == (1.0, 1.0, 1.0) and set(agg["iqm"]) == {"rad", "vit"}
    assert [c["verdict"] for c in agg["claims"]] == ["cannot decide"] * 3
    text = (tmp_path / "claims.md").read_text()
    assert "P(rad > vit) = 1.00 [1.00, 1.00]: ahead" in text and "rad vs vit-mae: vit-mae was not run" in text
    assert "methods never run: vit-mae, vit-data2vec, vit-contrastive" in text
    assert "missing" in (tmp_path / "table.md").read_text()


def test_report_cli_writes_every_file(tmp_path):
    grid(tmp_path / "runs", {m: [100, 200] for m in METHODS})
    env = dict(os.environ, PYTHONPATH=str(Path(minivitrl.__file__).resolve().parents[1]))
    p = subprocess.run([sys.executable, "-m", "minivitrl", "report", tmp_path / "runs", "--out",
                        tmp_path / "rep", "--reps", "500"], capture_output=True, text=True, env=env, timeout=300)
    assert p.returncode == 0, p.stderr
    assert "| cartpole-swingup | 200 |" in p.stdout and "cannot decide" in p.stdout
    for name in ("table.md", "table.tex", "table.csv", "curves.png", "aggregates.md", "claims.md"):
        assert (tmp_path / "rep" / name).stat().st_size > 0
    p = subprocess.run([sys.executable, "-m", "minivitrl", "report", tmp_path / "nothing"],
                       capture_output=True, text=True, env=env, timeout=300)
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "holds no run folders" in p.stderr


def test_a_reference_run_is_labelled_by_its_code_and_never_counted_as_ours(tmp_path):
    """tools/rad_reference.py's folders: our settings (a valid rad Config) run by RAD's own code."""
    from minivitrl.errors import RunFolderError
    from minivitrl.experiment.runs import load_run

    ours = fake_run(tmp_path, "rad", 1, {0: 10.0, 200: 300.0})
    ref = fake_run(tmp_path / "made-elsewhere", "rad", 1, {0: 12.0, 200: 500.0})
    (ref / "reference.json").write_text(json.dumps({"label": "RAD's code", "code": "MishaLaskin/rad"}))
    with pytest.raises(RunFolderError, match="holds no run folders"):  # alone, it is no run of ours
        report.find_runs(ref.parent)
    ref = ref.rename(tmp_path / "cartpole-swingup-rad-reference-s1")
    assert report.find_runs(tmp_path) == {(TASK, "rad", 1): ours}  # not over our seed 1
    assert report.collect(tmp_path, [None])["tables"][None][TASK]["rad"]["scores"] == {1: 300.0}
    assert load_run(ref).label == "RAD's code cartpole-swingup s1" and load_run(ref).eval[-1]["eval_mean"] == 500.0
    assert load_run(ours).label == "rad cartpole-swingup s1"
    (ref / "reference.json").write_text("[1]")
    with pytest.raises(RunFolderError, match="not a reference run's record"):
        load_run(ref)


def test_curves_title_fits_a_one_task_figure(tmp_path):
    """One task's panel is narrower than 'budget cpu-200k (25,000 agent steps, batch 128): ...':
    the title is wrapped, so none of it falls outside the saved figure."""
    import matplotlib
    matplotlib.use("Agg")
    grid(tmp_path, {"rad": [100, 200]}, steps=(0, 12_500, 25_000))
    data = report.collect(tmp_path, [None], unit="step")
    fig = report.plot_curves(data, RANDOM)
    fig.canvas.draw()
    title = fig.texts[0]
    box, frame = title.get_window_extent(), fig.bbox
    assert "agent steps" in title.get_text() and "over seeds" in title.get_text()
    assert box.x0 >= frame.x0 and box.x1 <= frame.x1, (box, frame)
