"""One FPS run of the online cloud (1 x 172,800 -> 4,096) on each split kernel, for Nsight
Compute: the planner's plan (the rounds kernel) and the grid kernel on as many blocks, where a
round's cost stands beside a pick's. On a GPU node:

    ncu --profile-from-start off --section SpeedOfLight --section WarpStateStats \\
        -k "regex:fps_rounds|fps_grid" python bench/tools/profile_rounds.py

Only the calls between ``cudaProfilerStart`` and ``cudaProfilerStop`` are profiled.
"""

from __future__ import annotations

import torch

import warp_obs as wo
from warp_obs.demo.obs import PCD_RANGE, r1pro_intrinsics, synthetic_r1pro_obs
from warp_obs.downsample import fps_plan, run_fps
from warp_obs.kernels.fps.plan import FpsPlan


def main() -> None:
    dev = torch.device("cuda")
    wo.warmup((wo._torch.wp_device(dev),))
    ratios = {"head": 3, "left_wrist": 2, "right_wrist": 2}
    obs = synthetic_r1pro_obs(1, dev, downsample_ratio=ratios)
    xyz = wo.process_fused_point_cloud(obs, r1pro_intrinsics(ratios), PCD_RANGE)[..., 3:].contiguous()
    B, N, _ = xyz.shape
    plan = fps_plan(B, N, dev)
    start = torch.zeros(B, dtype=torch.int64, device=dev)
    plans = list(dict.fromkeys([plan, FpsPlan("rounds", blocks=plan.blocks), FpsPlan("grid", blocks=plan.blocks)]))
    for p in plans:  # compile and allocate: not profiled
        run_fps(xyz, 4096, start, p)
    torch.cuda.synchronize()
    torch.cuda.profiler.start()
    for p in plans:
        run_fps(xyz, 4096, start, p)
    torch.cuda.synchronize()
    torch.cuda.profiler.stop()
    print("profiled:", *plans, sep="\n  ")


if __name__ == "__main__":
    main()
