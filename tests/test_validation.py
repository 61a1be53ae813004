"""Bad input, through the CLI and the Python API (issue 10): every case fails at once with
one line that names the bad value and what is valid (CLI: exit 2; API: a MinivitrlError),
and leaves the file system exactly as it was. Most CLI cases run `cli.main` in-process,
which is what `python -m minivitrl` runs; test_cli.py runs the real subprocess."""
import dataclasses
import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

import minivitrl as mv
from minivitrl import cli, replay
from minivitrl.errors import ConfigError, ConfigTypeError, MinivitrlError, NotEnoughMemory, RunFolderError
from minivitrl.experiment.report import make_report
from minivitrl.experiment.sweep import make_grid

TINY = dict(task="cartpole-swingup", method="rad", seed=5, action_repeat=25, steps=40, init_steps=30,
            eval_every=40, eval_episodes=1, batch_size=8, hidden_dim=32, feature_dim=32,
            image_size=48, crop_size=40, replay_capacity=200, device="cpu")
PACKAGE_ROOT = str(Path(mv.__file__).resolve().parents[1])


@pytest.fixture(scope="module")
def done_run(tmp_path_factory):
    """A finished 40-step run (one episode) to resume and to damage, one copy per case."""
    out = tmp_path_factory.mktemp("done") / "run"
    mv.train(mv.make_config("smoke", out=str(out), **TINY), progress=False)
    return out


def snapshot(root: Path) -> dict:
    """Every path under root with its kind and content hash: 'unchanged' means equal."""
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "dir"
            for p in sorted(root.rglob("*"))}


def run_cli(argv, capsys) -> tuple[int, str, str]:
    try:
        code = cli.main([str(a) for a in argv])
    except SystemExit as exc:  # argparse's usage errors
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, err


def one_line(message: str) -> str:
    lines = message.strip().splitlines()
    assert len(lines) == 1, message
    assert "Traceback" not in message
    return lines[0]


# --- what each case prepares in its working folder --------------------------------------

def _copy(done_run, tmp):
    shutil.copytree(done_run, tmp / "run")
    return tmp / "run"


def _edit(path_in_run, change):
    def prepare(done_run, tmp):
        run = _copy(done_run, tmp)
        change(run / path_in_run)
    return prepare


def _evil_pickle(path):
    """A pickle that would create a folder when unpickled by a full (unsafe) load."""
    class Evil:
        def __reduce__(self):
            return os.mkdir, (str(path.parent.parent / "PWNED"),)
    torch.save({"format": "minivitrl-checkpoint-1", "x": Evil()}, path)


def _cut(fraction):
    return lambda p: p.write_bytes(p.read_bytes()[: int(len(p.read_bytes()) * fraction)])


def _cut_mid_row(p):
    data = p.read_bytes()
    p.write_bytes(data[: data.rindex(b"\n", 0, len(data) - 1) + 20])


def _outdated(p):
    data = json.loads(p.read_text())
    data["old_field"] = 1
    del data["lr"]
    p.write_text(json.dumps(data))


def _invalid_steps(p):
    p.write_text(json.dumps({**json.loads(p.read_text()), "steps": -5}))


def _no_checkpoint(done_run, tmp):
    run = _copy(done_run, tmp)
    (run / "checkpoint.pt").unlink()


def _file(done_run, tmp):
    (tmp / "afile").write_text("not a folder")


def _notes(done_run, tmp):
    (tmp / "mine").mkdir()
    (tmp / "mine" / "notes.txt").write_text("my notes")


def _foreign_config(done_run, tmp):
    (tmp / "proj").mkdir()
    (tmp / "proj" / "config.json").write_text('{"name": "another tool"}')


def _nothing(done_run, tmp):
    pass


def _ckpt_without(*fields):
    def change(p):
        ckpt = torch.load(p, weights_only=True)
        torch.save({k: v for k, v in ckpt.items() if k not in fields}, p)
    return _edit("checkpoint.pt", change)


RUN = "cartpole-swingup-rad-s5"  # done_run's name in a sweep's folder


