"""``depth_to_pcd`` and ``process_fused_point_cloud`` replayed (see warp_obs/_plans.py): the key
of a call's structure, the plan a first call of that structure stores, and a later call's replay.

A key holds everything the full call checks and launches from: each input tensor's layout
(shape, strides, dtype, device), a host K's value, the box, which inputs share memory, the
sample, and the launch settings read at launch time. A call that cannot be keyed cheaply (a CUDA
K, whose value would need a synchronisation; a sparse tensor; an FPS sample, whose host decisions
sit between its launches) gets None and runs in full, raising what a full call raises. A replay
prepares its inputs through the same functions as the full call (warp_obs/_fusion.py), allocates
its outputs and scratch from the plan's shapes, checks its poses as a full call does
(warp_obs/_pose_check.py) and relaunches the recorded commands on its own memory.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np
import torch
import warp as wp

from . import _fusion as fusion
from . import _plans
from ._pose_check import pose_check
from .kernels import pointcloud as kpc


def host_value(K):
    """A host K's value as a key, None for a CUDA K (reading it would synchronise)."""
    try:
        if isinstance(K, torch.Tensor):
            return None if K.device.type != "cpu" else (K.dtype, K.shape, K.detach().numpy().tobytes())
        if isinstance(K, np.ndarray):
            return (K.dtype.str, K.shape, K.tobytes())
    except Exception:  # a dtype numpy lacks (bfloat16): the call runs in full
        return None
    return None


def _layout(t: torch.Tensor) -> tuple:
    return (t.shape, t.stride(), t.dtype, t.device)


def _launch_settings() -> tuple:
    # read by the launchers at each launch, so part of what a recorded launch was built from
    return kpc.CUDA_PIXELS_PER_THREAD, getattr(wp.config, "enable_cpu_blocks", False)


# ---------------------------------------------------------------------------------------
# depth_to_pcd
# ---------------------------------------------------------------------------------------

def depth_key(depth, rel_pose, K):
    """depth_to_pcd's structure, or None (the call runs in full)."""
    if not _plans.active() or not isinstance(depth, torch.Tensor) or not isinstance(rel_pose, torch.Tensor):
        return None
    k = host_value(K)
    if k is None:
        return None
    try:
        return ("depth_to_pcd", _layout(depth), _layout(rel_pose), k, depth.data_ptr() == rel_pose.data_ptr(),
                *_launch_settings())
    except Exception:  # no strides (sparse): the full call names the argument
        return None


def plan_depth(key, rec, frames, poses, rot, pos, points, K, out_shape) -> None:
    """Store the plan of a depth_to_pcd call just recorded (``fusion.depth_points``'s tensors)."""
    meta = (points.device, tuple(rot.shape), tuple(points.shape), tuple(out_shape))
    try:
        _plans.store(key, _plans.CallPlan(rec, [frames, poses, rot, pos, points], [K], meta))
    except _plans.Unplannable:
        pass  # this structure runs in full every call


def replay_depth(plan, depth, rel_pose):
    device, rot_shape, points_shape, out_shape = plan.meta
    frames = fusion.kernel_depth(depth)
    poses = rel_pose.reshape(points_shape[0], 7).to(device=device, dtype=torch.float32)
    rot = torch.empty(rot_shape, dtype=torch.float32, device=device)
    pos = torch.empty(rot_shape[:2] + (3,), dtype=torch.float32, device=device)
    points = torch.empty(points_shape, dtype=torch.float32, device=device)
    plan.launch([frames, poses, rot, pos, points], device)
    return points.reshape(out_shape)


# ---------------------------------------------------------------------------------------
# process_fused_point_cloud
# ---------------------------------------------------------------------------------------

def fused_key(obs, camera_intrinsics, pcd_range, sample=None):
    """(key, the call's input tensors in role order, its poses), or None (the call runs in
    full). ``sample``: (pcd_num_points, use_fps) of a sampled call, None for the whole cloud."""
    if not _plans.active() or type(obs) is not dict or type(camera_intrinsics) is not dict or not camera_intrinsics:
        return None
    try:
        return _fused_key_of(obs, camera_intrinsics, pcd_range, sample)
    except Exception:  # a sparse tensor has no strides, a box no floats: the full call's errors name them
        return None


