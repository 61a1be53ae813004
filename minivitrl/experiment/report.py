"""`python -m minivitrl report`: a sweep folder -> the paper's Table I, Fig. 4, rliable
aggregates and the paper's three claims checked against them (lesson 08).

A seed's score at a point is the first evaluation at or after it (evaluations fall on the
first episode end past each `eval_every`), the mean return of its deterministic episodes.
A run that is missing, or whose log stops short of the point, is shown as such and left
out of every mean; aggregates and claims use only the tasks where all five methods have
every seed. Scores are normalised per task: uniformly random actions (measured here) -> 0,
the paper's best method at the nearest of its two budgets -> 1.
"""
from __future__ import annotations

import csv
import math
import textwrap
from importlib import resources
from pathlib import Path

import numpy as np

from . import stats
from ..envs import ACTION_REPEAT, PAPER_TASKS, RANDOM_EPISODES, random_returns
from ..errors import ConfigError, RunFolderError
from ..methods import PAPER_METHODS
from .runfolder import RunFolder, read_json
from .runs import load_run

VIT_METHODS = PAPER_METHODS[1:]
CLAIMS = [  # the paper's three claims, each a list of "X is ahead of Y"
    ("RAD is ahead of every ViT method (in most tasks)", [("rad", m) for m in VIT_METHODS]),
    ("among ViT methods, the reconstruction-based ones (MAE, Data2Vec) are ahead of contrastive",
     [("vit-mae", "vit-contrastive"), ("vit-data2vec", "vit-contrastive")]),
    ("every auxiliary task is ahead of plain ViT", [(m, "vit") for m in VIT_METHODS[1:]]),
]


def paper_table() -> dict:
    """The paper's Table I: {(budget '100k'|'500k', task, method): (mean, std)}, 5 seeds."""
    text = resources.files("minivitrl").joinpath("data/table1.csv").read_text()
    return {(r["budget"], r["task"], r["method"]): (float(r["mean"]), float(r["std"]))
            for r in csv.DictReader(text.splitlines())}


def paper_column(step: float) -> str:
    """The paper budget nearest to an agent step: '100k' up to 300k steps, else '500k'."""
    return "100k" if step <= 300_000 else "500k"


def find_runs(root) -> dict:
    """{(task, method, seed): run folder or None}: the sweep's grid plus every run folder of
    ours (a reference run, made by other code at our settings, is not our method's)."""
    root = Path(root)
    if not root.is_dir():
        raise RunFolderError(f"{root} is a file, not a sweep's folder" if root.exists() else
                             f"{root} does not exist: it holds no run folders (TASK-METHOD-sSEED/metrics.csv)")
    runs = {}
    if (root / "sweep.json").exists():
        grid = read_json(root / "sweep.json", "a JSON object of a sweep's runs")
        entries = grid.get("runs") if isinstance(grid, dict) else None
        if not isinstance(entries, dict) or not all(isinstance(r, dict) and {"task", "method", "seed"} <= set(r)
                                                    for r in entries.values()):
            raise RunFolderError(f"{root / 'sweep.json'} is not a sweep's sweep.json (runs with task, method, "
                                 f"seed); move it away to report the run folders alone")
        for name, r in entries.items():
            runs[(r["task"], r["method"], r["seed"])] = root / name if (root / name / "metrics.csv").exists() else None
    for cfg_path in sorted(root.glob("*/config.json")):
        folder = RunFolder(cfg_path.parent)
        if folder.log_path.exists() and folder.reference() is None:
            c = folder.config_dict()
            runs[(c["task"], c["method"], c["seed"])] = cfg_path.parent
    if not runs:
        raise RunFolderError(f"{root} holds no run folders (TASK-METHOD-sSEED/metrics.csv) and no sweep.json")
    return runs


def score_at(run, at: int | None, unit: str) -> tuple[float | None, int | None, str]:
    """(score or None, the point asked, note) of a loaded run (None: missing).
    at=None: the end of the run's budget."""
    if run is None:
        return None, at, "missing"
    repeat = run.config["action_repeat"] or ACTION_REPEAT.get(run.config["task"], 2)
    target = at if at is not None else run.config["steps"] * (repeat if unit == "frame" else 1)
    row = next((r for r in run.eval if r[unit] >= target), None)
    if row is None:
        return None, target, f"short: {unit} {run.eval[-1][unit] if run.eval else 0}"
    return float(row["eval_mean"]), target, ""


