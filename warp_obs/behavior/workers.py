"""Several episodes at once on one node without Ray: K worker processes taking a queue of episodes.

One episode's ``rgbd_vid_to_pcd`` is bound by its six decoding threads, which decode one frame
at a time each; the GPU (and a CPU node's other cores) wait. So a node converts several
episodes at once, and ``auto`` sizes that from its CPUs, GPUs, GPU memory and RAM
(``episodes_at_once``; the measurements behind the rule: docs/design/offline-job.md).

Each worker runs ``convert_episode``, the plain job's step (done-check, claim, atomic write,
release), so these workers, other nodes' workers, Ray runs and reruns can share one output
folder. Workers are spawned (never forked: a CUDA context does not survive a fork), each with
its own CUDA context, video decoders, HDF5 writer process and a 1/K share of torch's CPU threads;
a one-GPU job's first NVDEC process is the job's own instead, its episodes threads of it
(``_InThisProcess``).
"""

from __future__ import annotations

import collections
import contextlib
import faulthandler
import multiprocessing as mp
import multiprocessing.connection as mp_connection
import os
import pickle
import signal
import sys
import threading
import time
from dataclasses import asdict
from typing import Callable, Dict, List, Optional, Sequence, Tuple, Union

from . import claims
from .h5writer import signals_held
from .offline import EpisodeResult, JobSummary, completed, convert_episode

# auto: an episode every 2 CPUs a GPU, at most 8 at once: on the 16-CPU GPU nodes measured, 8
# at once beat 5 and matched 6, and no more than 8 was measured (docs/design/offline-job.md)
CPUS_AN_EPISODE = 2
MAX_AT_ONCE = 8
# decoders "nvdec" and "mixed": a GPU's NVDEC episodes run in threads of few processes (few CUDA
# contexts: contexts time-slice the GPU, which held many processes' decoders to a fraction of
# the engines' rate), this many at once, each episode's six decoders in native threads
# (docs/design/gpu-decoding.md)
NVDEC_AT_ONCE = 8
# CPUs a GPU's NVDEC process keeps busy at NVDEC_AT_ONCE episodes (docs/design/gpu-decoding.md)
NVDEC_CPUS = 8
# nvdec_processes="auto" for a job on one GPU decoding NVDEC_AT_ONCE or more episodes at once on
# NVDEC: two processes share out the decoders' hand-over (each episode's Python steps, under an
# interpreter lock a process) at a second CUDA context, which measured faster than one on such
# a job (docs/design/gpu-decoding.md); a job over several GPUs keeps one a GPU, as measured there
NVDEC_PROCESSES = 2


def episode_threads(at_once: int) -> int:
    """Threads of a worker that decodes ``at_once`` episodes at once in threads: half as many
    again finish episodes (their last batch compressed, written and renamed into place) while
    the others decode."""
    return at_once + at_once // 2 if at_once > 1 else 1


