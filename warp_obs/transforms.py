"""Rotation helpers with OmniGibson's conventions (``omnigibson.utils.transform_utils``)."""

from __future__ import annotations

import math
from typing import Optional

import torch


def quat2mat(quaternion: torch.Tensor) -> torch.Tensor:
    """Rotation matrices from (x, y, z, w) quaternions.

    Parameters
    ----------
    quaternion : torch.Tensor, shape (..., 4), floating
        Quaternions in (x, y, z, w) order; normalised here first. A non-finite quaternion, or
        one with no norm to normalise by (zero, or too large or small for its dtype), raises
        ValueError naming its index (the seed's torch path gives NaN or a wrong rotation). On
        CUDA the check reads one value, which waits for the quaternions' producers; nothing is
        read while a CUDA graph is captured.

    Returns
    -------
    torch.Tensor, shape (..., 3, 3), same dtype and device
    """
    if not isinstance(quaternion, torch.Tensor) or quaternion.shape[-1:] != (4,):
        raise ValueError(f"quaternion: expected a tensor of shape (..., 4), got {getattr(quaternion, 'shape', None)}")
    if not quaternion.is_floating_point():
        quaternion = quaternion.float()
    n = torch.linalg.vector_norm(quaternion, dim=-1, keepdim=True)
    if quaternion.numel() and (quaternion.device.type != "cuda" or not torch.cuda.is_current_stream_capturing()):
        ok = torch.isfinite(n) & (n > 0)
        if not bool(ok.all()):
            _raise_bad_quaternion(quaternion.detach(), ok[..., 0])
    return rotation_of(quaternion, n)


def rotation_of(quaternion: torch.Tensor, norm: Optional[torch.Tensor] = None) -> torch.Tensor:
    """``quat2mat`` without its check, for callers that checked the quaternions themselves (the
    point-cloud functions' pose checks, which name the camera and frame); ``norm``: their
    (..., 1) norms where already computed."""
    n = torch.linalg.vector_norm(quaternion, dim=-1, keepdim=True) if norm is None else norm
    # as the seed: q / |q| (a quaternion not checked gives NaN or a non-rotation, never the identity)
    q = quaternion / n
    x, y, z, w = q.unbind(-1)
    rows = [
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    ]
    return torch.stack(rows, dim=-1).reshape(*quaternion.shape[:-1], 3, 3)


def _raise_bad_quaternion(quaternion: torch.Tensor, ok: torch.Tensor) -> None:
    index = tuple(int(v) for v in (~ok).nonzero()[0])
    values = quaternion[index].cpu().tolist()
    at = "" if not index else f" at index {index[0] if len(index) == 1 else index}"
    if not all(map(math.isfinite, values)):
        raise ValueError(f"quaternion: non-finite quaternion{at}: {values}")
    raise ValueError(f"quaternion: the quaternion{at} has no norm to normalise by in "
                     f"{str(quaternion.dtype).replace('torch.', '')} (zero, or out of range): {values}")


def euler2mat(euler: torch.Tensor) -> torch.Tensor:
    """Rotation matrices from extrinsic x-y-z Euler angles (roll, pitch, yaw).

    ``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``, as scipy's ``from_euler("xyz")``.

    Parameters
    ----------
    euler : torch.Tensor, shape (..., 3), floating

    Returns
    -------
    torch.Tensor, shape (..., 3, 3)
    """
    if not isinstance(euler, torch.Tensor):
        euler = torch.as_tensor(euler, dtype=torch.float32)
    if euler.shape[-1:] != (3,):
        raise ValueError(f"euler: expected a tensor of shape (..., 3), got {tuple(euler.shape)}")
    if not euler.is_floating_point():
        euler = euler.float()
    cr, cp, cy = torch.cos(euler).unbind(-1)
    sr, sp, sy = torch.sin(euler).unbind(-1)
    rows = [
        cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr,
        sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr,
        -sp, cp * sr, cp * cr,
    ]
    return torch.stack(rows, dim=-1).reshape(*euler.shape[:-1], 3, 3)