def _sweep(change=None, path_in_sweep=None):
    """A sweep folder `sw` holding done_run under its run name; `change(sw / path_in_sweep)`."""
    def prepare(done_run, tmp):
        shutil.copytree(done_run, tmp / "sw" / RUN)
        if change is not None:
            change(tmp / "sw" / path_in_sweep)
    return prepare


def _and_file(prepare):
    def both(done_run, tmp):
        prepare(done_run, tmp)
        _file(done_run, tmp)
    return both


SWEEP = ["sweep", "--methods", "rad", "--tasks", "cartpole-swingup", "--seeds", "5", "--budget", "smoke",
         "--no-progress"]


def _done(done_run, tmp):
    _copy(done_run, tmp)


HUGE = 10**9
# (id, prepare, argv, words the message must contain)
CLI_CASES = [
    ("task", _nothing, ["train", "--task", "cartpole-nope"], ["'cartpole-nope'", "cartpole-swingup", "cup-catch"]),
    ("method", _nothing, ["train", "--method", "transformer"], ["'transformer'", "rad", "vit-mae", "sac-state"]),
    ("steps0", _nothing, ["train", "--steps", "0"], ["steps", "got 0", "positive integer"]),
    ("steps-neg", _nothing, ["train", "--steps", "-3"], ["steps", "got -3", "positive integer"]),
    ("budget", _nothing, ["train", "--budget", "huge"], ["'huge'", "smoke", "lesson", "cpu-100k", "paper"]),
    ("device-gpu", _nothing, ["train", "--device", "gpu"], ["'gpu'", "cpu", "cuda"]),
    ("device-meta", _nothing, ["train", "--device", "meta"], ["'meta'", "cpu", "cuda:N"]),
    ("capacity3", _nothing, ["train", "--replay-capacity", "3"], ["replay_capacity", "got 3", "frame_stack + 1 = 4"]),
    ("repeat-neg", _nothing, ["train", "--action-repeat", "-1"], ["action_repeat", "got -1", "1..1000"]),
    ("seed-neg", _nothing, ["train", "--seed", "-1"], ["seed", "got -1", "0..2147483647"]),
    ("seed-big", _nothing, ["train", "--seed", str(2**31)], ["seed", str(2**31), "0..2147483647"]),
    ("lr-nan", _nothing, ["train", "--lr", "nan"], ["lr", "nan", "finite number > 0"]),
    ("lr-inf", _nothing, ["train", "--lr", "inf"], ["lr", "inf", "finite number > 0"]),
    ("lr-neg", _nothing, ["train", "--lr", "-0.1"], ["lr", "-0.1", "> 0"]),
    ("alpha-lr0", _nothing, ["train", "--alpha-lr", "0"], ["alpha_lr", "got 0", "> 0"]),
    ("patch5", _nothing, ["train", "--method", "vit", "--patch-size", "5"], ["patch_size", "got 5", "12", "crop_size (84)"]),
    ("crop200", _nothing, ["train", "--crop-size", "200"], ["crop_size", "got 200", "image_size (100)"]),
    ("crop-tiny", _nothing, ["train", "--crop-size", "10", "--image-size", "12"], ["crop_size", "got 10", "at least 15"]),
    ("stack0", _nothing, ["train", "--frame-stack", "0"], ["frame_stack", "got 0", "positive integer"]),
    ("batch-huge", _nothing, ["train", "--batch-size", "5000000"], ["batch_size", "5,000,000", "replay_capacity (100,000)"]),
    ("batch0", _nothing, ["train", "--batch-size", "0"], ["batch_size", "got 0", "positive integer"]),
    ("episodes0", _nothing, ["train", "--eval-episodes", "0"], ["eval_episodes", "got 0", "positive integer"]),
    ("discount", _nothing, ["train", "--discount", "1.5"], ["discount", "1.5", "(0, 1]"]),
    ("tau0", _nothing, ["train", "--critic-tau", "0"], ["critic_tau", "got 0", "(0, 1]"]),
    ("precision", _nothing, ["train", "--precision", "fp16"], ["'fp16'", "fp32", "bf16"]),
    ("d2v-target", _nothing, ["train", "--d2v-target", "median"], ["'median'", "mean", "sum"]),
    ("mae-ratio", _nothing, ["train", "--method", "vit-mae", "--mae-mask-ratio", "1.0"], ["mae_mask_ratio", "1.0", "(0, 1)"]),
    ("vit-heads", _nothing, ["train", "--method", "vit", "--vit-heads", "3"], ["vit_heads", "got 3", "vit_dim (128)"]),
    ("d2v-top-k", _nothing, ["train", "--method", "vit-data2vec", "--d2v-top-k", "9"], ["d2v_top_k", "got 9", "vit_depth (4)"]),
    ("log-std", _nothing, ["train", "--log-std-min", "3"], ["log_std_min (3.0)", "log_std_max (2.0)"]),
    ("memory", _nothing, ["train", "--replay-capacity", HUGE, "--steps", HUGE], ["replay_capacity", "GiB", "at most"]),
    ("int-text", _nothing, ["train", "--steps", "abc"], ["--steps", "invalid int value: 'abc'"]),
    ("float-text", _nothing, ["train", "--lr", "fast"], ["--lr", "invalid float value: 'fast'"]),
    ("int-float", _nothing, ["train", "--batch-size", "12.5"], ["--batch-size", "'12.5'"]),
    ("no-flag", _nothing, ["train", "--learning-rate", "1"], ["unrecognized arguments", "--learning-rate"]),
    ("no-command", _nothing, ["fly"], ["invalid choice: 'fly'", "train"]),
    ("out-under-file", _file, ["train", "--budget", "smoke", "--out", "afile/run"], ["afile", "is a file"]),
    ("out-is-file", _file, ["train", "--budget", "smoke", "--out", "afile"], ["afile", "is a file", "--out"]),
    ("out-unwritable", _nothing, ["train", "--budget", "smoke", "--out", "/proc/minivitrl/run"], ["/proc/minivitrl/run", "cannot"]),
    ("out-not-a-run", _notes, ["train", "--budget", "smoke", "--out", "mine"], ["mine", "not a minivitrl run folder", "new or empty"]),
    ("out-foreign-config", _foreign_config, ["train", "--budget", "smoke", "--out", "proj"], ["proj", "not a minivitrl run folder"]),
    ("out-holds-a-run", _done, ["train", "--budget", "smoke", "--out", "run"], ["already holds a run", "--resume"]),
    ("log-no-checkpoint", _no_checkpoint, ["train", "--budget", "smoke", "--out", "run"], ["run", "no checkpoint.pt", "another --out"]),
    ("resume-no-out", _nothing, ["train", "--resume"], ["--resume needs --out"]),
    ("resume-missing", _nothing, ["train", "--resume", "--out", "missing"], ["nothing to resume", "missing"]),
    ("resume-garbage-ckpt", _edit("checkpoint.pt", lambda p: p.write_bytes(b"garbage" * 100)),
     ["train", "--resume", "--out", "run"], ["checkpoint.pt", "not a readable minivitrl checkpoint", "restore it"]),
    ("resume-cut-ckpt", _edit("checkpoint.pt", _cut(0.5)), ["train", "--resume", "--out", "run"],
     ["checkpoint.pt", "not a readable minivitrl checkpoint"]),
    ("resume-empty-ckpt", _edit("checkpoint.pt", lambda p: p.write_bytes(b"")), ["train", "--resume", "--out", "run"],
     ["checkpoint.pt", "(empty)"]),
    ("resume-foreign-ckpt", _edit("checkpoint.pt", lambda p: torch.save({"weights": torch.zeros(3)}, p)),
     ["train", "--resume", "--out", "run"], ["checkpoint.pt", "not a minivitrl checkpoint", "minivitrl-checkpoint-1"]),
    ("resume-code-in-ckpt", _edit("checkpoint.pt", _evil_pickle), ["train", "--resume", "--out", "run"],
     ["checkpoint.pt", "not a readable minivitrl checkpoint", "weights-only load refuses"]),
    ("resume-bad-json", _edit("config.json", lambda p: p.write_text("{task: oops")), ["train", "--resume", "--out", "run"],
     ["config.json", "not a JSON object"]),
    ("resume-outdated-config", _edit("config.json", _outdated), ["train", "--resume", "--out", "run"],
     ["another minivitrl version", "old_field", "missing field(s) lr"]),
    ("resume-invalid-config", _edit("config.json", _invalid_steps), ["train", "--resume", "--out", "run"],
     ["config.json", "steps", "got -5"]),
    ("resume-change-task", _done, ["train", "--resume", "--out", "run", "--task", "walker-walk"],
     ["cannot change task ('cartpole-swingup' -> 'walker-walk')", "lr", "eval_every"]),
    ("resume-change-batch", _done, ["train", "--resume", "--out", "run", "--batch-size", "4"],
     ["cannot change batch_size (8 -> 4)", "steps"]),
    ("resume-fewer-steps", _done, ["train", "--resume", "--out", "run", "--steps", "10"], ["steps", "at least the 40", "got 10"]),
    ("resume-bad-override", _done, ["train", "--resume", "--out", "run", "--lr", "-1"], ["lr", "got -1", "> 0"]),
    ("resume-cut-log", _edit("metrics.csv", _cut(0.6)), ["train", "--resume", "--out", "run"],
     ["metrics.csv", "bytes but the checkpoint of step 40 recorded", "restore it"]),
    ("resume-no-log", _edit("metrics.csv", lambda p: p.unlink()), ["train", "--resume", "--out", "run"],
     ["metrics.csv is 0 bytes", "recorded"]),
    ("plot-cut-log", _edit("metrics.csv", _cut_mid_row), ["plot", "run"], ["metrics.csv line 4", "fields instead of 16"]),
    ("plot-nul-log", _edit("metrics.csv", lambda p: p.write_bytes(p.read_bytes() + b"\0" * 50)), ["plot", "run"],
     ["metrics.csv line", "NUL"]),
    ("plot-bad-header", _edit("metrics.csv", lambda p: p.write_text("a,b\n1,2\n")), ["plot", "run"],
     ["line 1", "header 'a,b'"]),
    ("plot-bad-number", _edit("metrics.csv", lambda p: p.write_text(p.read_text().replace("eval,40,", "eval,forty,"))),
     ["plot", "run"], ["metrics.csv line", "not a number"]),
    ("plot-not-a-run", _notes, ["plot", "mine"], ["mine", "not a run folder"]),
    ("plot-out-unwritable", _done, ["plot", "run", "--out", "/proc/minivitrl/curve.png"], ["cannot write the plot", "/proc"]),
    ("plot-out-folder", _done, ["plot", "run", "--out", "run"], ["cannot write the plot", "it is a folder"]),
    ("plot-out-type", _done, ["plot", "run", "--out", "curve.xyz"], ["unknown image type 'xyz'", "png"]),
    # issue 17: train
    ("resume-ckpt-no-step", _ckpt_without("step"), ["train", "--resume", "--out", "run"],
     ["checkpoint.pt", "not a whole minivitrl checkpoint", "step", "restore it"]),
    ("resume-ckpt-no-replay", _ckpt_without("replay"), ["train", "--resume", "--out", "run"],
     ["checkpoint.pt", "not a whole minivitrl checkpoint", "replay", "restore it"]),
    ("resume-budget", _done, ["train", "--resume", "--out", "run", "--budget", "paper"], ["--resume", "budget", "--steps"]),
    ("steps-absurd", _nothing, ["train", "--steps", 10**20], ["steps", "100,000,000,000,000,000,000", "years", "at most"]),
    # issue 17: report
    ("report-garbage-config", _sweep(lambda p: p.write_text("{garbage"), f"{RUN}/config.json"), ["report", "sw"],
     [f"{RUN}/config.json", "line 1 column 2"]),
    ("report-empty-config", _sweep(lambda p: p.write_text("{}"), f"{RUN}/config.json"), ["report", "sw"],
     [f"{RUN}/config.json", "not a JSON object of a run's config", "task, method, seed"]),
    ("report-garbage-sweep-json", _sweep(lambda p: p.write_text("garbage"), "sweep.json"), ["report", "sw"],
     ["sw/sweep.json", "Expecting value"]),
    ("report-sweep-json-no-task", _sweep(lambda p: p.write_text('{"runs": {"x": {}}}'), "sweep.json"), ["report", "sw"],
     ["sw/sweep.json", "not a sweep's sweep.json", "task, method"]),
    ("report-root-file", _file, ["report", "afile"], ["afile", "is a file", "sweep's folder"]),
    ("report-root-missing", _nothing, ["report", "nonexistent/"], ["nonexistent", "does not exist", "holds no run folders"]),
    ("report-out-file", _and_file(_sweep()), ["report", "sw", "--out", "afile"], ["afile", "is a file", "--out"]),
    ("report-at-negative", _sweep(), ["report", "sw", "--at", "-5"], ["--at", "-5", ">= 0"]),
    ("report-at-text", _sweep(), ["report", "sw", "--at", "end"], ["--at", "invalid int value: 'end'"]),
    ("report-reps", _sweep(), ["report", "sw", "--reps", "5"], ["--reps", "at least 100"]),
    # issue 17: sweep
    ("sweep-out-file", _file, [*SWEEP, "--out", "afile"], ["afile", "is a file", "--out"]),
    ("sweep-garbage-sweep-json", _sweep(lambda p: p.write_text("garbage"), "sweep.json"), [*SWEEP, "--out", "sw"],
     ["sw/sweep.json", "Expecting value"]),
    ("sweep-sweep-json-not-a-record", _sweep(lambda p: p.write_text("[1, 2]"), "sweep.json"), [*SWEEP, "--out", "sw"],
     ["sw/sweep.json", "not a sweep's sweep.json"]),
    ("sweep-ray-nothing-listening", _nothing, [*SWEEP, "--out", "sw", "--launcher", "ray", "--address", "127.0.0.1:1"],
     ["127.0.0.1:1", "within 10 s", "ray start --head"]),
    ("sweep-ray-bad-address", _nothing, [*SWEEP, "--out", "sw", "--launcher", "ray", "--address", "nowhere"],
     ["--address", "HOST:PORT", "'nowhere'"]),
    ("sweep-ray-auto-no-cluster", _nothing, [*SWEEP, "--out", "sw", "--launcher", "ray", "--address", "auto"],
     ["Ray cluster", "auto", "ray start --head"]),
]


