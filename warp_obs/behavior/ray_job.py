"""rgbd_vid_to_pcd over a Ray cluster: one Ray task an episode (optional extra ``warp-obs[ray]``).

Each task runs ``convert_episode``, the plain job's step (done-check, claim, atomic write,
release), so a Ray run, plain ``warp-obs pcd`` workers and reruns can share one output folder.
Where the cluster has GPUs a task asks for ``1 / episodes_per_gpu`` of one (Ray places that many
episodes on each GPU at once and sets ``CUDA_VISIBLE_DEVICES``) and a share of the node's CPUs
for video decoding; on a CPU-only cluster it asks for ``cpus_per_task`` CPUs. More than one
episode a GPU pays where one episode cannot fill the GPU: its six video streams decode one frame
at a time each, so a node with CPUs (or video engines) to spare converts more at once.
A worker killed mid-episode (or a node lost) makes Ray run the task again (``max_retries``);
the new attempt takes over the dead worker's stale claim and removes its temporary file. An
episode that fails its checks is reported as failed, not retried.
"""

from __future__ import annotations

import os
import time
from dataclasses import asdict
from typing import Callable, Optional, Sequence, Union

from . import claims
from .offline import EpisodeResult, JobSummary, convert_episode
from .workers import auto_episodes_per_gpu, check_episodes_per_gpu, worker_kwargs

INSTALL_HINT = "the Ray job needs Ray: pip install 'warp-obs[ray]' (or pip install 'ray>=2.60')"


def _ray():
    try:
        import ray
    except ImportError:
        raise ImportError(INSTALL_HINT) from None
    return ray


def _convert_task(data_folder, task_id, episode, kwargs) -> dict:
    # inside a Ray worker: Ray's CUDA_VISIBLE_DEVICES makes the task's GPU cuda:0, which
    # rgbd_vid_to_pcd takes when no device is given (else the CPU)
    return asdict(convert_episode(data_folder, task_id, episode, progress=False, **kwargs))


