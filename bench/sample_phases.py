"""The one-launch random sample (kernels/samplesort.py), step by step.

Kernels that stop after each of ``samplesort.PHASES`` (candidates, count, scatter, sort, gather)
are timed alone on the same scratch; a step's cost is the difference from the kernel before it
(the steps of a block a cloud run one after another, but the blocks of a wave overlap, so this
is the step's share of the launch, not its latency); the library's kernel after them (the
same code as the last, built in the library's module).

    python -m warp_obs.bench.sample_phases [--device cuda] [--clouds 500] [--points 61200] [--num 4096]
"""

from __future__ import annotations

import argparse

import torch

from warp_obs import _torch as tb
from warp_obs.bench.common import best_device, device_name, timeit
from warp_obs.downsample import sample_without_replacement
from warp_obs.kernels import bucketsort, samplesort
from warp_obs.kernels.pointcloud import vec6
from warp_obs.kernels.sampling import CAP


def run(device: str | None = None, clouds: int = 500, points: int = 61200, num: int = 4096,
        repeats: int = 10) -> list[str]:
    dev = torch.device(device) if device else best_device()
    B, N, M = clouds, points, num
    want = sample_without_replacement(B, N, M, 0, dev, sort="torch")
    scratch = [torch.empty((B, int(CAP)), dtype=torch.int64, device=dev),
               torch.empty((B, int(bucketsort.NB)), dtype=torch.int32, device=dev),
               torch.empty((B, int(CAP)), dtype=torch.int64, device=dev),
               torch.empty(B, dtype=torch.int64, device=dev),
               torch.empty((B, M), dtype=torch.int64, device=dev)]
    idx = scratch[-1]
    args = [tb.as_warp(a) for a in scratch]
    rows = torch.randn((B, N, 6), device=dev)
    out_rows = torch.empty((B, M, 6), device=dev)
    want_rows = rows.gather(1, want.unsqueeze(-1).expand(B, M, 6))
    gather = dict(src=tb.as_warp(rows, dtype=vec6), points=tb.as_warp(out_rows, dtype=vec6))

    def time(kernel=None) -> float:
        def call():
            samplesort.launch_sample_sorted(0, N, *args, tb.wp_device(dev), tb.wp_stream(dev), kernel=kernel, **gather)
        return timeit(call, dev, repeats) * 1e3

    def same() -> str:
        ok = torch.equal(idx, want) and torch.equal(out_rows, want_rows)
        idx.zero_()
        out_rows.zero_()
        return "" if ok else " (DIFFER)"

    out = [f"{device_name(dev)}: {B} x {N} -> {M}, the one-launch sample step by step "
           f"({samplesort.LAUNCH_BOUNDS[0]} lanes, {samplesort.LAUNCH_BOUNDS[1]} blocks an SM)"]
    before, steps = 0.0, []
    for upto, phase in enumerate(samplesort.PHASES, 1):
        t = time(samplesort.profile_kernel(upto))
        steps.append(f"{phase} +{t - before:.3f}")
        before = t
    out.append(f"  the steps: {before:.3f} ms{same()} = " + ", ".join(steps))
    t_lib = time()
    out.append(f"  the library's kernel (samplesort.BOUNDED[{samplesort.LAUNCH_BOUNDS}]) {t_lib:.3f} ms{same()}")
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device")
    p.add_argument("--clouds", type=int, default=500)
    p.add_argument("--points", type=int, default=61200)
    p.add_argument("--num", type=int, default=4096)
    p.add_argument("--repeats", type=int, default=10)
    a = p.parse_args(argv)
    for line in run(a.device, a.clouds, a.points, a.num, a.repeats):
        print(line, flush=True)


if __name__ == "__main__":
    main()