@pytest.mark.parametrize("case_id, prepare, argv, words", CLI_CASES, ids=[c[0] for c in CLI_CASES])
def test_cli_bad_input_is_one_line_exit_2_and_writes_nothing(case_id, prepare, argv, words, done_run,
                                                             tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("MINIVITRL_BUDGET", raising=False)
    prepare(done_run, tmp_path)
    before = snapshot(tmp_path)
    code, out, err = run_cli(argv, capsys)
    assert code == 2, (out, err)
    line = one_line(err)
    assert line.startswith("minivitrl: error: ") and out == ""
    for word in words:
        assert word in line, (word, line)
    assert snapshot(tmp_path) == before
    assert not (tmp_path / "PWNED").exists()


def test_cuda_without_a_gpu(tmp_path, monkeypatch, capsys):
    if torch.cuda.is_available():
        pytest.skip("this machine has a CUDA GPU")
    monkeypatch.chdir(tmp_path)
    code, _, err = run_cli(["train", "--device", "cuda:1"], capsys)
    assert code == 2 and "no CUDA GPU" in one_line(err) and "cpu" in err
    assert list(tmp_path.iterdir()) == []


def test_unknown_mujoco_gl_is_one_line(tmp_path):
    """MUJOCO_GL is read once, when dm_control is imported: a fresh process is needed."""
    env = {**os.environ, "MUJOCO_GL": "nonsense", "PYTHONPATH": PACKAGE_ROOT}
    for argv in (["train", "--budget", "smoke", "--out", "run"], ["tasks"]):
        p = subprocess.run([sys.executable, "-m", "minivitrl", *argv], cwd=tmp_path, env=env,
                           capture_output=True, text=True, timeout=300)
        assert p.returncode == 2, p.stderr
        line = one_line(p.stderr)
        assert "MUJOCO_GL='nonsense'" in line and "egl" in line and "osmesa" in line
    assert list(tmp_path.iterdir()) == []


# --- the Python API ---------------------------------------------------------------------

def _train(**kw):
    return lambda tmp: mv.train(mv.Config(out=str(tmp / "run"), **kw), progress=False)


def _write_cut_run(tmp):
    run = tmp / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"task": "cartpole-swingup", "method": "rad", "seed": 1}))
    (run / "metrics.csv").write_text(",".join(mv.runs.COLUMNS) + "\neval,0,0,0,,3.5,0.0,,,,,,,,1.0,\neval,1")


