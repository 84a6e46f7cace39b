"""End to end: a synthetic episode at full R1Pro resolution (videos + parquet) to fused point
clouds in HDF5, the seed's path (PyAV decode on one thread, torch ops; bench/reference.py)
against ``rgbd_vid_to_pcd``, in one process. Prints frames/s and where warp-obs' time goes.

    python -m warp_obs.bench.e2e [--frames 1000] [--device D] [--data DIR] [--decoders cpu nvdec]
        [--detail 0.3 --preset default] [--record [PATH]]

``--detail``/``--preset``: the episode's surfaces textured and its videos at x265's default
preset (BEHAVIOR's), rgb streams with residuals to decode (the default: flat colours, "ultrafast").
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import torch

from . import reference as ref
from .common import add_episode_args, add_record_arg, best_device, device_name, episode_style, record, record_path


def run(frames: int | None = None, device: str | None = None, data: str | None = None, keep: bool = False,
        decoders=("cpu",), rounds: int = 2, style: dict | None = None, record_to=None) -> list[str]:
    """The benchmark's lines, a decoder each (``rgbd_vid_to_pcd``'s ``decoder``); ``record_to``: a
    results file to append its figures to (None: none)."""
    from warp_obs.behavior.layout import EpisodePaths
    from warp_obs.behavior.offline import rgbd_vid_to_pcd
    from warp_obs.demo.synthetic import write_episode

    import warp_obs as wo

    dev = torch.device(device) if device else best_device()
    frames = frames or 1000
    wo.warmup((wo._torch.wp_device(dev),))
    folder = data or tempfile.mkdtemp(prefix="warp-obs-e2e-")
    ep_id = 10
    marker = EpisodePaths.of(folder, 0, ep_id).parquet
    if not os.path.exists(marker):
        t0 = time.perf_counter()
        # rendered on the GPU when there is one (Warp's CPU backend is one thread); encoded on the CPU
        write_episode(folder, frames=frames, episode_id=ep_id, device="cuda:0" if dev.type == "cuda" else "cpu",
                      **(style or {}))
        print(f"wrote a {frames}-frame synthetic episode in {time.perf_counter() - t0:.1f} s", flush=True)
    out_ref = os.path.join(folder, "seed_reference.hdf5")
    t0 = time.perf_counter()
    ref.rgbd_vid_to_pcd(folder, 0, ep_id, ep_id, out_ref, device=str(dev))
    t_ref = time.perf_counter() - t0
    lines = []
    if "nvdec" in decoders:
        # a process's first NVDEC run pays the decoders' first opening: once, untimed, so that
        # the first decoder timed does not carry it
        rgbd_vid_to_pcd(folder, 0, ep_id, ep_id, device=dev, progress=False, decoder="nvdec",
                        out_dir=os.path.join(folder, "out-warmup"))

    for decoder in decoders:
        # the headline runs untimed (timing synchronises the device twice a batch), the best of
        # `rounds`; then a timed run for the split
        kw = dict(device=dev, progress=False, decoder=decoder, out_dir=os.path.join(folder, f"out-{decoder}"))
        runs = [rgbd_vid_to_pcd(folder, 0, ep_id, ep_id, **kw) for _ in range(max(1, rounds))]
        res = max(runs, key=lambda r: r["frames_per_s"])
        timed = rgbd_vid_to_pcd(folder, 0, ep_id, ep_id, timing=True, **kw)
        t = timed["timing"]
        n = res["frames"]
        rates = ", ".join(f"{r['frames_per_s']:.1f}" for r in runs)
        share = {k: v / timed["seconds"] for k, v in t.items()}
        line = (f"end-to-end {n} frames on {device_name(dev)}, {os.cpu_count()} CPUs, decoder {decoder}: "
                f"seed path {n / t_ref:.1f} frames/s ({t_ref:.1f} s), "
                f"warp-obs {res['frames_per_s']:.1f} frames/s ({res['seconds']:.1f} s; best of {rates}), speed-up "
                f"{t_ref / res['seconds']:.1f}x | timed run ({timed['frames_per_s']:.1f} frames/s): "
                + ", ".join(f"{k} {v:.2f} s ({share[k]:.0%})" for k, v in t.items()))
        print(line, flush=True)
        lines.append(line)
        if record_to is not None:
            look = {"detail": 0.0, "preset": "ultrafast", **(style or {})}  # write_episode's defaults
            params = dict(frames=n, decoder=decoder, detail=look["detail"], preset=look["preset"] or "default")
            record("e2e", params, n / t_ref, res["frames_per_s"], unit="frames/s", path=record_to,
                   reference_name="the seed's path", extra={"timed run": timed["frames_per_s"]}, device=dev)
    if not keep and data is None:
        import shutil

        shutil.rmtree(folder, ignore_errors=True)
    return lines


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--frames", type=int, default=1000)
    p.add_argument("--device", default=None)
    p.add_argument("--data", default=None, help="reuse (or create) the synthetic episode in this folder")
    p.add_argument("--rounds", type=int, default=2, help="headline runs a decoder (the best is reported)")
    p.add_argument("--decoders", nargs="+", default=["cpu"], choices=["cpu", "nvdec"],
                   help="rgbd_vid_to_pcd's decoders, timed one after the other (nvdec needs CUDA)")
    add_episode_args(p)
    add_record_arg(p)
    a = p.parse_args(argv)
    run(a.frames, a.device, a.data, decoders=a.decoders, rounds=a.rounds, style=episode_style(a),
        record_to=record_path(a.record))


if __name__ == "__main__":
    main()
