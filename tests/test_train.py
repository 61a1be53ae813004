"""The training loop (minivitrl.experiment.train): run folder contents, the log's units, seeding,
bit-for-bit resume after a crash, and stopping on a NaN loss.

The expensive part is shared: one uninterrupted run (A) and one run (B) of the same seed
that crashes twice (in an update, then in the final evaluation) and is resumed each time.
cartpole-swingup has 125 agent steps per episode; with eval_every=125 the checkpoints fall
at steps 0, 125 and 250.
"""
import csv
import dataclasses
import hashlib
import importlib
import json
import math
import os
import shutil
import signal

import pytest
import torch

from minivitrl.config import make_config
from minivitrl.errors import RunFolderError
from minivitrl.sac import SACAgent
from minivitrl.experiment.runfolder import COLUMNS
from minivitrl.experiment.train import TrainingDiverged, train

# 64x64 renders cropped to 56 make each update ~3x cheaper than 100 -> 84 (rendering costs
# the same); the paper-sized pipeline runs end to end in test_cli.py and test_sac.py.
SMALL = dict(task="cartpole-swingup", method="rad", seed=3, steps=250, init_steps=110,
             eval_every=125, eval_episodes=1, batch_size=16, hidden_dim=64, feature_dim=50,
             replay_capacity=2000, image_size=64, crop_size=56, device="cpu")
TIMING = ("wall_time", "steps_per_sec")
train_mod = importlib.import_module("minivitrl.experiment.train")  # `minivitrl.experiment.train` is also the function


class Recorder:
    """Wraps SACAgent.update: records (step, metrics) and can crash at a given step."""

    def __init__(self, crash_at=None, before=None):
        self.calls, self.crash_at, self.before = [], crash_at, before
        self._update = SACAgent.update

    def install(self, mp):
        def update(agent, batch, step):
            return self._record(agent, batch, step)
        mp.setattr(SACAgent, "update", update)

    def _record(self, agent, batch, step):
        if step == self.crash_at:
            raise RuntimeError(f"simulated crash at step {step}")
        if self.before is not None:
            self.before(agent, step)
        metrics = self._update(agent, batch, step)
        self.calls.append((step, dict(metrics)))
        return metrics

    @property
    def steps(self):
        return [s for s, _ in self.calls]


def read_rows(run_dir):
    with open(run_dir / "metrics.csv", newline="") as f:
        return list(csv.DictReader(f))


def strip_timing(rows):
    return [{k: v for k, v in r.items() if k not in TIMING} for r in rows]


def run(cfg, recorder, resume=False, evaluate=None):
    with pytest.MonkeyPatch.context() as mp:
        recorder.install(mp)
        if evaluate is not None:
            mp.setattr(train_mod, "evaluate", evaluate)
        return train(cfg, resume=resume, progress=False)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    out = {}
    # A: uninterrupted.
    cfg_a = make_config("smoke", out=str(root / "a"), **SMALL)
    out["rec_a"] = Recorder()
    out["dir_a"] = run(cfg_a, out["rec_a"])
    out["cfg_a"] = cfg_a

    # B: same seed; crashes inside the update of step 140 (checkpoint: step 125).
    cfg_b = make_config("smoke", out=str(root / "b"), **SMALL)
    dir_b = root / "b"
    out["rec_b1"] = Recorder(crash_at=140)
    with pytest.raises(RuntimeError, match="simulated crash"):
        run(cfg_b, out["rec_b1"])
    out["ckpt_step_b1"] = torch.load(dir_b / "checkpoint.pt", weights_only=True)["step"]
    out["rows_b1"] = read_rows(dir_b)

    # Resumed, B crashes again: Ctrl-C in the evaluation at step 250, after the train row of
    # episode 2 was logged but before the checkpoint that would cover it.
    def interrupted_eval(*args, **kwargs):
        raise KeyboardInterrupt

    out["rec_b2"] = Recorder()
    with pytest.raises(KeyboardInterrupt):
        run(cfg_b, out["rec_b2"], resume=True, evaluate=interrupted_eval)
    out["ckpt_step_b2"] = torch.load(dir_b / "checkpoint.pt", weights_only=True)["step"]
    out["rows_b2"] = read_rows(dir_b)

    # Resumed again, B runs to the end.
    out["rec_b3"] = Recorder()
    out["dir_b"] = run(cfg_b, out["rec_b3"], resume=True)
    return out


# --- one smoke run, end to end -----------------------------------------------------------

def test_run_folder_holds_config_metrics_and_checkpoint(runs):
    run_dir = runs["dir_a"]
    assert {p.name for p in run_dir.iterdir()} == {"config.json", "machine.jsonl", "metrics.csv",
                                                   "checkpoint.pt"}
    config = json.loads((run_dir / "config.json").read_text())
    assert config == runs["cfg_a"].to_dict()
    assert config["budget"] == "smoke" and config["steps"] == 250 and config["batch_size"] == 16
    ckpt = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    assert ckpt["step"] == 250 and ckpt["episode"] == 2
    assert {"agent", "optimizers", "replay", "rng", "env_random", "eval_env_random",
            "log_offset"} <= set(ckpt)
    assert ckpt["log_offset"] == (run_dir / "metrics.csv").stat().st_size
    assert ckpt["replay"]["size"] == 252  # 250 transitions + 2 reset frames
    assert all(torch.isfinite(v).all() for v in ckpt["agent"].values() if v.is_floating_point())


