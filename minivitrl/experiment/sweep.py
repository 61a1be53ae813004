"""`python -m minivitrl sweep`: a grid of (method, task, seed) runs (lesson 08).

Each run is `<out>/<task>-<method>-s<seed>/`, exactly the folder `train --out` writes, so
`train --resume --out` continues any of them and runs started by hand in that layout are
picked up. What to do with a run is `RunFolder.state(cfg)`, the rules `train --resume` follows:
  done         a checkpoint at the sweep's `steps` or later         -> skipped
  resumable    a checkpoint before it                               -> train(resume=True)
  new, restartable  nothing yet, or nothing past the step-0 evaluation -> train from step 0
  foreign      not a run folder, another tool's files, a damaged file, a run with settings a
               resume may not change, a log without a checkpoint    -> left alone (nothing
               in it is written or deleted), reported as failed
A run that raises writes `<run>/error.txt` and is marked failed in `<out>/sweep.json`; the
others go on, and the next sweep retries it. Workers are spawned processes (EGL and fork do not
mix: docs/pitfalls.md) that die with the sweep, or Ray tasks, each with its share of the torch
threads.
"""
from __future__ import annotations

import ctypes
import json
import math
import multiprocessing as mp
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import traceback
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from ..config import Config, add_config_flags, config_overrides, make_config
from ..envs import PAPER_TASKS, check_task, make_env
from ..errors import ConfigError, RunFolderError
from ..methods import PAPER_METHODS, check_method, uses_pixels
from ..replay import ReplayBuffer
from ..sac import make_agent
from .runfolder import RunFolder, read_json, write_atomic
from .train import listen_for_checkpoint_requests, train

RAY_CONNECT_TIMEOUT_S = 10  # a --address nothing answers at fails after this, not after Ray's minutes of retries
RESULT_FILES = ("config.json", "metrics.csv", "machine.jsonl", "error.txt")


def make_grid(methods, tasks, seeds, budget: str, out: str, **overrides) -> list[Config]:
    """One Config per run, seed-major: a grid stopped half-way holds whole comparisons."""
    methods = list(PAPER_METHODS) if list(methods) == ["all"] else list(dict.fromkeys(methods))
    tasks = list(PAPER_TASKS) if list(tasks) == ["all"] else list(dict.fromkeys(tasks))
    seeds = list(dict.fromkeys(seeds))  # `--seeds 1 1` is one run, not the same run twice
    for m in methods:
        check_method(m)
    for t in tasks:
        check_task(t)
    return [make_config(budget, task=t, method=m, seed=s, **overrides,
                        out=os.path.join(out, f"{t}-{m}-s{s}"))
            for s in seeds for t in tasks for m in methods]


def _die_with_parent() -> None:
    """Linux: ask the kernel to kill this worker when the sweep process dies (kill -9
    included), so no orphan goes on writing the run folder beside a restarted sweep (were
    one left, the folder's lock refuses the second writer)."""
    if sys.platform.startswith("linux"):
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # 1 = PR_SET_PDEATHSIG
    parent = mp.parent_process()
    if parent is not None and os.getppid() != parent.pid:  # it died before the prctl
        os._exit(1)


def run_one(cfg_dict: dict, threads: int, log: str | None = None) -> dict:
    """Train or resume one run in this process; returns {'error', 'files'}. Never raises.
    A foreign folder is left exactly as it is: this function writes nothing into it."""
    cfg = Config(**cfg_dict)
    run_dir = Path(cfg.out)
    state, detail = RunFolder(cfg.out).state(cfg)[:2]
    if state == "foreign":
        return {"error": f"left alone: {detail}", "files": {}}
    if log:  # a spawned worker: its output goes to the run's sweep.log, not the sweep's bar
        listen_for_checkpoint_requests()  # before the slow start, not only once train runs
        _die_with_parent()
        Path(log).parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_APPEND)
        os.dup2(fd, 1)
        os.dup2(fd, 2)
    torch.set_num_threads(threads)
    (run_dir / "error.txt").unlink(missing_ok=True)
    error = None
    try:
        if state != "done":
            train(cfg, resume=state == "resumable", progress=False)
    except Exception as exc:  # recorded, so the other runs go on
        error = f"{type(exc).__name__}: {exc}"
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "error.txt").write_text(traceback.format_exc())
    return {"error": error, "files": {n: (run_dir / n).read_text() for n in RESULT_FILES
                                      if (run_dir / n).exists()}}


