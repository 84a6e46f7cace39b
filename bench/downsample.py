"""Farthest point sampling and random sampling, warp-obs against the references in one run:
the seed's randperm loop, a plain batched torch FPS, torch_cluster.fps and fpsample when
importable (neither is a dependency).

    python -m warp_obs.bench.downsample [--device D] [--clouds B] [--only fps|random]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

import warp_obs as wo
from warp_obs import _plans
from warp_obs import downsample as ds
from warp_obs.downsample import sample_without_replacement

from . import reference as ref
from .common import (PCD_RANGE, best_device, device_name, graph_time, r1pro_intrinsics, report, setting,
                     synthetic_r1pro_obs, timeit)


def surface_cloud(n: int, seed: int = 0) -> np.ndarray:
    """A table-top-like cloud: two planes, a sphere, clutter, and 10% cropped points at 0."""
    g = np.random.default_rng(seed)
    k = n // 4
    table = np.c_[g.uniform(0, 1, k), g.uniform(-0.5, 0.5, k), np.full(k, 0.7)]
    wall = np.c_[np.full(k, 1.0), g.uniform(-1, 1, k), g.uniform(-0.2, 1.5, k)]
    v = g.normal(size=(k, 3))
    ball = 0.1 * v / np.linalg.norm(v, axis=1, keepdims=True) + [0.5, 0.1, 0.8]
    rest = g.uniform([-0.2, -1, -0.2], [1, 1, 1.5], (n - 3 * k, 3))
    pts = np.concatenate([table, wall, ball, rest])
    pts[g.choice(n, n // 10, replace=False)] = 0.0
    return pts[g.permutation(n)].astype(np.float32)


def _sync(dev):
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)


def _fpsample():
    try:
        import fpsample

        return fpsample
    except ImportError:
        return None


def _torch_cluster_fps():
    from .tc_fps import torch_cluster_fps

    return torch_cluster_fps()


def run(frames: int | None = None, device: str | None = None, repeats: int = 5, only: str | None = None) -> list[str]:
    dev = torch.device(device) if device else best_device()
    wo.warmup((wo._torch.wp_device(dev),))
    lines = []
    M = 4096
    B = frames or (500 if dev.type == "cuda" else 1)
    N = 61200
    clouds = {}
    if only != "random":
        clouds["surface cloud"] = torch.tensor(np.stack([surface_cloud(N, s) for s in range(B)]), device=dev)
        obs = synthetic_r1pro_obs(B, dev)
        fused = wo.process_fused_point_cloud(obs, r1pro_intrinsics(), PCD_RANGE)
        clouds["fused synthetic R1Pro frame"] = fused[..., 3:].contiguous()
    for name, xyz in clouds.items():
        ours = timeit(lambda: wo.farthest_point_sampling(xyz, M, random_start=False), dev, repeats, warmup=1)
        # plain batched torch FPS: one full pass per step (slow: timed once)
        _sync(dev)
        t0 = time.perf_counter()
        b = ref.fps_torch(xyz, M)
        _sync(dev)
        t_ref = time.perf_counter() - t0
        a = wo.farthest_point_sampling(xyz, M, random_start=False)
        agree = (a == b).float().mean().item()
        extra = f" | {B} x {N} -> {M} on {device_name(dev)}, indices equal to torch FPS {agree:.1%}"
        tc = _torch_cluster_fps()
        if tc is not None and dev.type == "cuda":
            flat = xyz.reshape(-1, 3)
            batch = torch.arange(B, device=dev).repeat_interleave(N)
            t_tc = timeit(lambda: tc(flat, batch, ratio=M / N, random_start=False), dev, repeats, warmup=1)
            extra += f"; torch_cluster.fps {t_tc * 1e3:.1f} ms ({t_tc / ours:.1f}x slower than warp-obs)"
        fs = _fpsample()
        if fs is not None and dev.type == "cpu" and B == 1:
            pts = xyz[0].cpu().numpy()
            t_fs = timeit(lambda: fs.bucket_fps_kdline_sampling(pts, M, h=7), dev, repeats, warmup=1)
            extra += f"; fpsample bucket_fps_kdline {t_fs * 1e3:.1f} ms (warp-obs / fpsample = {ours / t_fs:.2f})"
        lines.append(report(f"FPS ({name})", t_ref, ours, extra))
    if only == "fps":
        return lines
    # random sampling without replacement
    pcd = torch.zeros(B if dev.type == "cuda" else 20, N, 6, device=dev)
    t_ref = timeit(lambda: ref.downsample_pcd_random(pcd, M), dev, repeats)
    ours = timeit(lambda: wo.downsample_pcd(pcd, M, use_fps=False, seed=0), dev, repeats)
    idx_only = timeit(lambda: sample_without_replacement(pcd.shape[0], N, M, 0, dev), dev, repeats)
    with _plans.disabled():  # the same call run in full every time (CUDA's call is replayed: _plans)
        full = timeit(lambda: wo.downsample_pcd(pcd, M, use_fps=False, seed=0), dev, repeats)
    extra = f" | run in full every call {full * 1e3:.3f} ms; indices alone {idx_only * 1e3:.3f} ms"
    if dev.type == "cuda":
        try:
            t_graph = graph_time(lambda: wo.downsample_pcd(pcd, M, use_fps=False, seed=0), dev, 20)
            extra += f"; the call replayed as a CUDA graph {t_graph * 1e3:.3f} ms"
        except Exception as exc:  # report it, and keep the run's other figures
            extra += f"; CUDA graph failed: {type(exc).__name__}: {exc}"
        for other in ("bucket", "fused"):
            if other != ds.CUDA_SORT:
                with setting(ds, "CUDA_SORT", other):
                    t = timeit(lambda: wo.downsample_pcd(pcd, M, use_fps=False, seed=0), dev, repeats)
                extra += f"; the call with the {other!r} ordering {t * 1e3:.3f} ms"
        if ds.CUDA_SORT == "fused":
            with setting(ds, "FUSED_GATHER", not ds.FUSED_GATHER):
                t = timeit(lambda: wo.downsample_pcd(pcd, M, use_fps=False, seed=0), dev, repeats)
            extra += f"; the call with the gather {'in a launch of its own' if ds.FUSED_GATHER else 'in the sample'}" \
                f" {t * 1e3:.3f} ms"
        extra += f"; the indices by each candidate ordering (default {ds._auto_sort(dev)!r}): " + \
            ", ".join(_sort_sweep(pcd.shape[0], N, M, dev, repeats))
    extra += f", on {device_name(dev)}"
    lines.append(report(f"random sampling {pcd.shape[0]} x {N} -> {M}", t_ref, ours, extra))
    return lines


def _sort_sweep(B: int, N: int, M: int, dev: torch.device, repeats: int) -> list:
    """The indices alone, by every candidate ordering, and the one-launch form at other block
    widths (its lanes a cloud), each checked against the default's indices."""
    from warp_obs import _torch as tb
    from warp_obs.kernels import bucketsort, samplesort
    from warp_obs.kernels.pointcloud import vec6
    from warp_obs.kernels.sampling import CAP

    want = sample_without_replacement(B, N, M, 0, dev)
    out = []
    for sort in ("bucket", "fused", "tile", "torch"):
        t = timeit(lambda: sample_without_replacement(B, N, M, 0, dev, sort=sort), dev, repeats)
        same = torch.equal(sample_without_replacement(B, N, M, 0, dev, sort=sort), want)
        out.append(f"{sort} {t * 1e3:.3f} ms{'' if same else ' (INDICES DIFFER)'}")
    keys = torch.empty((B, int(CAP)), dtype=torch.int64, device=dev)
    cursor = torch.empty((B, int(bucketsort.NB)), dtype=torch.int32, device=dev)
    ordered = torch.empty((B, int(CAP)), dtype=torch.int64, device=dev)
    limits = torch.empty(B, dtype=torch.int64, device=dev)
    idx = torch.empty((B, M), dtype=torch.int64, device=dev)
    args = [tb.as_warp(a) for a in (keys, cursor, ordered, limits, idx)]
    for width in (128, 256, 512, 1024):
        def run():
            samplesort.launch_sample_sorted(0, N, *args, tb.wp_device(dev), tb.wp_stream(dev), block_dim=width)
        try:
            t = timeit(run, dev, repeats)
            same = torch.equal(idx, want)
            out.append(f"fused launched alone at {width} lanes {t * 1e3:.3f} ms{'' if same else ' (INDICES DIFFER)'}")
        except Exception as exc:  # a width the device refuses: report it, keep the others
            out.append(f"fused at {width} lanes failed: {type(exc).__name__}: {exc}")
    rows = torch.randn((B, N, 6), device=dev)
    points = torch.empty((B, M, 6), device=dev)
    gather = dict(src=tb.as_warp(rows, dtype=vec6), points=tb.as_warp(points, dtype=vec6))
    want_rows = rows.gather(1, want.unsqueeze(-1).expand(B, M, 6))
    try:  # the uncapped kernel at its module's width: a form the registers may refuse (session 23's mask form)
        t = timeit(lambda: samplesort.launch_sample_sorted(0, N, *args, tb.wp_device(dev), tb.wp_stream(dev),
                                                           block_dim=samplesort.BLOCK_DIM, **gather), dev, repeats)
        same = torch.equal(idx, want) and torch.equal(points, want_rows)
        out.append(f"fused launched alone at {samplesort.BLOCK_DIM} lanes with the gather {t * 1e3:.3f} ms"
                   f"{'' if same else ' (ROWS DIFFER)'}")
    except Exception as exc:
        out.append(f"fused at {samplesort.BLOCK_DIM} lanes with the gather failed: {type(exc).__name__}: {exc}")
    for bounds in samplesort.BOUNDED:  # registers capped so that more blocks share an SM (the default first)
        for how, kw in (("", {}), (" with the gather", gather)):
            points.zero_()
            idx.zero_()

            def run():
                samplesort.launch_sample_sorted(0, N, *args, tb.wp_device(dev), tb.wp_stream(dev), bounds=bounds, **kw)
            try:
                t = timeit(run, dev, repeats)
                same = torch.equal(idx, want) and (not kw or torch.equal(points, want_rows))
                out.append(f"fused at {bounds[0]} lanes, {bounds[1]} blocks an SM{how} {t * 1e3:.3f} ms"
                           f"{'' if same else ' (DIFFER)'}")
            except Exception as exc:
                out.append(f"fused at {bounds} failed: {type(exc).__name__}: {exc}")
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--device", default=None)
    p.add_argument("--clouds", type=int, default=None)
    p.add_argument("--only", choices=("fps", "random"), default=None)
    a = p.parse_args(argv)
    run(a.clouds, a.device, only=a.only)


if __name__ == "__main__":
    main()
