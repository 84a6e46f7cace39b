"""The offline job on a local Ray instance against the plain job, on the same machine and the
same resources (Ray limited to the CPUs, and GPUs, the plain job uses): frames/s of each and
Ray's overhead per episode, as a share of an episode's time (goal: under 5%).

    python -m warp_obs.bench.ray_job [--episodes 4] [--frames 150] [--data DIR] [--gpus 0|1] [--record [PATH]]

Ray's workers are started and warmed (imports, kernel cache) before the timed run, as they
are once per worker on a cluster; the cold figure is printed too.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import torch

from .common import add_record_arg, record, record_path


def _write(data: str, episodes, frames: int) -> None:
    from warp_obs.behavior.offline import EpisodePaths
    from warp_obs.demo.synthetic import write_episode

    for ep in episodes:
        if not os.path.exists(EpisodePaths.of(data, 0, ep).parquet):
            t0 = time.perf_counter()
            write_episode(data, frames=frames, episode_id=ep)
            print(f"wrote episode {ep} ({frames} frames) in {time.perf_counter() - t0:.1f} s", flush=True)


def run(frames: int | None = None, device: str | None = None, episodes: int = 4, data: str | None = None,
        gpus: int | None = None, record_to=None) -> list[str]:
    """``frames`` per episode (150); ``device`` "cpu" or "cuda" picks Ray's GPUs (0 or 1);
    ``record_to``: a results file to append the figures to (None: none)."""
    import ray

    import warp_obs as wo
    from warp_obs.behavior.offline import convert_episode

    frames = frames or 150
    if gpus is None:
        gpus = int(torch.cuda.is_available()) if device is None else int(str(device).startswith("cuda"))
    data = data or tempfile.mkdtemp(prefix="warp-obs-ray-bench-")
    eps = [10 * (i + 1) for i in range(episodes)]
    _write(data, eps, frames)
    out = tempfile.mkdtemp(prefix="warp-obs-ray-out-")
    device = "cuda" if gpus else "cpu"
    wo.warmup((wo._torch.wp_device(torch.device(device)),))
    # the plain job: one process, episodes in turn; a first pass pays the process's one-time
    # costs (swscale tables, the HDF5 writer's start), as Ray's cold pass does for its workers
    for name in ("plain-cold", "plain"):
        t0 = time.perf_counter()
        for ep in eps:
            r = convert_episode(data, 0, ep, out_dir=os.path.join(out, name), overwrite=True, device=device, seed=0,
                                progress=False)
            assert r.status == "done", r
        t_plain = time.perf_counter() - t0
    n_frames = episodes * frames
    cpus = os.cpu_count() or 1
    ray.init(num_cpus=cpus, num_gpus=gpus, include_dashboard=False, log_to_driver=False)
    try:
        # as many tasks at once as the plain job's resources hold: one on a GPU, else one on every CPU
        per_task = None if gpus else float(cpus)
        runs = []
        for name in ("cold", "warm"):  # the first pass starts and warms the workers Ray picks
            t0 = time.perf_counter()
            s = wo.rgbd_vid_to_pcd_ray(data, 0, eps, out_dir=os.path.join(out, name), overwrite=True, seed=0,
                                       cpus_per_task=per_task, progress=False)
            runs.append((time.perf_counter() - t0, sum(r.seconds for r in s.results)))
            task_s = sorted(r.seconds for r in s.results)
            assert s.done == episodes, s.results
    finally:
        ray.shutdown()
    (t_cold, _), (t_ray, in_tasks) = runs
    per_episode = (t_ray - t_plain) / episodes
    share = per_episode / (t_plain / episodes)
    dev = torch.cuda.get_device_name() if gpus else f"cpu ({cpus} CPUs)"
    line = (f"Ray job vs plain job, {episodes} episodes x {frames} frames on {dev}: plain {n_frames / t_plain:.1f} "
            f"frames/s ({t_plain:.1f} s), Ray {n_frames / t_ray:.1f} frames/s ({t_ray:.1f} s); Ray overhead "
            f"{per_episode * 1e3:+.0f} ms an episode = {share:+.1%} of an episode's time (goal < 5%), of which "
            f"{(t_ray - in_tasks) / episodes * 1e3:.0f} ms outside the tasks (scheduling, transfer); the cold "
            f"first pass (worker start, imports, kernel load) took {t_cold:.1f} s; warm pass task times "
            f"{', '.join(f'{t:.2f}' for t in task_s)} s against {t_plain / episodes:.2f} s an episode in the plain job")
    print(line, flush=True)
    if record_to is not None:
        record("ray job", dict(episodes=episodes, frames=frames, gpus=gpus), n_frames / t_plain, n_frames / t_ray,
               unit="frames/s", path=record_to, reference_name="the plain job", device=torch.device(device))
    return [line]


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--episodes", type=int, default=4)
    p.add_argument("--frames", type=int, default=150)
    p.add_argument("--data", default=None, help="reuse (or create) the synthetic episodes in this folder")
    p.add_argument("--gpus", type=int, default=None, help="GPUs for Ray (default: 1 if CUDA, else 0)")
    add_record_arg(p)
    a = p.parse_args(argv)
    run(a.frames, None, a.episodes, a.data, a.gpus, record_to=record_path(a.record))


if __name__ == "__main__":
    main()
