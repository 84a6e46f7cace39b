"""Farthest point sampling and random sampling of B clouds of 61,200 points (500 on CUDA; on the
CPU 1 for FPS, 20 for random sampling) to 4,096, warp-obs against the references in one run:
for FPS a plain batched torch FPS (its indices compared), and where importable torch_cluster.fps
(the seed's, on CUDA) and fpsample (on the CPU; neither is a dependency); for random sampling
the seed's randperm loop.

    python -m warp_obs.bench.downsample [--device D] [--clouds B] [--only fps|random]
        [--torch-cluster-src DIR] [--record [PATH]]

``--torch-cluster-src``: torch_cluster's sdist, its FPS operator built from it where
torch_cluster is not installed (bench/tc_fps.py).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

import warp_obs as wo
from warp_obs.downsample import sample_without_replacement

from . import reference as ref
from .common import (PCD_RANGE, add_record_arg, best_device, device_name, graph_time, r1pro_intrinsics, record,
                     record_path, report, synthetic_r1pro_obs, timeit)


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


def _torch_cluster_fps(src: str | None = None):
    from .tc_fps import torch_cluster_fps

    return torch_cluster_fps(src)


def run(frames: int | None = None, device: str | None = None, repeats: int = 5, only: str | None = None,
        record_to=None, torch_cluster_src: str | None = None) -> list[str]:
    """The benchmark's lines; ``record_to``: a results file to append its figures to (None: none);
    ``torch_cluster_src``: torch_cluster's sdist for its FPS where it is not installed."""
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
    tc = _torch_cluster_fps(torch_cluster_src) if only != "random" and dev.type == "cuda" else None
    for name, xyz in clouds.items():
        others = {}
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
        if tc is not None:
            flat = xyz.reshape(-1, 3)
            batch = torch.arange(B, device=dev).repeat_interleave(N)
            t_tc = others["torch_cluster.fps"] = timeit(lambda: tc(flat, batch, ratio=M / N, random_start=False), dev,
                                                        repeats, warmup=1)
            extra += f"; torch_cluster.fps {t_tc * 1e3:.1f} ms ({t_tc / ours:.1f}x slower than warp-obs)"
        fs = _fpsample()
        if fs is not None and dev.type == "cpu" and B == 1:
            pts = xyz[0].cpu().numpy()
            t_fs = others["fpsample"] = timeit(lambda: fs.bucket_fps_kdline_sampling(pts, M, h=7), dev, repeats,
                                               warmup=1)
            extra += f"; fpsample bucket_fps_kdline {t_fs * 1e3:.1f} ms (warp-obs / fpsample = {ours / t_fs:.2f})"
        lines.append(report(f"FPS ({name})", t_ref, ours, extra))
        if record_to is not None:
            cloud = "fused R1Pro frames" if name.startswith("fused") else "surface clouds"
            record("fps", dict(clouds=B, points=N, num=M, cloud=cloud), t_ref, ours, path=record_to,
                   reference_name="plain torch FPS", extra=others, device=dev)
    if only == "fps":
        return lines
    # random sampling without replacement
    pcd = torch.zeros(B if dev.type == "cuda" else 20, N, 6, device=dev)
    t_ref = timeit(lambda: ref.downsample_pcd_random(pcd, M), dev, repeats)
    ours = timeit(lambda: wo.downsample_pcd(pcd, M, use_fps=False, seed=0), dev, repeats)
    others = {"indices alone": timeit(lambda: sample_without_replacement(pcd.shape[0], N, M, 0, dev), dev, repeats)}
    extra = f" | indices alone {others['indices alone'] * 1e3:.3f} ms"
    if dev.type == "cuda":
        try:
            others["CUDA graph"] = graph_time(lambda: wo.downsample_pcd(pcd, M, use_fps=False, seed=0), dev, 20)
            extra += f"; the call replayed as a CUDA graph {others['CUDA graph'] * 1e3:.3f} ms"
        except Exception as exc:  # report it, and keep the run's other figures
            extra += f"; CUDA graph failed: {type(exc).__name__}: {exc}"
    extra += f", on {device_name(dev)}"
    lines.append(report(f"random sampling {pcd.shape[0]} x {N} -> {M}", t_ref, ours, extra))
    if record_to is not None:
        record("random sampling", dict(clouds=pcd.shape[0], points=N, num=M), t_ref, ours, path=record_to,
               reference_name="the seed's randperm loop", extra=others, device=dev)
    return lines


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--device", default=None)
    p.add_argument("--clouds", type=int, default=None)
    p.add_argument("--only", choices=("fps", "random"), default=None)
    p.add_argument("--torch-cluster-src", default=None, metavar="DIR",
                   help="torch_cluster's sdist: its FPS operator built from it where torch_cluster is not installed")
    add_record_arg(p)
    a = p.parse_args(argv)
    run(a.clouds, a.device, only=a.only, record_to=record_path(a.record), torch_cluster_src=a.torch_cluster_src)


if __name__ == "__main__":
    main()
