"""The kernel timeline of one random-sampling call and one fuse + crop call on 500 R1Pro frames
(61,200 points each), from torch.profiler (CUPTI): each kernel's start, duration and the gap
before it. ncu times kernels one by one; this shows where a call's time goes between them.

    python bench/tools/profile_timeline.py [--device cuda] [--frames 500]
"""

from __future__ import annotations

import argparse
import functools

import torch
from torch.profiler import ProfilerActivity, profile

import warp_obs as wo
from warp_obs.bench.common import best_device, device_name
from warp_obs.demo.obs import PCD_RANGE, r1pro_intrinsics, synthetic_r1pro_obs


def timeline(fn, device: torch.device) -> list[tuple[str, float, float]]:
    """(name, start in us from the first kernel, duration in us) of every device event of one
    ``fn()`` after three warm-up calls; on the CPU, torch's own operators instead."""
    for _ in range(3):
        fn()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device.type == "cuda" else [])
    with profile(activities=activities) as prof:
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
    kind = torch.autograd.DeviceType.CUDA if device.type == "cuda" else torch.autograd.DeviceType.CPU
    events = sorted((e for e in prof.events() if e.device_type == kind), key=lambda e: e.time_range.start)
    if not events:
        return []
    t0 = events[0].time_range.start
    return [(e.name, e.time_range.start - t0, e.time_range.end - e.time_range.start) for e in events]


def report(label: str, events: list[tuple[str, float, float]]) -> str:
    if not events:
        return f"{label}: no device events recorded"
    span = max(start + dur for _, start, dur in events)
    busy = sum(dur for _, _, dur in events)
    lines = [f"{label}: {len(events)} events, span {span:.1f} us, busy {busy:.1f} us, idle {span - busy:.1f} us"]
    end = 0.0
    for name, start, dur in events:
        lines.append(f"  +{start:8.1f} us  gap {start - end:6.1f}  {dur:7.1f} us  {name[:90]}")
        end = max(end, start + dur)
    return "\n".join(lines)


def run(device: str | None = None, frames: int = 500) -> list[str]:
    dev = torch.device(device) if device else best_device()
    wo.warmup((wo._torch.wp_device(dev),))
    obs = synthetic_r1pro_obs(frames, dev)
    intr = r1pro_intrinsics()
    fused = wo.process_fused_point_cloud(obs, intr, PCD_RANGE)
    lines = [f"kernel timelines on {device_name(dev)}, {frames} frames"]
    for label, fn in (("random sampling to 4,096 (downsample_pcd)",
                       functools.partial(wo.downsample_pcd, fused, 4096, use_fps=False, seed=0)),
                      ("fuse + crop (process_fused_point_cloud)",
                       lambda: wo.process_fused_point_cloud(obs, intr, PCD_RANGE))):
        lines.append(report(label, timeline(fn, dev)))
        print(lines[-1], flush=True)
    return lines


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--device", default=None)
    p.add_argument("--frames", type=int, default=500)
    a = p.parse_args(argv)
    run(a.device, a.frames)


if __name__ == "__main__":
    main()