def collect(root, ats, unit: str = "step") -> dict:
    """{'seeds', 'tasks', 'budgets', 'configs', 'tables': {at: {task: {method: cell}}}};
    a cell is {'scores': {seed: score}, 'absent': {seed: note}, 'at': point}; 'runs': {(task,
    method, seed): Run or None}."""
    runs = {k: d and load_run(d) for k, d in find_runs(root).items()}
    seeds = sorted({s for _, _, s in runs})
    order = list(dict.fromkeys(t for _, t, _ in paper_table()))  # Table I's row order
    tasks = sorted({t for t, _, _ in runs}, key=lambda t: (order.index(t) if t in order else len(order), t))
    configs = {k: r.config for k, r in runs.items() if r is not None}
    tables = {}
    for at in ats:
        tables[at] = {t: {m: {"scores": {}, "absent": {}, "at": at} for m in PAPER_METHODS} for t in tasks}
        for t in tasks:
            for m in PAPER_METHODS:
                cell = tables[at][t][m]
                for s in seeds:
                    value, target, note = score_at(runs.get((t, m, s)), at, unit)
                    cell["at"] = target if target is not None else cell["at"]
                    if value is None:
                        cell["absent"][s] = note
                    else:
                        cell["scores"][s] = value
    methods = [m for m in PAPER_METHODS if any(k[1] == m for k in runs)]
    return {"seeds": seeds, "tasks": tasks, "methods": methods, "runs": runs, "configs": configs,
            "tables": tables, "unit": unit,
            "budgets": sorted({f"{c['budget']} ({c['steps']:,} agent steps, batch {c['batch_size']})"
                               for c in configs.values()})}


def mean_std(cell) -> tuple[float | None, float | None]:
    """Mean and sample std (ddof 1) over the seeds present; std None below 2 seeds."""
    x = np.array(list(cell["scores"].values()))
    return (float(x.mean()) if len(x) else None), (float(x.std(ddof=1)) if len(x) > 1 else None)


def best(row: dict, n_seeds: int) -> tuple[str | None, str | None]:
    """(best method, best ViT variant) by mean, among cells that have every seed."""
    full = {m: mean_std(c)[0] for m, c in row.items() if len(c["scores"]) == n_seeds}
    top = lambda ms: max((m for m in ms if m in full), key=full.get, default=None)  # noqa: E731
    return top(PAPER_METHODS), top(VIT_METHODS)


def row_at(row: dict):
    """The point a table row is at (with at=None, the end of its runs' budget)."""
    return next((c["at"] for c in row.values() if c["at"] is not None), None)


def _step_of(data, task: str, at: int) -> float:
    """A point in agent steps (the paper's unit), whatever unit the report uses."""
    if data["unit"] == "step":
        return at
    repeat = next((c["action_repeat"] for (t, _, _), c in data["configs"].items() if t == task), 0)
    return at / (repeat or ACTION_REPEAT.get(task, 2))


def aggregates(data, at, random: dict, reps: int = 50_000, seed: int = 0) -> dict:
    """IQM and P(X > Y) with 95 % stratified-bootstrap intervals, and each claim's verdict,
    over the tasks where every method of the sweep has every seed (a method the sweep never
    ran is left out, and a claim about it cannot be decided). `random`: {task: returns}."""
    table, n, methods = data["tables"][at], len(data["seeds"]), data["methods"]
    tasks = [t for t in data["tasks"] if t in PAPER_TASKS and
             all(len(table[t][m]["scores"]) == n for m in methods)]
    result = {"tasks": tasks, "left_out": [t for t in data["tasks"] if t not in tasks], "reps": reps,
              "seed": seed, "methods": methods, "iqm": {}, "poi": {}, "claims": [], "norm": {}}
    if not tasks:
        return result
    paper = paper_table()
    for t in tasks:
        col = paper_column(_step_of(data, t, row_at(table[t])))
        result["norm"][t] = (float(np.mean(random[t])), max(paper[(col, t, m)][0] for m in PAPER_METHODS), col)
    low, high = (np.array([result["norm"][t][i] for t in tasks]) for i in (0, 1))
    scores = {m: stats.normalize([[table[t][m]["scores"][s] for t in tasks] for s in data["seeds"]], low, high)
              for m in methods}
    for m in methods:
        result["iqm"][m] = stats.stratified_bootstrap(scores[m], reps=reps, seed=seed)
        for y in methods:
            if y != m:
                result["poi"][(m, y)] = stats.probability_of_improvement(scores[m], scores[y], reps=reps, seed=seed)
    result["too_few"] = stats.separable_by_chance(n, len(tasks))
    for text, pairs in CLAIMS:
        evidence = [(x, y, result["poi"].get((x, y))) for x, y in pairs]
        result["claims"].append({"claim": text, "evidence": evidence,
                                 "verdict": verdict([e[2] for e in evidence], result["too_few"])})
    return result