def _local_result(cfg: Config, exitcode: int) -> str | None:
    """The error of a finished local worker (None: done), from its exit code and files."""
    error = Path(cfg.out) / "error.txt"
    if error.exists():
        return error.read_text().strip().splitlines()[-1]
    if exitcode != 0:
        return f"worker exited with code {exitcode} (see {Path(cfg.out) / 'sweep.log'})"
    return None if RunFolder(cfg.out).state(cfg).name == "done" else "worker ended before the last evaluation"


class _Tracker:
    """sweep.json, one printed line per state change, and the overall bar in agent steps
    (tqdm's ETA: the steps left over the steps per second measured so far)."""

    def __init__(self, out: Path, cfgs: list[Config], seen: dict, progress: bool):
        self.path, self.cfgs, self.seen = out / "sweep.json", {c.run_name: c for c in cfgs}, seen
        self.started: dict[str, float] = {}
        old = read_json(self.path, "a JSON object of a sweep's runs") if self.path.exists() else {"runs": {}}
        old = old.get("runs") if isinstance(old, dict) else None
        if not isinstance(old, dict) or not all(isinstance(r, dict) for r in old.values()):
            raise RunFolderError(f"{self.path} is not a sweep's sweep.json (no \"runs\" object); "
                                 f"move it away to start the record again")
        self.runs = {**old, **{n: {**old.get(n, {}), "method": c.method, "task": c.task, "seed": c.seed,
                                   "state": "left"} for n, c in self.cfgs.items()}}  # keeps "seconds"
        self.bar = tqdm(total=sum(c.steps for c in cfgs), initial=sum(seen.values()), unit="step",
                        disable=not progress, desc="sweep", dynamic_ncols=True)

    def set(self, name: str, state: str, note: str = "") -> None:
        entry = self.runs[name]
        if state == "running":
            self.started[name] = time.time()
        elif name in self.started:  # the sweep's wall time for it, start-up included
            entry["seconds"] = round(time.time() - self.started.pop(name), 1)
        entry.update(state=state, error=note if state == "failed" else None, time=time.strftime("%Y-%m-%d %H:%M:%S"))
        self.bar.write(f"{time.strftime('%H:%M:%S')}  {name:<34} {state}" + (f": {note}" if note else ""))
        if state == "done":
            self.poll([name], final=True)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        write_atomic(self.path, json.dumps({"runs": self.runs}, indent=1).encode())
        states = [self.runs[n]["state"] for n in self.cfgs]
        self.bar.set_postfix_str(" | ".join(f"{s} {states.count(s)}" for s in ("done", "running", "failed", "left")))

    def poll(self, names, final: bool = False) -> None:
        """Move the bar to the step each run's log has reached, back as well as forward: a
        resumed run's log still holds the rows past its checkpoint until the run cuts them."""
        for n in names:
            step = self.cfgs[n].steps if final else RunFolder(self.cfgs[n].out).last_step()
            if step != self.seen[n] and (step or final):
                self.bar.update(step - self.seen[n])
                self.seen[n] = step


def _launch_local(todo, tracker, workers: int, threads: int) -> None:
    """Runs in spawned processes, `workers` at a time. SIGUSR1 to the sweep is passed on to
    them: each writes a checkpoint at its episode's end and goes on (train.py)."""
    ctx = mp.get_context("spawn")
    pending, running = list(todo), {}
    main = threading.current_thread() is threading.main_thread()
    previous = main and signal.signal(signal.SIGUSR1, lambda *_: [os.kill(p.pid, signal.SIGUSR1)
                                                                 for _, p in running.values() if p.is_alive()])
    try:
        while pending or running:
            while pending and len(running) < workers:
                cfg = pending.pop(0)
                p = ctx.Process(target=run_one, args=(cfg.to_dict(), threads, str(Path(cfg.out) / "sweep.log")))
                p.start()
                running[cfg.run_name] = (cfg, p)
                tracker.set(cfg.run_name, "running")
            time.sleep(1)
            tracker.poll(list(running))
            for name, (cfg, p) in list(running.items()):
                if not p.is_alive():
                    del running[name]
                    error = _local_result(cfg, p.exitcode)
                    tracker.set(name, "failed" if error else "done", error or "")
    except KeyboardInterrupt:  # a notebook's interrupt reaches only this process
        for name, (_, p) in running.items():
            p.terminate()  # checkpoints are written atomically: the run resumes from its last
            p.join()
            tracker.set(name, "left", "interrupted; run the sweep again to resume")
        raise
    finally:
        if main:
            signal.signal(signal.SIGUSR1, previous)