def test_metrics_csv_rows_and_units(runs):
    with open(runs["dir_a"] / "metrics.csv", newline="") as f:
        assert next(csv.reader(f)) == COLUMNS
    rows = read_rows(runs["dir_a"])
    evals = [r for r in rows if r["kind"] == "eval"]
    trains = [r for r in rows if r["kind"] == "train"]
    assert len(evals) + len(trains) == len(rows)
    assert [int(r["step"]) for r in evals] == [0, 125, 250]  # first and last included
    assert [int(r["step"]) for r in trains] == [125, 250]
    assert [int(r["episode"]) for r in trains] == [1, 2]
    for r in rows:
        assert int(r["frame"]) == 8 * int(r["step"])  # frame = step x action repeat
    for r in evals:
        assert 0 <= float(r["eval_mean"]) <= 1000 and float(r["eval_std"]) == 0.0  # 1 episode
        assert r["critic_loss"] == ""
    for r in trains:
        assert 0 < float(r["episode_reward"]) <= 1000
        for k in ("critic_loss", "actor_loss", "alpha_loss", "entropy", "q", "temperature"):
            assert math.isfinite(float(r[k])), (k, r)
        assert r["aux_loss"] == ""  # rad has no auxiliary loss
        assert float(r["critic_loss"]) > 0 and float(r["steps_per_sec"]) > 0
        assert float(r["temperature"]) == pytest.approx(0.1, rel=0.05)
    walls = [float(r["wall_time"]) for r in rows]
    assert walls == sorted(walls)


def test_train_rows_average_the_updates_of_their_episode(runs):
    calls = runs["rec_a"].calls
    assert [s for s, _ in calls] == list(range(111, 251))  # updates start after init_steps
    trains = [r for r in read_rows(runs["dir_a"]) if r["kind"] == "train"]
    for row, (lo, hi) in zip(trains, [(111, 125), (126, 250)]):
        ep = [m for s, m in calls if lo <= s <= hi]
        for k in ("critic_loss", "q", "temperature", "actor_loss", "alpha_loss", "entropy"):
            values = [m[k] for m in ep if k in m]
            assert values, k
            assert float(row[k]) == pytest.approx(sum(values) / len(values), rel=1e-9), k
    # The actor (and its metrics) update every 2nd step only.
    assert all(("actor_loss" in m) == (s % 2 == 0) for s, m in calls)


def test_same_seed_gives_identical_first_updates(runs):
    a, b = runs["rec_a"].calls, runs["rec_b1"].calls
    assert [s for s, _ in b] == list(range(111, 140))
    assert b == a[: len(b)]  # every metric of every update, bit for bit
    losses = [m["critic_loss"] for _, m in b]
    assert len(set(losses)) == len(losses)  # they change, so equality says something


# --- resume ------------------------------------------------------------------------------

def test_resume_continues_from_the_checkpoint_step(runs):
    assert runs["ckpt_step_b1"] == 125
    assert [(r["kind"], r["step"]) for r in runs["rows_b1"]] == [("eval", "0"), ("train", "125"), ("eval", "125")]
    assert runs["rec_b2"].steps == list(range(126, 251))
    assert runs["ckpt_step_b2"] == 125  # the second crash came before the next checkpoint
    assert runs["rec_b3"].steps == list(range(126, 251))


def test_each_start_records_its_machine_and_resolved_precision(runs):
    lines = [json.loads(x) for x in (runs["dir_b"] / "machine.jsonl").read_text().splitlines()]
    assert [x["from_step"] for x in lines] == [0, 125, 125]  # the start and two resumes
    for x in lines:
        assert x["device"] == "cpu" and x["precision"] in ("fp32", "bf16")
        assert x["torch_threads"] >= 1 and x["torch"] == torch.__version__


def test_resumed_updates_are_bit_for_bit_the_uninterrupted_ones(runs):
    a = [c for c in runs["rec_a"].calls if c[0] >= 126]
    assert runs["rec_b2"].calls == a
    assert runs["rec_b3"].calls == a


def test_resumed_log_equals_the_uninterrupted_log(runs):
    # Precondition: the second crash left a train row that its checkpoint does not cover.
    kinds_at_crash = [(r["kind"], r["step"]) for r in runs["rows_b2"]]
    assert kinds_at_crash == [("eval", "0"), ("train", "125"), ("eval", "125"), ("train", "250")]
    a, b = read_rows(runs["dir_a"]), read_rows(runs["dir_b"])
    assert len(a) == len(b) == 5  # no duplicated and no lost rows
    assert strip_timing(a) == strip_timing(b)
    with open(runs["dir_b"] / "metrics.csv") as f:
        assert f.read().count("kind,step,frame") == 1  # one header
    ckpt = torch.load(runs["dir_b"] / "checkpoint.pt", weights_only=True)
    ref = torch.load(runs["dir_a"] / "checkpoint.pt", weights_only=True)
    assert ckpt["step"] == ref["step"] == 250
    for k, v in ref["agent"].items():
        assert torch.equal(v, ckpt["agent"][k]), k


