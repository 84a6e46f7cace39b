"""The offline job as a node runs it: K worker processes converting episodes at once on one GPU
(as K CLI workers sharing a job through its claims, or Ray tasks), NVDEC against CPU decoding.

One episode's ``rgbd_vid_to_pcd`` is bound by its six decoding threads (bench/e2e.py: on an
H200 about 257 frames/s with NVDEC, 564 with CPU decoding); the GPU's seven NVDEC engines and
its SMs are far from busy. A node converting thousands of episodes runs several at once, so
this measures the node's frames/s with 1, 2, 4... workers: each worker process converts a short
episode first (untimed: CUDA, Warp and NVDEC's first opening), waits for the others, then
converts the full episode into an output of its own; the rate is every worker's frames over
the wall time from the common start to the last worker's end.

    python -m warp_obs.bench.e2e_workers [--frames 1000] [--workers 1 2 4] [--decoders nvdec cpu mixed]
        [--data DIR] [--detail 0.3 --preset default] [--sched auto blocking] [--switch 0.005 0.0005]

``mixed`` puts even workers on NVDEC and odd ones on the CPU (the node's two kinds of decoder at
once); ``--sched`` and ``--switch`` run each case under each WARP_OBS_CUDA_SCHED and
WARP_OBS_SWITCH_INTERVAL.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import tempfile
import time
from typing import Optional

import torch

from .common import add_episode_args, best_device, episode_style, run_together

EPISODE, WARMUP_EPISODE = 10, 11


def _worker(folder: str, device: str, decoder: str, index: int, ready, go, results) -> None:
    try:
        from warp_obs.behavior.offline import rgbd_vid_to_pcd
        from warp_obs.behavior.video import RGBVideoLoader

        # CPU decoding's RGB forced one way, as bench/e2e.py: "cpu-planes" the kept pixels'
        # planes converted on the device, "cpu-swscale" swscale's whole frames then picked
        if decoder in ("cpu-planes", "cpu-swscale"):
            RGBVideoLoader.cpu_planes = decoder == "cpu-planes"
        decoder = decoder.split("-")[0]

        out = os.path.join(folder, f"out-{decoder}-w{index}")
        rgbd_vid_to_pcd(folder, 0, WARMUP_EPISODE, WARMUP_EPISODE, device=device, progress=False, decoder=decoder,
                        out_dir=out)
        ready.put(index)
        go.wait()
        t0 = time.time()
        res = rgbd_vid_to_pcd(folder, 0, EPISODE, EPISODE, device=device, progress=False, decoder=decoder,
                              out_dir=out)
        results.put((index, t0, time.time(), res["frames"], ""))
    except BaseException as exc:  # reported by the parent
        ready.put(index)
        results.put((index, 0.0, 0.0, 0, f"{type(exc).__name__}: {exc}"))


def run_workers(folder: str, device: str, decoder: str, k: int, timeout_s: float = 600.0,
                sched: Optional[str] = None, switch: Optional[float] = None) -> str:
    """K workers at once; the line the parent prints (frames/s of the node, and of each worker).
    ``sched``, ``switch``: the workers' WARP_OBS_CUDA_SCHED and WARP_OBS_SWITCH_INTERVAL (None: as
    this process has them)."""
    from warp_obs.behavior.workers import worker_decoder

    ctx = mp.get_context("spawn")  # CUDA in the parent: children must not fork it
    ready, results, go = ctx.Queue(), ctx.Queue(), ctx.Event()
    # "mixed": the node's two kinds of decoder at once, by the CLI's own rule (worker_decoder)
    each = [worker_decoder(decoder, i, k) if decoder == "mixed" else decoder for i in range(k)]
    procs = [ctx.Process(target=_worker, args=(folder, device, each[i], i, ready, go, results), daemon=True)
             for i in range(k)]
    env = {name: str(v) for name, v in (("WARP_OBS_CUDA_SCHED", sched), ("WARP_OBS_SWITCH_INTERVAL", switch))
           if v is not None}
    saved = {name: os.environ.get(name) for name in env}
    os.environ.update(env)  # a spawned child takes the parent's environment as it starts
    try:
        for p in procs:
            p.start()
    finally:
        for name, v in saved.items():
            os.environ.pop(name, None)
            if v is not None:
                os.environ[name] = v
    got = run_together(procs, ready, go, results, timeout_s)
    label = decoder + (f", sched {sched}" if sched is not None else "") + \
        (f", switch interval {switch * 1e3:g} ms" if switch is not None else "")
    errors = [e for *_, e in got if e]
    if errors:
        line = f"{k} workers, decoder {label}: FAILED ({errors[0]})"
    else:
        start, end = min(g[1] for g in got), max(g[2] for g in got)
        frames = sum(g[3] for g in got)
        each = ", ".join(f"{g[3] / (g[2] - g[1]):.0f}" for g in sorted(got))
        line = (f"{k} workers, decoder {label}: {frames / (end - start):.1f} frames/s on the node "
                f"({frames} frames in {end - start:.2f} s; a worker's own rate {each})")
    print(line, flush=True)
    return line


def main(argv=None) -> list:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--frames", type=int, default=1000)
    p.add_argument("--device", default=None)
    p.add_argument("--data", default=None, help="reuse (or create) the synthetic episodes in this folder")
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2, 4])
    p.add_argument("--decoders", nargs="+", default=["nvdec", "cpu"],
                   choices=["nvdec", "cpu", "cpu-planes", "cpu-swscale", "mixed"])
    p.add_argument("--sched", nargs="+", default=[None], choices=["auto", "spin", "yield", "blocking"],
                   help="each case under each WARP_OBS_CUDA_SCHED (how the workers' threads wait for the GPU)")
    p.add_argument("--switch", type=float, nargs="+", default=[None],
                   help="each case under each WARP_OBS_SWITCH_INTERVAL (seconds: Python's thread switch interval)")
    add_episode_args(p)
    a = p.parse_args(argv)
    from warp_obs.behavior.layout import EpisodePaths
    from warp_obs.demo.synthetic import write_episode

    dev = torch.device(a.device) if a.device else best_device()
    name = torch.cuda.get_device_name(dev) if dev.type == "cuda" else "cpu"
    print(f"device {dev} ({name}), {os.cpu_count()} CPUs", flush=True)
    folder = a.data or tempfile.mkdtemp(prefix="warp-obs-workers-")
    render = "cuda:0" if dev.type == "cuda" else "cpu"
    for ep, frames in ((EPISODE, a.frames), (WARMUP_EPISODE, min(30, a.frames))):
        if not os.path.exists(EpisodePaths.of(folder, 0, ep).parquet):
            t0 = time.perf_counter()
            write_episode(folder, frames=frames, episode_id=ep, device=render, **episode_style(a))
            print(f"wrote a {frames}-frame synthetic episode in {time.perf_counter() - t0:.1f} s", flush=True)
    lines = []
    for decoder in a.decoders:
        if decoder in ("nvdec", "mixed") and dev.type != "cuda":
            continue
        for sched in a.sched:
            for switch in a.switch:
                for k in a.workers:
                    lines.append(run_workers(folder, str(dev), decoder, k, sched=sched, switch=switch))
    return lines


if __name__ == "__main__":
    main()
