"""The offline job's six loaders without the job: how fast do ``RGBVideoLoader`` and
``DepthVideoLoader`` deliver batches on NVDEC and on the CPU, one stream alone and an episode's
six at once (drained in turn, as ``rgbd_vid_to_pcd`` does), and where a decoding thread's time
goes per NVDEC frame (FFmpeg's decode, the planes' export, the plane kernel, the wait for it).

On an H200 (session 21) the decoders alone gave 5,300 frames/s of 720 x 720 depth in seven
threads (``pynvc_probe --scaling``), but the job with NVDEC took 84-154 episode frames/s, its
main thread waiting for frames 72-76% of the time: the loaders' own per-frame work is measured
here. (Session 21's run used the loaders' default stride of 1, overlapping batches: its frame
rates counted every window and are void; its step times stand, with the main thread's extra
work a batch competing for the interpreter.)

    python -m warp_obs.bench.nvdec_loaders [--frames 600] [--batch 50] [--episode DIR]

``--episode DIR``: the streams of the synthetic episode that bench/e2e.py writes (``--data DIR``),
head camera and one wrist, instead of the probe's own: the job's content, so that the loaders'
rate here and the job's compare.
"""

from __future__ import annotations

import argparse
import collections
import functools
import os
import sys
import threading
import time

import torch

from warp_obs.behavior import video

from .common import setting
from .nvdec_probe import write_streams

KINDS = (("rgb", video.RGBVideoLoader, (180, 180)), ("depth", video.DepthVideoLoader, (180, 180)),
         ("rgb480", video.RGBVideoLoader, (120, 120)), ("depth480", video.DepthVideoLoader, (120, 120)))


class StepTimes:
    """Seconds per decoding-thread step, summed over threads (wrapping the loaders' methods)."""

    def __init__(self):
        self.lock = threading.Lock()
        self.totals = collections.Counter()
        self.counts = collections.Counter()
        self.saved = []

    def wrap(self, owner, name: str, label: str) -> None:
        fn = getattr(owner, name)
        self.saved.append((owner, name, fn))

        @functools.wraps(fn)
        def timed(*a, **kw):
            t0 = time.perf_counter()
            try:
                return fn(*a, **kw)
            finally:
                dt = time.perf_counter() - t0
                with self.lock:
                    self.totals[label] += dt
                    self.counts[label] += 1

        setattr(owner, name, timed)

    def restore(self) -> None:
        for owner, name, fn in reversed(self.saved):
            setattr(owner, name, fn)
        self.saved.clear()

    def line(self) -> str:
        return ", ".join(f"{k} {self.totals[k] / max(self.counts[k], 1) * 1e6:.0f} us x {self.counts[k]}"
                         for k in self.totals)


def episode_streams(folder: str, episode: int = 10) -> dict:
    """The four kinds of stream from a written episode: the head camera's and a wrist's."""
    from warp_obs.behavior.layout import EpisodePaths
    from warp_obs.constants import ROBOT_CAMERA_NAMES

    videos = EpisodePaths.of(folder, 0, episode).videos
    wrist = next(c for c in ROBOT_CAMERA_NAMES["R1Pro"] if c != "head")
    return {"rgb": videos[("head", "rgb")], "depth": videos[("head", "depth_linear")],
            "rgb480": videos[(wrist, "rgb")], "depth480": videos[(wrist, "depth_linear")]}


def describe(files: dict) -> None:
    """Each stream's frames and coded bytes a frame (decoding time follows the bitstream)."""
    import av

    for kind, path in files.items():
        with av.open(path) as c:
            n = c.streams.video[0].frames
        print(f"{kind}: {n} frames, {os.path.getsize(path) / max(n, 1) / 1e3:.1f} kB a frame ({path})", flush=True)


def _sync() -> None:
    if torch.cuda.is_available():
        torch.cuda.synchronize()


def drain(loaders: list) -> int:
    """Every batch of every loader, taken in turn as the job takes them; frames per loader."""
    n = 0
    its = [iter(ld) for ld in loaders]
    while True:
        got = [next(it, None) for it in its]
        if any(g is None for g in got):
            return n
        _sync()
        n += got[0].shape[0]


