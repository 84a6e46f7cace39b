"""The offline job's HDF5 writer alone: how many frames a second one writer process takes in
(lzf chunks of 10 frames, as the seed), against the seed's way (h5py in the calling process).

At 1,000 frames/s the job writes 4,096 x 6 float32 x 1,000 = 98 MB/s. The writer compresses
and writes one batch while the job computes the next, so its rate is a ceiling for one episode
at a time; the batch it is given last is not overlapped (the tail). Frames are a fused cloud's
layout (xyz in metres, rgb in [0, 1]) from a seeded generator.

    python -m warp_obs.bench.h5_write [--frames 1000] [--batch 500] [--points 4096] [--record [PATH]]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import h5py
import numpy as np

from warp_obs.behavior.h5writer import EpisodeWriter

from .common import add_record_arg, card, record, record_path


def frames(n: int, points: int, seed: int = 0) -> np.ndarray:
    g = np.random.default_rng(seed)
    out = np.empty((n, points, 6), np.float32)
    out[..., :3] = g.uniform((-0.2, -1.0, -0.2), (1.0, 1.0, 1.5), (n, points, 3))
    out[..., 3:] = g.integers(0, 256, (n, points, 3)) / 255.0
    return out


def time_writer(path: str, data: np.ndarray, batch: int, chunk: int = 10) -> dict:
    """Seconds: open, each write call (returns once the writer has the batch), and close (the
    last batch, then fsync)."""
    T = data.shape[0]
    t0 = time.perf_counter()
    writes = []
    with EpisodeWriter(path, "data/x", data.shape, (min(chunk, T), *data.shape[1:])) as w:
        t_open = time.perf_counter() - t0
        for i in range(0, T, batch):
            t = time.perf_counter()
            w.write(i, data[i:i + batch])
            writes.append(time.perf_counter() - t)
        t = time.perf_counter()
    t_close = time.perf_counter() - t
    return dict(open=t_open, writes=writes, close=t_close, total=time.perf_counter() - t0)


def time_seed_way(path: str, data: np.ndarray, chunk: int = 10) -> float:
    t0 = time.perf_counter()
    with h5py.File(path, "w") as f:
        f.create_dataset("data/x", data=data, chunks=(min(chunk, data.shape[0]), *data.shape[1:]), compression="lzf")
    return time.perf_counter() - t0


def run(n: int = 1000, batch: int = 500, points: int = 4096, rounds: int = 2, record_to=None) -> list:
    """The benchmark's lines, a round each (the first also starts the writer process);
    ``record_to``: a results file to append its figures to (None: none)."""
    data = frames(n, points)
    folder = tempfile.mkdtemp(prefix="warp-obs-h5-")
    lines = []
    try:
        for r in range(rounds):  # the first round also starts the writer process
            path = os.path.join(folder, f"w{r}.hdf5")
            t = time_writer(path, data, batch)
            with h5py.File(path, "r") as f:
                if not np.array_equal(f["data/x"][...], data):
                    raise AssertionError(f"{path}: the frames read back differ from those written")
            seed = time_seed_way(os.path.join(folder, f"s{r}.hdf5"), data)
            mb = data.nbytes / 1e6
            line = (f"HDF5 writer, {n} x {points} x 6 float32 ({mb:.0f} MB) in batches of {batch}, round {r + 1}: "
                    f"{n / t['total']:.0f} frames/s ({t['total']:.2f} s: open {t['open']:.2f}, writes "
                    + "/".join(f"{w:.2f}" for w in t["writes"]) + f", close (last batch + fsync) {t['close']:.2f}; "
                    f"compressed to {os.path.getsize(path) / data.nbytes:.0%}) | "
                    f"seed's way (h5py in the caller, no overlap) "
                    f"{n / seed:.0f} frames/s ({seed:.2f} s) | {card()}")
            print(line, flush=True)
            lines.append(line)
            if record_to is not None:
                record("h5 write", dict(frames=n, batch=batch, points=points, round=r + 1), n / seed,
                       n / t["total"], unit="frames/s", path=record_to,
                       reference_name="the seed's way: h5py in the caller")
    finally:
        import shutil

        shutil.rmtree(folder, ignore_errors=True)
    return lines


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--frames", type=int, default=1000)
    p.add_argument("--batch", type=int, default=500)
    p.add_argument("--points", type=int, default=4096)
    p.add_argument("--rounds", type=int, default=2)
    add_record_arg(p)
    a = p.parse_args(argv)
    run(a.frames, a.batch, a.points, a.rounds, record_to=record_path(a.record))


if __name__ == "__main__":
    main()
