"""Fuse + crop of synthetic R1Pro frames (downsample 4: 61,200 points a frame), the seed's torch
path against warp-obs in one process.

    python -m warp_obs.bench.fused [--frames N] [--device D]
"""

from __future__ import annotations

import argparse

import torch

import warp_obs as wo
from warp_obs import _plans
from warp_obs.kernels import pointcloud as kpc

from . import reference as ref
from .common import (PCD_RANGE, back_to_back_time, best_device, device_name, graph_time, r1pro_intrinsics, report,
                     setting, synthetic_r1pro_obs, timeit)


def run(frames: int | None = None, device: str | None = None, repeats: int = 10) -> list[str]:
    dev = torch.device(device) if device else best_device()
    frames = frames or (500 if dev.type == "cuda" else 20)
    obs = synthetic_r1pro_obs(frames, dev)
    intr = r1pro_intrinsics()
    wo.warmup((wo._torch.wp_device(dev),))
    # same result first: the benchmark times equal work
    a = ref.process_fused_point_cloud(obs, intr, PCD_RANGE)
    b = wo.process_fused_point_cloud(obs, intr, PCD_RANGE)
    # a point on a face of the box may be kept by one side only (float rounding of the box
    # test): count those, and take the error over the points both keep
    keep_a, keep_b = a.abs().sum(-1) > 0, b.abs().sum(-1) > 0
    flips = int((keep_a != keep_b).sum())
    both = keep_a & keep_b
    err = (a - b)[both].abs().max().item() if both.any() else 0.0
    kept = keep_b.float().mean().item()
    t_ref = timeit(lambda: ref.process_fused_point_cloud(obs, intr, PCD_RANGE), dev, repeats)
    t_ours = timeit(lambda: wo.process_fused_point_cloud(obs, intr, PCD_RANGE), dev, repeats)
    with _plans.disabled():  # the same call run in full every time (no replay)
        t_full = timeit(lambda: wo.process_fused_point_cloud(obs, intr, PCD_RANGE), dev, repeats)
    moved = sum(t.numel() * t.element_size() for t in obs.values()) + b.numel() * 4
    extra = (f" | {frames} frames on {device_name(dev)}, "
             f"{b.shape[-2]} pts/frame, {kept:.0%} in range, max |ref - ours| {err:.2e} over the points both keep, "
             f"{flips} of {keep_a.numel()} points kept by one side only, {moved / t_ours / 1e9:.0f} GB/s "
             f"(memory floor {moved / 1e9:.2f} GB); run in full every call {t_full * 1e3:.3f} ms")
    if dev.type == "cuda":
        # a batch job's rate: the next call's host work overlaps this call's kernels
        t_b2b = back_to_back_time(lambda: wo.process_fused_point_cloud(obs, intr, PCD_RANGE), dev)
        extra += f"; back to back {t_b2b * 1e3:.3f} ms a call"
        try:
            t_graph = graph_time(lambda: wo.process_fused_point_cloud(obs, intr, PCD_RANGE), dev, repeats)
            extra += f"; replayed as a CUDA graph {t_graph * 1e3:.3f} ms (no host work)"
        except Exception as exc:  # the benchmark reports, whatever breaks
            extra += f"; CUDA graph capture FAILED ({type(exc).__name__}: {exc})"
    lines = [report("fuse+crop", t_ref, t_ours, extra)]
    if dev.type == "cuda":
        lines.append(pose_check_order(obs, intr, b, dev, repeats))
        lines.append(pixels_per_thread_sweep(obs, intr, b, dev, repeats))
    return lines


def pose_check_order(obs, intr, want, dev, repeats, rounds=5) -> str:
    """One call timed alone with the pose check on a side stream after the launches (the
    default) and before them on torch's stream (``pc.CHECK_ON_SIDE_STREAM = False``, session
    20's order), alternated ``rounds`` times; the medians, and whether the clouds are equal."""
    from warp_obs import pointcloud as pc

    times = {True: [], False: []}
    same = True
    call = lambda: wo.process_fused_point_cloud(obs, intr, PCD_RANGE)  # noqa: E731
    for _ in range(rounds):
        for side in (True, False):
            with setting(pc, "CHECK_ON_SIDE_STREAM", side):
                same = same and torch.equal(call(), want)
                times[side].append(timeit(call, dev, repeats))
    med = {side: sorted(v)[len(v) // 2] for side, v in times.items()}
    line = (f"fuse+crop, one call alone, by where the pose check runs ({rounds} alternations, medians): "
            f"side stream after the launches {med[True] * 1e3:.3f} ms; torch's stream before them "
            f"{med[False] * 1e3:.3f} ms; clouds {'equal' if same else 'DIFFERENT'}")
    print(line, flush=True)
    return line


def pixels_per_thread_sweep(obs, intr, want, dev, repeats, choices=(1, 2, 4, 8)) -> str:
    """The depth kernels with each CUDA thread taking 1, 2, 4, 8 pixels of its row
    (``kpc.CUDA_PIXELS_PER_THREAD``): a call, its graph replay (the kernels alone), and whether the
    cloud equals the default's bit for bit."""
    saved = kpc.CUDA_PIXELS_PER_THREAD
    parts = []
    try:
        for per in choices:
            kpc.CUDA_PIXELS_PER_THREAD = per
            call = lambda: wo.process_fused_point_cloud(obs, intr, PCD_RANGE)  # noqa: E731
            same = torch.equal(call(), want)
            t = timeit(call, dev, repeats)
            g = graph_time(call, dev, repeats)
            parts.append(f"{per}: {t * 1e3:.3f} ms a call, graph {g * 1e3:.3f} ms, {'equal' if same else 'DIFFERENT'}")
    finally:
        kpc.CUDA_PIXELS_PER_THREAD = saved
    line = f"fuse+crop by pixels a CUDA thread (default {saved}): " + "; ".join(parts)
    print(line, flush=True)
    return line


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--frames", type=int, default=None)
    p.add_argument("--device", default=None)
    p.add_argument("--repeats", type=int, default=10)
    a = p.parse_args(argv)
    run(a.frames, a.device, a.repeats)


if __name__ == "__main__":
    main()