def open_loaders(files: dict, kinds, decoder: str, batch: int) -> list:
    device = "cuda" if torch.cuda.is_available() else "cpu"
    # stride = batch: batches that do not overlap, as the job reads them (the loaders' default
    # stride of 1 slides a window a frame at a time)
    return [cls(None, 0, "x", "0", path=files[kind], batch_size=batch, stride=batch, output_size=size,
                device=device, decoder=decoder) for kind, cls, size in kinds]


def run_case(files: dict, kinds, decoder: str, batch: int, label: str) -> str:
    t0 = time.perf_counter()
    loaders = open_loaders(files, kinds, decoder, batch)
    t1 = time.perf_counter()
    try:
        n = drain(loaders)
    finally:
        for ld in loaders:
            ld.close()
    dt = time.perf_counter() - t0  # from the opening: the loaders start decoding as they open
    line = (f"{label}, {decoder}: {n / dt:.0f} frames/s a stream ({len(kinds) * n / dt:.0f} in all; "
            f"{n} frames each, {dt:.2f} s from opening, of which opening {t1 - t0:.2f} s)")
    print(line, flush=True)
    return line


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--frames", type=int, default=600)
    p.add_argument("--batch", type=int, default=50)
    p.add_argument("--episode", default=None, help="the folder of bench/e2e.py's episode (its --data)")
    p.add_argument("--switch", type=float, nargs="+", default=None,
                   help="only the six streams, under each sys.setswitchinterval (seconds; Python's is 0.005)")
    a = p.parse_args(argv)
    cuda = torch.cuda.is_available()
    _sync()
    print(f"GPU {torch.cuda.get_device_name(0)}" if cuda else "no GPU: CPU decoding only", flush=True)
    files = episode_streams(a.episode) if a.episode else write_streams(a.frames)
    describe(files)
    episode = [KINDS[0], KINDS[1], KINDS[2], KINDS[3], KINDS[2], KINDS[3]]
    if a.switch:  # only the six streams, under each of Python's thread switch intervals
        saved = sys.getswitchinterval()
        try:
            for decoder in ("nvdec", "cpu") if cuda else ("cpu",):
                for interval in a.switch:
                    sys.setswitchinterval(interval)
                    run_case(files, episode, decoder, a.batch,
                             f"an episode's six streams, switch interval {interval * 1e3:g} ms")
        finally:
            sys.setswitchinterval(saved)
        return
    for decoder in ("nvdec", "cpu") if cuda else ("cpu",):
        for kind in KINDS:
            run_case(files, [kind], decoder, a.batch, f"{kind[0]} alone")
        if decoder != "cpu":
            run_case(files, episode, decoder, a.batch, "an episode's six streams")
        else:  # a decoding thread's work a frame, RGB both ways (swscale's whole frame: before a2d10a6)
            for planes, how in ((None, "rgb as the default takes it"), (False, "rgb by swscale's whole frame"),
                                (True, "rgb by the kept pixels' planes")):
                steps = StepTimes()
                steps.wrap(video.RGBVideoLoader, "_decode", "rgb frame")
                steps.wrap(video.DepthVideoLoader, "_decode", "depth frame")
                try:
                    with setting(video.RGBVideoLoader, "cpu_planes", planes):
                        run_case(files, episode, decoder, a.batch, f"an episode's six streams, {how}")
                finally:
                    steps.restore()
                print("  in the decoding threads: " + steps.line(), flush=True)
        if decoder == "nvdec":  # the default's other way: a synchronise a frame (0 in flight a thread)
            with setting(video.VideoLoader, "hw_inflight", 0):
                run_case(files, episode, decoder, a.batch, "an episode's six streams, a synchronise a frame")
    if not cuda:
        return
    # where an NVDEC decoding thread's time goes, the six streams at once
    steps = StepTimes()
    steps.wrap(video.VideoLoader, "_hw_planes", "planes (wait + export)")
    steps.wrap(video, "hw_frame_planes", "export")
    steps.wrap(video.RGBVideoLoader, "_decode", "rgb frame (all of it)")
    steps.wrap(video.DepthVideoLoader, "_decode", "depth frame (all of it)")
    try:
        run_case(files, episode, "nvdec", a.batch, "an episode's six streams, steps timed")
    finally:
        steps.restore()
    print("per NVDEC frame, the six threads together: " + steps.line(), flush=True)


if __name__ == "__main__":
    main()