API_CASES = [  # (id, call(tmp), error type, words)
    ("make_config-task", lambda t: mv.make_config(task="nope"), ConfigError, ["'nope'", "cartpole-swingup"]),
    ("make_config-lr", lambda t: mv.make_config(lr=-1), ConfigError, ["lr", "got -1", "> 0"]),
    ("make_config-seed", lambda t: mv.make_config(seed=-1), ConfigError, ["seed", "got -1", "0..2147483647"]),
    ("make_config-type", lambda t: mv.make_config(steps=10.5), ConfigError, ["steps", "an integer", "10.5"]),
    ("make_config-bool", lambda t: mv.make_config(frame_stack=True), ConfigError, ["frame_stack", "an integer", "True"]),
    ("make_config-str", lambda t: mv.make_config(lr="0.1"), ConfigError, ["lr", "a number", "'0.1'"]),
    ("make_config-field", lambda t: mv.make_config(learning_rate=1), ConfigError, ["learning_rate", "lr", "batch_size"]),
    ("make_config-budget", lambda t: mv.make_config("huge"), ConfigError, ["'huge'", "smoke"]),
    ("make_config-repeat", lambda t: mv.make_config("cpu-100k", action_repeat=-2), ConfigError, ["action_repeat", "-2"]),
    ("Config-field", lambda t: mv.Config(foo=1), ConfigTypeError, ["unknown config field(s) foo", "valid: task"]),
    ("Config-validate", lambda t: mv.Config(steps=0), ConfigError, ["steps", "got 0", "positive integer"]),
    ("Config-crop", lambda t: mv.Config(crop_size=101), ConfigError, ["crop_size", "got 101", "image_size (100)"]),
    ("train-steps", _train(steps=0), ConfigError, ["steps", "got 0"]),
    ("train-batch", _train(batch_size=0), ConfigError, ["batch_size", "got 0"]),
    ("train-device", _train(device="meta"), ConfigError, ["'meta'", "cpu"]),
    ("train-memory", _train(replay_capacity=HUGE, steps=HUGE), NotEnoughMemory, ["replay_capacity", "at most"]),
    ("make_agent-lr", lambda t: mv.make_agent("rad", (9, 100, 100), 1, mv.Config(lr=float("nan"))), ConfigError,
     ["lr", "nan", "finite"]),
    ("make_agent-patch", lambda t: mv.make_agent("vit", (9, 100, 100), 1, mv.Config(patch_size=5)), ConfigError,
     ["patch_size", "got 5", "12"]),
    ("make_agent-method", lambda t: mv.make_agent("nope", (9, 100, 100), 1), ConfigError, ["'nope'", "vit-mae"]),
    ("center_crop", lambda t: mv.center_crop(torch.zeros(3, 50, 50), 84), ConfigError, ["50x50", "84x84", "1..50"]),
    ("masking-ratio", lambda t: mv.random_masking(2, 49, 1.5), ConfigError, ["1.5", "0 <= ratio < 1"]),
    ("masking-none-kept", lambda t: mv.random_masking(2, 49, 0.99), ConfigError, ["0.99", "keeping >= 1"]),
    ("patchify-0", lambda t: mv.patchify(torch.zeros(1, 3, 84, 84), 0), ConfigError, ["0x0", "dividing 84"]),
    ("patchify-5", lambda t: mv.patchify(torch.zeros(1, 3, 84, 84), 5), ConfigError, ["5x5", "dividing 84"]),
    ("pick_device", lambda t: mv.utils.pick_device("tpu"), ConfigError, ["'tpu'", "cuda:N"]),
    ("load_run-cut", lambda t: mv.load_run(t / "run"), RunFolderError, ["line 3", "2 fields instead of 16"]),
    ("load_run-missing", lambda t: mv.load_run(t / "nope"), RunFolderError, ["nope", "not a run folder"]),
    ("resume-new", lambda t: mv.train(mv.make_config("smoke", out=str(t / "n"), **TINY), resume=True), RunFolderError,
     ["nothing to resume", "holds no run"]),
    # issue 17
    ("train-dict", lambda t: mv.train({"task": "cartpole-swingup", "out": str(t / "run")}), ConfigTypeError,
     ["train takes a Config", "got dict", "make_config"]),
    ("make_agent-action-neg", lambda t: mv.make_agent("rad", (9, 100, 100), -1), ConfigError,
     ["action_dim", "positive integer", "got -1"]),
    ("make_agent-action-0", lambda t: mv.make_agent("rad", (9, 100, 100), 0), ConfigError,
     ["action_dim", "positive integer", "got 0"]),
    ("Config-type", lambda t: mv.Config(steps="5"), ConfigTypeError, ["steps", "an integer", "'5'"]),
    ("Config-steps-absurd", lambda t: mv.make_config("smoke", steps=10**20), ConfigError, ["steps", "years", "at most"]),
    ("make_env-task", lambda t: mv.make_env("cartpole-nope"), ConfigError, ["'cartpole-nope'", "cartpole-swingup"]),
    ("ReplayBuffer-capacity", lambda t: mv.ReplayBuffer((3, 8, 8), 1, 2), ConfigError, ["capacity", "got 2"]),
    ("random_crop-size", lambda t: mv.random_crop(torch.zeros(1, 3, 50, 50), 84), ConfigError, ["50x50", "84x84"]),
    ("make_grid-method", lambda t: make_grid(["transformer"], ["cartpole-swingup"], [1], "smoke", "sw"), ConfigError,
     ["'transformer'", "vit-mae"]),
    ("make_report-missing", lambda t: make_report(t / "nope"), RunFolderError, ["nope", "does not exist"]),
    ("make_report-at", lambda t: make_report(t / "nope", ats=[-5]), ConfigError, ["--at", "-5"]),
]


