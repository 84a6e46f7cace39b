"""Random R1Pro observations shaped as ``rgbd_vid_to_pcd`` feeds them to
``process_fused_point_cloud``, and the cameras' intrinsics at a downsampling ratio: the inputs
the benchmarks time and the tests share. No scene, no videos (``synthetic.py`` writes those)."""

from __future__ import annotations

import torch

from ..constants import DEFAULT_PCD_RANGE, ROBOT_CAMERA_NAMES, downsampled_size, scaled_intrinsics

PCD_RANGE = DEFAULT_PCD_RANGE


def _ratio(downsample_ratio, cam_id: str) -> int:
    # one ratio for every camera, or a {camera id: ratio} dict (the online case: 240 x 240 each)
    return downsample_ratio[cam_id] if isinstance(downsample_ratio, dict) else downsample_ratio


def r1pro_intrinsics(downsample_ratio: int | dict = 4) -> dict:
    """{camera name: (3, 3) float64 K} in ``ROBOT_CAMERA_NAMES`` order, scaled by
    ``downsample_ratio`` (one int, or a {camera id: int} dict)."""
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
