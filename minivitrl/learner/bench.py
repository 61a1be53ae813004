"""`python -m minivitrl bench`: milliseconds per full agent update, and what feeds it.

A full update is what the trainer runs each agent step: sample a batch from the replay
buffer, crop it, update critic (+ encoder), actor and temperature every 2nd step, targets,
and the auxiliary task. We time pairs of updates (one with and one without the actor step)
and report per-update medians, so the 1-in-2 actor step is counted at its true rate.

The roofline columns say how far each update is from what this machine can do: the FLOPs
of one update pair are counted by torch's FlopCounterMode (matmuls, convolutions and
attention, forward and backward, as dispatched; no hand estimate), divided by the measured
median time, and set against a peak measured at start-up with a large matmul and a
convolution shaped like the CNN's first layer in the same precision.
"""
from __future__ import annotations

import json
import resource
import statistics
import time

import torch

from torch.utils.flop_counter import FlopCounterMode, sdpa_backward_flop_count, sdpa_flop_count

from ..config import make_config
from ..envs import make_env
from ..methods import METHODS
from ..replay import ReplayBuffer
from ..sac import make_agent
from ..utils import PRECISIONS, bf16_supported, machine_info, pick_device  # noqa: F401  (lesson 09: bench.machine_info)

# torch's counter knows the CUDA attention kernels but not the CPU one SDPA picks here:
# without these two formulas the ViT's attention would count as zero FLOPs.
_aten = torch.ops.aten
CPU_SDPA_FLOPS = {
    _aten._scaled_dot_product_flash_attention_for_cpu:
        lambda q, k, v, *args, out_shape=None, **kw: sdpa_flop_count(q, k, v),
    _aten._scaled_dot_product_flash_attention_for_cpu_backward:
        lambda grad, q, k, v, *args, out_shape=None, **kw: sdpa_backward_flop_count(grad, q, k, v),
}