@pytest.mark.parametrize("case_id, call, error, words", API_CASES, ids=[c[0] for c in API_CASES])
def test_api_bad_input_raises_one_line_library_error(case_id, call, error, words, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    if case_id == "load_run-cut":
        _write_cut_run(tmp_path)
    before = snapshot(tmp_path)
    with pytest.raises(error) as err:
        call(tmp_path)
    assert isinstance(err.value, MinivitrlError)
    # the built-in a caller would catch: existing `except ValueError / TypeError` code keeps working
    assert isinstance(err.value, TypeError if issubclass(error, TypeError) else (ValueError, MemoryError))
    line = one_line(str(err.value))
    for word in words:
        assert word in line, (word, line)
    assert snapshot(tmp_path) == before


def test_there_are_at_least_40_bad_inputs():
    assert len(CLI_CASES) + len(API_CASES) >= 40 and len(CLI_CASES) >= 40


def test_config_defaults_are_the_lesson_budget_and_valid():
    cfg = mv.Config()
    lesson = mv.make_config("lesson", out="")
    for name in mv.config.BUDGET_FIELDS:
        assert getattr(cfg, name) == getattr(lesson, name) == mv.BUDGETS["lesson"][name]
    assert cfg.budget == "lesson"


def test_a_budget_is_applied_when_the_config_is_made_and_a_config_cannot_change():
    paper = mv.Config(budget="paper")
    assert (paper.steps, paper.batch_size, paper.eval_every) == (500_000, 512, 10_000)
    assert mv.Config(budget="paper", steps=7).steps == 7          # a length given wins
    frames = mv.Config(budget="cpu-100k", task="walker-walk")    # 100 000 frames / repeat 2
    assert (frames.steps, frames.eval_every) == (50_000, 5_000)
    grid = mv.Config(budget="cpu-200k", task="cartpole-swingup")  # the grid's: 200 000 frames / repeat 8
    assert (grid.steps, grid.eval_every, grid.batch_size) == (25_000, 1_250, 128)
    with pytest.raises(ConfigError, match="unknown budget 'papr'; valid: smoke, lesson"):
        mv.Config(budget="papr")
    with pytest.raises(dataclasses.FrozenInstanceError):
        paper.steps = 0                                          # it would skip the checks
    with pytest.raises(ConfigError, match="steps must be a positive integer, got 0"):
        paper.replace(steps=0)


def test_every_budget_builds_a_valid_config_for_every_method():
    for budget in mv.BUDGETS:
        for method in mv.METHODS:
            cfg = mv.make_config(budget, method=method, task="walker-walk")
            assert cfg.steps > 0 and cfg.eval_every > 0, (budget, method)


# --- memory: what this process may use ---------------------------------------------------

def _cgroup(tmp, lines, files):
    (tmp / "proc").write_text("\n".join(lines) + "\n")
    for rel, text in files.items():
        p = tmp / "cg" / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(text)
    return replay.cgroup_available(str(tmp / "proc"), str(tmp / "cg"))


def test_cgroup_v2_limit_of_this_cgroup_or_a_parent(tmp_path):
    room = _cgroup(tmp_path, ["0::/a/b"], {
        "a/memory.max": "1000000\n", "a/memory.current": "600000\n", "a/memory.stat": "anon 1\ninactive_file 50000\n",
        "a/b/memory.max": "max\n", "a/b/memory.current": "100\n"})
    assert room == 1_000_000 - 600_000 + 50_000  # the parent's limit binds; page cache is reclaimable


def test_cgroup_v1_limit_and_namespace_root(tmp_path):
    room = _cgroup(tmp_path, ["5:cpu:/", "4:memory:/docker/x"], {
        "memory/memory.limit_in_bytes": "800000\n", "memory/memory.usage_in_bytes": "300000\n"})
    assert room == 500_000  # the path is hidden by a namespace: the mount's root holds the limit


def test_no_cgroup_limit_is_none(tmp_path):
    assert _cgroup(tmp_path, ["0::/"], {"memory.max": "max\n", "memory.current": "5\n"}) is None
    assert replay.cgroup_available(str(tmp_path / "missing")) is None


def test_available_memory_takes_the_cgroup_limit(monkeypatch):
    monkeypatch.setattr(replay, "cgroup_available", lambda: 12345)
    assert replay.available_memory() == 12345  # below MemAvailable on any machine running this


def test_memory_check_counts_the_checkpoint_copy_and_the_batch(monkeypatch):
    cfg = mv.make_config("smoke", replay_capacity=10_000, steps=100_000)  # fills all 10 000 slots
    slot = replay.slot_bytes((3, 100, 100), 6)
    monkeypatch.setattr(replay, "available_memory", lambda: int(1.5 * 10_000 * slot / 0.9))
    with pytest.raises(NotEnoughMemory, match="checkpoint copy"):  # the buffer fits, its copy not
        cfg.replace()  # a Config is checked when it is made
    monkeypatch.setattr(replay, "available_memory", lambda: int(2.001 * 10_000 * slot / 0.9))
    with pytest.raises(NotEnoughMemory, match="batch_size of at most"):  # buffer + copy fit, batch not
        cfg.replace()
    monkeypatch.setattr(replay, "available_memory", lambda: int(2.2 * 10_000 * slot / 0.9))
    cfg.replace()
    # A 200-step run fills at most 401 slots, so a big capacity is not held against it.
    short = mv.make_config("smoke", replay_capacity=10_000_000, batch_size=32)
    assert mv.config.replay_slots(short) == 401
    short.replace()


def test_checkpoints_hold_only_tensors_and_plain_values(done_run):
    ckpt = torch.load(done_run / "checkpoint.pt", weights_only=True)  # would raise otherwise
    assert ckpt["format"] == "minivitrl-checkpoint-1" and ckpt["step"] == 40
    assert isinstance(ckpt["rng"]["numpy"]["keys"], torch.Tensor)
    assert isinstance(ckpt["env_random"]["keys"], torch.Tensor)


def test_a_second_writer_is_refused_and_writes_nothing(done_run, tmp_path):
    """A run holds its folder's lock while it writes (a sweep restarted beside a worker
    still running): a second train into the same folder is refused in one line."""
    from minivitrl.experiment.runfolder import RunFolder

    run = _copy(done_run, tmp_path)
    before = snapshot(tmp_path)
    with RunFolder(run).lock():
        with pytest.raises(RunFolderError) as err:
            mv.train(mv.make_config("smoke", out=str(run), **{**TINY, "steps": 80}), resume=True, progress=False)
    line = one_line(str(err.value))
    assert str(run) in line and "being written by another process" in line
    assert snapshot(tmp_path) == before