def ahead(interval) -> str:
    """'ahead' if the whole interval of P(X > Y) is above 1/2, 'behind' if below, else
    'undecided' ('no runs' where a method was not run)."""
    if interval is None:
        return "no runs"
    _, lo, hi = interval
    return "ahead" if lo > 0.5 else "behind" if hi < 0.5 else "undecided"


def verdict(intervals, too_few: bool = False) -> str:
    """A claim "X ahead of Y" for every pair: supported if every interval says ahead,
    contradicted if any says behind, otherwise (or with too few runs) cannot decide."""
    said = [ahead(i) for i in intervals]
    if too_few:
        return "cannot decide"
    return "contradicted" if "behind" in said else "supported" if all(s == "ahead" for s in said) else "cannot decide"


# --- writing the files ---

def _label(data, at) -> str:
    return f"{data['unit']} {at}" if at is not None else f"the end of the budget ({data['unit']}s)"


def _cell_text(cell, n, paper, bold, italic, tex=False) -> str:
    mean, std = mean_std(cell)
    p = f"[{paper[0]:.0f} / {paper[1]:.0f}]"
    if mean is None:
        text = "missing" if all(v == "missing" for v in cell["absent"].values()) else \
            "; ".join(f"s{s} {v}" for s, v in cell["absent"].items())
        return f"{text} {p}" if not tex else f"{text} {{\\scriptsize {p}}}"
    pm = "$\\pm$" if tex else "±"
    value = f"{mean:.0f} {pm} {std:.0f}" if std is not None else f"{mean:.0f}"
    if bold:
        value = f"\\textbf{{{value}}}" if tex else f"**{value}**"
    if italic:
        value = f"\\textit{{{value}}}" if tex else f"*{value}*"
    if len(cell["scores"]) < n:
        value += f" ({len(cell['scores'])} of {n} seeds: " + "; ".join(f"s{s} {v}" for s, v in cell["absent"].items()) + ")"
    return f"{value} {{\\scriptsize {p}}}" if tex else f"{value} {p}"


def _caption(data) -> str:
    n = len(data["seeds"])
    return (f"Evaluation return, mean ± std (ddof 1) over {n} seed{'s' * (n > 1)} "
            f"({', '.join(map(str, data['seeds']))}); budget {', '.join(data['budgets'])}; unit: "
            f"{'agent steps' if data['unit'] == 'step' else 'env frames (agent steps x action repeat)'}. "
            f"Bold: best method; italic: best ViT variant (among cells with every seed). In brackets: "
            f"the paper's Table I at 100k / 500k agent steps (5 seeds; docs/paper-notes.md, decision 5).")


def write_tables(data, out: Path) -> None:
    paper, n = paper_table(), len(data["seeds"])
    md, tex = ["# Table I, reproduced at a reduced budget", "", _caption(data), ""], []
    rows = []
    for at, table in data["tables"].items():
        md += [f"## at {_label(data, at)}", "", "| task | at | " + " | ".join(PAPER_METHODS) + " |",
               "|---" * (len(PAPER_METHODS) + 2) + "|"]
        caption = _caption(data).replace("±", "$\\pm$")
        tex += ["\\begin{table}[t]\\centering\\small", f"\\caption{{{caption} At {_label(data, at)}.}}", "\\begin{tabular}{l" + "c" * len(PAPER_METHODS) + "}", "\\toprule",
                "task & " + " & ".join(PAPER_METHODS) + " \\\\", "\\midrule"]
        for task, row in table.items():
            b, i = best(row, n)
            pp = {m: (paper[("100k", task, m)][0], paper[("500k", task, m)][0]) if ("100k", task, m) in paper
                  else (float("nan"), float("nan")) for m in PAPER_METHODS}
            md.append(f"| {task} | {row_at(row)} | " + " | ".join(
                _cell_text(row[m], n, pp[m], m == b, m == i) for m in PAPER_METHODS) + " |")
            tex.append(f"{task} & " + " & ".join(_cell_text(row[m], n, pp[m], m == b, m == i, tex=True)
                                                 for m in PAPER_METHODS) + " \\\\")
            line = {"at": row_at(row), "unit": data["unit"], "task": task, "seeds": n,
                    "budget": "; ".join(data["budgets"])}
            for m in PAPER_METHODS:
                mean, std = mean_std(row[m])
                line.update({f"{m}_mean": mean, f"{m}_std": std, f"{m}_n": len(row[m]["scores"]),
                             f"{m}_paper_100k": pp[m][0], f"{m}_paper_500k": pp[m][1]})
            rows.append(line)
        md.append("")
        tex += ["\\bottomrule", "\\end{tabular}", "\\end{table}", ""]
    (out / "table.md").write_text("\n".join(md))
    (out / "table.tex").write_text("\n".join(tex))
    with open(out / "table.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows({k: ("" if v is None else round(v, 2) if isinstance(v, float) else v) for k, v in r.items()}
                    for r in rows)


