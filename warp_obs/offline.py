"""rgbd_vid_to_pcd: an episode's RGB-D videos -> fused, cropped, downsampled point clouds in HDF5."""

from __future__ import annotations

import logging
import os
import time
from typing import Dict, Optional, Tuple

import h5py
import numpy as np
import pandas as pd
import torch

from .constants import CAMERA_INTRINSICS, HEAD_RESOLUTION, ROBOT_CAMERA_NAMES, WRIST_RESOLUTION
from .pointcloud import process_fused_point_cloud
from .video import OBS_LOADER_MAP

logger = logging.getLogger(__name__)

DEFAULT_PCD_RANGE = (-0.2, 1.0, -1.0, 1.0, -0.2, 1.5)


def episode_paths(data_folder: str, task_id: int, demo_id: int, robot_camera_names: Dict[str, str]):
    """The seed's input and output paths for one episode."""
    root = os.path.join(os.fspath(data_folder), "2025-challenge-demos")
    name = f"episode_{int(demo_id):08d}"
    parquet = os.path.join(root, "data", f"task-{int(task_id):04d}", f"{name}.parquet")
    videos = {(cam, key): os.path.join(root, "videos", f"task-{int(task_id):04d}",
                                       f"observation.images.{'depth' if key == 'depth_linear' else key}.{cam}", f"{name}.mp4")
              for cam in robot_camera_names for key in ("rgb", "depth_linear")}
    out = os.path.join(os.fspath(data_folder), "pcd_vid", f"task-{int(task_id):04d}", f"{name}.hdf5")
    return root, parquet, videos, out


def _default_device() -> torch.device:
    return torch.device("cuda") if torch.cuda.is_available() else torch.device("cpu")


