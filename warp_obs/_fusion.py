"""The launches of ``depth_to_pcd`` and ``process_fused_point_cloud`` on validated inputs.

What the kernels read of an input (``kernel_depth``, ``kernel_rgb``, ``kernel_cloud``) is
prepared here for a full call and for its replays alike, so that a replay reads its inputs as
the recorded call did. Every launch goes through ``kernels/replay.launch``, so that a call's
launches can be recorded and replayed (warp_obs/_pointcloud_plans.py).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np
import torch
import warp as wp

from . import _torch as tb
from .kernels import geometry as kgeo
from .kernels import pointcloud as kpc

_RGB_NATIVE = (torch.uint8, torch.float32)
_UNIT_TABLES: dict = {}


def unit_table(device: torch.device) -> torch.Tensor:
    """float32(c) / 255 for c in 0..255, computed by torch exactly as the seed's `rgb / 255.0`."""
    table = _UNIT_TABLES.get(device)
    if table is None:
        table = torch.arange(256, device=device).to(torch.uint8) / 255.0
        _UNIT_TABLES[device] = table
    return table


def kernel_depth(depth: torch.Tensor) -> torch.Tensor:
    """(B, [T], H, W) float depth -> the (F, H, W) float32 frames the kernels read."""
    return tb.flatten_batch(depth if depth.dtype == torch.float32 else depth.float(), 2)


def kernel_rgb(rgb: torch.Tensor) -> torch.Tensor:
    """(B, [T], H, W, C) colours -> (F, H, W, C) uint8 or float32."""
    return tb.flatten_batch(rgb if rgb.dtype in _RGB_NATIVE else rgb.float(), 3)


def kernel_cloud(pcd: torch.Tensor) -> torch.Tensor:
    """(B, [T], M, 6) ready cloud -> (F, M, 6) uint8 or float32."""
    return tb.flatten_batch(pcd if pcd.dtype in _RGB_NATIVE else pcd.float(), 2)


@dataclass
class Camera:
    """One camera's validated inputs, flattened to frames: either a depth + rgb pair or a
    ready point cloud."""

    name: str
    index: int
    lead: Tuple[int, ...]
    n_points: int
    depth: Optional[torch.Tensor] = None  # (F, H, W) float32
    rgb: Optional[torch.Tensor] = None  # (F, H, W, C) uint8 | float32
    K: Optional[torch.Tensor] = None
    pcd: Optional[torch.Tensor] = None  # (F, M, 6)


def camera_to_base(poses: torch.Tensor, K: torch.Tensor, device: torch.device):
    """Per-frame folded transforms of every camera in one launch: rot (C, B, 3, 3) =
    R diag(1,-1,-1) inv(K), pos (C, B, 3), camera i's pose at ``poses[:, 7 i : 7 i + 7]`` and its
    intrinsics ``K[i]`` (C, 3, 3)."""
    C, B = K.shape[0], poses.shape[0]
    rot = torch.empty((C, B, 3, 3), dtype=torch.float32, device=device)
    pos = torch.empty((C, B, 3), dtype=torch.float32, device=device)
    if B and C:
        kgeo.launch_camera_to_base(
            tb.as_warp(poses, name="rel_pose"), tb.as_warp(K, name="K"),
            tb.as_warp(rot, dtype=wp.mat33, name="rot"), tb.as_warp(pos, dtype=wp.vec3, name="pos"),
            tb.wp_device(device), tb.wp_stream(device),
        )
    return rot, pos


def depth_points(frames: torch.Tensor, poses: torch.Tensor, K: torch.Tensor, device: torch.device):
    """``depth_to_pcd``'s launches: frames (F, H, W) float32, poses (F, 7), K (3, 3) on
    ``device``. Returns rot, pos (``camera_to_base`` of the one camera) and the (F, H, W, 3)
    points."""
    rot, pos = camera_to_base(poses, K[None], device)
    points = torch.empty((*frames.shape, 3), dtype=torch.float32, device=device)
    if points.numel():
        kpc.launch_depth_to_pcd(
            tb.as_warp(frames, name="depth"), tb.as_warp(rot[0], dtype=wp.mat33),
            tb.as_warp(pos[0], dtype=wp.vec3), tb.as_warp(points, dtype=wp.vec3, name="points"),
            tb.wp_device(device), tb.wp_stream(device),
        )
    return rot, pos, points


@dataclass
class _Launch:
    """Warp views of one camera's inputs, ready to launch."""

    wdev: str
    stream: object
    src: object  # rgb (F, H, W, C) or the ready cloud (F, M, 6)
    depth: object = None
    rot: object = None
    pos: object = None
    unit: object = None


