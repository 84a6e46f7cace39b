"""One FPS run of the online cloud (1 x 172,800 -> 4,096) on each grid exchange the planner
weighs, for Nsight Compute: where a rounds round spends its ~19 us (H100, session 8) against
a key step's ~2.8 us. bench/gpu_session.sh runs

    ncu --profile-from-start off --section SpeedOfLight --section WarpStateStats \
        -k "regex:fps_rounds|fps_grid|fps_warp" python -m warp_obs.bench.profile_rounds

Only the calls between ``cudaProfilerStart`` and ``cudaProfilerStop`` are profiled.
"""

from __future__ import annotations

import dataclasses

import torch

import warp_obs as wo
from warp_obs.downsample import fps_plan, run_fps
from warp_obs.kernels import fps_rounds

from .common import PCD_RANGE, r1pro_intrinsics, synthetic_r1pro_obs


def main() -> None:
    dev = torch.device("cuda")
    wo.warmup((wo._torch.wp_device(dev),))
    ratios = {"head": 3, "left_wrist": 2, "right_wrist": 2}
    obs = synthetic_r1pro_obs(1, dev, downsample_ratio=ratios)
    xyz = wo.process_fused_point_cloud(obs, r1pro_intrinsics(ratios), PCD_RANGE)[..., 3:].contiguous()
    B, N, _ = xyz.shape
    plan = fps_plan(B, N, dev)
    start = torch.zeros(B, dtype=torch.int64, device=dev)
    # every variant from the block picker's form: the warp picker and the loops of picks each
    # take only some polls (FpsPlan's checks)
    block = dataclasses.replace(plan, picker="block")
    plans = [plan, dataclasses.replace(block, picker="warp", poll="key_first"),
             dataclasses.replace(block, poll="key_first"),
             dataclasses.replace(block, poll="volatile", picks=fps_rounds.LOOP_PICKS),
             dataclasses.replace(block, exchange="key", poll="volatile")]
    plans = list(dict.fromkeys(plans))  # the planner's own plan once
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
