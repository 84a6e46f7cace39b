"""The offline job as a node runs it: K worker processes converting episodes at once on one GPU
(as K CLI workers sharing a job through its claims, or Ray tasks), NVDEC against CPU decoding.

One episode's ``rgbd_vid_to_pcd`` is bound by its six decoding threads (bench/e2e.py), while the
GPU's video engines and SMs are far from busy, so a node converting thousands of episodes runs
several at once. This measures the node's frames/s with 1, 2, 4... workers: each worker process
converts a short episode first (untimed: CUDA, Warp and NVDEC's first opening), waits for the
others, then converts the full episode into an output of its own; the rate is every worker's
frames over the wall time from the common start to the last worker's end. ``warp-obs pcd
--episodes-per-gpu K`` as a user runs it is bench/cli_workers.py.

    python bench/tools/e2e_workers.py [--frames 1000] [--workers 1 2 4] [--decoders nvdec cpu mixed]
        [--data DIR] [--detail 0.3 --preset default] [--record [PATH]]

``mixed`` puts the workers on NVDEC and on the CPU by the CLI's rule (``workers.worker_decoder``).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import tempfile
import time

import torch

from warp_obs.bench.common import (add_episode_args, add_record_arg, best_device, card, episode_style, record,
                                   record_path, run_together)

EPISODE, WARMUP_EPISODE = 10, 11


def _worker(folder: str, device: str, decoder: str, index: int, ready, go, results) -> None:
    try:
        from warp_obs.behavior.offline import rgbd_vid_to_pcd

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


def run_workers(folder: str, device: str, decoder: str, k: int, timeout_s: float = 600.0) -> tuple:
    """K workers at once: the line the parent prints (frames/s of the node, and of each worker)
    and the node's frames/s (None where a worker failed)."""
    from warp_obs.behavior.workers import worker_decoder

    ctx = mp.get_context("spawn")  # CUDA in the parent: children must not fork it
    ready, results, go = ctx.Queue(), ctx.Queue(), ctx.Event()
    # "mixed": the node's two kinds of decoder at once, by the CLI's own rule (worker_decoder)
    each = [worker_decoder(decoder, i, k) if decoder == "mixed" else decoder for i in range(k)]
    procs = [ctx.Process(target=_worker, args=(folder, device, each[i], i, ready, go, results), daemon=True)
             for i in range(k)]
    for p in procs:
        p.start()
    got = run_together(procs, ready, go, results, timeout_s)
    errors = [e for *_, e in got if e]
    rate = None
    if errors:
        line = f"{k} workers, decoder {decoder}: FAILED ({errors[0]})"
    else:
        start, end = min(g[1] for g in got), max(g[2] for g in got)
        frames = sum(g[3] for g in got)
        each = ", ".join(f"{g[3] / (g[2] - g[1]):.0f}" for g in sorted(got))
        rate = frames / (end - start)
        line = (f"{k} workers, decoder {decoder}: {rate:.1f} frames/s on the node "
                f"({frames} frames in {end - start:.2f} s; a worker's own rate {each})")
    print(line, flush=True)
    return line, rate


def main(argv=None) -> list:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--frames", type=int, default=1000)
    p.add_argument("--device", default=None)
    p.add_argument("--data", default=None, help="reuse (or create) the synthetic episodes in this folder")
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2, 4])
    p.add_argument("--decoders", nargs="+", default=["nvdec", "cpu"], choices=["nvdec", "cpu", "mixed"])
    add_episode_args(p)
    add_record_arg(p)
    a = p.parse_args(argv)
    from warp_obs.behavior.layout import EpisodePaths
    from warp_obs.demo.synthetic import write_episode

    dev = torch.device(a.device) if a.device else best_device()
    print(f"device {dev} ({card(dev)}), {os.cpu_count()} CPUs; no reference (the node's rate by K)", flush=True)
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
        for k in a.workers:
            line, rate = run_workers(folder, str(dev), decoder, k)
            lines.append(line)
            if rate is not None and a.record is not None:
                params = dict(frames=a.frames, workers=k, decoder=decoder, detail=a.detail, preset=a.preset)
                record("e2e workers", params, None, rate, unit="frames/s", device=dev, path=record_path(a.record))
    return lines


if __name__ == "__main__":
    main()
