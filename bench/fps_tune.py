"""Farthest point sampling launch parameters: bucket size, buckets per super-bucket, refresh
chunk (0: a lane refreshes its whole bucket; > 0: the block refreshes together, kernels/fps_coop.py)
and block size, on 500 (CUDA) or 1 (CPU) clouds of 61,200 points -> 4,096. Prints one line a setting and
the time of the set-up (Morton sort, bucket boxes) apart from the greedy loop. Indices must not
depend on the setting; each line says whether they equal the default's.

    python -m warp_obs.bench.fps_tune [--device D] [--clouds B]
"""

from __future__ import annotations

import argparse
import itertools
import time

import numpy as np
import torch

import warp_obs as wo
from warp_obs.kernels import fps as kfps

from .common import best_device, timeit
from .downsample import surface_cloud


def run(clouds: int | None = None, device: str | None = None, repeats: int = 3, budget_s: float = 45.0) -> list[str]:
    dev = torch.device(device) if device else best_device()
    wo.warmup((wo._torch.wp_device(dev),))
    B = clouds or (500 if dev.type == "cuda" else 1)
    N, M = 61200, 4096
    base = torch.tensor(np.stack([surface_cloud(N, s) for s in range(min(B, 16))]), device=dev)
    g = torch.Generator(device=dev).manual_seed(0)
    xyz = base[torch.arange(B, device=dev) % base.shape[0]]
    xyz = (xyz + 1e-3 * torch.randn(xyz.shape, generator=g, device=dev)).contiguous()
    key = "cpu" if dev.type == "cpu" else "cuda"
    defaults = (kfps.LAYOUT[key], kfps.BLOCK_DIM)
    ref_idx = wo.farthest_point_sampling(xyz, M, random_start=False)
    lines = []
    if dev.type == "cuda":
        grid = [(16, 16, 0, 256), (64, 4, 0, 256)]
        grid += [(b, g, c, k) for b, g, c, k in itertools.product((32, 64, 128), (4, 8), (4, 8), (128, 256))]
    else:
        grid = [(b, g, 0, 256) for b, g in itertools.product((8, 16, 32), (16, 32, 64))] + [(32, 8, 4, 256)]
    t_end = time.perf_counter() + budget_s
    try:
        for bucket, group, chunk, block in grid:
            if time.perf_counter() > t_end:
                break
            kfps.LAYOUT[key], kfps.BLOCK_DIM = (bucket, group, chunk), block
            t = timeit(lambda: wo.farthest_point_sampling(xyz, M, random_start=False), dev, repeats, warmup=1)
            same = torch.equal(wo.farthest_point_sampling(xyz, M, random_start=False), ref_idx)
            line = (f"FPS {B} x {N} -> {M} on {dev}: bucket {bucket}, group {group}, chunk {chunk}, block {block}: "
                    f"{t * 1e3:.2f} ms, indices {'equal' if same else 'DIFFER'}")
            print(line, flush=True)
            lines.append(line)
    finally:
        kfps.LAYOUT[key], kfps.BLOCK_DIM = defaults
    # set-up alone: everything but the greedy loop (num_points = 1 leaves one step)
    t1 = timeit(lambda: wo.farthest_point_sampling(xyz, 1, random_start=False), dev, repeats, warmup=1)
    line = f"FPS set-up (Morton sort, gather, boxes) + one step, {B} x {N}: {t1 * 1e3:.2f} ms"
    print(line, flush=True)
    return lines + [line]


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--device", default=None)
    p.add_argument("--clouds", type=int, default=None)
    p.add_argument("--budget", type=float, default=45.0, help="seconds for the sweep (settings past it are skipped)")
    a = p.parse_args(argv)
    run(a.clouds, a.device, budget_s=a.budget)


if __name__ == "__main__":
    main()
