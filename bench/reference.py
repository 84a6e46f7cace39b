"""Faithful torch re-implementations of the seed's code paths (OmniGibson obs_utils), used only
as the baseline in benchmarks. Written from the seed's documented semantics with the same torch
ops it uses; the only change is that results stay on the input's device (the seed moves the
fused cloud to "cuda", which a CPU-only machine does not have)."""

from __future__ import annotations

import numpy as np
import torch as th


def quat2mat(q):
    q = q / th.norm(q, dim=-1, keepdim=True)
    outer = q.unsqueeze(-1) * q.unsqueeze(-2)
    xx, yy, zz = outer[..., 0, 0], outer[..., 1, 1], outer[..., 2, 2]
    xy, xz, yz = outer[..., 0, 1], outer[..., 0, 2], outer[..., 1, 2]
    xw, yw, zw = outer[..., 0, 3], outer[..., 1, 3], outer[..., 2, 3]
    m = th.stack([
        1 - 2 * (yy + zz), 2 * (xy - zw), 2 * (xz + yw),
        2 * (xy + zw), 1 - 2 * (xx + zz), 2 * (yz - xw),
        2 * (xz - yw), 2 * (yz + xw), 1 - 2 * (xx + yy),
    ], dim=-1)
    return m.reshape(*q.shape[:-1], 3, 3)


def euler2mat(e):
    r, p, y = e.unbind(-1)
    cr, sr, cp, sp, cy, sy = th.cos(r), th.sin(r), th.cos(p), th.sin(p), th.cos(y), th.sin(y)
    return th.stack([
        cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr,
        sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr,
        -sp, cp * sr, cp * cr,
    ], -1).reshape(*e.shape[:-1], 3, 3)


def depth_to_pcd(depth, rel_pose, K):
    original_shape = depth.shape
    depth = depth.view(-1, original_shape[-2], original_shape[-1])
    rel_pose = rel_pose.reshape(-1, 7)
    B, H, W = depth.shape
    device = depth.device
    rel_rot = quat2mat(rel_pose[:, 3:])
    rot_add = euler2mat(th.tensor([np.pi, 0, 0], device=device))
    tf = th.eye(4, device=device).unsqueeze(0).expand(B, 4, 4).clone()
    tf[:, :3, :3] = th.matmul(rel_rot, rot_add)
    tf[:, :3, 3] = rel_pose[:, :3]
    y, x = th.meshgrid(th.arange(H, device=device), th.arange(W, device=device), indexing="ij")
    uv = th.stack([x.unsqueeze(0).expand(B, H, W), y.unsqueeze(0).expand(B, H, W),
                   th.ones_like(x.unsqueeze(0).expand(B, H, W))], dim=-1).float()
    Kinv = th.linalg.inv(K).to(device)
    pc_camera = depth.unsqueeze(-1) * th.matmul(uv, Kinv.transpose(-2, -1))
    homo = th.cat([pc_camera, th.ones_like(pc_camera[..., :1])], dim=-1).view(B, -1, 4)
    pc_base = th.matmul(homo, tf.transpose(-2, -1))
    return pc_base[..., :3].view(*original_shape, 3)


def downsample_pcd_random(color_pcd, num_points):
    """The seed's use_fps=False branch: a randperm per cloud."""
    shape = color_pcd.shape
    color_pcd = color_pcd.view(-1, shape[-2], shape[-1])
    B, N, C = color_pcd.shape
    device = color_pcd.device
    idx = th.stack([th.randperm(N, device=device)[:num_points] for _ in range(B)], dim=0)
    bi = th.arange(B, device=device).unsqueeze(1).expand(B, num_points)
    return color_pcd[bi, idx].view(*shape[:-2], num_points, C), idx


def fps_torch(xyz, num_points, start=None):
    """A plain batched greedy FPS in torch ops: one argmax per step over all clouds."""
    B, N, _ = xyz.shape
    device = xyz.device
    idx = th.empty(B, num_points, dtype=th.long, device=device)
    dist = th.full((B, N), float("inf"), device=device)
    cur = th.zeros(B, dtype=th.long, device=device) if start is None else start.to(device)
    ar = th.arange(B, device=device)
    for i in range(num_points):
        idx[:, i] = cur
        d = ((xyz - xyz[ar, cur].unsqueeze(1)) ** 2).sum(-1)
        dist = th.minimum(dist, d)
        cur = dist.argmax(-1)
    return idx


def process_fused_point_cloud(obs, camera_intrinsics, pcd_range, pcd_num_points=None, use_fps=True):
    rgb_pcd = []
    for idx, (camera_name, intrinsics) in enumerate(camera_intrinsics.items()):
        pcd = depth_to_pcd(obs[f"{camera_name}::depth_linear"], obs["cam_rel_poses"][..., 7 * idx: 7 * idx + 7],
                           intrinsics)
        rgb_pcd.append(th.cat([obs[f"{camera_name}::rgb"][..., :3] / 255.0, pcd], dim=-1).flatten(-3, -2))
    fused = th.cat(rgb_pcd, dim=-2)
    x_min, x_max, y_min, y_max, z_min, z_max = pcd_range
    mask = ((fused[..., 3] >= x_min) & (fused[..., 3] <= x_max) & (fused[..., 4] >= y_min)
            & (fused[..., 4] <= y_max) & (fused[..., 5] >= z_min) & (fused[..., 5] <= z_max))
    fused[~mask] = 0.0
    if pcd_num_points is not None:
        if use_fps:
            xyz = fused[..., 3:6].reshape(-1, fused.shape[-2], 3)
            idx = fps_torch(xyz, pcd_num_points)
            flat = fused.reshape(-1, fused.shape[-2], 6)
            return flat[th.arange(flat.shape[0], device=flat.device).unsqueeze(1), idx].float()
        return downsample_pcd_random(fused, pcd_num_points)[0].float()
    return fused.float()


def instance_to_bbox(obs, instance_mapping, unique_ins_ids):
    """The seed's per-id, per-frame loops."""
    if len(obs.shape) == 2:
        obs = obs.unsqueeze(0)
    N = obs.shape[0]
    bboxes = [[] for _ in range(N)]
    for instance_id in [i for i in instance_mapping if i in unique_ins_ids]:
        mask = obs == instance_id
        for n in range(N):
            frame_mask = mask[n]
            if not frame_mask.any():
                continue
            y, x = th.where(frame_mask)
            if len(y) == 0:
                continue
            bboxes[n].append((x.min().item(), y.min().item(), x.max().item(), y.max().item(), instance_id))
    return bboxes


def lookup_semantic(obs, lookup):
    """The seed's final step of instance_to_semantic: a long-tensor lookup indexed by the ids."""
    return lookup[obs]
