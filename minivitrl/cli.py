"""`python -m minivitrl train | watch | sweep | report | plot | bench | pretrain | tasks` (see README).

Every expected failure is one line on stderr and exit status 2: argparse's usage errors,
and any MinivitrlError (bad input, a bad or foreign run folder, a corrupt checkpoint, an
unknown MUJOCO_GL), caught once in `main`. Anything else is a bug and keeps its traceback.
"""
from __future__ import annotations

import argparse
import sys

from .config import BUDGETS, RESUMABLE_FIELDS, add_config_flags, config_overrides, make_config
from .envs import ACTION_REPEAT, valid_tasks
from .errors import ConfigError, MinivitrlError
from .experiment.pretrain import add_pretrain_parser
from .experiment.report import add_report_parser
from .experiment.runfolder import RunFolder
from .experiment.runs import plot_runs
from .experiment.sweep import add_sweep_parser
from .experiment.train import train
from .experiment.video import watch
from .learner.bench import add_bench_parser


class _Parser(argparse.ArgumentParser):
    """argparse with a usage error as one line instead of the whole usage text first."""

    def error(self, message: str):
        self.exit(2, f"minivitrl: error: {message} (see {self.prog} --help)\n")


def _train_parser(sub) -> None:
    p = sub.add_parser("train", help="train an agent; every Config field is a flag",
                       description="Train SAC from pixels. Budgets: " + ", ".join(
                           f"{k} ({', '.join(f'{n}={v}' for n, v in b.items())})" for k, b in BUDGETS.items()))
    p.add_argument("--resume", action="store_true",
                   help="continue the run in --out from its checkpoint; it may change " +
                        ", ".join("--" + f.replace("_", "-") for f in RESUMABLE_FIELDS))
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    add_config_flags(p)


def _train(args) -> int:
    given = config_overrides(args, given_only=True)
    if args.resume:
        if not args.out:
            raise ConfigError("--resume needs --out RUN_DIR, the run to continue")
        if "budget" in given:
            raise ConfigError("--resume keeps the run's own budget; change its length with --steps")
        folder = RunFolder(args.out)
        if not folder.config_path.is_file():
            raise ConfigError(f"nothing to resume: {folder.config_path} does not exist")
        cfg = folder.config().replace(**given)
    else:
        cfg = make_config(given.pop("budget", None), **given)
    try:
        run_dir = train(cfg, resume=args.resume, progress=not args.no_progress)
    except KeyboardInterrupt:
        print(f"\ninterrupted; continue with: python -m minivitrl train --resume --out {cfg.out}",
              file=sys.stderr)
        return 130
    print(f"run written to {run_dir}")
    return 0


def _plot(args) -> int:
    out = args.out or f"{args.runs[0].rstrip('/')}/curve.png"
    plot_runs(args.runs, out=out, x=args.x, reference=args.reference)
    print(f"learning curves written to {out}")
    return 0


def _watch(args) -> int:
    out, returns, step = watch(args.run, args.episodes, args.out)
    for i, ret in enumerate(returns, 1):
        print(f"episode {i}: return {ret:.1f}")
    print(f"{len(returns)} episode(s) of the policy at agent step {step:,} written to {out} "
          f"({out.stat().st_size / 1000:.0f} kB)")
    return 0


def _tasks(args) -> int:
    for task in valid_tasks():
        mark = f"  (paper task, action repeat {ACTION_REPEAT[task]})" if task in ACTION_REPEAT else ""
        print(task + mark)
    return 0


def main(argv=None) -> int:
    parser = _Parser(prog="python -m minivitrl", description=(
        "minivitrl: SAC from pixels (RAD and ViT encoders, MAE/Data2Vec/contrastive "
        "auxiliary losses) on DeepMind Control."))
    sub = parser.add_subparsers(dest="command", metavar="{train,watch,sweep,report,plot,bench,pretrain,tasks}")
    _train_parser(sub)
    p = sub.add_parser("watch", help="play a run's latest policy (its checkpoint) into an animated GIF")
    p.add_argument("run", metavar="RUN_DIR", help="a run folder written by train")
    p.add_argument("--episodes", type=int, default=1, help="deterministic episodes to play (default: 1)")
    p.add_argument("--out", help="GIF path (default: RUN_DIR/watch.gif)")
    add_sweep_parser(sub)
    add_report_parser(sub)
    p = sub.add_parser("plot", help="learning curves of one or more run folders -> PNG")
    p.add_argument("runs", nargs="+", help="run folders")
    p.add_argument("--out", help="PNG path (default: FIRST_RUN/curve.png)")
    p.add_argument("--x", choices=["step", "frame"], default="step", help="x axis unit")
    p.add_argument("--reference", nargs="*", default=[], metavar="RUN",
                   help="run folders drawn as thin dashed lines underneath (e.g. results/cpu-10k/*-rad-s*)")
    add_bench_parser(sub)
    add_pretrain_parser(sub)
    sub.add_parser("tasks", help="list the dm_control tasks make_env accepts")
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    try:
        return {"train": _train, "watch": _watch, "plot": _plot, "tasks": _tasks}.get(args.command, lambda a: a.func(a))(args)
    except MinivitrlError as exc:
        print(f"minivitrl: error: {exc}", file=sys.stderr)
        return 2
