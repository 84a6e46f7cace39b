"""One call of each batch kernel the H100 goals name, for Nsight Compute (``ncu``) to profile:
fuse + crop, the random sample (the one-launch kernel with its gather, then the indices alone,
as ``process_fused_point_cloud`` asks them), the segmentation lookup and FPS as a batch of
clouds runs it. From the checkout's root:

    ncu --profile-from-start off --section SpeedOfLight -k "regex:fuse_depth|sample_sorted|lookup_ids|fps" \\
        python bench/tools/profile_cuda.py

Only the calls between ``cudaProfilerStart`` and ``cudaProfilerStop`` are profiled: the first
call of each, which compiles and allocates, runs before. ``--fps-only C M``: FPS alone, on C
fused frames to M points (C = 500 as the batch runs: its clouds then live in DRAM, not L2).
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

import warp_obs as wo
from warp_obs.demo.obs import PCD_RANGE, r1pro_intrinsics, synthetic_r1pro_obs
from warp_obs.downsample import fps_plan, run_fps, sample_without_replacement

CLOUDS = 500  # the batch the goals name: FPS runs the plan of this many clouds


def _ids(frames: int, H: int, W: int, n_ids: int, device: torch.device) -> torch.Tensor:
    # instance ids in 12 x 12 patches, as bench/segmentation.py times them
    coarse = np.random.default_rng(0).integers(0, n_ids + 2, size=(frames, H // 12 + 1, W // 12 + 1))
    return torch.tensor(np.repeat(np.repeat(coarse, 12, 1), 12, 2)[:, :H, :W], dtype=torch.int64, device=device)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--fps-only", type=int, nargs=2, metavar=("CLOUDS", "POINTS"), default=None)
    a = p.parse_args(argv)
    dev = torch.device("cuda")
    wo.warmup((wo._torch.wp_device(dev),))
    obs = synthetic_r1pro_obs(CLOUDS, dev)
    intr = r1pro_intrinsics()
    fused = wo.process_fused_point_cloud(obs, intr, PCD_RANGE)
    B, N = fused.shape[:2]
    plan = fps_plan(CLOUDS, N, dev)
    if a.fps_only:
        clouds, m = a.fps_only
        xyz = fused[:clouds, :, 3:].contiguous()
        start = torch.zeros(clouds, dtype=torch.int64, device=dev)
        _profile([lambda: run_fps(xyz, m, start, plan)])
        return
    ids = _ids(CLOUDS, 180, 180, 40, dev)
    mapping = {i: f"/World/scene_0/cat{i % 7}_model_{i}/visual_mesh_0" for i in range(2, 42)}
    xyz = fused[:16, :, 3:].contiguous()  # FPS: 16 clouds, so that ncu's replays stay short
    start = torch.zeros(16, dtype=torch.int64, device=dev)
    ops = [
        lambda: wo.process_fused_point_cloud(obs, intr, PCD_RANGE),
        lambda: wo.downsample_pcd(fused, 4096, use_fps=False, seed=0),  # the sample with its gather
        lambda: sample_without_replacement(B, N, 4096, 0, dev),  # the indices alone
        lambda: wo.instance_to_semantic(ids, mapping, list(range(42))),
        lambda: run_fps(xyz, 4096, start, plan),  # the batch's FPS kernel, on 16 of its clouds
    ]
    _profile(ops)


def _profile(ops) -> None:
    for op in ops:  # compile, allocate, fill the table cache: not profiled
        op()
    torch.cuda.synchronize()
    torch.cuda.profiler.start()
    for op in ops:
        op()
    torch.cuda.synchronize()
    torch.cuda.profiler.stop()


if __name__ == "__main__":
    main()