def transforms(cameras, poses, device):
    """rot, pos (``camera_to_base``) of the depth cameras and the stacked K they were made
    from, or (None, None, None) without a depth camera."""
    depth_cams = [c for c in cameras if c.depth is not None]
    if not depth_cams:
        return None, None, None
    # cameras are in pose-column order; one from a ready cloud has no K and its transform
    # goes unused: any invertible K stands in
    eye = tb.device_copy(np.eye(3, dtype=np.float32), device)
    Ks = [eye] * (depth_cams[-1].index + 1)
    for c in depth_cams:
        Ks[c.index] = c.K
    Ks = torch.stack(Ks)
    rot, pos = camera_to_base(poses, Ks, device)
    return rot, pos, Ks


def _launch_plan(cameras, rot, pos, device):
    """(camera, column offset in the fused cloud, warp views) in fusion order."""
    wdev, stream = tb.wp_device(device), tb.wp_stream(device)
    unit = tb.as_warp(unit_table(device))
    offset = 0
    for c in cameras:
        if c.pcd is not None:
            ctx = _Launch(wdev, stream, tb.as_warp(c.pcd, name=f"{c.name}::pointcloud"))
        else:
            ctx = _Launch(wdev, stream, tb.as_warp(c.rgb, name=f"{c.name}::rgb"),
                          tb.as_warp(c.depth, name=f"{c.name}::depth_linear"),
                          tb.as_warp(rot[c.index], dtype=wp.mat33), tb.as_warp(pos[c.index], dtype=wp.vec3), unit)
        yield c, offset, ctx
        offset += c.n_points


def fuse(cameras, poses, lo, hi, frames, total, device):
    """The whole (frames, total, 6) cloud, a launch a camera; returns it with the transforms
    and K stack the launches read."""
    rot, pos, Ks = transforms(cameras, poses, device)
    fused = torch.empty((frames, total, 6), dtype=torch.float32, device=device)
    if fused.numel():
        fused_wp = tb.as_warp(fused, dtype=kpc.vec6, name="fused")
        for c, offset, ctx in _launch_plan(cameras, rot, pos, device):
            if c.pcd is not None:
                kpc.launch_fuse_points(ctx.src, lo, hi, offset, fused_wp, ctx.wdev, ctx.stream)
            else:
                kpc.launch_fuse_depth(ctx.depth, ctx.src, ctx.rot, ctx.pos, lo, hi, offset, ctx.unit, fused_wp,
                                      ctx.wdev, ctx.stream)
    return fused, rot, pos, Ks


def fused_sample(cameras, poses, lo, hi, frames, total, device, n, use_fps, random_start, seed, scratch):
    """Sample indices into the fused cloud first, then back-project only those pixels: the
    (frames, total, 6) cloud is never built. FPS reads only the cropped xyz (frames, total, 3).
    Returns the (frames, n, 6) cloud (allocated in ``scratch``, as the random rule's scratch
    is) with the transforms and K stack the launches read, and the (frames, n) int64 fused
    indices sampled."""
    from .downsample import sample_indices

    rot, pos, Ks = transforms(cameras, poses, device)
    plan = list(_launch_plan(cameras, rot, pos, device))

    def cropped_xyz():
        xyz = torch.empty((frames, total, 3), dtype=torch.float32, device=device)
        xyz_wp = tb.as_warp(xyz, dtype=wp.vec3)
        for c, offset, ctx in plan:
            if c.pcd is not None:
                kpc.launch_crop_xyz_points(ctx.src, lo, hi, offset, xyz_wp, ctx.wdev, ctx.stream)
            else:
                kpc.launch_crop_xyz_depth(ctx.depth, ctx.rot, ctx.pos, lo, hi, offset, xyz_wp, ctx.wdev, ctx.stream)
        return xyz

    idx = sample_indices(frames, total, n, use_fps, cropped_xyz, random_start, seed, device, scratch)
    out = scratch.empty((frames, n, 6), torch.float32)
    if out.numel():
        idx_wp, out_wp = tb.as_warp(idx), tb.as_warp(out, dtype=kpc.vec6)
        for c, offset, ctx in plan:
            if c.pcd is not None:
                kpc.launch_gather_points(idx_wp, ctx.src, lo, hi, offset, out_wp, ctx.wdev, ctx.stream)
            else:
                kpc.launch_gather_depth(idx_wp, ctx.depth, ctx.src, ctx.rot, ctx.pos, lo, hi, offset, ctx.unit,
                                        out_wp, ctx.wdev, ctx.stream)
    return out, rot, pos, Ks, idx
