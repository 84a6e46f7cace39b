"""The offline job's six loaders without the job: how fast ``RGBVideoLoader`` and
``DepthVideoLoader`` deliver batches on NVDEC and on the CPU, one stream alone and an episode's
six at once (drained in turn, as ``rgbd_vid_to_pcd`` does), and where a decoding thread's time
goes a frame (the whole ``_decode``; on NVDEC also the wait after FFmpeg's copy and the planes'
export). Beside ``bench/tools/nvdec_ceiling.py`` (the bare decoders, frames dropped) it tells what
the loaders' own per-frame work costs (docs/design/gpu-decoding.md).

    python bench/tools/nvdec_loaders.py [--episode DIR | --frames 600] [--batch 50]

``--episode DIR``: the head camera's and a wrist's streams of the synthetic episode 10 that
``bench/e2e.py --data DIR`` writes (``--detail 0.3 --preset default``: textured, as BEHAVIOR's
videos cost a decoder); without it a flat ``--frames``-frame episode is written to a temporary
folder first.
"""

from __future__ import annotations

import argparse
import collections
import functools
import os
import shutil
import tempfile
import threading
import time

import torch

from warp_obs.behavior.layout import EpisodePaths
from warp_obs.behavior.video import DepthVideoLoader, RGBVideoLoader, VideoLoader
from warp_obs.behavior.video import loader as loader_module
from warp_obs.constants import ROBOT_CAMERA_NAMES

EPISODE = 10
KINDS = (("rgb", RGBVideoLoader, (180, 180)), ("depth", DepthVideoLoader, (180, 180)),
         ("rgb480", RGBVideoLoader, (120, 120)), ("depth480", DepthVideoLoader, (120, 120)))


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


def episode_streams(folder: str) -> dict:
    """The four kinds of stream of episode 10: the head camera's and a wrist's."""
    videos = EpisodePaths.of(folder, 0, EPISODE).videos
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


def run_timed(files: dict, kinds, decoder: str, batch: int) -> str:
    """The six streams with each decoding-thread step timed (the wrappers' own cost included,
    and the main thread's work competing for the interpreter: an upper bound a step)."""
    steps = StepTimes()
    if decoder == "nvdec":
        steps.wrap(VideoLoader, "_hw_planes", "planes (wait + export)")
        steps.wrap(loader_module, "hw_frame_planes", "export")
    steps.wrap(RGBVideoLoader, "_decode", "rgb frame (all of it)")
    steps.wrap(DepthVideoLoader, "_decode", "depth frame (all of it)")
    try:
        run_case(files, kinds, decoder, batch, "an episode's six streams, steps timed")
    finally:
        steps.restore()
    line = f"per {decoder} frame, the six threads together: " + steps.line()
    print(line, flush=True)
    return line


def main(argv=None) -> list:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--frames", type=int, default=600, help="frames of the episode written without --episode")
    p.add_argument("--batch", type=int, default=50)
    p.add_argument("--episode", default=None, help="the folder of bench/e2e.py's episode (its --data)")
    a = p.parse_args(argv)
    cuda = torch.cuda.is_available()
    _sync()
    print(f"GPU {torch.cuda.get_device_name(0)}" if cuda else "no GPU: CPU decoding only", flush=True)
    folder = a.episode or tempfile.mkdtemp(prefix="warp-obs-loaders-")
    try:
        if a.episode is None:
            from warp_obs.demo.synthetic import write_episode

            write_episode(folder, frames=a.frames, task_id=0, episode_id=EPISODE, device="cuda:0" if cuda else "cpu")
        files = episode_streams(folder)
        describe(files)
        episode = [KINDS[0], KINDS[1], KINDS[2], KINDS[3], KINDS[2], KINDS[3]]
        lines = []
        for decoder in ("nvdec", "cpu") if cuda else ("cpu",):
            for kind in KINDS:
                lines.append(run_case(files, [kind], decoder, a.batch, f"{kind[0]} alone"))
            lines.append(run_case(files, episode, decoder, a.batch, "an episode's six streams"))
            lines.append(run_timed(files, episode, decoder, a.batch))
        return lines
    finally:
        if a.episode is None:
            shutil.rmtree(folder, ignore_errors=True)


if __name__ == "__main__":
    main()