def _iv(x) -> str:
    return f"{x[0]:.2f} [{x[1]:.2f}, {x[2]:.2f}]"


def write_aggregates(data, aggs: dict, out: Path) -> None:
    n = len(data["seeds"])
    md = ["# Aggregates across tasks (rliable's definitions)", "",
          "Each seed's score is min-max normalised per task: **uniformly random actions -> 0, the "
          "paper's best method at the nearest of its budgets (Table I) -> 1**. IQM: mean of the middle "
          "50 % of all runs x tasks. P(X > Y): probability that a run of X beats a run of Y on the same "
          "task (ties count half), averaged over tasks. Brackets: 95 % percentile intervals of a "
          "stratified bootstrap (seeds resampled within each task).", ""]
    cl = ["# The paper's three claims, checked against these runs", "",
          "Each claim is a set of \"X is ahead of Y\"; one holds when the whole 95 % interval of "
          "P(X > Y) is above 0.5 and fails when it is below. **supported**: every comparison holds; "
          "**contradicted**: one fails; **cannot decide**: otherwise. Computed by `minivitrl report`.", ""]
    for at, a in aggs.items():
        head = f"## at {_label(data, at)}"
        md += [head, ""]
        cl += [head, ""]
        if not a["tasks"]:
            msg = (f"No task has every method of the sweep ({', '.join(a['methods'])}) with all {n} seeds "
                   f"here; nothing to aggregate "
                   f"(left out: {', '.join(a['left_out'])}).")
            md += [msg, ""]
            cl += [msg, ""]
            continue
        absent = [m for m in PAPER_METHODS if m not in a["methods"]]
        used = (f"Tasks: {', '.join(a['tasks'])} ({n} seed{'s' * (n > 1)} each)" +
                (f"; left out (a method lacks a seed): {', '.join(a['left_out'])}" if a["left_out"] else "") +
                (f"; methods never run: {', '.join(absent)}" if absent else "") +
                f". Bootstrap: {a['reps']} resamples, seed {a['seed']}.")
        md += [used, "", "| task | random (0) | paper best (1) |", "|---|---|---|"]
        md += [f"| {t} | {lo:.1f} | {hi:.1f} ({col}) |" for t, (lo, hi, col) in a["norm"].items()]
        ms = a["methods"]
        md += ["", "| method | IQM of normalised score |", "|---|---|"]
        md += [f"| {m} | {_iv(a['iqm'][m])} |" for m in ms]
        md += ["", "P(row > column):", "", "| | " + " | ".join(ms) + " |", "|---" * (len(ms) + 1) + "|"]
        md += [f"| {x} | " + " | ".join("" if x == y else _iv(a["poi"][(x, y)]) for y in ms) + " |" for x in ms]
        md.append("")
        cl += [used, ""]
        if a["too_few"]:
            cl += [f"**Too few runs to decide anything:** with {n} seed(s) on {len(a['tasks'])} task(s), runs of "
                   f"two equally good methods separate completely by chance alone with probability "
                   f"{math.comb(2 * n, n) ** -len(a['tasks']):.3f} (above 0.025), and a bootstrap of "
                   f"separated runs gives the interval [1, 1]. More seeds or tasks are needed.", ""]
        for c in a["claims"]:
            cl += [f"- **{c['verdict']}**: {c['claim']}."]
            cl += [f"  - P({x} > {y}) = {_iv(iv)}: {ahead(iv)}" if iv else f"  - {x} vs {y}: {x if x not in a['methods'] else y} "
                   f"was not run" for x, y, iv in c["evidence"]]
        cl.append("")
    (out / "aggregates.md").write_text("\n".join(md))
    (out / "claims.md").write_text("\n".join(cl))


