"""Descriptor extraction speed vs this machine's dense float32 matmul floor, measured in one run.

For each model (paper sizes: PointNet on 20,000 points + ORCHNet head, 2048-d; ResNet50 on a 256 x 256 BEV
+ ORCHNet head, 512-d) it counts the FLOPs of one scan (torch's FlopCounterMode on the unfused model:
matmuls and convolutions), times the unfused training module in eval mode and the fused inference path
(`model.fuse()`), and reports time / floor with floor = FLOPs / matmul rate. The matmul rate is the best
of square sgemm sizes 1024, 2048 and 4096, measured before and after the models (the machine is shared),
so a higher, i.e. stricter, rate is used. Times are the best of `--reps` single-scan runs.

Usage: .venv/bin/python benchmarks/model_speed.py [--threads 2] [--reps 7] [--check]
With --check the exit code is 1 if a fused model misses its goal (PointNet <= 2.0x, ResNet50 <= 1.5x).
"""

from __future__ import annotations

import argparse
import time

import torch
from torch.utils.flop_counter import FlopCounterMode

from orchnet.config import load_config
from orchnet.models import build_model_from_config

GOALS = {"pointnet": 2.0, "resnet50": 1.5}


def matmul_rate(sizes: tuple[int, ...] = (1024, 2048, 4096), seconds: float = 0.5) -> float:
    """Best dense float32 (n x n) @ (n x n) rate in FLOP/s over the sizes."""
    best = 0.0
    for n in sizes:
        a, b, c = torch.randn(n, n), torch.randn(n, n), torch.empty(n, n)
        torch.mm(a, b, out=c)
        reps, t_end = 0, time.perf_counter() + seconds
        while time.perf_counter() < t_end or reps < 3:
            t0 = time.perf_counter()
            torch.mm(a, b, out=c)
            best = max(best, 2 * n**3 / (time.perf_counter() - t0))
            reps += 1
    return best


def best_time(fn, x: torch.Tensor, reps: int) -> float:
    """Best wall time in seconds of fn(x) over reps runs after two warm-up runs."""
    with torch.inference_mode():
        fn(x)
        fn(x)
        times = []
        for _ in range(reps):
            t0 = time.perf_counter()
            fn(x)
            times.append(time.perf_counter() - t0)
    return min(times)


def count_flops(model: torch.nn.Module, x: torch.Tensor) -> int:
    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        model(x)
    return counter.get_total_flops()


def randomise_bn(model: torch.nn.Module) -> None:
    """Non-trivial batch-norm statistics, so folding is exercised as after training."""
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, (torch.nn.BatchNorm1d, torch.nn.BatchNorm2d)):
                m.running_mean.copy_(torch.rand(m.num_features, generator=g) - 0.5)
                m.running_var.copy_(torch.rand(m.num_features, generator=g) + 0.5)
                m.weight.copy_(torch.rand(m.num_features, generator=g) + 0.5)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--reps", type=int, default=7)
    ap.add_argument("--check", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)

    paper = load_config("paper").model
    cases = [
        ("PointNet-20k + ORCHNet", paper, torch.randn(1, paper.num_points, 3)),
        ("ResNet50-BEV + ORCHNet", paper.model_copy(update={"backbone": "resnet50", "out_dim": 512}),
         torch.rand(1, 3, paper.bev_size, paper.bev_size)),
    ]
    rate = matmul_rate()
    rows = []
    for name, cfg, x in cases:
        model = build_model_from_config(cfg).eval()
        randomise_bn(model)
        fused = model.fuse()
        with torch.no_grad():
            diff = (fused(x) - model(x)).abs().max().item()
        flops = count_flops(model, x)
        t_plain = best_time(model, x, args.reps)
        t_fused = best_time(fused, x, args.reps)
        rows.append((name, cfg.backbone, flops, t_plain, t_fused, diff))
    rate = max(rate, matmul_rate())

    print(f"threads {args.threads}, dense float32 matmul rate {rate / 1e9:.0f} GFLOP/s (best square sgemm)")
    print(f"{'model':26s} {'GFLOPs':>7s} {'floor ms':>8s} {'plain ms':>8s} {'ratio':>6s} {'fused ms':>8s} {'ratio':>6s} {'goal':>5s} {'max|diff|':>9s}")
    failed = False
    for name, backbone, flops, t_plain, t_fused, diff in rows:
        floor = flops / rate
        ratio = t_fused / floor
        failed |= ratio > GOALS[backbone]
        print(f"{name:26s} {flops / 1e9:7.2f} {floor * 1e3:8.1f} {t_plain * 1e3:8.1f} {t_plain / floor:5.2f}x "
              f"{t_fused * 1e3:8.1f} {ratio:5.2f}x {GOALS[backbone]:4.1f}x {diff:9.1e}")
    return 1 if (args.check and failed) else 0


if __name__ == "__main__":
    raise SystemExit(main())
