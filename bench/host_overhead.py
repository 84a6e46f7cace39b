"""Host work per call: ``process_fused_point_cloud`` on one tiny frame (three cameras of 12 x 12
or 9 x 9 pixels, where the kernels take next to nothing), the seed's torch path against
warp-obs, medians of ``common.timeit``'s per-call timings. A call of a known structure replays
its recorded launches (warp_obs/_plans.py); the same call run in full every time is printed
beside. On CUDA each call is timed with events around it and synchronised, so the Python before
its launches counts: the figure is a policy step's fixed cost; the CUDA-graph line is the same
call replayed. A second line does the same for the frame randomly sampled to 64 points.

    python -m warp_obs.bench.host_overhead [--device D] [--calls N] [--record [PATH]]
"""

from __future__ import annotations

import argparse

import torch

import warp_obs as wo
from warp_obs import _plans

from . import reference as ref
from .common import (PCD_RANGE, add_record_arg, best_device, device_name, graph_time, r1pro_intrinsics, record,
                     record_path, report, synthetic_r1pro_obs, timeit)

RATIOS = {"head": 80, "left_wrist": 40, "right_wrist": 40}


def run(frames: int | None = None, device: str | None = None, calls: int = 200, record_to=None) -> list[str]:
    # frames: unused (one tiny frame is the point), accepted as every benchmark's run();
    # record_to: a results file to append the figures to (None: none)
    dev = torch.device(device) if device else best_device()
    wo.warmup((wo._torch.wp_device(dev),))
    obs = synthetic_r1pro_obs(1, dev, downsample_ratio=RATIOS)
    intr = r1pro_intrinsics(RATIOS)
    pixels = sum(v.numel() for k, v in obs.items() if "depth" in k)
    lines = [_line("fuse + crop, host work per call", obs, intr, dev, calls,
                   f"1 frame of {pixels} pixels on {device_name(dev)}; ", record_to)]
    # the same frame randomly sampled to 64 points: a replay on CUDA (the one-launch sample); on the
    # CPU torch's sort of the candidates sits between the launches, so it runs in full there too
    lines.append(_line("fuse + crop + random sampling to 64, host work per call", obs, intr, dev, calls, "",
                       record_to, pcd_num_points=64, use_fps=False))
    return lines


def _line(label: str, obs, intr, dev: torch.device, calls: int, note: str, record_to=None, **kw) -> str:
    """One call's host work: the seed's path, warp-obs (replayed), warp-obs run in full every
    call and, on CUDA, replayed as a CUDA graph."""
    ours = {"seed": 0, **kw} if kw else {}
    t_ref = timeit(lambda: ref.process_fused_point_cloud(obs, intr, PCD_RANGE, **kw), dev, calls)
    t_ours = timeit(lambda: wo.process_fused_point_cloud(obs, intr, PCD_RANGE, **ours), dev, calls)
    with _plans.disabled():  # the same call run in full every time (no replay)
        t_full = timeit(lambda: wo.process_fused_point_cloud(obs, intr, PCD_RANGE, **ours), dev, calls)
    extra = f" | {note}run in full every call (no replay) {t_full * 1e3:.3f} ms"
    others = {}
    if dev.type == "cuda":
        t_graph = others["CUDA graph"] = graph_time(lambda: wo.process_fused_point_cloud(obs, intr, PCD_RANGE, **ours),
                                                    dev, 20)
        extra += f"; replayed as a CUDA graph {t_graph * 1e6:.0f} us"
    if record_to is not None:
        record("host overhead", dict(pcd_num_points=kw.get("pcd_num_points")), t_ref, t_ours, path=record_to,
               reference_name="the seed's torch path", extra=others, device=dev)
    return report(label, t_ref, t_ours, extra)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--device", default=None)
    p.add_argument("--calls", type=int, default=200)
    add_record_arg(p)
    a = p.parse_args(argv)
    run(None, a.device, a.calls, record_to=record_path(a.record))


if __name__ == "__main__":
    main()
