"""The run folder: the one module that reads and writes its files and says what state it is
in (lesson 05; `train`, `sweep`, `report`, `load_run` and the widgets all go through it).

  config.json    the Config; written first, rewritten when a resume changes a field
  machine.jsonl  one line per start: from_step, the machine, the device and precision that
                 `auto` resolved to, and the fields this start changed
  metrics.csv    one `train` row per episode, one `eval` row per evaluation (COLUMNS)
  checkpoint.pt  written after each evaluation: weights, optimiser moments, replay contents,
                 RNG states and the log's length, so a resumed run is the uninterrupted one

Writes go through a temp file and a rename, so a kill -9 at any moment leaves the folder in
one of the states of `RunFolder.state()`:
  new          absent, or empty but for temp files and a sweep's sweep.log / error.txt
  restartable  config.json but no checkpoint.pt and no log row past step 0 (killed before the
               first checkpoint): starting it again loses nothing computed
  resumable    checkpoint.pt before the config's `steps`: a resume continues from it
  done         checkpoint.pt at `steps` (a resume may still raise `steps`), or an evaluation
               at `steps` and no checkpoint (a finished run whose checkpoint was removed)
  foreign      anything else: not a run, another tool's files, a damaged file, a log that a
               restart would throw away. Nothing in minivitrl writes into it.
A resume may change RESUMABLE_FIELDS (recorded in machine.jsonl and config.json), never
another field; `out` and `budget` say where and under which name a Config was made, not
what the run is, and are not compared.
"""
from __future__ import annotations

import csv
import dataclasses
import fcntl
import json
import os
import pickle
from contextlib import contextmanager
from pathlib import Path
from typing import NamedTuple

import torch

from ..config import RESUMABLE_FIELDS, Config
from ..errors import ConfigError, MinivitrlError, RunFolderError

COLUMNS = ["kind", "step", "frame", "episode", "episode_reward", "eval_mean", "eval_std",
           "critic_loss", "actor_loss", "alpha_loss", "aux_loss", "entropy", "q",
           "temperature", "wall_time", "steps_per_sec"]
CHECKPOINT_FORMAT = "minivitrl-checkpoint-1"
CHECKPOINT_FIELDS = {**dict.fromkeys(("agent", "optimizers", "replay", "env_random", "eval_env_random", "rng"), dict),
                     **dict.fromkeys(("step", "episode", "last_eval", "log_offset"), int), "elapsed": (int, float)}
TEMP_FILES = {"config.json.tmp", "checkpoint.pt.tmp"}  # what a kill may leave beside the run
SWEEP_FILES = {"sweep.log", "error.txt"}  # what a sweep's worker writes before `train` starts
NOT_COMPARED = ("out", "budget")


