"""Reading run folders back and drawing learning curves (lesson 05)."""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..envs import RANDOM_EPISODES, random_returns
from ..errors import RunFolderError
from .runfolder import COLUMNS, RunFolder, write_atomic  # noqa: F401  (COLUMNS: metrics.csv's columns, in order)


@dataclass
class Run:
    path: Path
    config: dict
    train: list[dict]   # one row per training episode
    eval: list[dict]    # one row per evaluation: step, frame, eval_mean, eval_std, ...
    reference: dict | None = None  # reference.json: the run was made by other code (its label)

    @property
    def label(self) -> str:
        c = self.config
        if self.reference:
            return f"{self.reference['label']} {c['task']} s{c['seed']}"
        init = f" from {Path(c['init_encoder']).name}" if c.get("init_encoder") else ""  # lesson 10
        frozen = " (frozen)" if c.get("encoder_mode") == "frozen" else ""
        return f"{c['method']}{init}{frozen} {c['task']} s{c['seed']}"


def load_run(run_dir) -> Run:
    """A run folder written by `train` -> its config and its metrics as lists of dicts.
    Raises RunFolderError for a folder that is not a run or a log that is not whole."""
    folder = RunFolder(run_dir)
    if not folder.log_path.is_file():
        raise RunFolderError(f"{folder.path} is not a run folder (no metrics.csv)")
    rows = folder.rows()
    return Run(folder.path, folder.config().to_dict(), [r for r in rows if r["kind"] == "train"],
               [r for r in rows if r["kind"] == "eval"], folder.reference())


def random_level(task: str, action_repeat: int = 0, episodes: int = RANDOM_EPISODES) -> tuple[float, float]:
    """(mean, std) return of uniformly random actions on `task` (envs.random_returns, seed 0):
    the band a learning curve must clear to show learning (lessons 05, 08)."""
    returns = random_returns(task, episodes, seed=0, action_repeat=action_repeat or None)
    return float(np.mean(returns)), float(np.std(returns))


def plot_runs(run_dirs, out=None, x: str = "step", random_band: bool = True, reference=()):
    """Evaluation return (mean +- std over episodes) against agent steps or env frames,
    with the random-action level of each task as a grey band (mean +- std, 20 episodes).
    `reference` runs (e.g. the shipped results/ runs) are drawn as thin dashed lines under
    the others, so a short run shows where it sits on a longer curve (`make demo`).
    With `out`, the PNG is written whole or not at all (temp file + rename)."""
    if x not in ("step", "frame"):
        raise RunFolderError(f"unknown x axis {x!r}; valid: step, frame")
    refs = [load_run(d) for d in reference]
    runs = [load_run(d) for d in run_dirs]  # every run is read before anything is drawn
    if out is not None:
        out = Path(out)
        folder = out.absolute().parent
        if out.is_dir() or not folder.is_dir() or not os.access(folder, os.W_OK | os.X_OK):
            raise RunFolderError(f"cannot write the plot to {out}: "
                                 f"{'it is a folder' if out.is_dir() else f'{folder} is not a writable folder'}")
    import matplotlib
    if out is not None:
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for run in refs:
        budget = run.config.get("budget") or f"{run.config.get('steps')} steps"
        ax.plot([r[x] for r in run.eval], [r["eval_mean"] for r in run.eval], ls="--", lw=1,
                alpha=0.7, label=f"shipped: {run.label} ({budget})")
    for run in runs:
        xs = [r[x] for r in run.eval]
        mean = [r["eval_mean"] for r in run.eval]
        std = [r["eval_std"] for r in run.eval]
        line, = ax.plot(xs, mean, marker="o", label=run.label)
        ax.fill_between(xs, [m - s for m, s in zip(mean, std)], [m + s for m, s in zip(mean, std)],
                        alpha=0.2, color=line.get_color())
    tasks = {(r.config["task"], r.config.get("action_repeat", 0)) for r in runs + refs} if random_band else ()
    for task, repeat in sorted(tasks):
        mean, std = random_level(task, repeat)
        ax.axhspan(mean - std, mean + std, color="grey", alpha=0.15, lw=0)
        ax.axhline(mean, color="grey", ls="--", lw=1, label=f"random actions, {task} ({mean:.0f} ± {std:.0f})")
    ax.set_xlabel("agent steps" if x == "step" else "env frames (agent steps x action repeat)")
    ax.set_ylabel("evaluation return")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    if out is not None:
        kind, kinds = out.suffix.lstrip(".").lower() or "png", fig.canvas.get_supported_filetypes()
        try:
            if kind not in kinds:
                raise RunFolderError(f"cannot write the plot to {out}: unknown image type {kind!r}; "
                                     f"valid: {', '.join(sorted(kinds))}")
            write_atomic(out, lambda f: fig.savefig(f, dpi=120, format=kind))
        except OSError as exc:
            out.with_name(out.name + ".tmp").unlink(missing_ok=True)
            raise RunFolderError(f"cannot write the plot to {out}: {exc.strerror or exc}") from None
        finally:
            plt.close(fig)
    return fig