def conv2d_flops(x_shape, w_shape, stride: int = 1) -> int:
    """FLOPs of one unpadded conv2d forward, by hand (lesson 09): each of the B x C_out x
    H_out x W_out outputs is a sum of C_in x kh x kw products, a multiply and an add each,
    with H_out = (H - kh) // stride + 1. What FlopCounterMode counts for the same call."""
    b, c_in, h, w = x_shape
    c_out, _, kh, kw = w_shape
    return 2 * b * c_out * ((h - kh) // stride + 1) * ((w - kw) // stride + 1) * c_in * kh * kw


def filled_buffer(frame_shape, action_dim: int, capacity: int, episode_len: int = 125) -> ReplayBuffer:
    """A buffer whose every slot is written, laid out as episodes of `episode_len` steps."""
    buf = ReplayBuffer(frame_shape, action_dim, capacity)
    g = torch.Generator().manual_seed(0)
    buf.frames.fill_(128)  # touch every page, as a real full buffer would
    buf.actions.uniform_(-1, 1, generator=g)
    buf.rewards.uniform_(0, 1, generator=g)
    buf.not_dones.fill_(1.0)
    buf.step_in_episode.copy_(torch.arange(capacity) % (episode_len + 1))
    buf.ptr, buf.size = 0, capacity
    return buf


def count_flops(fn, *args) -> int:
    """FLOPs of `fn(*args)` as torch dispatches them (a multiply-add counts 2), forward and
    backward. Only matmuls, convolutions and attention are counted: the element-wise
    rest (LayerNorm, GELU, Adam) is memory-bound and small in FLOPs, so it shows up as
    time but not as arithmetic, which is what a roofline should make visible."""
    with FlopCounterMode(display=False, custom_mapping=CPU_SDPA_FLOPS) as counter:
        fn(*args)
    return counter.get_total_flops()


def update_flops(agent, batch, step: int) -> int:
    """FLOPs of one real `agent.update(batch, step)` (it does update the agent)."""
    return count_flops(agent.update, batch, step)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _best_gflops(fn, flops: int, device: torch.device, repeats: int = 5) -> float:
    fn()  # warm-up: kernel selection, allocation
    best = float("inf")
    for _ in range(repeats):
        _sync(device)
        t0 = time.perf_counter()
        fn()
        _sync(device)
        best = min(best, time.perf_counter() - t0)
    return flops / best / 1e9


def peak_gflops(device: torch.device, dtype: torch.dtype = torch.float32) -> dict:
    """The machine's attainable GFLOP/s in `dtype`, from two short probes (a few hundred ms
    on a CPU): a 1024^3 matmul and a batch-64 convolution like the CNN's first layer
    (9 -> 32 channels, 3x3, stride 2, 84x84). Best of 5 each; 'peak' is the better one.
    A measured peak, not the datasheet's: it is what the same kernels can reach here."""
    n = 1024
    a, b = (torch.randn(n, n, device=device, dtype=dtype) for _ in range(2))
    x = torch.randn(64, 9, 84, 84, device=device, dtype=dtype)
    w = torch.randn(32, 9, 3, 3, device=device, dtype=dtype)
    with torch.no_grad():
        probes = {"matmul": _best_gflops(lambda: a @ b, 2 * n ** 3, device),
                  "conv": _best_gflops(lambda: torch.nn.functional.conv2d(x, w, stride=2),
                                       conv2d_flops(x.shape, w.shape, 2), device)}
    return {**{k: round(v, 1) for k, v in probes.items()}, "peak": round(max(probes.values()), 1)}


def _median_iqr(xs):
    q = statistics.quantiles(xs, n=4) if len(xs) > 1 else [xs[0]] * 3
    return statistics.median(xs), q[2] - q[0]


def _time_pair(agent, buf, batch_size, i, sample_ms) -> float:
    """ms per update over two updates (steps 2i, 2i+1: one with the actor step, one without)."""
    t0 = time.perf_counter()
    for s in (2 * i, 2 * i + 1):
        t1 = time.perf_counter()
        batch = buf.sample(batch_size, device=agent.device)
        sample_ms.append((time.perf_counter() - t1) * 1e3)
        agent.update(batch, s)
    _sync(agent.device)
    return (time.perf_counter() - t0) * 1e3 / 2


def bench_update(method: str, batch_size: int, repeats: int, device: str, buf: ReplayBuffer,
                 precision: str = "auto", baseline: bool = True) -> dict:
    """Median ms per full update for `precision`, interleaved with plain fp32 (the baseline)
    so that both see the same machine load; the ratio is the speed-up of the fast path."""
    agents = {"fast": make_agent(method, (9, 100, 100), buf.action_dim, make_config(
        "smoke", method=method, batch_size=batch_size, device=device, precision=precision))}
    if baseline and agents["fast"].bf16:  # an fp32 fast path *is* the baseline: time it once
        agents["fp32"] = make_agent(method, (9, 100, 100), buf.action_dim, make_config(
            "smoke", method=method, batch_size=batch_size, device=device, precision="fp32"))
    for agent in agents.values():
        for s in range(4):  # warm-up: allocator, Adam state, lazy init
            agent.update(buf.sample(batch_size, device=agent.device), s)
    fast = agents["fast"]  # FLOPs of one pair (actor step and not), per update
    flops = sum(update_flops(fast, buf.sample(batch_size, device=fast.device), s) for s in (0, 1)) // 2
    times = {k: [] for k in agents}
    sample_ms: list[float] = []
    for i in range(repeats):
        for name, agent in agents.items():
            times[name].append(_time_pair(agent, buf, batch_size, i, sample_ms))
    med, iqr = _median_iqr(times["fast"])
    row = {"method": method, "batch_size": batch_size,
           "precision": "bf16" if agents["fast"].bf16 else "fp32",
           "update_ms": round(med, 1), "update_iqr_ms": round(iqr, 1),
           "flops": flops, "gflop_per_update": round(flops / 1e9, 3),
           "gflops_per_s": round(flops / med / 1e6, 2),
           "sample_ms": round(statistics.median(sample_ms), 2),
           "params": sum(p.numel() for p in agents["fast"].encoder.parameters())}
    if baseline:
        row["fp32_ms"] = round(statistics.median(times.get("fp32", times["fast"])), 1)
        row["speedup"] = round(row["fp32_ms"] / med, 2)
    return row


def bench_env(task: str = "cartpole-swingup", steps: int = 30) -> float:
    """Median ms of one agent step (action repeat physics steps + one 100x100 render)."""
    env = make_env(task, 0)
    env.reset()
    times = []
    for _ in range(steps):
        t0 = time.perf_counter()
        env.step(torch.zeros(env.action_dim).numpy())
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def run_bench(args) -> int:
    info = machine_info()
    device = pick_device(args.device)  # 'cuda' without a GPU: a one-line error naming valid ones
    print(f"machine: {info['cpu']} | {info['cores']} cores | bf16 native: {info['bf16_native']} | torch {info['torch']} "
          f"({info['torch_threads']} threads) | device {device}")
    dtypes = {"fp32": torch.float32}
    if args.precision == "bf16" or (args.precision == "auto" and bf16_supported(device)):
        dtypes["bf16"] = torch.bfloat16
    peaks = {name: peak_gflops(device, dtype) for name, dtype in dtypes.items()}
    for name, p in peaks.items():
        print(f"peak {name}: matmul 1024^3 {p['matmul']:.1f} GFLOP/s | conv 9->32 3x3/2 "
              f"{p['conv']:.1f} GFLOP/s | peak {p['peak']:.1f} GFLOP/s")
    buf = filled_buffer((3, 100, 100), 6, args.buffer_size)
    print(f"replay buffer: {args.buffer_size:,} frames of 3x100x100 uint8 = "
          f"{buf.nbytes / 2**30:.2f} GiB (RAD's stacked obs+next_obs layout: "
          f"{args.buffer_size * 2 * 9 * 100 * 100 / 2**30:.1f} GiB)")
    rows = []
    print(f"{'method':<17}{'batch':>6}{'prec':>6}{'ms/update':>11}{'IQR':>8}{'fp32 ms':>9}"
          f"{'speedup':>9}{'sample ms':>11}{'enc params':>12}{'GFLOP/upd':>11}{'GFLOP/s':>9}{'% peak':>8}")
    for method in args.methods:
        for bs in args.batch_sizes:
            r = bench_update(method, bs, args.repeats, str(device), buf, args.precision)
            r["pct_of_peak"] = round(100 * r["gflops_per_s"] / peaks[r["precision"]]["peak"], 1)
            rows.append(r)
            print(f"{method:<17}{bs:>6}{r['precision']:>6}{r['update_ms']:>11.1f}{r['update_iqr_ms']:>8.1f}"
                  f"{r['fp32_ms']:>9.1f}{r['speedup']:>8.2f}x{r['sample_ms']:>11.2f}{r['params']:>12,}"
                  f"{r['gflop_per_update']:>11.2f}{r['gflops_per_s']:>9.1f}{r['pct_of_peak']:>7.1f}%",
                  flush=True)
    env_ms = bench_env()
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB -> GiB on Linux
    print(f"env step+render (cartpole-swingup, action repeat 8): {env_ms:.1f} ms/agent step")
    print(f"peak resident memory: {peak:.2f} GiB")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"machine": info, "peak_gflops": peaks, "updates": rows, "env_step_ms": env_ms,
                       "replay_gib": buf.nbytes / 2**30, "peak_rss_gib": peak}, f, indent=2)
    return 0


def add_bench_parser(sub) -> None:
    p = sub.add_parser("bench", help="median ms per full agent update, buffer sampling, env step")
    p.add_argument("--methods", nargs="+", default=[m for m in METHODS if m != "sac-state"],
                   choices=[m for m in METHODS if m != "sac-state"])
    p.add_argument("--batch-sizes", nargs="+", type=int, default=[128, 512])
    p.add_argument("--repeats", type=int, default=10, help="timed update pairs per setting")
    p.add_argument("--buffer-size", type=int, default=100_000, help="frames in the sampled buffer")
    p.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N")
    p.add_argument("--precision", default="auto", choices=PRECISIONS,
                   help="the fast path to time; plain fp32 is always timed beside it")
    p.add_argument("--json", help="also write the figures to this JSON file")
    p.set_defaults(func=run_bench)
