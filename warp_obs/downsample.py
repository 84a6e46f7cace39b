"""farthest_point_sampling and downsample_pcd on Warp kernels."""

from __future__ import annotations

import math
import warnings
from typing import Callable, Optional, Tuple

import torch
import warp as wp

from . import _torch as tb
from .kernels import fps as kfps
from .kernels import fps_coop as kfps_coop
from .kernels import sampling as ksamp


def _seed(seed: Optional[int]) -> int:
    if seed is None:
        # from torch's CPU generator: honours torch.manual_seed, never touches the device
        return int(torch.randint(0, 2**32 - 1, (1,), dtype=torch.int64).item())
    if int(seed) != seed:
        raise TypeError(f"seed: expected an integer or None, got {seed!r}")
    return int(seed) % (2**32)


def check_num_points(num_points, name: str = "num_points") -> int:
    if isinstance(num_points, bool) or int(num_points) != num_points or num_points < 1:
        raise ValueError(f"{name}: expected a positive integer, got {num_points!r}")
    return int(num_points)


def _starts(B: int, N: int, random_start: bool, seed: int, device) -> torch.Tensor:
    start = torch.zeros(B, dtype=torch.int64, device=device)
    if random_start and B:
        ksamp.launch_random_start(seed, N, tb.as_warp(start), tb.wp_device(device), tb.wp_stream(device))
    return start


