"""The decoders alone, as the offline job runs them: many episodes at once, each episode's six
videos opened by the job's own loaders (``rgbd_vid_to_pcd``'s sizes and batch), drained as the
job drains them, the frames converted to the loaders' batches on the GPU and then dropped (no
point clouds, no HDF5). Beside each stack's rate, what the node's engines and CPUs did.

- ``nvdec``: one process (one CUDA context; ``--processes N``: N, the episodes at once shared
  out), ``--at-once`` episodes in threads, each episode's six NVDEC decoders stepped in turn
  (PyNvVideoCodec's threaded decoders, the job's path). Timed after a first round of
  ``--at-once`` episodes, which leaves their decoders idle for the next, as in a job's process
  after its first round: the rate is the job's steady state, without the decoders' making;
- ``cpu``: ``--at-once`` processes, one episode each, CPU decoding (FFmpeg's frame threads),
  as the job's CPU workers.

The engines' and CPUs' load is sampled over the timed part only.

    python -m warp_obs.bench.decoders --data DIR [--source-episode 10] [--stacks nvdec cpu]
        [--at-once 8] [--processes 1 2] [--episodes 16] [--record [PATH]]

DIR holds the task's episodes (``bench/cli_workers.py --data DIR`` writes them); the episode
``--source-episode`` is copied under ``--episodes`` ids first.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import queue
import threading
import time

import torch

from .common import EngineLoad, add_record_arg, card, record, record_path

FIRST = 100


def drain_episode(folder: str, episode: int, device: torch.device, decoder: str) -> int:
    """Every frame of ``episode``'s six videos through the job's loaders, as ``rgbd_vid_to_pcd``
    takes them; the video frames converted."""
    import contextlib

    from warp_obs import _torch as tb
    from warp_obs.behavior.layout import EpisodePaths
    from warp_obs.behavior.offline import _next_batch, _open_loaders, parquet_rows
    from warp_obs.constants import ROBOT_CAMERA_NAMES

    cams = ROBOT_CAMERA_NAMES["R1Pro"]
    paths = EpisodePaths.of(folder, 0, episode, cams)
    frames = parquet_rows(paths.parquet)
    batch = 500
    with contextlib.ExitStack() as stack:
        stack.enter_context(tb.stream_of_its_own(device))  # as rgbd_vid_to_pcd: synchronised at the end
        loaders, _ = _open_loaders(stack, paths, cams, 4, batch, frames, device, decoder)
        for i in range(0, frames, batch):
            _next_batch(loaders, i, min(batch, frames - i), frames)
    return frames * len(loaders)


def _drain_in_threads(folder: str, episodes, at_once: int, device: torch.device) -> int:
    """``at_once`` threads of this process draining ``episodes``: the video frames drained."""
    todo = queue.Queue()
    for ep in episodes:
        todo.put(ep)
    done, errors, lock = [0], [], threading.Lock()

    def run():
        while True:
            try:
                ep = todo.get_nowait()
            except queue.Empty:
                return
            try:
                n = drain_episode(folder, ep, device, "nvdec")
            except Exception as exc:  # reported below
                errors.append(exc)
                return
            with lock:
                done[0] += n

    threads = [threading.Thread(target=run) for _ in range(at_once)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    if errors:
        raise errors[0]
    return done[0]


def _warm(folder: str, episodes, at_once: int, device: torch.device) -> None:
    """A first round, untimed: Warp's modules loaded, and ``at_once`` episodes' decoders made and
    left idle in this process, as a job's NVDEC process holds them after its first round (the
    driver makes decoders one after another; a job makes them once)."""
    from warp_obs import warmup

    warmup(str(device))
    _drain_in_threads(folder, list(episodes[:at_once]), at_once, device)


def nvdec_stack(folder: str, episodes, at_once: int, device: torch.device, processes: int = 1) -> dict:
    """``at_once`` episodes at once in threads of ``processes`` processes (1: this one) draining
    ``episodes`` after a first round: (video frames, seconds, the engines' load while timed)."""
    if processes > 1:
        return _nvdec_processes(folder, episodes, at_once, device, processes)
    _warm(folder, episodes, at_once, device)
    with EngineLoad() as load:
        t0 = time.perf_counter()
        frames = _drain_in_threads(folder, episodes, at_once, device)
        seconds = time.perf_counter() - t0
    return dict(frames=frames, seconds=seconds, load=load)


def _nvdec_worker(folder, episodes, at_once, ready, go, results, device) -> None:
    dev = torch.device(device)
    try:
        _warm(folder, episodes, at_once, dev)
        ready.put(None)
        go.wait()
        results.put(_drain_in_threads(folder, episodes, at_once, dev))
    except Exception as exc:  # the parent raises it
        ready.put(repr(exc))
        results.put(repr(exc))


def _share(items, k: int, i: int) -> list:
    """Share ``i`` of ``k`` of ``items``, shared out evenly in order."""
    n, r = divmod(len(items), k)
    a = i * n + min(i, r)
    return list(items[a:a + n + (1 if i < r else 0)])


def _get(q, procs, timeout: float, what: str):
    """The next item of ``q``, or RuntimeError naming a process of ``procs`` that died first (a
    crash in the binding's native threads sends nothing) or the wait that ran out."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            return q.get(timeout=0.5)
        except queue.Empty:
            dead = [(i, p.exitcode) for i, p in enumerate(procs) if p.exitcode not in (None, 0)]
            if dead:
                raise RuntimeError(f"process {dead[0][0]} exited with code {dead[0][1]} before its {what}") from None
    raise RuntimeError(f"no process gave its {what} in {timeout:.0f} s")


def _timed(procs, ready, go, results) -> dict:
    """Start ``procs``, wait for each one's ``ready`` (None, or what failed), then time them from
    one ``go`` until each has put its frames (or what failed) on ``results``. A process that
    fails or dies fails the run, and every other is ended."""
    finished = False
    try:
        for p in procs:
            p.start()
        for _ in procs:
            problem = _get(ready, procs, 600, "first round")
            if problem is not None:
                raise RuntimeError(f"a process failed its first round: {problem}")
        with EngineLoad() as load:
            t0 = time.perf_counter()
            go.set()
            got = [_get(results, procs, 3600, "frames") for _ in procs]
            seconds = time.perf_counter() - t0
        finished = True
    finally:
        for p in procs:
            if not finished and p.is_alive():
                p.terminate()
            p.join(timeout=60)
            if p.is_alive():
                p.kill()
                p.join()
    bad = [g for g in got if isinstance(g, str)]
    if bad:
        raise RuntimeError(f"a process failed: {bad[0]}")
    return dict(frames=sum(got), seconds=seconds, load=load)


def _nvdec_processes(folder: str, episodes, at_once: int, device: torch.device, processes: int) -> dict:
    """``processes`` processes (a CUDA context each; no more than ``at_once``), each with its
    share of ``at_once`` and of ``episodes``, timed together from their common start once every
    one has had its first round."""
    processes = min(processes, at_once)
    ctx = mp.get_context("spawn")
    ready, results, go = ctx.Queue(), ctx.Queue(), ctx.Event()
    return _timed([ctx.Process(target=_nvdec_worker, args=(folder, _share(episodes, processes, i),
                                                           len(_share(range(at_once), processes, i)), ready, go,
                                                           results, str(device)))
                   for i in range(processes)], ready, go, results)


def _cpu_worker(folder, todo, ready, go, results, device) -> None:
    from warp_obs import warmup

    dev = torch.device(device)
    try:
        warmup(str(dev))
        torch.set_num_threads(1)
        ready.put(None)
        go.wait()
        n = 0
        while True:
            try:
                ep = todo.get_nowait()
            except queue.Empty:
                break
            n += drain_episode(folder, ep, dev, "cpu")
        results.put(n)
    except Exception as exc:  # the parent raises it
        ready.put(repr(exc))
        results.put(repr(exc))


def cpu_stack(folder: str, episodes, at_once: int, device: torch.device) -> dict:
    """``at_once`` processes draining ``episodes`` with CPU decoding."""
    ctx = mp.get_context("spawn")
    todo, ready, results, go = ctx.Queue(), ctx.Queue(), ctx.Queue(), ctx.Event()
    for ep in episodes:
        todo.put(ep)
    return _timed([ctx.Process(target=_cpu_worker, args=(folder, todo, ready, go, results, str(device)))
                   for _ in range(at_once)], ready, go, results)


def main(argv=None) -> list:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--data", required=True, help="the task's folder (the dataset root's parent)")
    p.add_argument("--source-episode", type=int, default=10, help="the episode copied under --episodes ids")
    p.add_argument("--episodes", type=int, default=16)
    p.add_argument("--stacks", nargs="+", default=["nvdec", "cpu"], choices=["nvdec", "cpu"])
    p.add_argument("--at-once", nargs="+", type=int, default=[8], help="episodes at once (one run each)")
    p.add_argument("--processes", nargs="+", type=int, default=[1],
                   help="nvdec: the episodes at once shared out over N processes, no more than --at-once "
                        "(one run each)")
    p.add_argument("--device", default="cuda")
    add_record_arg(p)
    a = p.parse_args(argv)
    if min(a.processes) < 1 or min(a.at_once) < 1:
        p.error("--processes, --at-once: expected ints >= 1")
    from warp_obs.behavior.layout import EpisodePaths
    from warp_obs.behavior.offline import parquet_rows
    from warp_obs.demo.synthetic import copy_episode

    dev = torch.device(a.device)
    ids = list(range(FIRST, FIRST + a.episodes))
    copy_episode(a.data, a.source_episode, ids)
    frames = parquet_rows(EpisodePaths.of(a.data, 0, FIRST).parquet)
    name = card(dev)
    print(f"{name}, {os.cpu_count()} CPUs; {a.episodes} episodes of {frames} frames (six videos each)", flush=True)
    lines = []
    runs = []
    for stack in a.stacks:
        for k in a.at_once:  # no more NVDEC processes than episodes at once: each has one at least
            runs += [(stack, k, n) for n in (sorted({min(n, k) for n in a.processes}) if stack == "nvdec" else [1])]
    for stack, k, n in runs:
        r = nvdec_stack(a.data, ids, k, dev, n) if stack == "nvdec" else cpu_stack(a.data, ids, k, dev)
        load = r["load"]
        cores = load.cpus_busy
        rate = r["frames"] / r["seconds"]
        procs = f" in {n} processes" if n > 1 else ""
        line = (f"decoders {stack}, {k} episodes at once{procs}: {rate:,.0f} video frames/s "
                f"({rate / 6:,.0f} episode frames/s; {r['frames']} frames in {r['seconds']:.1f} s), "
                f"{cores:.1f} CPUs busy; {load.text()} | {name}")
        print(line, flush=True)
        lines.append(line)
        if a.record is not None:
            extra = dict(episode_frames_per_s=rate / 6, cpus_busy=cores, **(load.summary() or {}))
            params = dict(stack=stack, at_once=k, episodes=a.episodes, frames=frames)
            if n > 1:
                params["processes"] = n
            record("decoders", params, None, rate,
                   unit="frames/s", path=record_path(a.record), extra=extra, device=dev)
    return lines


if __name__ == "__main__":
    main()
