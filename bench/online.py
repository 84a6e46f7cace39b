"""The online policy step: one observation of the three R1Pro cameras at 240 x 240 (172,800
points) fused, cropped and reduced to 4,096 points by exact FPS, as a policy calls
``process_fused_point_cloud(..., pcd_num_points=4096, use_fps=True)`` on every step; and FPS
alone for B = 1 and B = 8 clouds of 61,200 points. The reference is torch_cluster.fps (the
seed's FPS) where importable, else the plain batched torch FPS of ``bench/reference.py``.

    python -m warp_obs.bench.online [--device D] [--torch-cluster-src DIR] [--record [PATH]]
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import torch

import warp_obs as wo
from warp_obs.downsample import fps_plan, run_fps
from warp_obs.kernels.fps import grid as kgrid
from warp_obs.kernels.fps import plan as kplan
from warp_obs.kernels.fps.plan import FpsPlan

from . import reference as ref
from .common import (PCD_RANGE, add_record_arg, best_device, device_name, graph_time, r1pro_intrinsics, record,
                     record_path, report, synthetic_r1pro_obs, timeit)
from .downsample import _torch_cluster_fps


def _ref_fps_time(xyz: torch.Tensor, M: int, dev: torch.device, repeats: int,
                  tc=None) -> tuple[str, float, torch.Tensor]:
    """The reference's name, seconds and (plain torch FPS) indices: ``tc`` (torch_cluster.fps)
    where given, else the plain batched torch FPS."""
    B, N, _ = xyz.shape
    if tc is not None:
        flat = xyz.reshape(-1, 3)
        batch = torch.arange(B, device=dev).repeat_interleave(N)
        t = timeit(lambda: tc(flat, batch, ratio=M / N, random_start=False), dev, repeats, warmup=1)
        return "torch_cluster.fps", t, None
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)
    t0 = time.perf_counter()
    idx = ref.fps_torch(xyz, M)
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)
    return "plain torch FPS", time.perf_counter() - t0, idx


def _plan_note(xyz: torch.Tensor, M: int, dev: torch.device, repeats: int) -> str:
    """Which FPS kernel ran, and on CUDA for a split plan (grid, rounds) its other forms' times
    beside it (the other split kernel on as many blocks, the grid kernel's slices in registers or
    memory) and the one-block-a-cloud kernel's."""
    B, N, _ = xyz.shape
    plan = fps_plan(B, N, dev)
    note = f"; FPS kernel {plan.kernel}" + (f" ({plan.blocks} blocks a cloud"
                                             f"{', slices in registers' if plan.resident else ''})"
                                             if plan.split else "")
    if plan.split:
        start = torch.zeros(B, dtype=torch.int64, device=dev)

        def timed(label: str, p) -> str:
            t = timeit(lambda: run_fps(xyz, M, start, p), dev, repeats, warmup=1)
            return f"{label} {t * 1e3:.2f} ms"

        grid = plan if plan.kernel == "grid" else FpsPlan("grid", blocks=plan.blocks)
        if plan.kernel == "grid":
            note += ", " + timed("the rounds kernel", FpsPlan("rounds", blocks=plan.blocks))
        else:
            note += ", " + timed("the grid kernel", grid)
        # the grid kernel's other form, where it can run: slices in memory or in registers
        if grid.resident or kgrid.fits_registers(N, grid.blocks):
            note += ", " + timed(f"the grid kernel, slices in {'memory' if grid.resident else 'registers'}",
                                 dataclasses.replace(grid, resident=not grid.resident))
        one = timeit(lambda: run_fps(xyz, M, start, kplan.CUDA_PLAN), dev, repeats, warmup=1)
        note += f", one block a cloud {one * 1e3:.2f} ms"
    return note


