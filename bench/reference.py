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


def instance_to_semantic(obs, instance_mapping, unique_ins_ids, is_instance_id=True):
    """The seed's whole instance_to_semantic: name parsing, a zeros_like it overwrites, the
    table filled one device element at a time, then the lookup."""
    from warp_obs.segmentation import semantic_class_name_to_id

    instance_mapping = {k: v for k, v in instance_mapping.items() if k in unique_ins_ids}
    instance_mapping.pop(0, None)
    instance_mapping.pop(1, None)
    if is_instance_id:
        instance_mapping = {k: v.split("/")[3] for k, v in instance_mapping.items()}
    names = {k: ("agent" if "robot" in v else v.rsplit("_", 2)[0]) for k, v in instance_mapping.items()}
    names.update({0: "background", 1: "unlabelled"})
    semantic_seg = th.zeros_like(obs)  # noqa: F841 (the seed's, overwritten below)
    name_to_id = semantic_class_name_to_id()
    lookup = th.full((max(unique_ins_ids) + 1,), -1, dtype=th.long, device=obs.device)
    for instance_id in instance_mapping:
        lookup[instance_id] = name_to_id[names[instance_id]]
    return lookup[obs]


# ---- the seed's offline job: PyAV decode on one thread, per-frame numpy + torch -------------

def _seed_loader(path, kind, size, batch_size):
    """The seed's VideoLoader + subclass _process_single_frame, batches of batch_size."""
    import av
    import torch.nn.functional as F

    from warp_obs.depth import dequantize_depth

    container = av.open(path)
    stream = container.streams.video[0]
    frames = []
    for frame in container.decode(stream):
        if kind == "rgb":
            rgb = frame.to_ndarray(format="rgb24")
            x = F.interpolate(th.from_numpy(rgb).to(th.uint8).movedim(-1, -3).unsqueeze(0), size=size,
                              mode="nearest-exact")
        else:
            g = frame.reformat(format="gray16le").to_ndarray()
            d = th.from_numpy(dequantize_depth(g)).unsqueeze(0).unsqueeze(0).float()
            x = F.interpolate(d, size=size, mode="nearest-exact").squeeze(0)
        frames.append(x)
        if len(frames) == batch_size:
            yield th.cat(frames, 0)
            frames = []
    if frames:
        yield th.cat(frames, 0)
    container.close()


def rgbd_vid_to_pcd(data_folder, task_id, demo_id, episode_id, out_path, downsample_ratio=4,
                    pcd_range=(-0.2, 1.0, -1.0, 1.0, -0.2, 1.5), pcd_num_points=4096, batch_size=500, device="cpu"):
    """The seed's rgbd_vid_to_pcd path (random sampling), writing to out_path."""
    import h5py
    import pandas as pd

    from warp_obs.constants import CAMERA_INTRINSICS, HEAD_RESOLUTION, ROBOT_CAMERA_NAMES, WRIST_RESOLUTION

    root = f"{data_folder}/2025-challenge-demos"
    names = ROBOT_CAMERA_NAMES["R1Pro"]
    in_f = pd.read_parquet(f"{root}/data/task-{task_id:04d}/episode_{demo_id:08d}.parquet")
    loaders, intr = {}, {}
    for cam_id, name in names.items():
        res = HEAD_RESOLUTION if cam_id == "head" else WRIST_RESOLUTION
        size = (res[0] // downsample_ratio, res[1] // downsample_ratio)
        for key, vkey in (("rgb", "rgb"), ("depth_linear", "depth")):
            path = f"{root}/videos/task-{task_id:04d}/observation.images.{vkey}.{cam_id}/episode_{demo_id:08d}.mp4"
            loaders[f"{name}::{key}"] = _seed_loader(path, "rgb" if key == "rgb" else "depth", size, batch_size)
        K = th.from_numpy(CAMERA_INTRINSICS["R1Pro"][cam_id]) / downsample_ratio
        K[-1, -1] = 1.0
        intr[name] = K
    poses = th.from_numpy(np.array(in_f["observation.cam_rel_poses"].tolist(), dtype=np.float32))
    T = poses.shape[0]
    with h5py.File(out_path, "w") as out_f:
        dset = out_f.create_dataset(f"data/demo_{episode_id}/robot_r1::fused_pcd", shape=(T, pcd_num_points, 6),
                                    compression="lzf")
        for i in range(0, T, batch_size):
            obs = {"cam_rel_poses": poses[i:i + batch_size].to(device)}
            for name in names.values():
                obs[f"{name}::rgb"] = next(loaders[f"{name}::rgb"]).movedim(-3, -1).to(device)
                obs[f"{name}::depth_linear"] = next(loaders[f"{name}::depth_linear"]).to(device)
            pcd = process_fused_point_cloud(obs, intr, pcd_range, pcd_num_points=pcd_num_points, use_fps=False)
            dset[i:i + batch_size] = pcd.cpu()
