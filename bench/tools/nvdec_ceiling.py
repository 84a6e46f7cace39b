"""What the node's decoders give an episode's six streams with nothing else running: K processes,
each decoding one copy of the episode's six videos in six threads (as K job workers do), frames
decoded and dropped (no kernel, no copy), by NVDEC (PyAV's CUDA hwaccel, the loaders' own
opening) or by the CPU (FFmpeg's frame threads, as the loaders). It bounds the job: no NVDEC
run of ``rgbd_vid_to_pcd`` can pass what the engines give here, and CPU decoding's job cannot
pass its own line. Each process also reports its CPU seconds over the timed window, so the
CPU cost of an episode frame is read beside the rate.

    python bench/tools/nvdec_ceiling.py --episode DIR [--procs 1 4 8] [--decoders nvdec cpu] [--record [PATH]]

DIR holds a synthetic episode 10 (``bench/tools/e2e_workers.py --data DIR`` writes it).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import threading
import time

from warp_obs.bench.common import add_record_arg, record, record_path, run_together

EPISODE = 10


def _decode_all(path: str, decoder: str, device, opened, go, counts, i) -> None:
    import av

    from warp_obs.behavior.video import nvdec as v

    if decoder == "nvdec":  # the loaders' opening: torch's context bound on this thread, then each setting
        container = None
        for _label, accel in v._hw_accels(device):
            try:
                container = v._open_on_device(path, accel, device)
                break
            except Exception:  # noqa: S112 (the next setting; none: reported below)
                continue
        if container is None:
            raise RuntimeError(f"NVDEC did not open {path}")
    else:
        container = av.open(path)
        container.streams.video[0].thread_type = "AUTO"
    with container:
        opened.wait()
        go.wait()
        n = 0
        for frame in container.decode(video=0):
            if n == 0 and decoder == "nvdec" and frame.format.name != "cuda":
                raise RuntimeError(f"{path}: NVDEC gave {frame.format.name} frames")
            n += 1
        counts[i] = n


def _process(paths, decoder: str, ready, go, results) -> None:
    try:
        import torch

        device = torch.device("cuda", 0)
        if decoder == "nvdec" or torch.cuda.is_available():  # a CPU-only machine: CPU decoding, no context
            torch.zeros(1, device=device)  # the context made before the threads bind it
        counts = [0] * len(paths)
        opened, start = threading.Barrier(len(paths) + 1), threading.Event()
        errors = []

        def run(i, pth):
            try:
                _decode_all(pth, decoder, device, opened, start, counts, i)
            except BaseException as exc:
                errors.append(f"{type(exc).__name__}: {exc}")
                opened.abort()

        threads = [threading.Thread(target=run, args=(i, p), daemon=True) for i, p in enumerate(paths)]
        for t in threads:
            t.start()
        opened.wait(timeout=120)
        ready.put("ok")
        go.wait()
        c0, t0 = time.process_time(), time.time()
        start.set()
        for t in threads:
            t.join()
        results.put((t0, time.time(), time.process_time() - c0, sum(counts), "; ".join(errors)))
    except BaseException as exc:  # reported by the parent
        ready.put("failed")
        results.put((0.0, 0.0, 0.0, 0, f"{type(exc).__name__}: {exc}"))


def run(paths, decoder: str, k: int, timeout_s: float = 300.0) -> tuple:
    """K processes at once: the line printed and the episode frames/s (None where one failed)."""
    ctx = mp.get_context("spawn")
    ready, results, go = ctx.Queue(), ctx.Queue(), ctx.Event()
    procs = [ctx.Process(target=_process, args=(paths, decoder, ready, go, results), daemon=True)
             for _ in range(k)]
    for p in procs:
        p.start()
    got = run_together(procs, ready, go, results, timeout_s)
    errors = [g[4] for g in got if g[4]]
    rate = None
    if errors:
        line = f"{decoder}, {k} at once: FAILED ({errors[0]})"
    else:
        wall = max(g[1] for g in got) - min(g[0] for g in got)
        frames = sum(g[3] for g in got)
        episode_frames = frames / len(paths)
        cpu = sum(g[2] for g in got)
        rate = episode_frames / wall
        line = (f"{decoder}, {k} at once: "
                f"{rate:.1f} episode frames/s on the node ({frames / wall:.0f} video frames/s; "
                f"{frames} frames in {wall:.2f} s), CPU {cpu / wall:.1f} cores busy, "
                f"{1e3 * cpu / episode_frames:.2f} CPU ms an episode frame")
    print(line, flush=True)
    return line, rate


def main(argv=None) -> list:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--episode", required=True, help="folder holding synthetic episode 10")
    p.add_argument("--procs", type=int, nargs="+", default=[1, 4, 8])
    p.add_argument("--decoders", nargs="+", default=["nvdec", "cpu"], choices=["nvdec", "cpu"])
    add_record_arg(p)
    a = p.parse_args(argv)
    from warp_obs.behavior.layout import EpisodePaths

    paths = sorted(EpisodePaths.of(a.episode, 0, EPISODE).videos.values())
    print(f"{len(paths)} streams: {', '.join(os.path.basename(os.path.dirname(pth)) for pth in paths)}; "
          f"{os.cpu_count()} CPUs", flush=True)
    lines = []
    for decoder in a.decoders:
        for k in a.procs:
            line, rate = run(paths, decoder, k)
            lines.append(line)
            if rate is not None and a.record is not None:
                record("nvdec ceiling", dict(procs=k, decoder=decoder), None, rate, unit="frames/s",
                       path=record_path(a.record))
    return lines


if __name__ == "__main__":
    main()
