"""`python -m minivitrl train | sweep | report | plot | bench | tasks` (see README)."""
from __future__ import annotations

import argparse
import dataclasses
import sys

from .config import BUDGETS, Config, default_budget, make_config

_TYPES = {"int": int, "float": float, "str": str}


def _train_parser(sub) -> None:
    p = sub.add_parser("train", help="train an agent; every Config field is a flag",
                       description="Train SAC from pixels. Budgets: " + ", ".join(
                           f"{k} ({', '.join(f'{n}={v}' for n, v in b.items())})" for k, b in BUDGETS.items()))
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    add_config_flags(p)


def add_config_flags(p, exclude=()) -> None:
    """Every Config field (but `exclude`) as a --flag whose default None means "not given"."""
    for f in dataclasses.fields(Config):
        if f.name in exclude:
            continue
        flag = "--" + f.name.replace("_", "-")
        p.add_argument(flag, dest=f.name, type=_TYPES[f.type], default=None,
                       help=f"default: {f.default!r}" + (f" (budget: $MINIVITRL_BUDGET or lesson)"
                                                          if f.name == "budget" else ""))


def config_overrides(args, exclude=()) -> dict:
    return {f.name: getattr(args, f.name) for f in dataclasses.fields(Config) if f.name not in exclude}


def _fail(message: str) -> int:
    print(f"minivitrl: error: {message}", file=sys.stderr)
    return 2


def _check_device(device: str) -> None:
    """A bad --device is a one-line usage error, not a traceback from inside the trainer."""
    from .utils import pick_device

    try:
        pick_device(device)
    except RuntimeError:  # torch.device() rejects the string itself
        raise ValueError(f"unknown device {device!r}; valid: auto, cpu, cuda, cuda:N") from None


def _train(args) -> int:
    from .envs import check_task
    from .methods import check_method
    from .train import TrainingDiverged, train

    overrides = config_overrides(args)
    if args.resume:
        if not args.out:
            return _fail("--resume needs --out RUN_DIR, the run to continue")
        cfg = Config(out=args.out)
    else:
        try:
            if overrides["task"] is not None:
                check_task(overrides["task"])
            if overrides["method"] is not None:
                check_method(overrides["method"])
            cfg = make_config(overrides.pop("budget") or default_budget(), **overrides)
            _check_device(cfg.device)
        except ValueError as exc:
            return _fail(str(exc))
    try:
        run_dir = train(cfg, resume=args.resume, progress=not args.no_progress)
    except (FileExistsError, FileNotFoundError, TrainingDiverged, MemoryError) as exc:
        return _fail(str(exc))
    except KeyboardInterrupt:
        print(f"\ninterrupted; continue with: python -m minivitrl train --resume --out {cfg.out}",
              file=sys.stderr)
        return 130
    print(f"run written to {run_dir}")
    return 0


def _plot(args) -> int:
    from .runs import plot_runs

    out = args.out or f"{args.runs[0].rstrip('/')}/curve.png"
    try:
        plot_runs(args.runs, out=out, x=args.x)
    except FileNotFoundError as exc:
        return _fail(str(exc))
    print(f"learning curves written to {out}")
    return 0


def _tasks(args) -> int:
    from .envs import ACTION_REPEAT, valid_tasks

    for task in valid_tasks():
        mark = f"  (paper task, action repeat {ACTION_REPEAT[task]})" if task in ACTION_REPEAT else ""
        print(task + mark)
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m minivitrl", description=(
        "minivitrl: SAC from pixels (RAD and ViT encoders, MAE/Data2Vec/contrastive "
        "auxiliary losses) on DeepMind Control."))
    sub = parser.add_subparsers(dest="command", metavar="{train,sweep,report,plot,bench,tasks}")
    _train_parser(sub)
    from .report import add_report_parser
    from .sweep import add_sweep_parser
    add_sweep_parser(sub)
    add_report_parser(sub)
    p = sub.add_parser("plot", help="learning curves of one or more run folders -> PNG")
    p.add_argument("runs", nargs="+", help="run folders")
    p.add_argument("--out", help="PNG path (default: FIRST_RUN/curve.png)")
    p.add_argument("--x", choices=["step", "frame"], default="step", help="x axis unit")
    from .bench import add_bench_parser
    add_bench_parser(sub)
    sub.add_parser("tasks", help="list the dm_control tasks make_env accepts")
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    return {"train": _train, "plot": _plot, "tasks": _tasks}.get(args.command, lambda a: a.func(a))(args)
