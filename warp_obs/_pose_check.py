"""The fused cloud's pose check: a depth camera's non-finite pose is an error, not a zeroed cloud.

A NaN pose would silently zero the camera's whole cloud (NaN fails every crop bound), so
``process_fused_point_cloud`` checks the poses of its depth cameras, a full call and a replayed
one alike. The check reads a value on the host, which on CUDA means waiting for the GPU: it is
built so that the wait covers the check alone. ``pose_check`` is called before the call's
launches and returns a callable to call after them; on CUDA that callable queues the check's
reduction on a high-priority side stream that waits only for what was queued before the
``pose_check`` call (the poses' producers), so the call's kernels start without waiting for the
check's host work, and the callable waits for the check alone, not for the kernels: back-to-back
calls keep the GPU busy (see docs/design/torch-boundary.md).
"""

from __future__ import annotations

from typing import Callable, Optional, Sequence

import torch

from . import _torch as tb

# one side stream per CUDA device, made at its first check
_CHECK_STREAMS: dict = {}


def pose_check(poses: torch.Tensor, cameras: Sequence) -> Optional[Callable[[], None]]:
    """A callable that raises ValueError if a depth camera's pose is non-finite, to call once the
    call's kernels are launched; None when nothing is checked (no poses, or a CUDA graph being
    captured, where no value may be read on the host).

    ``poses`` (frames, columns) holds camera ``c``'s pose at columns ``7 c.index .. 7 c.index + 6``
    for each of ``cameras`` (in pose-column order, each with ``.name`` and ``.index``)."""
    if not poses.numel() or not tb.host_checks_allowed(poses.device):
        return None
    cols = 7 * (cameras[-1].index + 1)
    if poses.device.type != "cuda":
        def check() -> None:
            if not bool(torch.isfinite(poses[:, :cols]).all()):
                _raise_bad_pose(poses, cameras)

        return check
    ready = torch.cuda.Event()
    ready.record(torch.cuda.current_stream(poses.device))

    def check_cuda() -> None:
        side = _check_stream(poses.device)
        side.wait_event(ready)
        with torch.cuda.stream(side):
            ok = torch.isfinite(poses[:, :cols]).all()
            flag = torch.empty((), dtype=torch.bool, pin_memory=True)
            flag.copy_(ok, non_blocking=True)
        side.synchronize()
        if not bool(flag):
            _raise_bad_pose(poses, cameras)

    return check_cuda


def _check_stream(device: torch.device) -> "torch.cuda.Stream":
    # high priority: the check's small kernels are dispatched ahead of the call's queued blocks
    index = device.index if device.index is not None else torch.cuda.current_device()
    stream = _CHECK_STREAMS.get(index)
    if stream is None:
        stream = _CHECK_STREAMS[index] = torch.cuda.Stream(device=index, priority=-1)
    return stream


def _raise_bad_pose(poses: torch.Tensor, cameras: Sequence) -> None:
    # something non-finite: name the first depth camera and frame it is in (the columns of a
    # camera read from a ready cloud may hold anything)
    per_cam = torch.stack([torch.isfinite(poses[:, 7 * c.index:7 * c.index + 7]).all(dim=1) for c in cameras])
    bad = (~per_cam).nonzero()[:1].tolist()
    if bad:
        cam, frame = cameras[bad[0][0]], bad[0][1]
        raise ValueError(f"obs['cam_rel_poses']: non-finite pose for camera '{cam.name}' "
                         f"(columns {7 * cam.index}:{7 * cam.index + 7}) in frame {frame}")
