"""Fuse + crop of synthetic R1Pro frames (downsample 4: 61,200 points a frame),
``process_fused_point_cloud`` against the seed's torch path (bench/reference.py) in one process,
their clouds compared first (the error over the points both keep, the points one side drops).
On CUDA also the calls back to back (a batch job's rate) and replayed as a CUDA graph (the
kernels without the call's host work).

    python -m warp_obs.bench.fused [--frames 500] [--device D] [--record [PATH]]
"""

from __future__ import annotations

import argparse

import torch

import warp_obs as wo

from . import reference as ref
from .common import (PCD_RANGE, add_record_arg, back_to_back_time, best_device, device_name, graph_time,
                     r1pro_intrinsics, record, record_path, report, synthetic_r1pro_obs, timeit)


def run(frames: int | None = None, device: str | None = None, repeats: int = 10, record_to=None) -> list[str]:
    """The benchmark's lines; ``record_to``: a results file to append its figures to (None: none)."""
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
    moved = sum(t.numel() * t.element_size() for t in obs.values()) + b.numel() * 4
    extra = (f" | {frames} frames on {device_name(dev)}, "
             f"{b.shape[-2]} pts/frame, {kept:.0%} in range, max |ref - ours| {err:.2e} over the points both keep, "
             f"{flips} of {keep_a.numel()} points kept by one side only, {moved / t_ours / 1e9:.0f} GB/s "
             f"(memory floor {moved / 1e9:.2f} GB)")
    others = {}
    if dev.type == "cuda":
        # a batch job's rate: the next call's host work overlaps this call's kernels
        others["back to back"] = back_to_back_time(lambda: wo.process_fused_point_cloud(obs, intr, PCD_RANGE), dev)
        extra += f"; back to back {others['back to back'] * 1e3:.3f} ms a call"
        try:
            others["CUDA graph"] = graph_time(lambda: wo.process_fused_point_cloud(obs, intr, PCD_RANGE), dev,
                                              repeats)
            extra += f"; replayed as a CUDA graph {others['CUDA graph'] * 1e3:.3f} ms (no host work)"
        except Exception as exc:  # the benchmark reports, whatever breaks
            extra += f"; CUDA graph capture FAILED ({type(exc).__name__}: {exc})"
    lines = [report("fuse+crop", t_ref, t_ours, extra)]
    if record_to is not None:
        record("fuse+crop", dict(frames=frames, points_per_frame=b.shape[-2]), t_ref, t_ours, path=record_to,
               reference_name="the seed's torch path", extra=others, device=dev)
    return lines


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--frames", type=int, default=None)
    p.add_argument("--device", default=None)
    p.add_argument("--repeats", type=int, default=10)
    add_record_arg(p)
    a = p.parse_args(argv)
    run(a.frames, a.device, a.repeats, record_to=record_path(a.record))


if __name__ == "__main__":
    main()