def _connect_ray(address: str | None):
    """Ray, initialised (and joined to `address`, if given), or a ConfigError in one line
    within RAY_CONNECT_TIMEOUT_S: an address nothing answers at, or `auto` with no cluster."""
    try:
        import ray
    except ImportError:
        raise ConfigError("the ray launcher needs Ray: pip install -e \".[ray]\"") from None
    if ray.is_initialized():
        return ray, False
    if address and address != "auto":
        host, _, port = address.removeprefix("ray://").rpartition(":")
        try:
            socket.create_connection((host, int(port)), timeout=RAY_CONNECT_TIMEOUT_S).close()
        except ValueError:
            raise ConfigError(f"--address must be auto or HOST:PORT, got {address!r}") from None
        except OSError as exc:
            raise ConfigError(f"no Ray cluster answers at {address} within {RAY_CONNECT_TIMEOUT_S} s "
                              f"({exc.strerror or exc}); start one there (ray start --head) or leave out "
                              f"--address to start one here") from None
    try:
        ray.init(address=address, include_dashboard=False)
    except ConnectionError as exc:
        raise ConfigError(f"cannot join the Ray cluster at --address {address} "
                          f"({str(exc).strip().splitlines()[0][:160]}); start one (ray start --head) or "
                          f"leave out --address to start one here") from None
    return ray, True


def _wait_ray(ray, todo, tracker, threads: int, gpus: float) -> None:
    remote = ray.remote(num_cpus=threads, num_gpus=gpus, max_calls=1)(run_one)
    # absolute paths: a Ray worker does not start in this directory (a cluster needs --out on
    # a filesystem every node mounts at the same path, or gets the small files back below)
    futures = {remote.remote({**cfg.to_dict(), "out": os.path.abspath(cfg.out)}, threads): cfg for cfg in todo}
    for cfg in todo:
        tracker.set(cfg.run_name, "running", "submitted to Ray")
    while futures:
        ready, _ = ray.wait(list(futures), num_returns=1, timeout=2)
        tracker.poll([c.run_name for c in futures.values()])
        for f in ready:
            cfg = futures.pop(f)
            try:
                result = ray.get(f)
            except Exception as exc:  # the worker itself died
                result = {"error": f"Ray task failed: {type(exc).__name__}: {exc}", "files": {}}
            run_dir = Path(cfg.out)  # without a shared filesystem the node's files come back here
            run_dir.mkdir(parents=True, exist_ok=True)
            for n, text in result["files"].items():
                if not (run_dir / n).exists() or (run_dir / n).read_text() != text:
                    (run_dir / n).write_text(text)
            tracker.set(cfg.run_name, "failed" if result["error"] else "done", result["error"] or "")


