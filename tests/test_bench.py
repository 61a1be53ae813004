"""The benchmark's roofline columns (issue 11): FLOPs counted by torch, not by hand, a peak
probe, and JSON figures whose arithmetic agrees; `--device cuda` without a GPU is one line."""
import json
import math
from types import SimpleNamespace

import pytest
import torch
import torch.nn.functional as F

import minivitrl as mv
from minivitrl import bench
from minivitrl.cli import main


def test_linear_flops_are_the_hand_count():
    b, n_in, n_out = 3, 7, 5
    lin = torch.nn.Linear(n_in, n_out)
    x = torch.randn(b, n_in)
    assert bench.count_flops(lin, x) == 2 * b * n_in * n_out  # forward: one multiply-add per weight per row
    x.requires_grad_(True)
    # forward + backward: grad of the input (2 B out in) and of the weight (2 out B in)
    assert bench.count_flops(lambda t: lin(t).sum().backward(), x) == 3 * 2 * b * n_in * n_out


def test_cpu_attention_is_counted():
    """The CPU SDPA kernel is missing from torch's table; without ours it would count 0."""
    b, h, n, d = 2, 4, 9, 8
    q, k, v = (torch.randn(b, h, n, d) for _ in range(3))
    assert bench.count_flops(F.scaled_dot_product_attention, q, k, v) == 2 * (2 * b * h * n * n * d)
    q.requires_grad_(True)
    fwd_bwd = bench.count_flops(lambda: F.scaled_dot_product_attention(q, k, v).sum().backward())
    assert fwd_bwd == 2 * (2 * b * h * n * n * d) * 3.5  # backward = 2.5x the forward, torch's formula


def test_update_flops_count_the_actor_step():
    cfg = mv.make_config("smoke", method="vit", batch_size=4, hidden_dim=32)
    agent = mv.make_agent("vit", (9, 100, 100), 2, cfg)
    buf = bench.filled_buffer((3, 100, 100), 2, 300)
    with_actor, without = (bench.update_flops(agent, buf.sample(4), s) for s in (0, 1))
    assert without > 0
    vit_forward = bench.count_flops(agent.encoder.forward_trunk, torch.zeros(4, 9, 84, 84, dtype=torch.uint8))
    assert without > 3 * vit_forward  # 3 encoder forwards (s', target s', s) and a backward
    assert with_actor > without  # the actor's projection, policy and its backward


def test_peak_probe_is_positive_and_the_better_of_two():
    p = bench.peak_gflops(torch.device("cpu"), torch.float32)
    assert set(p) == {"matmul", "conv", "peak"}
    assert all(math.isfinite(v) and v > 0 for v in p.values())
    assert p["peak"] == max(p["matmul"], p["conv"])


def test_bench_json_has_consistent_roofline_figures(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(bench, "bench_env", lambda: 1.0)  # no MuJoCo render in this test
    out = tmp_path / "bench.json"
    args = SimpleNamespace(methods=["vit"], batch_sizes=[4], repeats=2, buffer_size=300,
                           device="cpu", precision="fp32", json=str(out))
    assert bench.run_bench(args) == 0
    header = capsys.readouterr().out
    data = json.loads(out.read_text())
    peak = data["peak_gflops"]["fp32"]
    assert f"peak fp32: matmul 1024^3 {peak['matmul']:.1f} GFLOP/s" in header
    assert "GFLOP/upd" in header and "% peak" in header
    (row,) = data["updates"]
    assert row["flops"] > 1e8
    assert row["gflop_per_update"] == round(row["flops"] / 1e9, 3)
    assert row["gflops_per_s"] == pytest.approx(row["flops"] / row["update_ms"] / 1e6, rel=0.01)
    assert row["pct_of_peak"] == pytest.approx(100 * row["gflops_per_s"] / peak["peak"], abs=0.1)


def test_bench_on_cuda_without_a_gpu_is_one_line_naming_valid_devices(monkeypatch, capsys):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert main(["bench", "--device", "cuda", "--methods", "rad"]) == 2
    err = capsys.readouterr().err
    assert "cuda" in err and "valid here: cpu, auto" in err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