def _fps(xyz: torch.Tensor, num_points: int, start: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """xyz (B, N, 3) float32 -> (idx (B, M) int64, running distance of each pick (B, M) float32)."""
    B, N, _ = xyz.shape
    device = xyz.device
    wdev, stream = tb.wp_device(device), tb.wp_stream(device)
    xyz = xyz.contiguous()
    lo = torch.empty((B, 3), dtype=torch.float32, device=device)
    hi = torch.empty((B, 3), dtype=torch.float32, device=device)
    i32 = dict(dtype=torch.int32, device=device)
    codes, local = torch.empty(2 * B * N, **i32), torch.empty(2 * B * N, **i32)
    segments = torch.arange(0, (B + 1) * N, N, **i32)
    pd = torch.empty((B, N, 4), dtype=torch.float32, device=device)
    orig, inv = torch.empty((B, N), **i32), torch.empty((B, N), **i32)
    start_sorted = torch.empty(B, **i32)
    kfps.launch_sort(tb.as_warp(xyz, dtype=wp.vec3), tb.as_warp(lo, dtype=wp.vec3), tb.as_warp(hi, dtype=wp.vec3),
                     tb.as_warp(start), tb.as_warp(codes), tb.as_warp(local), tb.as_warp(segments),
                     tb.as_warp(pd, dtype=wp.vec4), tb.as_warp(orig), tb.as_warp(inv), tb.as_warp(start_sorted),
                     wdev, stream)
    bucket, group, chunk = kfps.layout(wdev)
    nb = math.ceil(N / bucket)
    ns = math.ceil(nb / group)
    f32 = dict(dtype=torch.float32, device=device)
    box = [torch.empty((B, nb, 3), **f32) for _ in range(2)]
    sbox = [torch.empty((B, ns, 3), **f32) for _ in range(2)]
    box_wp = [tb.as_warp(t, dtype=wp.vec3) for t in box + sbox]
    pd_wp = tb.as_warp(pd, dtype=wp.vec4)
    kfps.launch_bucket_bounds(pd_wp, *box_wp, wdev, stream)
    bkey = torch.empty((B, nb), dtype=torch.int64, device=device)
    skey = torch.empty((B, ns), dtype=torch.int64, device=device)
    idx = torch.empty((B, num_points), dtype=torch.int64, device=device)
    picked = torch.empty((B, num_points), **f32)
    if chunk:
        stamp = torch.full((B, ns), -1, **i32)
        todo = torch.empty((B, nb), **i32)
        kfps_coop.launch_fps_coop(tb.as_warp(orig), tb.as_warp(inv), *box_wp, tb.as_warp(start_sorted), num_points,
                                  bucket, group, chunk, pd_wp,
                                  *(tb.as_warp(t) for t in (bkey, skey, stamp, todo, idx, picked)), wdev, stream)
    else:
        bmax, smax = torch.empty((B, nb), **f32), torch.empty((B, ns), **f32)
        kfps.launch_fps(tb.as_warp(orig), *box_wp, tb.as_warp(start_sorted), num_points, pd_wp,
                        *(tb.as_warp(t) for t in (bmax, bkey, smax, skey, idx, picked)), wdev, stream)
    return idx, picked


def farthest_point_sampling(
    xyz: torch.Tensor, num_points: int, *, random_start: bool = True, seed: Optional[int] = None
) -> torch.Tensor:
    """Exact greedy farthest point sampling of every cloud in one launch.

    After the start, each step takes the point with the largest squared distance to the chosen
    set; ties go to the lowest index, so CPU and CUDA return the same indices.

    Parameters
    ----------
    xyz : torch.Tensor, (B, N, 3) floating (computed in float32)
    num_points : int, 1 <= num_points <= N
    random_start : bool
        False starts every cloud at index 0 (as torch_cluster); True draws the start per cloud.
    seed : int, optional
        Makes the random starts reproducible (default: drawn from torch's CPU generator).

    Returns
    -------
    torch.Tensor, (B, num_points) int64, indices local to each cloud, distinct.
    """
    tb.check_tensor("xyz", xyz, ndim=3, floating=True, last_dim=3)
    num_points = check_num_points(num_points)
    B, N, _ = xyz.shape
    if num_points > N:
        raise ValueError(f"num_points: expected at most N = {N} points (downsample_pcd pads), got {num_points}")
    xyz = xyz.float()
    start = _starts(B, N, random_start, _seed(seed), xyz.device)
    return _fps(xyz, num_points, start)[0]


def downsample_pcd(
    color_pcd: torch.Tensor, num_points: int, use_fps: bool = True, *,
    random_start: bool = True, seed: Optional[int] = None,
) -> Tuple[torch.Tensor, torch.Tensor]:
    """Downsample clouds by farthest point sampling or uniform sampling without replacement.

    Parameters
    ----------
    color_pcd : torch.Tensor, ([B], [T], N, C>=6), [r, g, b, x, y, z, ...]; xyz are channels 3:6
    num_points : int
    use_fps : bool
    random_start, seed : keyword-only, see ``farthest_point_sampling``; ``seed`` also fixes the
        random sample and the padding draws.

    Returns
    -------
    points : torch.Tensor, (B, [T], num_points, C), same dtype and device
    idx : torch.Tensor, (B*T, num_points) int64
        With N <= num_points: all N points in order, then uniform draws with replacement (as
        the seed).
    """
    tb.check_tensor("color_pcd", color_pcd, min_ndim=2, floating=True)
    if color_pcd.shape[-1] < 6:
        raise ValueError(f"color_pcd: expected at least 6 channels [r, g, b, x, y, z], got {tuple(color_pcd.shape)}")
    num_points = check_num_points(num_points)
    lead, (N, C) = color_pcd.shape[:-2], color_pcd.shape[-2:]
    flat = tb.flatten_batch(color_pcd, 2)
    B, device = flat.shape[0], flat.device
    if N == 0 and B:
        raise ValueError("color_pcd: cannot sample from clouds of 0 points")
    idx = sample_indices(B, N, num_points, use_fps, lambda: flat[..., 3:6].float(), random_start, seed, device)
    points = flat.gather(1, idx.unsqueeze(-1).expand(B, num_points, C))
    return points.reshape(*lead, num_points, C), idx


def sample_indices(B: int, N: int, num_points: int, use_fps: bool, xyz: Callable[[], torch.Tensor],
                   random_start: bool, seed: Optional[int], device) -> torch.Tensor:
    """The (B, num_points) int64 indices ``downsample_pcd`` picks from B clouds of N points:
    exact FPS over ``xyz()`` ((B, N, 3) float32, asked for only then) when ``use_fps`` and
    N > num_points, else the seed's random rule. ``process_fused_point_cloud(pcd_num_points=)``
    asks the same, so both pick the same points for the same seed."""
    s = _seed(seed)
    if N > num_points and use_fps:
        return _fps(xyz(), num_points, _starts(B, N, random_start, s, device))[0]
    return _sample_indices(B, N, num_points, s, device)


def _sample_indices(B: int, N: int, num_points: int, seed: int, device) -> torch.Tensor:
    """The seed's non-FPS rule: N > num_points draws without replacement; otherwise all N
    points in order, then uniform draws with replacement."""
    if N > num_points:
        return _sample_without_replacement(B, N, num_points, seed, device)
    idx = torch.empty((B, num_points), dtype=torch.int64, device=device)
    if B and N:
        ksamp.launch_pad_indices(seed, N, tb.as_warp(idx), tb.wp_device(device), tb.wp_stream(device))
    return idx


_tile_sort_ok: dict = {}


def _sample_without_replacement(B: int, N: int, num_points: int, seed: int, device,
                                sort: str = "auto") -> torch.Tensor:
    """(B, num_points) int64: per cloud, the num_points smallest random keys in key order.

    The survivors of the candidate pass are sorted in shared memory on CUDA ("tile"); on the
    CPU, where a block is one lane, torch's sort of the (B, CAP) rows is faster ("torch")."""
    if num_points <= ksamp.MAX_SAMPLE:
        cap = int(ksamp.CAP)
        keys = torch.empty(B * cap, dtype=torch.int64, device=device)
        if sort == "auto":
            sort = "torch" if device.type == "cpu" else "tile"
        if B:
            wdev, stream = tb.wp_device(device), tb.wp_stream(device)
            ksamp.launch_sample_candidates(seed, N, num_points, tb.as_warp(keys), wdev, stream)
            if sort == "tile" and not _tile_sort_ok.get(wdev, True):
                sort = "torch"
            if sort == "tile":
                try:
                    from .kernels import tilesort

                    order = torch.empty(B * cap, dtype=torch.int32, device=device)
                    tilesort.launch_sort_candidates(tb.as_warp(keys), tb.as_warp(order), wdev, stream)
                except Exception as exc:  # a device without the shared memory: same result via torch
                    warnings.warn(f"shared-memory candidate sort unavailable on {wdev} ({exc}); using torch.sort",
                                  stacklevel=2)
                    _tile_sort_ok[wdev] = False
                    sort = "torch"
            if sort == "torch":
                keys = torch.sort(keys.view(B, cap), dim=1).values
        return keys.view(B, cap)[:, :num_points] & 0xFFFFFFFF
    # very large samples: the same keys for every point, sorted whole
    keys = torch.empty((B, N), dtype=torch.int64, device=device)
    if B:
        ksamp.launch_point_keys(seed, tb.as_warp(keys), tb.wp_device(device), tb.wp_stream(device))
    return torch.sort(keys, dim=1).values[:, :num_points] & 0xFFFFFFFF
