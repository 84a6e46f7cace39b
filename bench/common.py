"""Timing and synthetic R1Pro inputs shared by the benchmarks."""

from __future__ import annotations

import contextlib
import statistics
import time

import torch

from warp_obs.constants import DEFAULT_PCD_RANGE, ROBOT_CAMERA_NAMES, downsampled_size, scaled_intrinsics

PCD_RANGE = DEFAULT_PCD_RANGE


@contextlib.contextmanager
def setting(owner, name: str, value):
    """``owner.name = value`` for the block, restored after it (a module's knob, a class default)."""
    saved = getattr(owner, name)
    setattr(owner, name, value)
    try:
        yield saved
    finally:
        setattr(owner, name, saved)


def run_together(procs, ready, go, results, timeout_s: float) -> list:
    """Started worker processes that each put one item on ``ready`` once set up, wait for ``go``,
    then put one result on ``results``: released together, their results collected (in arrival
    order), and every process joined (killed if it hangs)."""
    try:
        for _ in procs:
            ready.get(timeout=timeout_s)
        go.set()
        return [results.get(timeout=timeout_s) for _ in procs]
    finally:
        for p in procs:
            p.join(timeout=30)
            if p.is_alive():
                p.kill()


def best_device() -> torch.device:
    return torch.device("cuda") if torch.cuda.is_available() else torch.device("cpu")


def timeit(fn, device: torch.device, repeats: int = 10, warmup: int = 2) -> float:
    """Median seconds per call; CUDA calls are timed with events after a warm-up."""
    for _ in range(warmup):
        fn()
    times = []
    if device.type == "cuda":
        torch.cuda.synchronize(device)
        for _ in range(repeats):
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            start.record()
            fn()
            end.record()
            end.synchronize()
            times.append(start.elapsed_time(end) / 1e3)
    else:
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
    return statistics.median(times)


def back_to_back_time(fn, device: torch.device, calls: int = 10, repeats: int = 3) -> float:
    """Median seconds a call over ``repeats`` runs of ``calls`` calls issued back to back and timed
    as one (CUDA events around the run): a batch job's rate, where a call's host work overlaps
    the previous call's kernels; ``timeit`` synchronises after every call (a call's latency)."""
    fn()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    times = []
    for _ in range(repeats):
        if device.type == "cuda":
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            start.record()
            for _ in range(calls):
                fn()
            end.record()
            end.synchronize()
            times.append(start.elapsed_time(end) / 1e3 / calls)
        else:
            t0 = time.perf_counter()
            for _ in range(calls):
                fn()
            times.append((time.perf_counter() - t0) / calls)
    return statistics.median(times)


def graph_time(fn, device: torch.device, repeats: int = 10) -> float:
    """Median seconds per replay of ``fn`` captured in a CUDA graph (after an eager warm-up,
    which fills warp-obs's caches as a capture needs): the GPU's time without the call's host
    work, what a policy loop that replays its step gets."""
    fn()
    torch.cuda.synchronize(device)
    g = torch.cuda.CUDAGraph()
    with torch.cuda.graph(g):
        fn()
    return timeit(g.replay, device, repeats, warmup=1)


def device_name(dev: torch.device) -> str:
    return f"{dev} ({torch.cuda.get_device_name(dev)})" if dev.type == "cuda" else f"{dev} (cpu)"


def _ratio(downsample_ratio, cam_id: str) -> int:
    # one ratio for every camera, or a {camera id: ratio} dict (the online case: 240 x 240 each)
    return downsample_ratio[cam_id] if isinstance(downsample_ratio, dict) else downsample_ratio


def r1pro_intrinsics(downsample_ratio: int | dict = 4) -> dict:
    out = {}
    for cam_id, name in ROBOT_CAMERA_NAMES["R1Pro"].items():
        out[name] = torch.from_numpy(scaled_intrinsics(cam_id, _ratio(downsample_ratio, cam_id)))
    return out


def synthetic_r1pro_obs(frames: int, device: torch.device, downsample_ratio: int | dict = 4, seed: int = 0) -> dict:
    """Random R1Pro frames shaped as rgbd_vid_to_pcd feeds them: rgb (B, 3, H, W) uint8 moved to
    (B, H, W, 3) (a strided view), depth (B, H, W) float32, cam_rel_poses (B, 21)."""
    g = torch.Generator().manual_seed(seed)
    obs = {}
    poses = []
    for cam_id, name in ROBOT_CAMERA_NAMES["R1Pro"].items():
        H, W = downsampled_size(cam_id, _ratio(downsample_ratio, cam_id))
        rgb = torch.randint(0, 256, (frames, 3, H, W), generator=g, dtype=torch.uint8)
        obs[f"{name}::rgb"] = rgb.to(device).movedim(-3, -1)
        obs[f"{name}::depth_linear"] = (torch.rand((frames, H, W), generator=g) * 3.0 + 0.2).to(device)
        # cameras look forward-down from about 1.2 m: quaternion of a pitch near 35 degrees
        pitch = 0.6 + 0.05 * torch.randn(frames, generator=g)
        q = torch.stack([torch.zeros(frames), torch.sin(pitch / 2), torch.zeros(frames), torch.cos(pitch / 2)], -1)
        t = torch.tensor([0.1, 0.0, 1.2]) + 0.05 * torch.randn(frames, 3, generator=g)
        poses.append(torch.cat([t, q], -1))
    obs["cam_rel_poses"] = torch.cat(poses, -1).float().to(device)
    return obs


def report(name: str, ref_s: float, ours_s: float, extra: str = "") -> str:
    line = (f"{name}: reference {ref_s * 1e3:.3f} ms, warp-obs {ours_s * 1e3:.3f} ms, "
            f"speed-up {ref_s / ours_s:.1f}x{extra}")
    print(line, flush=True)
    return line


def add_episode_args(p) -> None:
    """The synthetic episode's look, for benchmarks that write one: ``--detail`` (its surfaces'
    texture, 0 flat) and ``--preset`` (x265's; "default" is x265's own, which BEHAVIOR's videos use)."""
    p.add_argument("--detail", type=float, default=0.0,
                   help="texture amplitude of the synthetic episode's surfaces (0: flat colours)")
    p.add_argument("--preset", default="ultrafast", help='x265 preset of its videos ("default": x265\'s own)')


def episode_style(a) -> dict:
    """write_episode's keywords from ``add_episode_args``' arguments."""
    return dict(detail=a.detail, preset=None if a.preset == "default" else a.preset)
