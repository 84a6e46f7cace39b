"""The online policy step: one observation of the three R1Pro cameras at 240 x 240 (172,800
points) fused, cropped and reduced to 4,096 points by exact FPS, as a policy calls
``process_fused_point_cloud(..., pcd_num_points=4096, use_fps=True)`` on every step; and FPS
alone for B = 1 and B = 8 clouds of 61,200 points. The reference is torch_cluster.fps (the
seed's FPS) where importable, else the plain batched torch FPS of ``bench/reference.py``.

    python -m warp_obs.bench.online [--device D]
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import torch

import warp_obs as wo
from warp_obs.downsample import fps_plan, run_fps
from warp_obs.kernels import fps_grid as kgrid
from warp_obs.kernels import fps_plan as kplan

from . import reference as ref
from .common import (PCD_RANGE, best_device, device_name, graph_time, r1pro_intrinsics, report,
                     synthetic_r1pro_obs, timeit)
from .downsample import _torch_cluster_fps


def _ref_fps_time(xyz: torch.Tensor, M: int, dev: torch.device, repeats: int) -> tuple[str, float, torch.Tensor]:
    B, N, _ = xyz.shape
    tc = _torch_cluster_fps()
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


def _variant(plan, **changes):
    """``plan`` with ``changes``, or None where FpsPlan has no such kernel (its checks)."""
    try:
        return dataclasses.replace(plan, **changes)
    except ValueError:
        return None


def _plan_note(xyz: torch.Tensor, M: int, dev: torch.device, repeats: int) -> str:
    """Which FPS kernel ran, and on CUDA its other forms' times beside it (the block picker's,
    slices in registers or memory, the other polls and exchanges) and the one-block-a-cloud
    kernel's."""
    B, N, _ = xyz.shape
    plan = fps_plan(B, N, dev)
    note = f"; FPS kernel {plan.kernel}" + (f" ({plan.blocks} blocks a cloud"
                                             f"{', slices in registers' if plan.resident else ''}"
                                             f"{', the warp picks' if plan.picker == 'warp' else ''})"
                                             if plan.kernel == "grid" else "")
    if plan.kernel == "grid":
        start = torch.zeros(B, dtype=torch.int64, device=dev)

        def timed(label: str, p) -> str:
            if p is None or p == plan:
                return ""
            t = timeit(lambda: run_fps(xyz, M, start, p), dev, repeats, warmup=1)
            return f"{label} {t * 1e3:.2f} ms"

        # the warp picker takes only some forms: the others are weighed on the block picker's
        base = plan
        if plan.picker == "warp":
            base = dataclasses.replace(plan, picker="block")
            note += ", " + timed("the block picks", base)
        # the grid kernel's other form, where it can run: slices in memory or in registers
        if base.resident or kgrid.fits_registers(N, base.blocks):
            part = timed(f"slices in {'memory' if base.resident else 'registers'}",
                         _variant(base, resident=not base.resident))
            note += f", {part}" if part else ""
        # the same plan with the slots polled the other way (atomics or volatile loads)
        for poll in kgrid.POLLS:
            part = timed(f"slots polled {poll}", _variant(base, poll=poll)) if poll != base.poll else ""
            note += f", {part}" if part else ""
        # the same plan with the blocks exchanging their points or their keys alone
        for exchange in kplan.EXCHANGES:
            if exchange == base.exchange:
                continue
            part = timed(f"exchange {exchange}", _variant(base, exchange=exchange))
            note += f", {part}" if part else ""
            for poll in kgrid.POLLS:
                if poll != base.poll:
                    part = timed(f"polled {poll}", _variant(base, exchange=exchange, poll=poll))
                    note += f" ({part})" if part else ""
        one = timeit(lambda: run_fps(xyz, M, start, kplan.CUDA_PLAN), dev, repeats, warmup=1)
        note += f", one block a cloud {one * 1e3:.2f} ms"
    return note


def run(frames: int | None = None, device: str | None = None, repeats: int = 10) -> list[str]:
    dev = torch.device(device) if device else best_device()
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
    name, t_ref, idx = _ref_fps_time(xyz, M, dev, repeats)
    extra = (f" | 1 x {N} -> {M} on {device_name(dev)}; FPS alone {fps_only * 1e3:.2f} ms "
             f"({t_ref / fps_only:.1f}x {name}){_plan_note(xyz, M, dev, repeats)}")
    if fps_plan(1, N, dev).exchange == "rounds":
        # the whole step again with the round's picks made the other way (FpsPlan.picker)
        own = kplan.ROUNDS_PICKER
        kplan.ROUNDS_PICKER = "warp" if own == "block" else "block"
        try:
            t_other = timeit(lambda: wo.process_fused_point_cloud(obs, intr, PCD_RANGE, pcd_num_points=M, use_fps=True,
                                                                  random_start=False), dev, repeats, warmup=2)
            same = torch.equal(wo.farthest_point_sampling(xyz, M, random_start=False), idx) if idx is not None else None
        finally:
            kplan.ROUNDS_PICKER = own
        extra += (f"; the step with the {'warp' if own == 'block' else 'block'} picker {t_other * 1e3:.2f} ms"
                  + ("" if same is None else f" (indices {'equal' if same else 'DIFFER'})"))
    if idx is not None:
        same = torch.equal(idx, wo.farthest_point_sampling(xyz, M, random_start=False))
        extra += f", indices {'equal' if same else 'DIFFER'}"
    if dev.type == "cuda":
        try:
            t_graph = graph_time(lambda: wo.process_fused_point_cloud(obs, intr, PCD_RANGE, pcd_num_points=M,
                                                                      use_fps=True, random_start=False), dev, repeats)
            extra += f"; the step replayed as a CUDA graph {t_graph * 1e3:.2f} ms"
        except Exception as exc:  # the benchmark reports, whatever breaks
            extra += f"; CUDA graph capture FAILED ({type(exc).__name__}: {exc})"
    lines.append(report(f"online step (fuse + crop + FPS) vs {name}", t_ref, step, extra))
    # FPS alone on B = 1 and B = 8 fused R1Pro frames at 1/4 resolution
    for B in (1, 8):
        obs = synthetic_r1pro_obs(B, dev, seed=B)
        xyz = wo.process_fused_point_cloud(obs, r1pro_intrinsics(), PCD_RANGE)[..., 3:].contiguous()
        ours = timeit(lambda: wo.farthest_point_sampling(xyz, M, random_start=False), dev, repeats, warmup=2)
        name, t_ref, idx = _ref_fps_time(xyz, M, dev, max(2, repeats // 3))
        extra = f" | {B} x {xyz.shape[-2]} -> {M} on {device_name(dev)}{_plan_note(xyz, M, dev, repeats)}"
        if idx is not None:
            same = torch.equal(idx, wo.farthest_point_sampling(xyz, M, random_start=False))
            extra += f", indices {'equal' if same else 'DIFFER'}"
        lines.append(report(f"FPS B={B} vs {name}", t_ref, ours, extra))
    return lines


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--device", default=None)
    p.add_argument("--repeats", type=int, default=10)
    a = p.parse_args(argv)
    run(None, a.device, a.repeats)


if __name__ == "__main__":
    main()