def plot_curves(data, random: dict, out=None):
    """The paper's Fig. 4 layout: a panel per task, a line per method (mean over seeds, band
    +-1 std), uniformly random actions as a grey line and band."""
    import matplotlib
    if out is not None:
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    unit, n = data["unit"], len(data["seeds"])
    cols = min(3, len(data["tasks"]))
    rows = -(-len(data["tasks"]) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.2 * rows), squeeze=False)
    for ax, task in zip(axes.flat, data["tasks"]):
        r = np.asarray(random[task])
        ax.axhline(r.mean(), color="grey", ls="--", lw=1, label="random actions")
        ax.axhspan(r.mean() - r.std(), r.mean() + r.std(), color="grey", alpha=0.15)
        for m in PAPER_METHODS:
            evals = [r.eval for (t, mm, _), r in data["runs"].items() if t == task and mm == m and r]
            if not evals:
                continue
            common = sorted(set.intersection(*({e[unit] for e in ev} for ev in evals)))
            y = np.array([[next(e["eval_mean"] for e in ev if e[unit] == x) for x in common] for ev in evals])
            line, = ax.plot(common, y.mean(0), label=f"{m} ({len(evals)} of {n} seeds)")
            ax.fill_between(common, y.mean(0) - y.std(0), y.mean(0) + y.std(0), color=line.get_color(), alpha=0.2)
        ax.set_title(task)
        ax.set_xlabel("agent steps" if unit == "step" else "env frames")
        ax.set_ylabel("evaluation return")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    for ax in axes.flat[len(data["tasks"]):]:
        ax.axis("off")
    # wrapped to the figure's width: one task's panel is narrower than the budget's name
    fig.suptitle(textwrap.fill(f"budget {', '.join(data['budgets'])}: mean ± std over seeds", 50 * cols),
                 fontsize=10)
    fig.tight_layout()
    if out is not None:
        fig.savefig(out, dpi=120)
        plt.close(fig)
    return fig


def random_levels(data, episodes: int = RANDOM_EPISODES, seed: int = 0) -> dict:
    """{task: returns of uniformly random actions}, with the runs' action repeat (states only)."""
    repeat = {t: c["action_repeat"] or None for (t, _, _), c in data["configs"].items()}
    return {t: random_returns(t, episodes, seed, action_repeat=repeat.get(t)) for t in data["tasks"]}


def make_report(root, ats=(None,), unit: str = "step", out=None, reps: int = 50_000, seed: int = 0,
                random: dict | None = None) -> dict:
    """Write table.md/.tex/.csv, curves.png, aggregates.md and claims.md into `out` (default:
    root); returns the collected data with its 'aggregates'."""
    out = Path(out or root)
    if any(at is not None and at < 0 for at in ats):
        raise ConfigError(f"--at must be points >= 0 (in {unit}s), got {', '.join(str(a) for a in ats)}")
    data = collect(root, list(ats), unit)  # everything is read before anything is written
    if out.exists() and not out.is_dir():
        raise RunFolderError(f"{out} is a file; the report's --out is a folder")
    out.mkdir(parents=True, exist_ok=True)
    random = random or random_levels(data)
    data["random"] = random
    data["aggregates"] = {at: aggregates(data, at, random, reps, seed) for at in data["tables"]}
    write_tables(data, out)
    write_aggregates(data, data["aggregates"], out)
    plot_curves(data, random, out / "curves.png")
    return data


def add_report_parser(sub) -> None:
    p = sub.add_parser("report", help="Table I, curves, IQM / P(X>Y) and the paper's claims for a sweep folder")
    p.add_argument("root", help="the sweep's folder (runs/NAME)")
    p.add_argument("--at", nargs="+", type=int, help="points to tabulate (default: the end of the budget)")
    p.add_argument("--unit", choices=["step", "frame"], default="step", help="unit of --at and of the curves")
    p.add_argument("--out", help="folder for the files (default: ROOT)")
    p.add_argument("--reps", type=int, default=50_000, help="bootstrap resamples")
    p.add_argument("--seed", type=int, default=0, help="bootstrap seed (same seed, same intervals)")
    p.set_defaults(func=report_command)


def report_command(args) -> int:
    if args.reps < 100:
        raise ConfigError(f"--reps must be at least 100, got {args.reps}")
    data = make_report(args.root, args.at or [None], args.unit, args.out, args.reps, args.seed)
    out = Path(args.out or args.root)
    print((out / "table.md").read_text())
    for at, a in data["aggregates"].items():
        for c in a["claims"]:
            print(f"{_label(data, at)}: {c['verdict']}: {c['claim']}")
    print(f"written to {out}: table.md table.tex table.csv curves.png aggregates.md claims.md")
    return 0