def test_sigusr1_checkpoints_at_the_episode_end_and_the_resumed_run_is_the_uninterrupted_one(tmp_path):
    # Evaluations only at 0 and 250: a checkpoint at 125 can come only from the signal.
    cfg = dict(SMALL, eval_every=1000)
    a = run(make_config("smoke", out=str(tmp_path / "a"), **cfg), Recorder())

    def ask(row):  # sent during the step-0 evaluation, i.e. in the middle of the run
        if row["step"] == 0:
            os.kill(os.getpid(), signal.SIGUSR1)

    cfg_b = make_config("smoke", out=str(tmp_path / "b"), **cfg)
    with pytest.MonkeyPatch.context() as mp:
        Recorder(crash_at=140).install(mp)
        with pytest.raises(RuntimeError, match="simulated crash"):
            train(cfg_b, progress=False, callback=ask)
    assert torch.load(tmp_path / "b" / "checkpoint.pt", weights_only=True)["step"] == 125
    assert not train_mod.CHECKPOINT_ASKED.is_set()  # asked once, saved once
    b = run(cfg_b, Recorder(), resume=True)
    assert strip_timing(read_rows(a)) == strip_timing(read_rows(b))
    assert [r["kind"] for r in read_rows(b)] == ["eval", "train", "train", "eval"]


def test_resuming_a_finished_run_changes_nothing(runs, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(runs["dir_a"], copy)  # a moved run folder resumes where it now is
    before = (copy / "metrics.csv").read_bytes()
    rec = Recorder()
    cfg = make_config("smoke", out=str(copy), **SMALL)
    assert run(cfg, rec, resume=True) == copy
    assert rec.calls == []
    assert (copy / "metrics.csv").read_bytes() == before
    assert (runs["dir_a"] / "metrics.csv").read_bytes() == before


def test_an_existing_run_is_not_overwritten_and_resume_needs_a_run(runs, tmp_path):
    before = (runs["dir_a"] / "metrics.csv").read_bytes()
    with pytest.raises(RunFolderError, match="--resume"):
        train(runs["cfg_a"], progress=False)
    assert (runs["dir_a"] / "metrics.csv").read_bytes() == before
    with pytest.raises(RunFolderError, match="nothing to resume"):
        train(make_config("smoke", out=str(tmp_path / "none"), **SMALL), resume=True, progress=False)
    assert list(tmp_path.iterdir()) == []


# --- divergence --------------------------------------------------------------------------

def test_nan_loss_stops_the_run_and_keeps_the_last_good_checkpoint(tmp_path):
    run_dir = tmp_path / "nan"
    cfg = make_config("smoke", out=str(run_dir), **{**SMALL, "init_steps": 125})
    seen = {}

    def poison(agent, step):
        if step == 126:  # the first update after the checkpoint of step 125
            seen["ckpt"] = hashlib.sha256((run_dir / "checkpoint.pt").read_bytes()).hexdigest()
        if step == 130:
            with torch.no_grad():
                agent.critic.q1[0].weight[0, 0] = float("nan")

    with pytest.raises(TrainingDiverged) as err:
        run(cfg, Recorder(before=poison))
    message = str(err.value)
    assert "critic_loss" in message and "nan" in message and "step 130" in message
    assert str(run_dir) in message
    assert hashlib.sha256((run_dir / "checkpoint.pt").read_bytes()).hexdigest() == seen["ckpt"]
    ckpt = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    assert ckpt["step"] == 125
    assert all(torch.isfinite(v).all() for v in ckpt["agent"].values() if v.is_floating_point())
    rows = read_rows(run_dir)
    assert [(r["kind"], r["step"]) for r in rows] == [("eval", "0"), ("train", "125"), ("eval", "125")]
    assert ckpt["log_offset"] == (run_dir / "metrics.csv").stat().st_size
    assert not (run_dir / "checkpoint.pt.tmp").exists()

    # The message's advice works: resumed with a lower learning rate, the run continues from
    # the kept checkpoint, uses the new rate and records the change.
    assert "--lr 0.0005" in message
    rec = Recorder()
    run(dataclasses.replace(cfg, lr=5e-4), rec, resume=True)
    assert rec.steps == list(range(126, 251))
    ckpt = torch.load(run_dir / "checkpoint.pt", weights_only=True)
    assert ckpt["step"] == 250
    assert {g["lr"] for name in ("critic", "actor") for g in ckpt["optimizers"][name]["param_groups"]} == {5e-4}
    assert ckpt["optimizers"]["alpha"]["param_groups"][0]["lr"] == cfg.alpha_lr
    last = json.loads((run_dir / "machine.jsonl").read_text().splitlines()[-1])
    assert last["from_step"] == 125 and last["changes"] == {"lr": [1e-3, 5e-4]}
    assert json.loads((run_dir / "config.json").read_text())["lr"] == 5e-4