def node_cpus() -> int:
    """CPUs this process may run on (its affinity mask: what SLURM or taskset gave it)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def auto_episodes_per_gpu(cpus_per_device: float) -> int:
    """CPU-decoding episodes to convert at once on one device that has ``cpus_per_device`` CPUs
    to itself: one every ``CPUS_AN_EPISODE`` CPUs, at least 1, at most ``MAX_AT_ONCE``."""
    return int(max(1, min(MAX_AT_ONCE, cpus_per_device // CPUS_AN_EPISODE)))


def mixed_cpu_workers(cpus_per_device: float) -> int:
    """CPU-decoding workers beside a GPU's NVDEC process in a ``"mixed"`` job: one every
    ``CPUS_AN_EPISODE`` CPUs of those the NVDEC process leaves (``NVDEC_CPUS``: its threads'
    Python and its episodes' HDF5 writers), at most ``MAX_AT_ONCE``."""
    return int(max(0, min(MAX_AT_ONCE, (cpus_per_device - NVDEC_CPUS) // CPUS_AN_EPISODE)))


def _int_or_auto(name: str, value) -> Union[int, str]:
    """``value`` if it is ``"auto"`` or an int >= 1, else ValueError naming the argument ``name``."""
    if value == "auto" or (isinstance(value, int) and not isinstance(value, bool) and value >= 1):
        return value
    raise ValueError(f"{name}: expected an int >= 1 or 'auto', got {value!r}")


def check_episodes_per_gpu(value) -> Union[int, str]:
    """``value`` if it is ``"auto"`` or an int >= 1, else ValueError naming the argument."""
    return _int_or_auto("episodes_per_gpu", value)


def worker_gpu_bytes(batch_size: int = 500) -> int:
    """GPU memory to allow a worker: its CUDA context and Warp's modules, a fixed part, and
    torch's working set, which grows with the batch: 0.75 GiB plus 0.5 GiB a 500-frame batch, a
    margin over what a worker was measured to hold on both (docs/design/offline-job.md)."""
    return int((0.75 + 0.5 * batch_size / 500) * 2 ** 30)


# a worker's RAM: a margin over its measured peak (docs/design/offline-job.md)
WORKER_HOST_BYTES = int(1.5 * 2 ** 30)


def available_ram() -> Optional[int]:
    """MemAvailable of /proc/meminfo in bytes (None where there is none)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def episodes_at_once(episodes_per_gpu, device=None, cpus: Optional[int] = None, batch_size: int = 500,
                     gpus: Optional[int] = None, gpu_bytes: Optional[int] = None,
                     ram_bytes: Optional[int] = None, decoder: str = "cpu") -> int:
    """Episodes converted at once on each device for ``episodes_per_gpu`` (an int, or
    ``"auto"``: CPU decoding's rule from the CPUs per CUDA device of this node, or all of its
    CPUs for a CPU device; ``"nvdec"`` on CUDA ``NVDEC_AT_ONCE``, ``"mixed"`` those and
    ``mixed_cpu_workers``), no more than 80% of the available RAM holds at
    ``WORKER_HOST_BYTES`` an episode, and on CUDA than 80% of the device's memory holds at
    ``worker_gpu_bytes(batch_size)``. ``cpus``, ``gpus``, ``gpu_bytes`` (the device's memory)
    and ``ram_bytes`` (the RAM available) default to this machine's."""
    check_episodes_per_gpu(episodes_per_gpu)
    if episodes_per_gpu != "auto":
        return episodes_per_gpu
    cpus = node_cpus() if cpus is None else cpus
    import torch

    on_cuda = (torch.device(device).type == "cuda") if device is not None else torch.cuda.is_available()
    if gpus is None:
        gpus = torch.cuda.device_count() if on_cuda else 1
    per = cpus / max(1, gpus)
    gpu_decoding = on_cuda and decoder in ("nvdec", "mixed")
    k = auto_episodes_per_gpu(per) if not gpu_decoding else (
        NVDEC_AT_ONCE + (mixed_cpu_workers(per) if decoder == "mixed" else 0))
    ram_bytes = available_ram() if ram_bytes is None else ram_bytes
    if ram_bytes is not None:  # a share of it: the node's GPUs each take k
        k = min(k, max(1, int(0.8 * ram_bytes / max(1, gpus) // WORKER_HOST_BYTES)))
    if on_cuda:
        if gpu_bytes is None:
            dev = torch.device(device) if device is not None else torch.device("cuda")
            gpu_bytes = torch.cuda.get_device_properties(dev.index or 0).total_memory
        k = min(k, max(1, int(0.8 * gpu_bytes // worker_gpu_bytes(batch_size))))
    return k


def visible_gpus() -> List[str]:
    """This process's GPUs as ``CUDA_VISIBLE_DEVICES`` names them (indices or UUIDs), in torch's
    order: what a worker pinned to one of them is given."""
    named = os.environ.get("CUDA_VISIBLE_DEVICES")
    if named is not None:
        return [g.strip() for g in named.split(",") if g.strip()]
    import torch

    return [str(i) for i in range(torch.cuda.device_count())]


def nvdec_refusal(device=None) -> Optional[str]:
    """Why a job on ``device`` (default: CUDA where there is one, else the CPU) cannot decode on
    NVDEC (a CPU device, PyNvVideoCodec missing); None: it can."""
    import torch

    from .video.nvdec import unavailable

    dev = torch.device(device) if device is not None else torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return unavailable(dev)


class Interrupted(BaseException):
    """SIGTERM (what SLURM and Kubernetes send) or SIGINT, raised where the job is: in the command
    (``raise_interrupted`` as its handler) and in each worker."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def raise_interrupted(signum, frame):
    raise Interrupted(signum)


def stacks_on_crash() -> None:
    """Have a native crash of this process (a decoder library's abort, a segmentation fault)
    print every thread's Python stack to stderr before it dies: where it was, for a report.
    The process's own stderr (``sys.__stderr__``), not one a caller swapped in for a while;
    nothing where it has no file descriptor."""
    try:
        faulthandler.enable(file=sys.__stderr__)
    except (AttributeError, ValueError, OSError):  # io.UnsupportedOperation is an OSError
        pass


def _worker_interrupted(signum, frame):
    # a worker stops once: a second SIGTERM (the batch system's and the parent's, ms apart) must
    # not cut its episodes' cleanup short
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    raise Interrupted(signum)


JOB_DECODERS = ("cpu", "nvdec", "mixed")


def worker_kwargs(kwargs: dict, index: int, workers: int) -> dict:
    """A job's ``convert_episode`` options as worker ``index`` of ``workers`` takes them: its own
    decoder where the job names one (``worker_decoder``)."""
    if "decoder" not in kwargs:
        return kwargs
    return dict(kwargs, decoder=worker_decoder(kwargs["decoder"], index, workers))


def job_decoder(decoder: str, on_corrupt: str = "raise", device=None, at_once: int = 2) -> str:
    """The CLI's ``--decoder``, ``"auto"`` made concrete: NVDEC (a GPU's episodes in threads)
    where ``device`` is CUDA with PyNvVideoCodec, the job converts corrupt streams
    (``on_corrupt="warn"``) and runs episodes ``at_once`` a GPU (more than one): that job measured
    faster end to end than CPU decoding on the GPU nodes measured. CPU decoding otherwise: on a CPU
    node, without PyNvVideoCodec, one episode at a time (a Ray task's, a one-episode job: there
    CPU decoding measured faster), and for ``on_corrupt="raise"`` (the default), because NVDEC
    conceals damage inside a frame and only CPU decoding can fail an episode for it
    (docs/design/gpu-decoding.md). A named decoder is checked and kept."""
    if decoder == "auto":
        use = on_corrupt == "warn" and at_once > 1 and nvdec_refusal(device) is None
        return "nvdec" if use else "cpu"
    worker_decoder(decoder, 0, 1)  # the choice checked
    return decoder


def worker_decoder(decoder: str, index: int, workers: int) -> str:
    """The decoder of worker ``index`` of ``workers`` in a job asked for ``decoder``. ``"mixed"``
    runs the node's two kinds of decoder at once: even workers on NVDEC, odd ones on the CPU.
    An NVDEC worker costs the node's CPUs a fraction of what a CPU-decoding one does, so both
    kinds keep busy side by side. A lone worker decodes on the CPU, the faster of the two for
    one episode at a time (docs/design/gpu-decoding.md)."""
    if decoder not in JOB_DECODERS:
        raise ValueError(f"decoder: expected one of {', '.join(JOB_DECODERS)}, got {decoder!r}")
    if decoder != "mixed":
        return decoder
    return "nvdec" if workers > 1 and index % 2 == 0 else "cpu"


def check_nvdec_processes(value) -> Union[int, str]:
    """``value`` if it is ``"auto"`` or an int >= 1, else ValueError naming the argument."""
    return _int_or_auto("nvdec_processes", value)


def nvdec_processes_for(value, decoder: str, at_once: int, gpus: int = 1) -> int:
    """``nvdec_processes`` made concrete for a job of ``decoder`` converting ``at_once``
    episodes at once over ``gpus`` devices (1: a job on one GPU, the CLI's ``--device`` too): an
    int is kept; ``"auto"`` is ``NVDEC_PROCESSES`` for an ``"nvdec"`` job on one GPU of
    ``NVDEC_AT_ONCE`` or more at once, else 1."""
    check_nvdec_processes(value)
    if value != "auto":
        return value
    return NVDEC_PROCESSES if decoder == "nvdec" and gpus <= 1 and at_once >= NVDEC_AT_ONCE else 1


def process_plan(decoder: str, at_once: int, gpus: int = 1, cpus: Optional[int] = None,
                 nvdec_processes: int = 1) -> List[Tuple[str, int, int]]:
    """The worker processes of a local job converting ``at_once`` episodes at once over ``gpus``
    devices (shared out evenly), each as (decoder, episodes it converts at once, device slot):

    - ``"cpu"``: a process an episode;
    - ``"nvdec"``: ``nvdec_processes`` processes a GPU (no more than the GPU's episodes)
      converting its share of the episodes in threads (shared out evenly), so a process's
      decoders serve one CUDA context (``EpisodeWorkers.run`` runs the first of a job on one GPU
      in the job's own process);
    - ``"mixed"``: those, and beside them CPU-decoding processes for the CPUs they leave
      (``mixed_cpu_workers``, which counts the CPUs of one NVDEC process a GPU; at least one
      episode stays on NVDEC). A lone episode decodes on the CPU, the faster decoder for one
      episode at a time.
    """
    if check_nvdec_processes(nvdec_processes) == "auto":
        raise ValueError("nvdec_processes: expected an int >= 1 (nvdec_processes_for makes 'auto' one)")
    g = max(1, gpus)
    if decoder == "cpu" or (decoder == "mixed" and at_once == 1):
        return [("cpu", 1, i % g) for i in range(at_once)]  # round robin over the devices
    per_cpus = (node_cpus() if cpus is None else cpus) / g
    plan = []
    for slot in range(g):
        k = at_once // g + (1 if slot < at_once % g else 0)
        if not k:
            continue
        c = min(mixed_cpu_workers(per_cpus), k - 1) if decoder == "mixed" else 0
        n = min(nvdec_processes, k - c)
        plan += [("nvdec", (k - c) // n + (1 if i < (k - c) % n else 0), slot) for i in range(n)]
        plan += [("cpu", 1, slot)] * c
    return plan


class _Link:
    """A worker's end of its pipe to the job: its episode threads take the job's orders through
    it (an episode, or None: no more) and send it their messages, one thread at a time each way.

    A pipe a worker, not one queue for all: a process that dies mid-message (a decoder library's
    abort) or while holding a shared queue's lock would corrupt or block every other worker's
    messages and orders, where here it ends its own pipe only; and a pipe holds no named
    semaphore that must outlive the job's threads to be unlinked at its exit. A message is sent
    whole: SIGTERM's handler runs after it (``signals_held``), never between its bytes."""

    def __init__(self, conn):
        self.conn = conn
        self._sending, self._taking = threading.Lock(), threading.Lock()
        self.gone = False  # the job's end closed (the job ended or died): nothing more to take or tell

    def send(self, message) -> None:
        with self._sending:
            if self.gone:
                return
            try:
                with signals_held():
                    self.conn.send(message)
            except OSError:
                self.gone = True

    def take(self, stop: threading.Event) -> Optional[int]:
        """The next episode the job orders, waiting for it; None once the job says no more, its
        end closes or ``stop`` is set."""
        while not (stop.is_set() or self.gone):
            if not self._taking.acquire(timeout=0.2):
                continue
            try:
                if self.conn.poll(0.2):
                    with signals_held():
                        return self.conn.recv()
            except (EOFError, OSError):
                self.gone = True
            finally:
                self._taking.release()
        return None


def _convert_episodes(index: int, slot: int, data_folder: str, task_id: int, link: _Link, kwargs: dict,
                      stop: threading.Event, decoding: Optional[threading.Semaphore] = None) -> None:
    """A worker's episodes, as the job orders them through ``link``, until it orders no more,
    its end closes or ``stop`` is set; ``slot`` names this thread's place among the worker's
    episode threads, ``decoding`` the slots they decode in (``stop_on``)."""
    from .offline import Stopped, stop_on

    seen = os.environ.get("CUDA_VISIBLE_DEVICES")
    with stop_on(stop, decoding):
        while True:
            episode = link.take(stop)
            if episode is None:
                break
            link.send(("start", index, (slot, episode, seen)))
            try:
                result = convert_episode(data_folder, task_id, episode, progress=False, **kwargs)
            except Stopped:
                break
            link.send(("result", index, (slot, asdict(result))))


def _worker(index: int, data_folder: str, task_id: int, conn, kwargs: dict, threads: int, at_once: int = 1) -> None:
    stacks_on_crash()
    # SIGTERM (the parent's, or the batch system's) ends the episode in hand the way the plain job
    # does: its temp file and claim removed. SIGINT was ignored from the start (see run): Ctrl-C
    # reaches the whole process group, and the parent answers it with SIGTERM
    signal.signal(signal.SIGTERM, _worker_interrupted)
    link = _Link(conn)
    code = 0
    try:
        import torch

        from .. import _torch

        torch.set_num_threads(threads)
        _torch.set_quiet(True)  # one Warp banner a worker would garble the parent's bar
        stop = threading.Event()
        # SIGTERM reaches this (the main) thread: each episode thread stops at its next batch or
        # NVDEC step and cleans up as an interrupted episode does
        pool = []
        try:
            if at_once == 1:
                _convert_episodes(index, 0, data_folder, task_id, link, kwargs, stop)
            else:
                _start_episode_threads(index, data_folder, task_id, link, kwargs, stop, at_once, pool)
                for t in pool:
                    while t.is_alive():
                        t.join(timeout=0.2)
        except Interrupted:
            signal.signal(signal.SIGTERM, signal.SIG_IGN)  # the threads' cleanup is not cut short
            stop.set()
            for t in pool:
                if t.is_alive() or t.ident is not None:
                    t.join()
            raise
    except Interrupted as exc:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # stop once
        code = 128 + exc.signum
    link.send(("exit", index, code))  # in the pipe before the process ends: the job reads it after
    os._exit(code)


def _start_episode_threads(index: int, data_folder: str, task_id: int, link: _Link, kwargs: dict,
                           stop: threading.Event, at_once: int, pool: List[threading.Thread]) -> None:
    """Start a worker's ``episode_threads(at_once)`` threads, ``at_once`` of them decoding, each
    put in ``pool`` before it starts: an interrupt on the way leaves the caller every thread to
    stop and join."""
    import torch

    from ..warmup import warmup

    # Warp loads a module on its first launch, which two threads must not do at once
    dev = kwargs.get("device") or ("cuda" if torch.cuda.is_available() else "cpu")
    warmup(str(torch.device(dev)))
    decoding = threading.Semaphore(at_once)
    for k in range(episode_threads(at_once)):
        pool.append(threading.Thread(target=_convert_episodes, name=f"warp-obs-episode-{k}", daemon=True,
                                     args=(index, k, data_folder, task_id, link, kwargs, stop, decoding)))
        pool[-1].start()


class _InThisProcess:
    """A worker's episode threads run in the job's own process, for ``run``'s loop as a worker
    process is (its pipe's other end in this process too): the first NVDEC worker of a job on one
    GPU, which then starts converting without a process start and a second import of torch, Warp
    and the decoders, in the CUDA context the job already has. Its end is its ``exit`` message
    alone (``exitcode`` stays None: its threads cannot die apart from the job). A crash of the
    process ends the job (a worker process's has its episodes converted again); the outputs stay
    atomic and the claims of a dead pid are taken over at once, so a rerun resumes."""

    exitcode = None

    def __init__(self, index: int, data_folder: str, task_id: int, link: _Link, kwargs: dict, at_once: int):
        self.args = (index, data_folder, task_id, link, kwargs)
        self.at_once, self.index, self.link = at_once, index, link
        self.stop = threading.Event()
        self.pid = os.getpid()
        self.pool: List[threading.Thread] = []
        self._watch: Optional[threading.Thread] = None

    def start(self) -> None:
        _start_episode_threads(*self.args, self.stop, self.at_once, self.pool)

        def watch():
            for t in self.pool:
                t.join()
            from .video.nvdec import drop_idle

            try:
                drop_idle()  # the job's decoders go with it: this process may go on (a notebook)
            finally:
                self.link.send(("exit", self.index, 0))

        self._watch = threading.Thread(target=watch, name="warp-obs-episodes", daemon=True)
        self._watch.start()

    def _threads(self) -> List[threading.Thread]:
        return [*self.pool, *([self._watch] if self._watch else [])]

    def is_alive(self) -> bool:
        return any(t.is_alive() for t in self._threads())

    def terminate(self) -> None:  # each thread stops at its next batch or NVDEC step, cleaning up
        self.stop.set()

    def join(self, timeout: Optional[float] = None) -> None:
        deadline = None if timeout is None else time.monotonic() + timeout
        for t in self._threads():
            if t.ident is not None:
                t.join(None if deadline is None else max(0.0, deadline - time.monotonic()))

    def kill(self) -> None:  # threads cannot be killed: they were told to stop
        self.stop.set()


def _episodes(episodes: Sequence[int]) -> str:
    """'episode 00000012' or 'episodes 00000012, 00000013'."""
    return f"episode{'s' if len(episodes) > 1 else ''} " + ", ".join(f"{ep:08d}" for ep in episodes)


class EpisodeWorkers:
    """K worker processes converting a task's episodes on one device, or spread over ``gpus``
    (``CUDA_VISIBLE_DEVICES`` names, round robin: each worker sees only its GPU, as cuda:0, and
    ``kwargs`` must then leave ``device`` unset).

    ``in_flight`` holds the episodes being converted ((worker index, its thread) -> episode):
    after an interrupt it names those whose temporary files and claims the workers removed.
    Workers are laid out by ``process_plan``: with ``decoder="nvdec"`` or ``"mixed"`` a GPU's
    NVDEC episodes are threads of ``nvdec_processes`` processes a GPU (an int >= 1, or
    ``"auto"``: ``nvdec_processes_for``; the first of them this one when ``gpus`` is not given).
    One process a GPU keeps one CUDA context and starts no worker; two share out the decoders'
    hand-over between two interpreters at a second context and a worker's start, and measured
    faster for a job on one GPU, so ``"auto"`` takes two there (docs/design/gpu-decoding.md).
    ``summary`` is the running job's summary.
    """

    def __init__(self, data_folder: str, task_id: int, workers: int, gpus: Optional[Sequence[str]] = None,
                 nvdec_processes: Union[int, str] = "auto", **kwargs):
        if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
            raise ValueError(f"workers: expected an int >= 1, got {workers!r}")
        worker_decoder(kwargs.get("decoder", "cpu"), 0, workers)  # checked before any worker starts
        self.nvdec_processes = check_nvdec_processes(nvdec_processes)
        claims.check_timeout(kwargs.get("claim_timeout_s", claims.DEFAULT_TIMEOUT_S))
        if gpus is not None and kwargs.get("device") is not None:
            raise ValueError("gpus, device: give one (gpus pins each worker to one of them; device puts them all "
                             "on one)")
        self.data_folder, self.task_id = os.fspath(data_folder), int(task_id)
        self.workers, self.kwargs = workers, kwargs
        self.gpus = list(gpus) if gpus else []
        self.in_flight: Dict[Tuple[int, int], int] = {}
        self.placed: Dict[int, Optional[str]] = {}  # episode -> its worker's CUDA_VISIBLE_DEVICES
        self.summary = JobSummary()  # run's results so far (on_result sees them counted)

    def run(self, episodes: Sequence[int], on_result: Optional[Callable[[EpisodeResult], None]] = None,
            stop_timeout_s: float = 60.0, on_notice: Optional[Callable[[str], None]] = None) -> JobSummary:
        """Convert ``episodes`` and return the job's summary; ``on_result`` gets each episode's
        result as it arrives. A worker process that dies (a crash of a decoder library, SIGKILL,
        out of memory) has the episodes it held converted again, once, one after another with
        CPU decoding by a worker of their own (their stale claims are taken over at once), and a
        worker of its kind takes its place for the queue; an episode whose second worker dies
        fails, and the others go on. ``on_notice`` gets the line that says so (default: stderr).
        A worker stopped alone (its own SIGTERM) leaves the episodes it held to the others. A
        crash of this process ends the job (``_InThisProcess``). Each worker has a pipe of its
        own to this process (``_Link``), which orders it an episode whenever a thread of it is
        free. An exception in the caller's thread (the CLI's SIGTERM, KeyboardInterrupt) stops
        every worker (processes with SIGTERM, this process's episode threads with their stop
        event) and propagates once they have cleaned up."""
        if on_notice is None:
            def on_notice(line: str) -> None:
                print(line, file=sys.stderr, flush=True)
        summary = self.summary = JobSummary()
        self.in_flight = {}
        t0 = time.perf_counter()
        episodes = [int(e) for e in episodes]
        left = set(episodes)

        def record(r: EpisodeResult) -> None:
            left.discard(r.episode)
            summary.add(r)

        def report(r: EpisodeResult) -> None:
            record(r)
            if on_result is not None:
                on_result(r)

        if not self.kwargs.get("overwrite"):  # complete outputs need no worker (a rerun starts none)
            for ep in episodes:
                try:
                    done = completed(self.data_folder, self.task_id, ep, **self.kwargs)
                except (OSError, ValueError):
                    done = None  # the worker's convert_episode reports it
                if done is not None:
                    report(done)
            episodes = [ep for ep in episodes if ep in left]
        if self.workers == 1 or len(episodes) <= 1:  # one at a time, or one left: in this process
            one = worker_kwargs(self.kwargs, 0, 1)
            for ep in episodes:
                self.in_flight[(0, 0)] = ep
                r = convert_episode(self.data_folder, self.task_id, ep, progress=False, **one)
                del self.in_flight[(0, 0)]
                report(r)
            summary.seconds = time.perf_counter() - t0
            return summary
        decoder = self.kwargs.get("decoder", "cpu")
        at_once = min(self.workers, len(episodes))
        refused = decoder in ("nvdec", "mixed") and nvdec_refusal(self.kwargs.get("device")) is not None
        if refused:
            # every NVDEC worker would decode on the CPU: a process an episode, as CPU decoding's
            # layout, each worker's loaders saying once why they decode on the CPU
            plan = [("nvdec", 1, slot) for _, _, slot in process_plan("cpu", at_once, max(1, len(self.gpus)))]
        else:
            g = max(1, len(self.gpus))
            plan = process_plan(decoder, at_once, g,
                                nvdec_processes=nvdec_processes_for(self.nvdec_processes, decoder, at_once, g))
        plan = list(plan)  # a dead worker's replacement is added to it
        ctx = mp.get_context("spawn")
        slots = [self.gpus[slot] if self.gpus else None for _, _, slot in plan]
        threads = max(1, node_cpus() // len(plan))
        waiting = collections.deque(episodes)  # the queue: episodes no worker holds
        conns: List = []  # the job's end of each worker's pipe
        theirs: Dict[int, object] = {}  # a worker process's end, held here until its start
        ordered: Dict[int, List[int]] = {}  # worker -> episodes it was sent and has not begun
        own: Dict[int, collections.deque] = {}  # a worker of dead ones' episodes -> those it has left
        parked: Dict[int, int] = {}  # worker -> its free threads that wait for an episode to come back
        closed: set = set()  # workers whose pipe reached its end
        stopping: List[bool] = []  # non-empty once the job is being stopped

        # a one-GPU job's first NVDEC process is this one (its other NVDEC processes, if any, are
        # workers: one CUDA context a process)
        first = None if refused or self.gpus else next(
            (i for i, (dec, _, _) in enumerate(plan) if dec == "nvdec"), None)

        def worker(i: int, dec: str, threads_k: int):
            kwargs = dict(self.kwargs, decoder=dec) if "decoder" in self.kwargs else self.kwargs
            mine, other = ctx.Pipe()  # first: an OSError here (no file descriptors) records nothing
            conns.append(mine)
            if i == first:
                return _InThisProcess(i, self.data_folder, self.task_id, _Link(other), kwargs, threads_k)
            theirs[i] = other
            return ctx.Process(target=_worker, name=f"warp-obs-worker-{i}",
                               args=(i, self.data_folder, self.task_id, other, kwargs, threads, threads_k))

        def may_come_back() -> bool:
            """Whether an episode may yet come back to the queue: one a worker began or was sent
            (its worker stopped alone, or dead before it began it), or one a retry worker has."""
            return bool(self.in_flight) or any(ordered.values()) or any(own.values())

        def send(i: int, episode: Optional[int]) -> bool:
            with signals_held():  # a message sent whole, and counted
                try:
                    conns[i].send(episode)
                except OSError:  # its process died: its end is handled as such
                    return False
                if episode is not None:
                    ordered.setdefault(i, []).append(episode)
            return True

        def order(i: int) -> None:
            """A thread of worker ``i`` is free: send it the next episode (of the worker's own list,
            else of the queue), or None (no more). A worker has one an episode thread at its start
            and one a result, so an episode goes out only when a thread is free for it and the
            queue balances the workers. With the queue empty while an episode may come back to it,
            the thread waits (``parked``) rather than end: the episode finds it there."""
            if stopping:
                return
            source = own.get(i, waiting)
            if source is waiting and not waiting and may_come_back():
                parked[i] = parked.get(i, 0) + 1
                return
            hand(i, source)

        def hand(i: int, source: collections.deque) -> bool:
            """Send worker ``i`` the next episode of ``source`` (None where it is empty); False where
            its process died, the episode back in ``source``."""
            episode = source.popleft() if source else None
            if send(i, episode):
                return True
            if episode is not None:
                source.appendleft(episode)
            return False

        def settle() -> None:
            """Parked threads take the episodes that came back; once none can, their no-more."""
            if stopping:
                return
            for i in list(parked):
                while parked.get(i) and waiting:
                    if not hand(i, waiting):
                        del parked[i]
                        break
                    parked[i] -= 1
                if not parked.get(i):
                    parked.pop(i, None)
            if parked and not waiting and not may_come_back():
                for i, n in parked.items():
                    for _ in range(n):
                        send(i, None)
                parked.clear()

        def start(indices: Sequence[int]) -> None:
            # started with SIGINT ignored, which they inherit through exec (Python then installs no
            # KeyboardInterrupt handler): a Ctrl-C during their start-up prints no tracebacks
            main = threading.current_thread() is threading.main_thread()  # signal.signal's rule
            sigint = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None
            visible = os.environ.get("CUDA_VISIBLE_DEVICES")
            try:
                for i in indices:
                    # a worker pinned to one GPU sees only it, as cuda:0 (Ray's way): every path,
                    # FFmpeg's NVDEC context included, then takes the worker's GPU by default
                    if slots[i] is not None:
                        os.environ["CUDA_VISIBLE_DEVICES"] = slots[i]
                    if not isinstance(procs[i], _InThisProcess):
                        procs[i].start()
                        theirs.pop(i).close()  # the worker's alone: its end is this pipe's end
                    for _ in range(episode_threads(plan[i][1])):  # read once its threads run
                        order(i)
            finally:
                if visible is None:
                    os.environ.pop("CUDA_VISIBLE_DEVICES", None)
                else:
                    os.environ["CUDA_VISIBLE_DEVICES"] = visible
                if main:
                    signal.signal(signal.SIGINT, sigint)

        died: Dict[int, int] = {}  # episode -> the exit code of the worker that died converting it
        initial, replaced = len(plan), [0]  # workers started in dead ones' places: at most the plan's count

        def add(entry: Tuple[str, int, int], only: Optional[Sequence[int]] = None) -> int:
            j = len(procs)
            proc = worker(j, entry[0], entry[1])
            plan.append(entry)
            slots.append(self.gpus[entry[2]] if self.gpus else None)
            procs.append(proc)
            if only is not None:
                own[j] = collections.deque(only)
            return j

        def release(i: int) -> Tuple[List[int], List[int]]:
            """Worker ``i`` ended: the episodes it had begun (taken out of ``in_flight``), and those
            it was sent and had not begun."""
            parked.pop(i, None)
            begun = [self.in_flight.pop(key) for key in [key for key in self.in_flight if key[0] == i]]
            return begun, [ep for ep in ordered.pop(i, []) if ep in left]

        def replace(i: int) -> None:
            """Worker ``i`` is dead. The episodes it had begun are converted again, one after another
            with CPU decoding (the decoder that cannot take its process down), by a worker of their
            own: no more processes at once than the job had. Those it had not begun go back to the
            queue, and a worker of its kind takes its place for them and the rest. A dead worker's
            episodes fail when the worker of their own dies too."""
            code = procs[i].exitcode
            begun, unbegun = release(i)
            retrying = i in own  # a worker of dead ones' episodes: none takes its place
            if retrying:
                held, unbegun = begun + [ep for ep in [*unbegun, *own.pop(i)] if ep in left and ep not in begun], []
            else:
                held = begun
                waiting.extendleft(reversed(unbegun))
            again = []
            for ep in held:
                if ep in died:
                    report(EpisodeResult(ep, "failed", error=f"its worker process died (exit code {died[ep]}), "
                                                             f"and so did the new worker that took it over (exit code "
                                                             f"{code}); rerun to convert it"))
                else:
                    died[ep] = code
                    again.append(ep)
            new: List[int] = []
            retry, trouble = None, None  # trouble: why a new worker could not be had (memory, process or file limits)
            if again:
                try:
                    retry = add(("cpu", 1, plan[i][2]), only=again)
                    new.append(retry)
                except OSError as exc:
                    trouble = exc
            settle()  # free threads take what came back first
            place = not retrying and bool(waiting) and replaced[0] < initial
            if place:
                try:
                    new.append(add(plan[i]))
                    replaced[0] += 1
                except OSError as exc:
                    place, trouble = False, trouble or exc
            what = []
            if retry is not None:
                what.append(f"{_episodes(again)} converted again with CPU decoding, in a worker of "
                            f"{'their' if len(again) > 1 else 'its'} own")
            if unbegun:
                what.append(f"{_episodes(unbegun)} it had not begun back in the queue")
            if place:
                what.append("a new worker in its place")
            on_notice(f"warp-obs: a worker process died (exit code {code})" + "".join(f"; {w}" for w in what))
            if new:
                try:
                    start(new)
                except OSError as exc:
                    trouble = exc
                    ended.update(j for j in new if procs[j].pid is None)  # those not started
            if trouble is not None:
                lost = again if retry is None else list(own.pop(retry, ())) if procs[retry].pid is None else []
                for ep in lost:
                    report(EpisodeResult(ep, "failed", error=f"its worker process died (exit code {code}) "
                                                             f"and no new one could start ({trouble}); rerun to "
                                                             f"convert it"))

        procs = [worker(i, dec, threads_k) for i, (dec, threads_k, _) in enumerate(plan)]
        ended: set = set()
        deaths: set = set()  # workers that died (sent no "exit")

        def handle(kind: str, i: int, payload, later: List[Callable[[], None]]) -> None:
            """A worker's message, in this job's books; what to tell the caller goes to ``later``."""
            if kind == "start":
                slot, episode, seen = payload
                if episode in ordered.get(i, ()):
                    ordered[i].remove(episode)
                self.in_flight[(i, slot)] = episode
                self.placed[episode] = seen
            elif kind == "result":
                slot, result = payload
                self.in_flight.pop((i, slot), None)
                r = EpisodeResult(**result)
                record(r)
                order(i)  # the thread that sent it is free
                if on_result is not None:
                    later.append(lambda: on_result(r))
            else:  # "exit": the job had no more for it, or it was stopped
                ended.add(i)
                if not stopping:  # stopped alone (its own SIGTERM): what it held goes back to the queue
                    begun, unbegun = release(i)
                    back = [*begun, *unbegun, *own.pop(i, ())]
                    waiting.extendleft(reversed(back))
                    if back:
                        line = (f"warp-obs: a worker process was stopped (exit code {payload}); "
                                f"{_episodes(back)} back in the queue")
                        later.append(lambda: on_notice(line))

        def read(i: int) -> None:
            """Handle worker ``i``'s next message; at its pipe's end (a message cut short by its death
            reads as the end too), ``closed`` has it."""
            later: List[Callable[[], None]] = []
            # a message read whole and booked with the signals held; the caller is told after, where
            # a signal can reach it (a stalled stdout must not make the job unstoppable)
            with signals_held():
                try:
                    data = conns[i].recv_bytes()
                except (EOFError, OSError):  # its end: the process is ending
                    closed.add(i)
                    return
                try:
                    message = pickle.loads(data)
                except Exception:  # bytes that are no message: the worker is ended, and its death handled
                    closed.add(i)
                    if isinstance(procs[i], _InThisProcess):
                        raise
                    procs[i].kill()
                    return
                handle(*message, later)
            for tell in later:
                tell()

        def drain(i: int) -> None:  # what an ended worker sent before its end
            while i not in closed and conns[i].poll(0):
                read(i)

        try:
            start(range(len(procs)))
            for p in procs:  # this process's own threads, once Ctrl-C reaches it again (Warp may compile)
                if isinstance(p, _InThisProcess):
                    p.start()
            while len(ended) < len(procs):
                live = {conns[i]: i for i in range(len(procs)) if i not in ended and i not in closed}
                if not live:  # every pipe at its end: their processes' exit codes come next
                    time.sleep(0.05)
                for conn in mp_connection.wait(list(live), timeout=0.5) if live else ():
                    read(live[conn])
                # each pass, not only when no message came: a busy job's messages would put a death
                # (and its episodes' second try) off until a lull
                for i in [i for i, p in enumerate(procs) if i not in ended and p.exitcode is not None]:
                    drain(i)
                    if i in ended:  # it sent "exit" before its end
                        continue
                    ended.add(i)
                    deaths.add(i)
                    replace(i)
                settle()
            for ep in sorted(left):  # no worker was left to take these
                why = ("every worker process had died" if len(deaths) == len(procs) else
                       "no worker was left to take it")
                report(EpisodeResult(ep, "failed", error=f"not converted: {why}; rerun to convert it"))
        except BaseException:
            # threads of this process are stopped and joined here: a second Ctrl-C or SIGTERM
            # waits for that, as an episode's own cleanup does
            stopping.append(True)  # in_flight keeps the episodes they were stopped in, for the caller
            here = any(isinstance(p, _InThisProcess) for p in procs)
            with signals_held() if here else contextlib.nullcontext():
                self._stop(procs, stop_timeout_s)
                for i in range(len(procs)):
                    drain(i)
            raise
        finally:
            for p in procs:
                if p.pid is not None:  # a replacement an interrupt stopped before its start has none
                    p.join(timeout=stop_timeout_s)
            # an in-process link's end stays open while a thread of it outlived the wait (it may read it)
            links = [p.link.conn for p in procs if isinstance(p, _InThisProcess) and not p.is_alive()]
            for conn in [*conns, *theirs.values(), *links]:
                conn.close()
        summary.seconds = time.perf_counter() - t0
        return summary

    @staticmethod
    def _stop(procs: List, timeout_s: float) -> None:
        for p in procs:
            # SIGTERM: the worker removes its temp file and claim, then exits; this process's
            # threads are told whatever they look like (one may be starting)
            if p.is_alive() or isinstance(p, _InThisProcess):
                p.terminate()
        deadline = time.monotonic() + timeout_s
        for p in procs:
            if p.pid is not None:
                p.join(timeout=max(0.0, deadline - time.monotonic()))
            if p.is_alive():
                p.kill()