def _fused_key_of(obs, camera_intrinsics, pcd_range, sample):
    bounds = tuple(float(v) for v in pcd_range)
    parts = [bounds, sample, *_launch_settings()]
    tensors = []
    depth_cams = False
    points = 0  # a frame's, for the sample
    for cam, K in camera_intrinsics.items():
        pkey = f"{cam}::pointcloud"
        if pkey in obs:
            t = obs[pkey]
            if not isinstance(t, torch.Tensor):
                return None
            parts.append((cam, _layout(t)))
            tensors.append(t)
            points += t.shape[-2]
            continue
        d, r, k = obs.get(f"{cam}::depth_linear"), obs.get(f"{cam}::rgb"), host_value(K)
        if not isinstance(d, torch.Tensor) or not isinstance(r, torch.Tensor) or k is None:
            return None
        parts.append((cam, _layout(d), _layout(r), k))
        tensors += (d, r)
        depth_cams = True
        points += d.shape[-2] * d.shape[-1]
    if sample is not None:
        from .downsample import _replayable

        n, use_fps = sample
        if type(n) is not int or n < 1 or not _replayable(tensors[0].device, points, n, use_fps):
            return None
    raw = None
    if depth_cams:
        raw = obs.get("cam_rel_poses")
        if not isinstance(raw, torch.Tensor):
            return None
        parts.append(_layout(raw))
    starts = [t.data_ptr() for t in tensors]
    parts.append(tuple(starts.index(a) for a in starts))
    return tuple(parts), tensors, raw


@dataclass
class FusedMeta:
    device: torch.device
    lead: Tuple[int, ...]
    frames: int
    total: int
    kinds: Tuple[str, ...]  # per input tensor: "cloud" | "depth" | "rgb"
    depth_cams: list  # fusion.Camera without tensors, for the pose check
    rot_shape: Optional[Tuple[int, ...]]
    misordered: bool
    sample: Optional[tuple] = None  # a sampled call's (Scratch specs, the output's place in them)


_PREPARE = {"cloud": fusion.kernel_cloud, "depth": fusion.kernel_depth, "rgb": fusion.kernel_rgb}


def plan_fused(key, rec, cameras, poses, rot, pos, Ks, fused, device, lead, misordered, scratch=None) -> None:
    """Store the plan of a call just recorded; ``scratch``: a sampled call's allocations, ``fused``
    (its output) among them."""
    inputs, kinds = [], []
    for c in cameras:
        if c.pcd is not None:
            inputs.append(c.pcd)
            kinds.append("cloud")
        else:
            inputs += (c.depth, c.rgb)
            kinds += ("depth", "rgb")
    roles = inputs + ([poses, rot, pos] if rot is not None else [])
    sample, values = None, ()
    if scratch is None:
        roles.append(fused)
    else:
        roles += scratch.tensors
        sample, values = (scratch.specs, scratch.index(fused)), ("seed",)
    kept = [fusion.unit_table(device)] + ([Ks] if Ks is not None else [])
    depth_cams = [fusion.Camera(c.name, c.index, c.lead, c.n_points) for c in cameras if c.depth is not None]
    meta = FusedMeta(device, lead, fused.shape[0], fused.shape[1], tuple(kinds), depth_cams,
                     tuple(rot.shape) if rot is not None else None, misordered, sample)
    try:
        _plans.store(key, _plans.CallPlan(rec, roles, kept, meta, values))
    except _plans.Unplannable:
        pass  # this structure runs in full every call


def replay_fused(plan, tensors, raw, seed=None):
    m = plan.meta
    values = ()
    if m.sample is not None:
        from .downsample import _seed

        values = (_seed(seed),)
    roles = [_PREPARE[kind](t) for kind, t in zip(m.kinds, tensors)]
    check = None
    if m.rot_shape is not None:
        poses = raw.reshape(m.frames, raw.shape[-1]).to(device=m.device, dtype=torch.float32)
        check = pose_check(poses, m.depth_cams)
        rot = torch.empty(m.rot_shape, dtype=torch.float32, device=m.device)
        pos = torch.empty(m.rot_shape[:2] + (3,), dtype=torch.float32, device=m.device)
        roles += (poses, rot, pos)
    if m.sample is None:
        fused = torch.empty((m.frames, m.total, 6), dtype=torch.float32, device=m.device)
        roles.append(fused)
    else:
        specs, at_out = m.sample
        scratch = _plans.allocate(specs, m.device)
        roles += scratch
        fused = scratch[at_out]
    plan.launch(roles, m.device, values)
    if check is not None:
        check()
    return fused.reshape(*m.lead, *fused.shape[1:])
