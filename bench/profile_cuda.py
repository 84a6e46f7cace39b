"""One call of each batch kernel the H100 goals name, for Nsight Compute (``ncu``) to profile:
fuse + crop, random sampling (candidates, then the counting sort, and the shared-memory sort
it replaced), the segmentation lookup and block FPS. bench/gpu_session.sh runs

    ncu --profile-from-start off --section SpeedOfLight -k "regex:fuse_depth|..." python -m warp_obs.bench.profile_cuda

Only the calls between ``cudaProfilerStart`` and ``cudaProfilerStop`` are profiled: the
first call of each, which compiles and allocates, runs before. ``--fps-only C M``: block FPS alone,
on C fused frames to M points (C = 500 as the batch runs: its clouds then live in DRAM, not L2).
"""

from __future__ import annotations

import argparse

import torch

import warp_obs as wo
from warp_obs.downsample import run_fps, sample_without_replacement
from warp_obs.kernels import fps_plan as kplan

from .common import PCD_RANGE, r1pro_intrinsics, synthetic_r1pro_obs
from .segmentation import _ids


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--fps-only", type=int, nargs=2, metavar=("CLOUDS", "POINTS"), default=None)
    a = p.parse_args(argv)
    dev = torch.device("cuda")
    wo.warmup((wo._torch.wp_device(dev),))
    obs = synthetic_r1pro_obs(500, dev)
    intr = r1pro_intrinsics()
    fused = wo.process_fused_point_cloud(obs, intr, PCD_RANGE)
    if a.fps_only:
        clouds, m = a.fps_only
        xyz = fused[:clouds, :, 3:].contiguous()
        start = torch.zeros(clouds, dtype=torch.int64, device=dev)
        _profile([lambda: run_fps(xyz, m, start, kplan.CUDA_PLAN)])
        return
    ids = _ids(500, 180, 180, 40, dev)
    mapping = {i: f"/World/scene_0/cat{i % 7}_model_{i}/visual_mesh_0" for i in range(2, 42)}
    xyz = fused[:16, :, 3:].contiguous()  # FPS: 16 clouds, so that ncu's replays stay short
    start = torch.zeros(16, dtype=torch.int64, device=dev)
    ops = [
        lambda: wo.process_fused_point_cloud(obs, intr, PCD_RANGE),
        lambda: wo.downsample_pcd(fused, 4096, use_fps=False, seed=0),  # candidates + counting sort
        lambda: sample_without_replacement(500, 61200, 4096, 0, dev, sort="tile"),  # the shared-memory sort
        lambda: sample_without_replacement(500, 61200, 4096, 0, dev, sort="fused"),  # the one-launch sample
        lambda: wo.instance_to_semantic(ids, mapping, list(range(42))),
        lambda: run_fps(xyz, 4096, start, kplan.CUDA_PLAN),  # the 500-cloud kernel, as 500 clouds run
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