def run(frames: int | None = None, device: str | None = None, repeats: int = 10, record_to=None,
        torch_cluster_src: str | None = None) -> list[str]:
    """The benchmark's lines; ``record_to``: a results file to append its figures to (None: none);
    ``torch_cluster_src``: torch_cluster's sdist for its FPS where it is not installed."""
    dev = torch.device(device) if device else best_device()
    tc = _torch_cluster_fps(torch_cluster_src)
    wo.warmup((wo._torch.wp_device(dev),))
    M = 4096
    lines = []
    # 1 x 3 cameras at 240 x 240: head 720 / 3, wrists 480 / 2
    ratios = {"head": 3, "left_wrist": 2, "right_wrist": 2}
    obs = synthetic_r1pro_obs(1, dev, downsample_ratio=ratios)
    intr = r1pro_intrinsics(ratios)
    full = wo.process_fused_point_cloud(obs, intr, PCD_RANGE)
    xyz = full[..., 3:].contiguous()
    N = xyz.shape[-2]
    step = timeit(lambda: wo.process_fused_point_cloud(obs, intr, PCD_RANGE, pcd_num_points=M, use_fps=True,
                                                       random_start=False), dev, repeats, warmup=2)
    fps_only = timeit(lambda: wo.farthest_point_sampling(xyz, M, random_start=False), dev, repeats, warmup=2)
    name, t_ref, idx = _ref_fps_time(xyz, M, dev, repeats, tc)
    others = {"FPS alone": fps_only}
    extra = (f" | 1 x {N} -> {M} on {device_name(dev)}; FPS alone {fps_only * 1e3:.2f} ms "
             f"({t_ref / fps_only:.1f}x {name}){_plan_note(xyz, M, dev, repeats)}")
    if idx is not None:
        same = torch.equal(idx, wo.farthest_point_sampling(xyz, M, random_start=False))
        extra += f", indices {'equal' if same else 'DIFFER'}"
    if dev.type == "cuda":
        try:
            t_graph = others["CUDA graph"] = graph_time(
                lambda: wo.process_fused_point_cloud(obs, intr, PCD_RANGE, pcd_num_points=M, use_fps=True,
                                                     random_start=False), dev, repeats)
            extra += f"; the step replayed as a CUDA graph {t_graph * 1e3:.2f} ms"
        except Exception as exc:  # the benchmark reports, whatever breaks
            extra += f"; CUDA graph capture FAILED ({type(exc).__name__}: {exc})"
    lines.append(report(f"online step (fuse + crop + FPS) vs {name}", t_ref, step, extra))
    if record_to is not None:
        record("online step", dict(clouds=1, points=N, num=M), t_ref, step, path=record_to, reference_name=name,
               extra=others, device=dev)
    # FPS alone on B = 1 and B = 8 fused R1Pro frames at 1/4 resolution
    for B in (1, 8):
        obs = synthetic_r1pro_obs(B, dev, seed=B)
        xyz = wo.process_fused_point_cloud(obs, r1pro_intrinsics(), PCD_RANGE)[..., 3:].contiguous()
        ours = timeit(lambda: wo.farthest_point_sampling(xyz, M, random_start=False), dev, repeats, warmup=2)
        name, t_ref, idx = _ref_fps_time(xyz, M, dev, max(2, repeats // 3), tc)
        extra = f" | {B} x {xyz.shape[-2]} -> {M} on {device_name(dev)}{_plan_note(xyz, M, dev, repeats)}"
        if idx is not None:
            same = torch.equal(idx, wo.farthest_point_sampling(xyz, M, random_start=False))
            extra += f", indices {'equal' if same else 'DIFFER'}"
        lines.append(report(f"FPS B={B} vs {name}", t_ref, ours, extra))
        if record_to is not None:
            record("fps small batch", dict(clouds=B, points=xyz.shape[-2], num=M), t_ref, ours, path=record_to,
                   reference_name=name, device=dev)
    return lines


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--device", default=None)
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--torch-cluster-src", default=None, metavar="DIR",
                   help="torch_cluster's sdist: its FPS operator built from it where torch_cluster is not installed")
    add_record_arg(p)
    a = p.parse_args(argv)
    run(None, a.device, a.repeats, record_to=record_path(a.record), torch_cluster_src=a.torch_cluster_src)


if __name__ == "__main__":
    main()
