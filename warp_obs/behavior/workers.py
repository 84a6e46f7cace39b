"""Several episodes at once on one node without Ray: K worker processes sharing a queue of episodes.

One episode's ``rgbd_vid_to_pcd`` is bound by its six decoding threads, which decode one frame
at a time each; the GPU (and a CPU node's other cores) wait. On an H200 node of 16 CPUs with CPU
decoding, 1 episode at a time converted 724 frames/s, 2 at once 1,107-1,203, 4 1,613, 6 2,103 and
8 2,107 (bench/RESULTS.md, session 26, ``bench/e2e_workers.py``): the node stops gaining near 3
CPUs an episode, which is the ``auto`` rule below.

Each worker runs ``convert_episode``, the plain job's step (done-check, claim, atomic write,
release), so these workers, other nodes' workers, Ray runs and reruns can share one output
folder. Workers are spawned (never forked: a CUDA context does not survive a fork), each with
its own CUDA context, video decoders, HDF5 writer process and a 1/K share of torch's CPU threads.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue
import signal
import time
from dataclasses import asdict
from typing import Callable, Dict, List, Optional, Sequence, Union

from .offline import EpisodeResult, JobSummary, convert_episode

CPUS_AN_EPISODE = 3  # where session 26's node stopped gaining (16 CPUs: 6 episodes at once, 2,103 frames/s)
MAX_AT_ONCE = 8  # each episode holds a CUDA context (~0.5 GB) and a batch of frames


def node_cpus() -> int:
    """CPUs this process may run on (its affinity mask: what SLURM or taskset gave it)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def auto_episodes_per_gpu(cpus_per_device: float) -> int:
    """Episodes to convert at once on one device that has ``cpus_per_device`` CPUs to itself:
    one every ``CPUS_AN_EPISODE`` CPUs, at least 1, at most ``MAX_AT_ONCE``."""
    return int(max(1, min(MAX_AT_ONCE, cpus_per_device // CPUS_AN_EPISODE)))


def check_episodes_per_gpu(value) -> Union[int, str]:
    """``value`` if it is ``"auto"`` or an int >= 1, else ValueError naming the argument."""
    if value == "auto" or (isinstance(value, int) and not isinstance(value, bool) and value >= 1):
        return value
    raise ValueError(f"episodes_per_gpu: expected an int >= 1 or 'auto', got {value!r}")


def episodes_at_once(episodes_per_gpu, device=None, cpus: Optional[int] = None) -> int:
    """The number of local workers for ``episodes_per_gpu`` (an int, or ``"auto"``: from the CPUs
    per CUDA device of this node, or all of its CPUs for a CPU device)."""
    check_episodes_per_gpu(episodes_per_gpu)
    if episodes_per_gpu != "auto":
        return episodes_per_gpu
    cpus = node_cpus() if cpus is None else cpus
    import torch

    on_cuda = (torch.device(device).type == "cuda") if device is not None else torch.cuda.is_available()
    gpus = torch.cuda.device_count() if on_cuda else 1
    return auto_episodes_per_gpu(cpus / max(1, gpus))


class _Stop(BaseException):
    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _raise_stop(signum, frame):
    raise _Stop(signum)


def _worker(index: int, data_folder: str, task_id: int, todo, events, kwargs: dict, threads: int) -> None:
    # SIGTERM (the parent's, or the batch system's) and SIGINT (Ctrl-C reaches the whole process
    # group) end the episode in hand the way the plain job does: its temp file and claim removed
    for s in (signal.SIGTERM, signal.SIGINT):
        signal.signal(s, _raise_stop)
    code = 0
    try:
        import torch

        from .. import _torch

        torch.set_num_threads(threads)
        _torch.set_quiet(True)  # one Warp banner a worker would garble the parent's bar
        while True:
            episode = todo.get()
            if episode is None:
                break
            events.put(("start", index, episode))
            result = convert_episode(data_folder, task_id, episode, progress=False, **kwargs)
            events.put(("result", index, asdict(result)))
    except _Stop as exc:
        for s in (signal.SIGTERM, signal.SIGINT):  # Ctrl-C and then the parent's SIGTERM: stop once
            signal.signal(s, signal.SIG_IGN)
        code = 128 + exc.signum
    events.put(("exit", index, code))
    events.close()
    events.join_thread()  # the parent gets every message before it sees this process end
    os._exit(code)


class EpisodeWorkers:
    """K worker processes converting a task's episodes on one device.

    ``in_flight`` holds the episodes being converted (worker index -> episode): after an
    interrupt it names those whose temporary files and claims the workers removed.
    """

    def __init__(self, data_folder: str, task_id: int, workers: int, **kwargs):
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise ValueError(f"workers: expected an int >= 1, got {workers!r}")
        self.data_folder, self.task_id = os.fspath(data_folder), int(task_id)
        self.workers, self.kwargs = workers, kwargs
        self.in_flight: Dict[int, int] = {}

    def run(self, episodes: Sequence[int], on_result: Optional[Callable[[EpisodeResult], None]] = None,
            stop_timeout_s: float = 60.0) -> JobSummary:
        """Convert ``episodes`` and return the job's summary; ``on_result`` gets each episode's
        result as it arrives. A worker that dies (SIGKILL, out of memory) fails the episode it
        held (its stale claim is taken over by the next run); the others go on. An exception in
        the caller's thread (the CLI's SIGTERM, KeyboardInterrupt) stops every worker with SIGTERM
        and propagates once they have cleaned up."""
        episodes = [int(e) for e in episodes]
        k = min(self.workers, max(1, len(episodes)))
        ctx = mp.get_context("spawn")
        todo, events = ctx.Queue(), ctx.Queue()
        for ep in episodes:
            todo.put(ep)
        for _ in range(k):
            todo.put(None)
        threads = max(1, node_cpus() // k)
        procs = [ctx.Process(target=_worker, name=f"warp-obs-worker-{i}",
                             args=(i, self.data_folder, self.task_id, todo, events, self.kwargs, threads))
                 for i in range(k)]
        summary = JobSummary()
        left = set(episodes)
        ended: set = set()
        self.in_flight = {}

        def report(r: EpisodeResult) -> None:
            left.discard(r.episode)
            summary.add(r)
            if on_result is not None:
                on_result(r)

        def handle(kind: str, i: int, payload) -> None:
            if kind == "start":
                self.in_flight[i] = payload
            elif kind == "result":
                self.in_flight.pop(i, None)
                report(EpisodeResult(**payload))
            else:
                ended.add(i)

        t0 = time.perf_counter()
        try:
            for p in procs:
                p.start()
            while len(ended) < k:
                try:
                    handle(*events.get(timeout=0.5))
                    continue
                except queue.Empty:
                    pass
                dead = [i for i, p in enumerate(procs) if i not in ended and p.exitcode is not None]
                if not dead:
                    continue
                self._drain(events, handle)  # what they sent before they ended
                for i in dead:
                    if i in ended:
                        continue
                    ended.add(i)
                    ep = self.in_flight.pop(i, None)
                    if ep is not None:
                        report(EpisodeResult(ep, "failed", error=f"its worker process died (exit code "
                                                                  f"{procs[i].exitcode}); rerun to convert it"))
            for ep in sorted(left):  # every worker ended before these were taken
                report(EpisodeResult(ep, "failed", error="not converted: every worker process had died"))
        except BaseException:
            self._stop(procs, stop_timeout_s)
            self._drain(events, handle)
            raise
        finally:
            for p in procs:
                p.join(timeout=stop_timeout_s)
            for q in (todo, events):
                q.cancel_join_thread()
                q.close()
        summary.seconds = time.perf_counter() - t0
        return summary

    @staticmethod
    def _drain(events, handle) -> None:
        while True:
            try:
                handle(*events.get(timeout=0.05))
            except queue.Empty:
                return
            except (EOFError, OSError):
                return

    @staticmethod
    def _stop(procs: List, timeout_s: float) -> None:
        for p in procs:
            if p.is_alive():
                p.terminate()  # SIGTERM: the worker removes its temp file and claim, then exits
        deadline = time.monotonic() + timeout_s
        for p in procs:
            if p.pid is not None:
                p.join(timeout=max(0.0, deadline - time.monotonic()))
            if p.is_alive():
                p.kill()
