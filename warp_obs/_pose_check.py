"""The pose checks: a depth camera's non-finite pose or zero quaternion is an error, not a
zeroed or misplaced cloud.

A NaN pose would silently zero the camera's whole cloud (NaN fails every crop bound), and a zero
quaternion has no rotation to normalise to, so ``process_fused_point_cloud`` checks the poses of
its depth cameras, a full call and a replayed one alike; ``depth_to_pcd`` checks its ``rel_pose``
(``check_rel_pose``). The fused call's check reads a value on the host, which on CUDA means
waiting for the GPU: it is built so that the wait covers the check alone. ``pose_check`` is
called before the call's launches and returns a callable to call after them; on CUDA that
callable queues the check's reduction on a high-priority side stream that waits only for what
was queued before the ``pose_check`` call (the poses' producers), so the call's kernels start
without waiting for the check's host work, and the callable waits for the check alone, not for
the kernels: back-to-back calls keep the GPU busy (see docs/design/torch-boundary.md).
"""

from __future__ import annotations

import math
from typing import Callable, Optional, Sequence

import numpy as np
import torch

from . import _torch as tb

# one side stream per CUDA device, made at its first check
_CHECK_STREAMS: dict = {}


def _poses_ok(poses: torch.Tensor) -> torch.Tensor:
    """Per row of (..., 7) poses [x, y, z, qx, qy, qz, qw]: every value finite and the quaternion
    not zero. The kernels normalise the quaternion in float64, where any nonzero float32
    component has a positive squared norm, so "not zero" is exactly what they can normalise."""
    return torch.isfinite(poses).all(dim=-1) & (poses[..., 3:7] != 0).any(dim=-1)


def check_rel_pose(rel_pose) -> None:
    """Raise ValueError naming ``rel_pose`` and the first frame whose pose is non-finite or whose
    quaternion is zero (``depth_to_pcd``: either would give a cloud of NaN). One reduction and one
    read of its result, before the call's launches (on CUDA that read waits for the poses'
    producers); nothing is read while a CUDA graph is captured. Anything but a strided floating
    tensor of last dimension 7 is left to the call's own argument checks."""
    if (not isinstance(rel_pose, torch.Tensor) or rel_pose.layout != torch.strided
            or not rel_pose.is_floating_point() or rel_pose.shape[-1:] != (7,) or not rel_pose.numel()
            or not tb.host_checks_allowed(rel_pose.device)):
        return
    flat = rel_pose.detach().reshape(-1, 7)
    ok = _poses_ok(flat)
    if bool(ok.all()):
        return
    i = int((~ok).nonzero()[0, 0])
    lead = tuple(rel_pose.shape[:-1])
    where = tuple(int(v) for v in np.unravel_index(i, lead)) if len(lead) > 1 else i
    pose = flat[i].cpu().tolist()
    what = "non-finite pose" if not all(map(math.isfinite, pose)) else "zero quaternion (no rotation)"
    raise ValueError(f"rel_pose: {what} in frame {where}: {pose}")


def pose_check(poses: torch.Tensor, cameras: Sequence) -> Optional[Callable[[], None]]:
    """A callable that raises ValueError if a depth camera's pose is non-finite or its quaternion
    zero, to call once the call's kernels are launched; None when nothing is checked (no poses,
    or a CUDA graph being captured, where no value may be read on the host).

    ``poses`` (frames, columns) holds camera ``c``'s pose at columns ``7 c.index .. 7 c.index + 6``
    for each of ``cameras`` (in pose-column order, each with ``.name`` and ``.index``)."""
    if not poses.numel() or not tb.host_checks_allowed(poses.device):
        return None
    if poses.device.type != "cuda":
        def check() -> None:
            if not bool(_depth_poses_ok(poses, cameras)):
                _raise_bad_pose(poses, cameras)

        return check
    caller = torch.cuda.current_stream(poses.device)
    ready = torch.cuda.Event()
    ready.record(caller)

    def check_cuda() -> None:
        side = _check_stream(poses.device, caller)
        side.wait_event(ready)
        with torch.cuda.stream(side):
            ok = _depth_poses_ok(poses, cameras)
            flag = torch.empty((), dtype=torch.bool, pin_memory=True)
            flag.copy_(ok, non_blocking=True)
        side.synchronize()
        if not bool(flag):
            _raise_bad_pose(poses, cameras)

    return check_cuda


def _depth_poses_ok(poses: torch.Tensor, cameras: Sequence) -> torch.Tensor:
    """One bool: every depth camera's pose in every frame finite, with a nonzero quaternion (the
    columns of a camera read from a ready cloud may hold anything)."""
    C = cameras[-1].index + 1
    if [c.index for c in cameras] == list(range(C)):  # every camera from depth: one view
        return _poses_ok(poses[:, :7 * C].reshape(poses.shape[0], C, 7)).all()
    return torch.stack([_poses_ok(poses[:, 7 * c.index:7 * c.index + 7]) for c in cameras]).all()


def _check_stream(device: torch.device, caller: "torch.cuda.Stream") -> "torch.cuda.Stream":
    # high priority: the check's small kernels are dispatched ahead of the call's queued blocks;
    # one a caller's stream: callers on streams of their own (episodes in threads) never wait for
    # each other's checks, queued behind each other's kernels
    index = tb.cuda_index(device)
    key = (index, caller.cuda_stream)
    stream = _CHECK_STREAMS.get(key)
    if stream is None:
        stream = _CHECK_STREAMS[key] = torch.cuda.Stream(device=index, priority=-1)
    return stream


def _raise_bad_pose(poses: torch.Tensor, cameras: Sequence) -> None:
    # name the first depth camera and frame with a bad pose
    per_cam = torch.stack([_poses_ok(poses[:, 7 * c.index:7 * c.index + 7]) for c in cameras])
    bad = (~per_cam).nonzero()[:1].tolist()
    if bad:
        cam, frame = cameras[bad[0][0]], bad[0][1]
        pose = poses[frame, 7 * cam.index:7 * cam.index + 7].tolist()
        what = "non-finite pose" if not all(map(math.isfinite, pose)) else "zero quaternion (no rotation)"
        raise ValueError(f"obs['cam_rel_poses']: {what} for camera '{cam.name}' "
                         f"(columns {7 * cam.index}:{7 * cam.index + 7}) in frame {frame}")
