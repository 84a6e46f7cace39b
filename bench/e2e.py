"""End to end: a synthetic episode at full R1Pro resolution (videos + parquet) to fused point
clouds in HDF5, the seed's path (PyAV decode on one thread, torch ops) against
rgbd_vid_to_pcd, in one process. Prints frames/s and where warp-obs' time goes.

    python -m warp_obs.bench.e2e [--frames 1000] [--device D] [--data DIR] [--detail 0.3 --preset default]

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
from .common import add_episode_args, best_device, episode_style, setting


def run(frames: int | None = None, device: str | None = None, data: str | None = None, keep: bool = False,
        decoders=("cpu",), rounds: int = 2, style: dict | None = None) -> list[str]:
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
    from warp_obs.behavior.video import RGBVideoLoader, VideoLoader

    if any(d.startswith("nvdec") for d in decoders):
        # the process's first NVDEC run pays the decoders' first opening (2.75 s of a stream's
        # 3.04 in session 22's bench/nvdec_loaders.py): once, untimed, so that the first decoder
        # timed does not carry it (session 22's headline nvdec 163 against 285 frames/s was that)
        rgbd_vid_to_pcd(folder, 0, ep_id, ep_id, device=dev, progress=False, decoder="nvdec",
                        out_dir=os.path.join(folder, "out-warmup"))

    for decoder in decoders:
        # "nvdec-device": NVDEC with a device-wide synchronise before each frame's kernel instead
        # of an event on FFmpeg's stream (VideoLoader.hw_wait)
        wait = "device" if decoder == "nvdec-device" else VideoLoader.hw_wait
        # "nvdec-inflight": up to 3 frames a thread released on their kernel's event (hw_inflight,
        # the default since session 22); "nvdec-sync": a synchronise a frame instead (hw_inflight 0)
        inflight = {"nvdec-inflight": 3, "nvdec-sync": 0}.get(decoder, VideoLoader.hw_inflight)
        # CPU decoding's RGB forced one way ("cpu" takes RGBVideoLoader's default: the kept
        # pixels' planes for CUDA batches, swscale for CPU ones): "cpu-swscale" whole frames by
        # swscale, then picked (before a2d10a6); "cpu-planes" the planes, converted on the device
        planes = {"cpu-swscale": False, "cpu-planes": True}.get(decoder, RGBVideoLoader.cpu_planes)
        with setting(VideoLoader, "hw_wait", wait), setting(VideoLoader, "hw_inflight", inflight), \
                setting(RGBVideoLoader, "cpu_planes", planes):
            # the headline run untimed (timing synchronises the device twice a batch), then a
            # timed run for the split
            kw = dict(device=dev, progress=False, decoder=decoder.split("-")[0],
                      out_dir=os.path.join(folder, f"out-{decoder}"))
            # the headline: the best of `rounds` runs
            runs = [rgbd_vid_to_pcd(folder, 0, ep_id, ep_id, **kw) for _ in range(max(1, rounds))]
            res = max(runs, key=lambda r: r["frames_per_s"])
            timed = rgbd_vid_to_pcd(folder, 0, ep_id, ep_id, timing=True, **kw)
        t = timed["timing"]
        n = res["frames"]
        rates = ", ".join(f"{r['frames_per_s']:.1f}" for r in runs)
        share = {k: v / timed["seconds"] for k, v in t.items()}
        line = (f"end-to-end {n} frames on {dev} ({torch.cuda.get_device_name(dev) if dev.type == 'cuda' else 'cpu'}, "
                f"{os.cpu_count()} CPUs), decoder {decoder}: seed path {n / t_ref:.1f} frames/s ({t_ref:.1f} s), "
                f"warp-obs {res['frames_per_s']:.1f} frames/s ({res['seconds']:.1f} s; best of {rates}), speed-up "
                f"{t_ref / res['seconds']:.1f}x | timed run ({timed['frames_per_s']:.1f} frames/s): "
                + ", ".join(f"{k} {v:.2f} s ({share[k]:.0%})" for k, v in t.items()))
        print(line, flush=True)
        lines.append(line)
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
    p.add_argument("--decoders", nargs="+", default=["cpu"],
                   choices=["cpu", "cpu-swscale", "cpu-planes", "nvdec", "nvdec-device", "nvdec-inflight",
                            "nvdec-sync"],
                   help="decoders to time one after the other (nvdec needs CUDA)")
    add_episode_args(p)
    a = p.parse_args(argv)
    run(a.frames, a.device, a.data, decoders=a.decoders, rounds=a.rounds, style=episode_style(a))


if __name__ == "__main__":
    main()
