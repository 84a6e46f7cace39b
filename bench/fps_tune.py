"""Farthest point sampling plans (kernels/fps_plan.py): the kernel (lane, block, grid), bucket
size, buckets per super-bucket, refresh chunk, blocks a cloud and block size, on 500 (CUDA) or 1
(CPU) clouds of 61,200 points -> 4,096, surface clouds or fused synthetic R1Pro frames (the
offline job's, with their many duplicate zero points). Prints one line a plan and the time of the set-up apart
from the greedy loop. Indices must not depend on the plan; each line says whether they equal
the default plan's.

    python -m warp_obs.bench.fps_tune [--device D] [--clouds B] [--points N] [--budget S] [--cloud fused]
"""

from __future__ import annotations

import argparse
import itertools
import time

import numpy as np
import torch

import warp as wp

import warp_obs as wo
from warp_obs.downsample import fps_plan, run_fps
from warp_obs.kernels import fps_grid, fps_rounds, fps_warp
from warp_obs.kernels.fps_plan import ROUNDS_MIN_BLOCKS, FpsPlan

from .common import PCD_RANGE, best_device, device_name, r1pro_intrinsics, synthetic_r1pro_obs, timeit
from .downsample import surface_cloud


def sweep(dev: torch.device, B: int, points: int) -> list[FpsPlan]:
    if dev.type == "cpu":
        sizes = itertools.product((8, 16, 32), (16, 32, 64))
        plans = [FpsPlan("lane", bucket=b, group=g, block_dim=256) for b, g in sizes]
        return plans + [FpsPlan("block", bucket=32, group=8, chunk=4, block_dim=256)]
    # the grid kernel (a cloud over several blocks) first, at a few widths while a cloud can
    # get two blocks, with its slice in memory or, where it fits, in registers
    most = wp.get_device(wo._torch.wp_device(dev)).sm_count // max(B, 1)
    widths = sorted(w for w in {2, most // 4, most // 2, most} if 2 <= w <= most)
    # (several proven picks a round first; then the blocks exchanging their best points, a line
    # each or packed, then their keys alone; the keys polled first, then every word by volatile
    # loads, then by atomics)
    # (the rounds' picks made by one warp first: fps_warp.py)
    plans = [FpsPlan("grid", blocks=w, block_dim=fps_grid.BLOCK_DIM, poll=poll, exchange="rounds", picker="warp")
             for w in sorted(widths, reverse=True) for poll in fps_warp.WARP_POLLS]
    plans += [FpsPlan("grid", blocks=w, block_dim=fps_grid.BLOCK_DIM, resident=res, poll=poll, exchange="rounds")
              for w in sorted(widths, reverse=True) for res in (False, True)
              if fps_grid.fits_registers(points, w) or not res
              for poll in ("key_first", "volatile", "atomic")]
    # up to LOOP_PICKS picks a round (fewer rounds, the loops over the picks not unrolled)
    plans += [FpsPlan("grid", blocks=w, block_dim=fps_grid.BLOCK_DIM, poll=poll, exchange="rounds",
                      picks=fps_rounds.LOOP_PICKS)
              for w in sorted(widths, reverse=True)[:2] for poll in ("atomic", "volatile")]
    # rounds on half-size blocks: at 255 registers a lane (sm_90) two of them fit an SM, so a
    # cloud gets twice the blocks, each block reduction a round waits on spans 4 warps, not 8
    plans += [FpsPlan("grid", blocks=w, block_dim=128, poll=poll, exchange="rounds", picks=picks)
              for w in (2 * most, most) if w >= ROUNDS_MIN_BLOCKS for poll in ("atomic", "volatile")
              for picks in fps_rounds.PICK_FORMS]
    plans += [FpsPlan("grid", blocks=w, block_dim=fps_grid.BLOCK_DIM, resident=True, poll=poll, exchange=x)
             for x in ("line", "point", "key") for w in widths if fps_grid.fits_registers(points, w)
             for poll in fps_grid.POLLS if x != "key" or poll not in fps_grid.KEY_FIRST]
    plans += [FpsPlan("grid", blocks=w, block_dim=fps_grid.BLOCK_DIM, poll=poll, exchange=x)
              for x in ("line", "point", "key") for w in widths for poll in fps_grid.POLLS
              if x != "key" or poll not in fps_grid.KEY_FIRST]
    plans += [FpsPlan("grid", blocks=w, block_dim=128) for w in widths]
    # the block kernel with one-barrier block operations, then Warp's tile operations
    plans += [FpsPlan("block", bucket=b, group=g, chunk=c, block_dim=k, native_sync=True)
              for b, g, c, k in itertools.product((64, 32), (4, 8), (4,), (128, 256))]
    plans += [FpsPlan("block", bucket=b, group=g, chunk=c, block_dim=k)
              for b, g, c, k in itertools.product((32, 64, 128), (4, 8), (4, 8), (128, 256))]
    plans += [FpsPlan("lane", bucket=16, group=16, block_dim=256), FpsPlan("lane", bucket=64, group=4, block_dim=256)]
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
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--device", default=None)
    p.add_argument("--clouds", type=int, default=None)
    p.add_argument("--points", type=int, default=61200)
    p.add_argument("--budget", type=float, default=45.0, help="seconds for the sweep (settings past it are skipped)")
    p.add_argument("--cloud", choices=("surface", "fused"), default="surface")
    a = p.parse_args(argv)
    run(a.clouds, a.device, budget_s=a.budget, points=a.points, cloud=a.cloud)


if __name__ == "__main__":
    main()