def task_resources(cluster: dict, episodes_per_gpu: Union[int, str] = 1, cpus_per_task: Optional[float] = None) -> dict:
    """Ray options (``num_gpus``, ``num_cpus``) of one episode's task on a cluster of ``cluster``'s resources.

    ``cluster`` is ``ray.cluster_resources()``. With GPUs: ``1 / episodes_per_gpu`` GPU (``"auto"``:
    one episode every 2 of the cluster's CPUs per GPU, 1 to 8, as ``workers.auto_episodes_per_gpu``) and, unless
    ``cpus_per_task`` is given, the node's CPUs per GPU shared among its episodes (at least 1, at
    most 8 a task: the six streams' decoding threads and the writer). Without GPUs: 2 CPUs.
    """
    check_episodes_per_gpu(episodes_per_gpu)
    if cpus_per_task is not None and not cpus_per_task > 0:
        raise ValueError(f"cpus_per_task: expected a number > 0, got {cpus_per_task!r}")
    gpus = int(cluster.get("GPU", 0))
    cpus = float(cluster.get("CPU", 1))
    if gpus:
        k = auto_episodes_per_gpu(cpus // gpus) if episodes_per_gpu == "auto" else episodes_per_gpu
        share = max(1.0, min(8.0, (cpus // gpus) // k))
        return dict(num_gpus=1.0 / k, num_cpus=cpus_per_task if cpus_per_task is not None else share)
    return dict(num_gpus=0, num_cpus=cpus_per_task if cpus_per_task is not None else min(2.0, cpus))


def rgbd_vid_to_pcd_ray(data_folder: str, task_id: int, episodes: Sequence[int], *, address: Optional[str] = None,
                        num_cpus: Optional[int] = None, cpus_per_task: Optional[float] = None,
                        episodes_per_gpu: Union[int, str] = 1, max_retries: int = 3, progress: bool = True,
                        on_result: Optional[Callable[[EpisodeResult], None]] = None, **kwargs) -> JobSummary:
    """Convert ``episodes`` of ``task_id`` on a Ray cluster and return the job's summary.

    Parameters
    ----------
    address : str, optional
        A running cluster to join (``ray.init(address=...)``, e.g. ``"auto"`` on a node where
        ``ray start`` ran, or ``"ray://head:10001"``). None starts a local Ray instance on this
        machine (``num_cpus`` limits it). An already initialised Ray is used as it is.
    cpus_per_task : float, optional
        CPUs a task asks for (its video decoding threads). Default: on GPU clusters the CPUs per
        GPU shared by its ``episodes_per_gpu`` tasks (at least 1, at most 8); on CPU-only clusters 2.
    episodes_per_gpu : int or "auto"
        Episodes converted at once on each GPU (a task asks for ``1 / episodes_per_gpu`` GPU; each
        has its own CUDA context, video decoders and HDF5 writer). Default 1; ``"auto"`` (the
        CLI's default): one every 2 CPUs per GPU, 1 to 8. One episode at a time leaves a GPU
        node's CPUs idle (docs/design/offline-job.md). Ignored on CPU-only clusters.
    max_retries : int
        Retries of a task whose worker died (killed, node lost). Episode errors are not retried.
    on_result : callable, optional
        Called on the driver with each episode's ``EpisodeResult`` as it arrives.
    kwargs
        ``convert_episode`` / ``rgbd_vid_to_pcd`` options: ``out_dir``, ``overwrite``,
        ``claim_timeout_s``, ``use_fps``, ``batch_size``, ``pcd_num_points``, ``seed``, ``device``...
    """
    task_resources({}, episodes_per_gpu, cpus_per_task)  # bad arguments fail before Ray starts
    claims.check_timeout(kwargs.get("claim_timeout_s", claims.DEFAULT_TIMEOUT_S))
    ray = _ray()
    if not ray.is_initialized():
        init = dict(address=address, include_dashboard=False, log_to_driver=False,
                    runtime_env={"env_vars": {"WARP_CACHE_PATH": os.environ["WARP_CACHE_PATH"]}}
                    if "WARP_CACHE_PATH" in os.environ else None)
        if address is None and num_cpus is not None:
            init["num_cpus"] = num_cpus
        ray.init(**{k: v for k, v in init.items() if v is not None})
    resources = ray.cluster_resources()
    gpus = int(resources.get("GPU", 0))
    options = task_resources(resources, episodes_per_gpu, cpus_per_task)
    task = ray.remote(_convert_task).options(max_retries=max_retries, retry_exceptions=False, **options)
    summary = JobSummary(gpus=gpus)
    t0 = time.perf_counter()
    # "mixed": every other episode's task on NVDEC, the others on the CPU (worker_decoder's rule by
    # the episode's place in the list: Ray places tasks, not workers)
    pending = {task.remote(os.fspath(data_folder), int(task_id), int(ep), worker_kwargs(kwargs, i, len(episodes))):
               int(ep) for i, ep in enumerate(episodes)}
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(pending), unit="episode", desc=f"task {int(task_id):04d} on Ray", dynamic_ncols=True)
    try:
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                ep = pending.pop(ref)
                try:
                    r = EpisodeResult(**ray.get(ref))
                except Exception as exc:  # the task's retries ran out (worker or node lost)
                    r = EpisodeResult(ep, "failed", error=f"{type(exc).__name__}: {exc}")
                summary.add(r)
                if on_result is not None:
                    on_result(r)
                if bar is not None:
                    wall = time.perf_counter() - t0
                    bar.set_postfix_str(f"{summary.frames / wall:.0f} frames/s, {summary.failed} failed", refresh=False)
                    bar.update(1)
    except BaseException:
        for ref in pending:  # interrupted: stop the queued and running tasks
            ray.cancel(ref, force=True)
        raise
    finally:
        if bar is not None:
            bar.close()
    summary.seconds = time.perf_counter() - t0
    return summary
