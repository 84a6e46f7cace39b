"""What one episode's conversion holds on the GPU: the memory a worker of ``--episodes-per-gpu``
needs, beside the seed's path on the same episode.

Runs ``rgbd_vid_to_pcd`` (CPU decoding, then NVDEC) and the seed's path (bench/reference.py) in
this process, one after the other, and prints for each torch's peak allocated and reserved bytes
and, from ``nvidia-smi``, what the process holds in all (CUDA context, Warp's modules, FFmpeg's
NVDEC surfaces and torch's cache together).

    python -m warp_obs.bench.gpu_memory [--frames 500] [--data DIR] [--batch-size 500] [--record [PATH]]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import tempfile
import time

import torch

from . import reference as ref
from .common import add_record_arg, record, record_path


def process_mib() -> int:
    """This process's GPU memory in MiB by nvidia-smi (-1 where it cannot tell)."""
    try:
        out = subprocess.run(["nvidia-smi", "--query-compute-apps=pid,used_memory", "--format=csv,noheader,nounits"],
                             capture_output=True, text=True, timeout=30).stdout
    except (OSError, subprocess.SubprocessError):
        return -1
    for line in out.splitlines():
        pid, _, used = line.partition(",")
        if pid.strip() == str(os.getpid()):
            return int(used)
    return -1


def _line(label: str, dev: torch.device, seconds: float) -> tuple:
    """The line, and what the process holds in MiB (nvidia-smi)."""
    gib = 2.0 ** 30
    held = process_mib()
    return (f"{label}: torch peak allocated {torch.cuda.max_memory_allocated(dev) / gib:.2f} GiB, reserved "
            f"{torch.cuda.max_memory_reserved(dev) / gib:.2f} GiB; the process holds {held} MiB "
            f"(nvidia-smi) | {seconds:.1f} s on {torch.cuda.get_device_name(dev)}"), held


def main(argv=None) -> list:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--frames", type=int, default=500)
    p.add_argument("--batch-size", type=int, default=500)
    p.add_argument("--data", default=None, help="reuse (or create) the synthetic episode in this folder")
    p.add_argument("--episode", type=int, default=10)
    add_record_arg(p)
    a = p.parse_args(argv)
    from warp_obs.behavior.layout import EpisodePaths
    from warp_obs.behavior.offline import rgbd_vid_to_pcd
    from warp_obs.demo.synthetic import write_episode

    dev = torch.device("cuda:0")
    torch.empty(1, device=dev)  # CUDA up: the peak statistics need an initialised device
    folder = a.data or tempfile.mkdtemp(prefix="warp-obs-mem-")
    if not os.path.exists(EpisodePaths.of(folder, 0, a.episode).parquet):
        write_episode(folder, frames=a.frames, episode_id=a.episode, device="cuda:0")
    lines, held = [], {}
    for decoder in ("cpu", "nvdec"):
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats(dev)
        t0 = time.perf_counter()
        rgbd_vid_to_pcd(folder, 0, a.episode, a.episode, device=dev, progress=False, decoder=decoder,
                        batch_size=a.batch_size, out_dir=os.path.join(folder, f"mem-{decoder}"))
        line, held[decoder] = _line(f"warp-obs rgbd_vid_to_pcd, decoder {decoder}, batches of {a.batch_size}", dev,
                                    time.perf_counter() - t0)
        lines.append(line)
        print(line, flush=True)
    torch.cuda.empty_cache()
    torch.cuda.reset_peak_memory_stats(dev)
    t0 = time.perf_counter()
    ref.rgbd_vid_to_pcd(folder, 0, a.episode, a.episode, os.path.join(folder, "mem-seed.hdf5"), device=str(dev))
    line, seed = _line("the seed's path (bench/reference.py)", dev, time.perf_counter() - t0)
    lines.append(line)
    print(line, flush=True)
    if a.record is not None:
        for decoder, mib in held.items():
            if mib > 0 and seed > 0:  # nvidia-smi told this process's share
                record("gpu memory", dict(frames=a.frames, batch=a.batch_size, decoder=decoder), seed, mib,
                       unit="MiB", path=record_path(a.record), reference_name="the seed's path", device=dev)
    return lines


if __name__ == "__main__":
    main()
