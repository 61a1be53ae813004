"""Reading run folders back and drawing learning curves (lesson 05)."""
from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path


@dataclass
class Run:
    path: Path
    config: dict
    train: list[dict]   # one row per training episode
    eval: list[dict]    # one row per evaluation: step, frame, eval_mean, eval_std, ...

    @property
    def label(self) -> str:
        c = self.config
        return f"{c['method']} {c['task']} s{c['seed']}"


def _number(value: str):
    if value == "":
        return None
    try:
        return int(value)
    except ValueError:
        try:
            return float(value)
        except ValueError:
            return value


def load_run(run_dir) -> Run:
    """A run folder written by `train` -> its config and its metrics as lists of dicts."""
    path = Path(run_dir)
    if not (path / "metrics.csv").exists():
        raise FileNotFoundError(f"{path} is not a run folder (no metrics.csv)")
    config = json.loads((path / "config.json").read_text())
    with open(path / "metrics.csv", newline="") as f:
        rows = [{k: _number(v) for k, v in row.items()} for row in csv.DictReader(f)]
    return Run(path, config, [r for r in rows if r["kind"] == "train"],
               [r for r in rows if r["kind"] == "eval"])


def plot_runs(run_dirs, out=None, x: str = "step"):
    """Evaluation return (mean +- std over episodes) against agent steps or env frames."""
    import matplotlib
    if out is not None:
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for run_dir in run_dirs:
        run = load_run(run_dir)
        xs = [r[x] for r in run.eval]
        mean = [r["eval_mean"] for r in run.eval]
        std = [r["eval_std"] for r in run.eval]
        ax.plot(xs, mean, marker="o", label=run.label)
        ax.fill_between(xs, [m - s for m, s in zip(mean, std)], [m + s for m, s in zip(mean, std)], alpha=0.2)
    ax.set_xlabel("agent steps" if x == "step" else "env frames (agent steps x action repeat)")
    ax.set_ylabel("evaluation return")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    if out is not None:
        fig.savefig(out, dpi=120)
        plt.close(fig)
    return fig