def run_sweep(cfgs: list[Config], workers: int = 1, threads: int | None = None, launcher: str = "local",
              address: str | None = None, gpus: float = 0.0, progress: bool = True) -> dict:
    """Run every config not yet done; returns {run name: its sweep.json entry}."""
    if not cfgs:
        return {}
    threads = threads or max(1, (os.cpu_count() or 1) // workers)
    root = Path(cfgs[0].out).parent
    if root.exists() and not root.is_dir():
        raise RunFolderError(f"{root} is a file; a sweep's --out is a folder (new, or a sweep's)")
    states = {c.run_name: RunFolder(c.out).state(c) for c in cfgs}
    seen = {n: {"done": c.steps, "resumable": states[n].step}.get(states[n].name, 0)
            for n, c in ((c.run_name, c) for c in cfgs)}
    ray, started_ray = _connect_ray(address) if launcher == "ray" else (None, False)
    try:
        tracker = _Tracker(root, cfgs, seen, progress)
        todo = []
        for cfg in cfgs:
            state, name = states[cfg.run_name], cfg.run_name
            if state.name == "done":
                tracker.set(name, "done", f"already finished ({state.detail})")
            elif state.name == "foreign":
                tracker.set(name, "failed", f"left alone: {state.detail}")
            else:
                todo.append(cfg)
        try:
            if ray is not None:
                _wait_ray(ray, todo, tracker, threads, gpus)
            else:
                _launch_local(todo, tracker, workers, threads)
        finally:
            tracker.bar.close()
    finally:
        if started_ray:
            ray.shutdown()
    return {n: tracker.runs[n] for n in tracker.cfgs}


# --- --dry-run: the grid and its wall time on this machine, from a short measurement ---

def measure(cfgs: list[Config], threads: int, updates: int = 4) -> dict:
    """The terms of `estimate_seconds`, measured here with `threads` torch threads:
    {'startup': {(task, pixels): s}, 'env': {(task, pixels): s per step}, 'agent': {method: (s per
    update, s per action)}}. Start-up = a fresh interpreter importing the trainer + 2 envs."""
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-c", "import minivitrl.experiment.train"], check=True)
    imports, times = time.perf_counter() - t0, {"startup": {}, "env": {}, "agent": {}}
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        for cfg in cfgs:
            env_key = (cfg.task, uses_pixels(cfg.method))
            if env_key in times["env"] and cfg.method in times["agent"]:
                continue
            t0 = time.perf_counter()
            env = make_env(cfg.task, 0, **cfg.env_kwargs())
            times["startup"][env_key] = imports + 2 * (time.perf_counter() - t0)
            buf = ReplayBuffer.for_env(env, 1_000)
            obs, _ = env.reset()
            ticks = []
            for _ in range(20):
                a = np.random.uniform(-1, 1, env.action_dim).astype(np.float32)
                t0 = time.perf_counter()
                nxt, r, term, trunc, _ = env.step(a)
                ticks.append(time.perf_counter() - t0)
                buf.add(obs, a, r, nxt, term, trunc)
                obs = nxt
            times["env"][env_key] = float(np.median(ticks))
            if cfg.method not in times["agent"]:
                agent = make_agent(cfg.method, env.observation_shape, env.action_dim, cfg)
                upd, act = [], []
                for i in range(2 + updates):  # 2 warm-up updates
                    t0 = time.perf_counter()
                    agent.update(buf.sample(cfg.batch_size, device=agent.device), i)
                    upd.append(time.perf_counter() - t0)
                    t0 = time.perf_counter()
                    agent.act(obs)
                    act.append(time.perf_counter() - t0)
                times["agent"][cfg.method] = (float(np.median(upd[2:])), float(np.median(act[2:])))
    finally:
        torch.set_num_threads(before)
    return times


def estimate_seconds(cfg: Config, env_s: float, update_s: float, act_s: float, from_step: int = 0,
                     startup_s: float = 0.0) -> float:
    """Wall time of steps from_step..steps: every step renders, learning steps also update
    and act, each evaluation plays `eval_episodes` episodes of 1000 frames, plus start-up."""
    steps = max(0, cfg.steps - from_step)
    learning = max(0, cfg.steps - max(from_step, cfg.init_steps))
    evals = math.ceil(steps / cfg.eval_every) + (from_step == 0)
    episode = math.ceil(1000 / cfg.resolved_action_repeat())
    return (startup_s + steps * env_s + learning * (update_s + act_s)
            + evals * cfg.eval_episodes * episode * (env_s + act_s))


def _minutes(seconds: float) -> str:
    return f"{seconds / 60:.0f} min" if seconds >= 90 else f"{seconds:.0f} s"


def dry_run(cfgs: list[Config], workers: int, threads: int) -> float:
    """Print the grid, each run's state and estimated time; returns the estimated total."""
    print(f"measuring on this machine ({threads} torch threads per run) ...", flush=True)
    times = measure(cfgs, threads)
    for (task, pixels), sec in times["env"].items():
        print(f"  {task}{'' if pixels else ' (states)'}: {sec * 1e3:.1f} ms per env step, "
              f"start-up {times['startup'][(task, pixels)]:.1f} s")
    for method, (upd, act) in times["agent"].items():
        print(f"  {method}: {upd * 1e3:.0f} ms per update, {act * 1e3:.1f} ms per action")
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else 0
    if load > (os.cpu_count() or 1) / 2:
        print(f"  (measured while this machine is busy: load {load:.1f} on {os.cpu_count()} cores)")
    total = 0.0
    methods, tasks, seeds = ({getattr(c, k) for c in cfgs} for k in ("method", "task", "seed"))
    print(f"grid: {len(methods)} methods x {len(tasks)} tasks x {len(seeds)} seeds = {len(cfgs)} runs, "
          f"budget {cfgs[0].budget}, in {Path(cfgs[0].out).parent}")
    print(f"{'run':<36}{'steps':>8}{'batch':>7}  {'state':<44}{'estimate':>9}")
    for cfg in cfgs:
        state = RunFolder(cfg.out).state(cfg)
        seconds, (name, detail) = 0.0, state[:2]
        if name in ("new", "restartable", "resumable"):
            from_step = state.step
            seconds = estimate_seconds(cfg, times["env"][(cfg.task, uses_pixels(cfg.method))],
                                       *times["agent"][cfg.method], from_step,
                                       times["startup"][(cfg.task, uses_pixels(cfg.method))])
        total += seconds
        print(f"{cfg.run_name:<36}{cfg.steps:>8}{cfg.batch_size:>7}  {(name + ' ' + detail)[:43]:<44}"
              f"{_minutes(seconds) if seconds else '-':>9}")
    print(f"total: {len(cfgs)} runs, {_minutes(total)} of run time; with {workers} worker(s) about "
          f"{_minutes(total / workers)} (if the workers do not slow each other down)")
    return total


def add_sweep_parser(sub) -> None:
    p = sub.add_parser("sweep", help="a grid of methods x tasks x seeds, resumable (local or Ray)",
                       description="Every (method, task, seed) is a `train` run folder OUT/TASK-METHOD-sSEED. "
                                   "Finished runs are skipped, interrupted ones resumed, failed ones retried.")
    p.add_argument("--methods", nargs="+", default=["all"], help=f"or all = {' '.join(PAPER_METHODS)}")
    p.add_argument("--tasks", nargs="+", required=True, help=f"or all = {' '.join(PAPER_TASKS)}")
    p.add_argument("--seeds", nargs="+", type=int, default=[1, 2, 3])
    p.add_argument("--out", required=True, help="the sweep's folder, e.g. runs/NAME")
    p.add_argument("--dry-run", action="store_true", help="print the grid and its estimated wall time here")
    p.add_argument("--launcher", choices=["local", "ray"], default="local")
    p.add_argument("--workers", type=int, default=1, help="runs at once (local launcher)")
    p.add_argument("--threads", type=int, help="torch threads per run (default: cores / workers); "
                                               "also the CPUs each Ray task asks for")
    p.add_argument("--address", help="Ray cluster to join: auto or HOST:PORT (default: start one here)")
    p.add_argument("--gpus-per-run", type=float, default=0.0, help="GPUs each Ray task asks for")
    p.add_argument("--no-progress", action="store_true", help="hide the overall bar")
    add_config_flags(p, exclude=("task", "method", "seed", "out"))
    p.set_defaults(func=sweep_command)


def sweep_command(args) -> int:
    if args.workers < 1 or (args.threads is not None and args.threads < 1):
        raise ConfigError("--workers and --threads must be at least 1")
    overrides = config_overrides(args, exclude=("task", "method", "seed", "out"))
    cfgs = make_grid(args.methods, args.tasks, args.seeds, overrides.pop("budget") or None, args.out, **overrides)
    threads = args.threads or max(1, (os.cpu_count() or 1) // args.workers)
    if args.dry_run:
        dry_run(cfgs, args.workers, threads)
        return 0
    try:
        runs = run_sweep(cfgs, args.workers, threads, args.launcher, args.address, args.gpus_per_run,
                         progress=not args.no_progress)
    except KeyboardInterrupt:
        print("\ninterrupted; run the same command again to resume", flush=True)
        return 130
    failed = [n for n, r in runs.items() if r["state"] == "failed"]
    print(f"{len(runs) - len(failed)} of {len(runs)} runs done in {args.out}" +
          (f"; failed: {', '.join(failed)} (see each run's error.txt; rerun to retry)" if failed else ""))
    return 1 if failed else 0
