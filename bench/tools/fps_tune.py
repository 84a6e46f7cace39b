"""Farthest point sampling plans (kernels/fps/plan.py) timed one after another: the kernel (lane,
block, grid, rounds), bucket size, buckets per super-bucket, refresh chunk, blocks a cloud and
the grid kernel's form (slices in registers or memory), on 500 (CUDA) or 1 (CPU) clouds of 61,200
points -> 4,096, surface clouds or fused synthetic R1Pro frames (the offline job's, with their
many duplicate zero points). Prints one line a plan and the time of the set-up apart from the
greedy loop. Indices must not depend on the plan; each line says whether they equal the default
plan's. The figures that chose the planner's rule are in docs/design/fps.md.

    python bench/tools/fps_tune.py [--device D] [--clouds B] [--points N] [--budget S] [--cloud fused]
"""

from __future__ import annotations

import argparse
import itertools
import time

import numpy as np
import torch
import warp as wp

import warp_obs as wo
from warp_obs.bench.common import best_device, device_name, timeit
from warp_obs.bench.downsample import surface_cloud
from warp_obs.demo.obs import PCD_RANGE, r1pro_intrinsics, synthetic_r1pro_obs
from warp_obs.downsample import fps_plan, run_fps
from warp_obs.kernels.fps import grid
from warp_obs.kernels.fps.plan import ROUNDS_MIN_BLOCKS, FpsPlan


def sweep(dev: torch.device, B: int, points: int) -> list[FpsPlan]:
    if dev.type == "cpu":
        sizes = itertools.product((8, 16, 32), (16, 32, 64))
        return [FpsPlan("lane", bucket=b, group=g) for b, g in sizes] + [FpsPlan("block", bucket=32, group=8, chunk=4)]
    # the split kernels first, at a few widths while a cloud can get two blocks (up to a block an
    # SM): rounds (the planner's from ROUNDS_MIN_BLOCKS blocks a cloud), then the grid kernel with
    # its slices in registers where they fit, and in memory
    most = wp.get_device(wo._torch.wp_device(dev)).sm_count // max(B, 1)
    widths = sorted((w for w in {2, most // 4, most // 2, most, ROUNDS_MIN_BLOCKS} if 2 <= w <= most), reverse=True)
    plans = [FpsPlan("rounds", blocks=w) for w in widths]
    plans += [FpsPlan("grid", blocks=w, resident=True) for w in widths if grid.fits_registers(points, w)]
    plans += [FpsPlan("grid", blocks=w) for w in widths]
    # the one-block kernels: the block kernel's bucket layouts, then the lane kernel's
    plans += [FpsPlan("block", bucket=b, group=g, chunk=c)
              for b, g, c in itertools.product((64, 32, 128), (4, 8), (4, 8))]
    plans += [FpsPlan("lane", bucket=16, group=16), FpsPlan("lane", bucket=64, group=4)]
    return plans


def run(clouds: int | None = None, device: str | None = None, repeats: int = 3, budget_s: float = 45.0,
        points: int = 61200, cloud: str = "surface") -> list[str]:
    dev = torch.device(device) if device else best_device()
    wo.warmup((wo._torch.wp_device(dev),))
    B = clouds or (500 if dev.type == "cuda" else 1)
    N, M = points, 4096
    if cloud == "fused":
        # the three cameras at 1/4 resolution: 61,200 points a frame whatever --points says
        obs = synthetic_r1pro_obs(B, dev)
        xyz = wo.process_fused_point_cloud(obs, r1pro_intrinsics(), PCD_RANGE)[..., 3:].contiguous()
        N = xyz.shape[1]
    else:
        base = torch.tensor(np.stack([surface_cloud(N, s) for s in range(min(B, 16))]), device=dev)
        g = torch.Generator(device=dev).manual_seed(0)
        xyz = base[torch.arange(B, device=dev) % base.shape[0]]
        xyz = (xyz + 1e-3 * torch.randn(xyz.shape, generator=g, device=dev)).contiguous()
    start = torch.zeros(B, dtype=torch.int64, device=dev)
    default = fps_plan(B, N, dev)
    ref_idx = run_fps(xyz, M, start)[0]
    lines = [f"FPS {B} x {N} -> {M}, {cloud} clouds, on {device_name(dev)}: default plan {default}"]
    print(lines[0], flush=True)
    t_end = time.perf_counter() + budget_s
    for plan in sweep(dev, B, N):
        if time.perf_counter() > t_end:
            break
        t = timeit(lambda: run_fps(xyz, M, start, plan), dev, repeats, warmup=1)
        same = torch.equal(run_fps(xyz, M, start, plan)[0], ref_idx)
        line = f"  {plan}: {t * 1e3:.2f} ms, indices {'equal' if same else 'DIFFER'}"
        print(line, flush=True)
        lines.append(line)
    # set-up alone: everything but the greedy loop (num_points = 1 leaves one step)
    t1 = timeit(lambda: run_fps(xyz, 1, start, default), dev, repeats, warmup=1)
    line = f"FPS set-up + one step, default plan, {B} x {N}: {t1 * 1e3:.2f} ms"
    print(line, flush=True)
    return lines + [line]


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default=None)
    p.add_argument("--clouds", type=int, default=None)
    p.add_argument("--points", type=int, default=61200)
    p.add_argument("--budget", type=float, default=45.0, help="seconds for the sweep (settings past it are skipped)")
    p.add_argument("--cloud", choices=("surface", "fused"), default="surface")
    a = p.parse_args(argv)
    run(a.clouds, a.device, budget_s=a.budget, points=a.points, cloud=a.cloud)


if __name__ == "__main__":
    main()