def rgbd_vid_to_pcd(
    data_folder: str,
    task_id: int,
    demo_id: int,
    episode_id: int,
    robot_camera_names: Dict[str, str] = ROBOT_CAMERA_NAMES["R1Pro"],
    downsample_ratio: int = 4,
    pcd_range: Tuple[float, float, float, float, float, float] = DEFAULT_PCD_RANGE,
    pcd_num_points: Optional[int] = 4096,
    batch_size: int = 500,
    use_fps: bool = False,
    *,
    device=None,
    overwrite: bool = True,
    progress: bool = True,
    seed: Optional[int] = None,
    chunk_frames: int = 10,
) -> dict:
    """Convert one episode's RGB-D videos into fused point clouds, as the seed does, faster.

    Reads ``{data_folder}/2025-challenge-demos/data/task-{task_id:04d}/episode_{demo_id:08d}.parquet``
    (``observation.cam_rel_poses``) and the rgb and depth videos of every camera, and writes
    ``{data_folder}/pcd_vid/task-{task_id:04d}/episode_{demo_id:08d}.hdf5`` with dataset
    ``data/demo_{episode_id}/robot_r1::fused_pcd`` of shape (T, pcd_num_points or N, 6) float32,
    lzf-compressed in chunks of ``chunk_frames`` frames.

    Differences from the seed: the six video streams decode in background threads while the
    kernels run on ``device`` (default CUDA when present, else CPU); the file is written under a
    temporary name and renamed on success, so an interrupted or failed run leaves no partial
    output; ``overwrite=False`` refuses to replace an existing output; every input is checked
    first (missing files, frame counts that differ from the parquet's rows, wrong depth sizes
    or pixel formats), each error naming its file.

    Returns
    -------
    dict with ``path``, ``frames``, ``seconds``, ``frames_per_s`` and ``timing`` (seconds
    spent waiting for decoded frames, in host->device transfer, in kernels, in device->host
    copies and in HDF5 writes).
    """
    t_start = time.perf_counter()
    dev = torch.device(device) if device is not None else _default_device()
    if int(downsample_ratio) != downsample_ratio or downsample_ratio < 1:
        raise ValueError(f"downsample_ratio: expected a positive integer, got {downsample_ratio}")
    if batch_size < 1:
        raise ValueError(f"batch_size: expected a positive integer, got {batch_size}")
    root, parquet, videos, out_path = episode_paths(data_folder, task_id, demo_id, robot_camera_names)
    for path in [parquet, *videos.values()]:
        if not os.path.isfile(path):
            raise FileNotFoundError(f"missing input: {path}")
    if os.path.exists(out_path) and not overwrite:
        raise FileExistsError(f"{out_path} exists (pass overwrite=True to replace it)")
    logger.info("Generating point cloud data from RGBD for %s in %s", demo_id, data_folder)

    try:
        frame = pd.read_parquet(parquet, columns=["observation.cam_rel_poses"])
        poses = np.stack(frame["observation.cam_rel_poses"].to_numpy()).astype(np.float32)
    except Exception as exc:
        raise ValueError(f"{parquet}: cannot read observation.cam_rel_poses ({exc})") from exc
    n_cams = len(robot_camera_names)
    if poses.ndim != 2 or poses.shape[1] < 7 * n_cams:
        raise ValueError(f"{parquet}: observation.cam_rel_poses must be (T, {7 * n_cams}), got {poses.shape}")
    T = poses.shape[0]

    loaders, intrinsics, total = {}, {}, 0
    try:
        for cam_id, cam_name in robot_camera_names.items():
            res = HEAD_RESOLUTION if cam_id == "head" else WRIST_RESOLUTION
            size = (res[0] // downsample_ratio, res[1] // downsample_ratio)
            total += size[0] * size[1]
            K = torch.from_numpy(CAMERA_INTRINSICS["R1Pro"][cam_id]) / downsample_ratio
            K[-1, -1] = 1.0
            intrinsics[cam_name] = K.to(dev)
            for key in ("rgb", "depth_linear"):
                path = videos[(cam_id, key)]
                loader = OBS_LOADER_MAP[key](data_path=root, task_id=task_id, demo_id=f"{int(demo_id):08d}",
                                             camera_id=cam_id, output_size=size, batch_size=batch_size,
                                             stride=batch_size, device=dev, path=path)
                stream = loader.stream
                if (stream.height, stream.width) != tuple(res):
                    raise ValueError(f"{path}: expected {res[0]}x{res[1]} frames for camera {cam_id}, "
                                     f"got {stream.height}x{stream.width}")
                if stream.frames != T:
                    raise ValueError(f"{path}: {stream.frames} video frames, but {parquet} has {T} rows")
                loaders[(cam_name, key)] = iter(loader)

        n_out = pcd_num_points if pcd_num_points is not None else total
        out_dir = os.path.dirname(out_path)
        os.makedirs(out_dir, exist_ok=True)
        tmp_path = f"{out_path}.tmp-{os.getpid()}"
        timing = dict(decode_wait=0.0, transfer=0.0, kernels=0.0, download=0.0, hdf5_write=0.0)
        poses_t = torch.from_numpy(poses)
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=T, unit="frame", desc=f"episode {int(demo_id):08d}", leave=False)
        try:
            with h5py.File(tmp_path, "w") as out_f:
                dset = out_f.create_dataset(
                    f"data/demo_{episode_id}/robot_r1::fused_pcd", shape=(T, n_out, 6), dtype="float32",
                    chunks=(max(1, min(chunk_frames, T)), n_out, 6), compression="lzf")
                for i in range(0, T, batch_size):
                    n = min(batch_size, T - i)
                    obs = {}
                    t0 = time.perf_counter()
                    for (cam_name, key), it in loaders.items():
                        try:
                            batch = next(it)
                        except StopIteration:
                            raise ValueError(f"{it.path}: ended before frame {i} of {T}") from None
                        if batch.shape[0] != n:
                            raise ValueError(f"{it.path}: decoded {batch.shape[0]} frames for rows "
                                             f"{i}..{i + n - 1}")
                        obs[f"{cam_name}::{key}"] = batch.movedim(-3, -1) if key == "rgb" else batch
                    t1 = time.perf_counter()
                    obs["cam_rel_poses"] = poses_t[i:i + n].to(dev, non_blocking=True)
                    _sync(dev)
                    t2 = time.perf_counter()
                    pcd = process_fused_point_cloud(obs, intrinsics, pcd_range, pcd_num_points=pcd_num_points,
                                                    use_fps=use_fps, seed=None if seed is None else seed + i)
                    _sync(dev)
                    t3 = time.perf_counter()
                    host = pcd.cpu().numpy()
                    t4 = time.perf_counter()
                    dset[i:i + n] = host
                    t5 = time.perf_counter()
                    for k, dt in zip(timing, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4)):
                        timing[k] += dt
                    if bar is not None:
                        bar.update(n)
            os.replace(tmp_path, out_path)
        except BaseException:
            if os.path.exists(tmp_path):
                os.remove(tmp_path)
            raise
        finally:
            if bar is not None:
                bar.close()
    finally:
        for it in loaders.values():
            it.close()
    seconds = time.perf_counter() - t_start
    logger.info("Point cloud data saved!")
    return dict(path=out_path, frames=T, seconds=seconds, frames_per_s=T / seconds if seconds else float("inf"),
                timing=timing, device=str(dev))


def _sync(dev: torch.device):
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)