def write_atomic(path, data) -> None:
    """Write `data` (bytes, or a function of the open file) to a temp file, then rename it
    over `path`: a kill leaves the old file or the new one, never half of one."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        data(f) if callable(data) else f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def read_json(path, what: str = "JSON"):
    """The parsed file; RunFolderError naming it (and where it broke) if it is not JSON."""
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise RunFolderError(f"{path} does not exist") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise RunFolderError(f"{path} cannot be read as {what} ({exc.__class__.__name__})") from None
    except json.JSONDecodeError as exc:
        raise RunFolderError(f"{path} is not {what} ({exc.msg} at line {exc.lineno} column {exc.colno})") from None


def _number(value: str):
    """'' -> None, '12' -> 12, '0.5' -> 0.5; ValueError for anything else."""
    if value == "":
        return None
    try:
        return int(value)
    except ValueError:
        return float(value)


def read_rows(path: Path) -> list[dict]:
    """metrics.csv -> rows of numbers; RunFolderError naming the first bad line."""
    def bad(line: int, what: str):
        return RunFolderError(f"{path} line {line}: {what}; minivitrl's rows have the {len(COLUMNS)} columns "
                              f"{','.join(COLUMNS[:3])},... (a killed run's cut last row: resume the run)")

    rows = []
    with open(path, newline="", encoding="utf-8", errors="replace") as f:
        reader = csv.reader(f)
        try:
            header = next(reader, None)
            if header != COLUMNS:
                raise bad(1, f"header {','.join(header or [])[:60]!r} is not minivitrl's")
            for values in reader:
                line = reader.line_num
                if any("\0" in v for v in values):
                    raise bad(line, "NUL bytes where a row should be")
                if len(values) != len(COLUMNS):
                    raise bad(line, f"{len(values)} fields instead of {len(COLUMNS)}")
                row = dict(zip(COLUMNS, values))
                if row["kind"] not in ("train", "eval"):
                    raise bad(line, f"kind {row['kind'][:20]!r} is neither train nor eval")
                try:
                    row = {"kind": row["kind"], **{k: _number(v) for k, v in row.items() if k != "kind"}}
                except ValueError:
                    raise bad(line, "a value that is not a number") from None
                if not all(isinstance(row[k], int) for k in ("step", "frame", "episode")):
                    raise bad(line, "step, frame and episode must be integers")
                rows.append(row)
        except csv.Error as exc:
            raise bad(reader.line_num, str(exc)) from None
    return rows


class State(NamedTuple):
    name: str        # new | restartable | resumable | done | foreign
    detail: str = ""  # for foreign: why, in one line, naming the file
    step: int = 0    # the checkpoint's agent step (resumable, done)


class RunFolder:
    """One run folder `path` (it need not exist yet)."""

    def __init__(self, path):
        self.path = Path(path)
        self.config_path = self.path / "config.json"
        self.log_path = self.path / "metrics.csv"
        self.checkpoint_path = self.path / "checkpoint.pt"
        self.reference_path = self.path / "reference.json"

    # --- reading ---

    def reference(self) -> dict | None:
        """reference.json, or None. It marks a run made by other code at this config's settings
        (tools/rad_reference.py: RAD's own agent): plotted beside ours under its `label`, never
        counted as our method's run by `report`."""
        if not self.reference_path.exists():
            return None
        data = read_json(self.reference_path, "a JSON object naming a reference run's code")
        if not isinstance(data, dict) or not isinstance(data.get("label"), str):
            raise RunFolderError(f"{self.reference_path} is not a reference run's record (a JSON object with a label)")
        return data

    def config_dict(self) -> dict:
        """config.json as stored; RunFolderError unless it is a run's (task, method, seed)."""
        data = read_json(self.config_path, "a JSON object of a run's config")
        if not isinstance(data, dict) or not {"task", "method", "seed"} <= set(data):
            raise RunFolderError(f"{self.config_path} is not a JSON object of a run's config "
                                 f"(task, method, seed)")
        return data

    def config(self) -> Config:
        """The validated Config. A field added to Config after the run was written takes its
        default; a field this version does not know means another version wrote it."""
        data, names = self.config_dict(), {f.name for f in dataclasses.fields(Config)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise RunFolderError(f"{self.config_path} was written by another minivitrl version: unknown "
                                 f"field(s) {', '.join(unknown)}; missing field(s) "
                                 f"{', '.join(sorted(names - set(data))) or 'none'}")
        try:
            return Config(**data)
        except MinivitrlError as exc:
            raise RunFolderError(f"{self.config_path}: {exc}") from None

    def rows(self) -> list[dict]:
        return read_rows(self.log_path)

    def eval_steps(self) -> list[int]:
        """The steps of the log's evaluations, [] if there is no readable log (progress only)."""
        try:
            return [r["step"] for r in self.rows() if r["kind"] == "eval"]
        except (OSError, RunFolderError):
            return []

    def last_step(self) -> int:
        """The last agent step the log reached (0 if none): a running run's progress. Reads
        only the last line, since a running run's last row may be cut."""
        try:
            lines = self.log_path.read_bytes().strip().splitlines()
            return int(lines[-1].split(b",")[1]) if len(lines) > 1 else 0
        except (OSError, ValueError, IndexError):
            return 0

    def checkpoint(self, mmap: bool = False) -> dict:
        """A weights-only load: it runs no code from the file (a pickle may hold any). mmap=True
        reads tensors only when touched (the step, not the replay)."""
        path = self.checkpoint_path
        try:
            ckpt = torch.load(path, map_location="cpu", weights_only=True, mmap=mmap)
        except (EOFError, pickle.UnpicklingError, RuntimeError, ValueError, OSError, KeyError) as exc:
            why = ("empty" if path.stat().st_size == 0 else
                   "it holds objects a weights-only load refuses: an older minivitrl's format, or not "
                   "minivitrl's" if "GLOBAL" in str(exc) else "cut short, or not a torch file")
            raise RunFolderError(f"{path} is not a readable minivitrl checkpoint ({why}); restore it from "
                                 f"a copy, or start the run again in a new --out") from None
        if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
            raise RunFolderError(f"{path} is not a minivitrl checkpoint (format {CHECKPOINT_FORMAT} expected)")
        bad = [k for k, kind in CHECKPOINT_FIELDS.items() if not isinstance(ckpt.get(k), kind)]
        if bad:
            raise RunFolderError(f"{path} is not a whole minivitrl checkpoint (missing or wrong: {', '.join(bad)}); "
                                 f"restore it from a copy, or start the run again in a new --out")
        return ckpt

    def state(self, cfg: Config | None = None) -> State:
        """Which of new / restartable / resumable / done / foreign (module docstring) the
        folder is in, from its own files; never raises, never writes. With `cfg` (a sweep's
        run), judged as a resume to `cfg` would be: a change `changes` refuses makes the
        folder foreign, and `done` means done at `cfg.steps`."""
        state = self._state()
        if cfg is None or state.name in ("new", "foreign"):
            return state
        try:
            self.changes(cfg)
        except RunFolderError as exc:
            return State("foreign", f"{exc}; use another --out")
        if state.name == "restartable":
            return state
        if not self.checkpoint_path.exists() and cfg.steps > state.step:
            return State("foreign", f"{self.path} finished at step {state.step} and holds no checkpoint.pt "
                                    f"to continue to {cfg.steps}: use another --out")
        return self._checkpoint_state(state.step, cfg.steps)

    @staticmethod
    def _checkpoint_state(step: int, steps: int) -> State:
        return State("done", f"step {step}", step) if step >= steps else State("resumable", f"from step {step}", step)

    def _state(self) -> State:
        path = self.path
        if path.exists() and not path.is_dir():
            return State("foreign", f"{path} is a file, not a run folder; choose another --out")
        if not path.exists():
            ancestor = next(p for p in path.absolute().parents if p.exists())
            if not ancestor.is_dir():
                return State("foreign", f"cannot create the run folder {path}: {ancestor} is a file")
            if not os.access(ancestor, os.W_OK | os.X_OK):
                return State("foreign", f"cannot create the run folder {path}: {ancestor} is not writable")
            return State("new")
        if not os.access(path, os.W_OK | os.X_OK):
            return State("foreign", f"cannot write into the run folder {path}: it is not writable")
        if not set(os.listdir(path)) - TEMP_FILES - SWEEP_FILES:
            return State("new")
        try:
            self.config_dict()
        except RunFolderError as exc:
            return State("foreign", f"{path} exists and is not a minivitrl run folder ({exc}); "
                                    f"choose a new or empty --out")
        try:
            if self.checkpoint_path.exists():
                return self._checkpoint_state(self.checkpoint(mmap=True)["step"], self.config().steps)
        except RunFolderError as exc:
            return State("foreign", str(exc))
        evals = self.eval_steps()
        try:
            if evals and evals[-1] >= self.config().steps:  # finished, checkpoint removed (results/)
                return State("done", f"step {evals[-1]}", evals[-1])
        except RunFolderError as exc:
            return State("foreign", str(exc))
        past = self._first_row_past_step_0()
        if past is not None:
            return State("foreign", f"{path} holds a log up to step {past} or more but no checkpoint.pt; "
                                    f"it can be neither resumed nor restarted without losing it: "
                                    f"choose another --out")
        return State("restartable")

    def _first_row_past_step_0(self):
        if not self.log_path.exists():
            return None
        try:
            with open(self.log_path, newline="", errors="replace") as f:
                return next((row["step"] for row in csv.DictReader(f) if row.get("step") not in ("0", None)), None)
        except csv.Error:
            return "?"

    def changes(self, cfg: Config) -> dict:
        """{field: [stored, asked]} for resuming this run as `cfg`: RunFolderError for a change
        outside RESUMABLE_FIELDS, or for fewer steps than the checkpoint has done."""
        stored = self.config()
        changed = {f.name: [getattr(stored, f.name), getattr(cfg, f.name)] for f in dataclasses.fields(Config)
                   if f.name not in NOT_COMPARED and getattr(stored, f.name) != getattr(cfg, f.name)}
        fixed = {k: v for k, v in changed.items() if k not in RESUMABLE_FIELDS}
        if fixed:
            raise RunFolderError(f"{self.path}: a resume cannot change " + ", ".join(
                f"{k} ({a!r} -> {b!r})" for k, (a, b) in fixed.items()) + f"; it may change {', '.join(RESUMABLE_FIELDS)}")
        if self.checkpoint_path.exists():
            done = self.checkpoint(mmap=True)["step"]
            if cfg.steps < done:
                raise RunFolderError(f"steps must be at least the {done} this run has done, got {cfg.steps}")
        return changed

    # --- writing (train only) ---

    @contextmanager
    def lock(self):
        """Hold an exclusive lock on the folder while a run writes it: a second writer (a
        restarted sweep beside a worker still running) is refused instead of interleaving
        rows. The kernel drops the lock when the process dies, kill -9 included."""
        try:
            self.path.mkdir(parents=True, exist_ok=True)
            fd = os.open(self.path, os.O_RDONLY)
        except OSError as exc:
            raise RunFolderError(f"cannot write the run folder {self.path}: {exc.strerror or exc}") from None
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                raise RunFolderError(f"{self.path} is being written by another process (a train or a sweep's "
                                     f"worker still running); wait for it to end or stop it") from None
            yield self
        finally:
            os.close(fd)

    def write_config(self, cfg: Config) -> None:
        write_atomic(self.config_path, json.dumps(cfg.to_dict(), indent=2).encode())

    def add_start(self, record: dict, first: bool) -> None:
        with open(self.path / "machine.jsonl", "w" if first else "a") as f:
            f.write(json.dumps(record) + "\n")

    def save_checkpoint(self, state: dict) -> None:
        write_atomic(self.checkpoint_path, lambda f: torch.save({"format": CHECKPOINT_FORMAT, **state}, f))


class MetricsLog:
    """metrics.csv, append-only; each checkpoint saves its byte length, and resume cuts it there."""

    def __init__(self, path: Path):
        self.path = path

    def start(self) -> None:
        with open(self.path, "w", newline="") as f:
            csv.writer(f).writerow(COLUMNS)

    def reopen(self, offset: int, step: int) -> None:
        """Cut the rows written after the checkpoint; a log shorter than the checkpoint
        says, or one that is not this run's, is an error (never padded)."""
        size = self.path.stat().st_size if self.path.exists() else 0
        if size < offset:
            raise RunFolderError(f"{self.path} is {size:,} bytes but the checkpoint of step {step} "
                                 f"recorded {offset:,}: the log was cut or replaced; restore it, or "
                                 f"start the run again in a new --out")
        with open(self.path, "r+b") as f:
            header = f.readline().decode("utf-8", "replace").strip()
            f.seek(offset - 1)
            ends_row = f.read(1) == b"\n"
            if header != ",".join(COLUMNS) or not ends_row:
                raise RunFolderError(f"{self.path} does not match its checkpoint (header or row end "
                                     f"at byte {offset:,}); restore it, or start again in a new --out")
            f.truncate(offset)

    def write(self, row: dict) -> None:
        with open(self.path, "a", newline="") as f:
            csv.writer(f).writerow(["" if row.get(c) is None else row.get(c) for c in COLUMNS])

    def offset(self) -> int:
        return self.path.stat().st_size


# A `pretrain` folder's encoder.pt (pretrain.py writes it): the format tag, and the fields a
# pre-trained trunk must agree on with the run that loads it.
ENCODER_FORMAT = "minivitrl-encoder-1"
ENCODER_FIELDS = ("frame_stack", "crop_size", "patch_size", "vit_dim", "vit_depth", "vit_heads", "vit_mlp_dim")


def read_encoder(folder) -> dict:
    """The contents of FOLDER/encoder.pt, checked for its format; a weights-only load."""
    path = Path(folder) / "encoder.pt"
    if not path.is_file():
        raise RunFolderError(f"no pre-trained encoder: {path} does not exist (write one with "
                             f"python -m minivitrl pretrain --out {folder})")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is the same user error
        raise RunFolderError(f"{path} is not a readable pre-trained encoder ({type(exc).__name__})") from None
    if not isinstance(data, dict) or data.get("format") != ENCODER_FORMAT:
        raise RunFolderError(f"{path} is not a minivitrl pre-trained encoder (format {ENCODER_FORMAT} expected)")
    return data


def pretrained_trunk(cfg: Config) -> dict | None:
    """The trunk `train` hands to `make_agent` for `cfg.init_encoder` (None without one); its
    ViT fields must equal the run's, or the weights would not mean what the run's layers do."""
    if not cfg.init_encoder:
        return None
    data = read_encoder(cfg.init_encoder)
    differ = [f"{k} {data['config'][k]} (run: {getattr(cfg, k)})" for k in ENCODER_FIELDS
              if data["config"].get(k) != getattr(cfg, k)]
    if differ:
        raise ConfigError(f"{cfg.init_encoder} was pre-trained with another ViT: {'; '.join(differ)}")
    return data["trunk"]
