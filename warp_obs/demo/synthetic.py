"""A synthetic BEHAVIOR episode in the real 2025-challenge layout: a table-top scene seen by
the three R1Pro cameras from plausible poses with slow motion, ray-cast (render_kernels.py),
encoded as BEHAVIOR encodes, with parquet, meta/episodes json, info.json, episodes.jsonl and
tasks.jsonl. Its geometry is known, so a fused cloud can be checked against it.
"""

from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import pandas as pd
import torch
import warp as wp

from .. import _torch as tb
from ..constants import CAMERA_INTRINSICS, MAX_DEPTH, ROBOT_CAMERA_NAMES, camera_resolution
from . import render_kernels as krender
from ..behavior.layout import EpisodePaths, task_folder, video_path
from ..behavior.video import create_video_writer, write_video

TABLE_TOP_Z = 0.70
TABLE = (np.array([0.35, -0.45, 0.66]), np.array([0.95, 0.45, TABLE_TOP_Z]))  # top slab, inside the crop box

# instance id -> (prim path, kind, geometry, rgb 0-1); ids are sparse like real episodes
SCENE = {
    5: ("/World/scene_0/floors_kqmcpx_0/visual_mesh_0", None, None, None),  # the plane z = 0
    7: ("/World/scene_0/coffee_table_fqluyq_0/visual_mesh_0", "box", TABLE, (0.55, 0.35, 0.2)),
    8: ("/World/scene_0/coffee_table_fqluyq_0/visual_mesh_1", "box",
        (np.array([0.40, -0.40, 0.0]), np.array([0.45, -0.35, 0.66])), (0.45, 0.3, 0.15)),
    9: ("/World/scene_0/coffee_table_fqluyq_0/visual_mesh_2", "box",
        (np.array([0.85, 0.35, 0.0]), np.array([0.90, 0.40, 0.66])), (0.45, 0.3, 0.15)),
    11: ("/World/scene_0/apple_agveuv_0/visual_mesh_0", "sphere", (np.array([0.55, 0.12, TABLE_TOP_Z + 0.05]), 0.05),
         (0.8, 0.1, 0.1)),
    12: ("/World/scene_0/bowl_xplzbo_1/visual_mesh_0", "box",
         (np.array([0.60, -0.25, TABLE_TOP_Z]), np.array([0.72, -0.13, TABLE_TOP_Z + 0.06])), (0.2, 0.4, 0.8)),
    14: ("/World/scene_0/wine_bottle_hlzfxw_0/visual_mesh_0", "box",
         (np.array([0.75, 0.05, TABLE_TOP_Z]), np.array([0.80, 0.10, TABLE_TOP_Z + 0.22])), (0.1, 0.5, 0.2)),
    15: ("/World/scene_0/wine_bottle_hlzfxw_0/visual_mesh_1", "box",
         (np.array([0.765, 0.065, TABLE_TOP_Z + 0.22]), np.array([0.785, 0.085, TABLE_TOP_Z + 0.30])),
         (0.9, 0.8, 0.2)),
    20: ("/World/scene_0/robot_r1/left_gripper_link/visual", "sphere", (np.array([0.30, 0.30, 0.95]), 0.03),
         (0.2, 0.2, 0.2)),
}
FLOOR_ID = 5
TASK_INDEX = 0
TASK_NAME = "picking_up_trash"


def look_at(eye: Sequence[float], target: Sequence[float], up: Sequence[float] = (0.0, 0.0, 1.0)) -> np.ndarray:
    """OmniGibson camera orientation in the base frame: the camera looks along its -Z, +Y up."""
    f = np.asarray(target, float) - np.asarray(eye, float)
    f /= np.linalg.norm(f)
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    u = np.cross(r, f)
    return np.stack([r, u, -f], axis=1)


def mat_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    tr = np.trace(R)
    if tr > 0:
        s = np.sqrt(tr + 1.0) * 2
        q = [(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, 0.25 * s]
    else:
        i = int(np.argmax(np.diag(R)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = np.sqrt(1.0 + R[i, i] - R[j, j] - R[k, k]) * 2
        q = [0.0, 0.0, 0.0, (R[k, j] - R[j, k]) / s]
        q[i] = 0.25 * s
        q[j] = (R[j, i] + R[i, j]) / s
        q[k] = (R[k, i] + R[i, k]) / s
    q = np.asarray(q)
    return q / np.linalg.norm(q)


def camera_poses(frames: int) -> Dict[str, np.ndarray]:
    """(frames, 7) [x, y, z, qx, qy, qz, qw] per camera id, relative to the base, slowly moving."""
    t = np.arange(frames) / 30.0
    out = {}
    for cam, eye0, target0 in (
        ("left_wrist", (0.30, 0.28, 1.05), (0.62, 0.05, TABLE_TOP_Z)),
        ("right_wrist", (0.30, -0.28, 1.05), (0.62, -0.08, TABLE_TOP_Z)),
        ("head", (0.05, 0.0, 1.60), (0.65, 0.0, TABLE_TOP_Z)),
    ):
        rows = []
        for ti in t:
            wob = 0.03 * np.sin(2 * np.pi * ti / 8.0)
            eye = np.array(eye0) + [0.5 * wob, wob, 0.3 * wob]
            target = np.array(target0) + [0.0, 1.5 * wob, 0.0]
            R = look_at(eye, target)
            rows.append(np.r_[eye, mat_to_quat_xyzw(R)])
        out[cam] = np.asarray(rows, dtype=np.float32)
    return out


def _scene_arrays(device):
    boxes = [(g[0], g[1], c, i) for i, (_, kind, g, c) in SCENE.items() if kind == "box"]
    spheres = [(g[0], g[1], c, i) for i, (_, kind, g, c) in SCENE.items() if kind == "sphere"]

    def arr(values, dtype):
        return wp.array(np.asarray(values), dtype=dtype, device=device)

    return (
        (arr([b[0] for b in boxes], wp.vec3), arr([b[1] for b in boxes], wp.vec3),
         arr([b[2] for b in boxes], wp.vec3), arr([b[3] for b in boxes], wp.int32)),
        (arr([s[0] for s in spheres], wp.vec3), arr([s[1] for s in spheres], wp.float32),
         arr([s[2] for s in spheres], wp.vec3), arr([s[3] for s in spheres], wp.int32)),
    )


def render(poses: np.ndarray, K: np.ndarray, resolution: Tuple[int, int],
           device: str = "cpu", detail: float = 0.0) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ray-cast frames: poses (F, 7), K (3, 3) -> depth (F, H, W) float32 m, rgb (F, H, W, 3)
    uint8, ids (F, H, W) int32. ``detail``: the surfaces' texture amplitude (see
    ``render_kernels.launch_render``); depth and ids do not depend on it."""
    tb._init()
    from ..transforms import quat2mat

    F = len(poses)
    H, W = resolution
    R = quat2mat(torch.tensor(poses[:, 3:], dtype=torch.float64)).numpy() @ np.diag([1.0, -1.0, -1.0])
    M = (R @ np.linalg.inv(np.asarray(K, np.float64))).astype(np.float32)
    boxes, spheres = _scene_arrays(device)
    depth = wp.empty((F, H, W), dtype=wp.float32, device=device)
    rgb = wp.empty((F, H, W, 3), dtype=wp.uint8, device=device)
    ids = wp.empty((F, H, W), dtype=wp.int32, device=device)
    krender.launch_render(wp.array(M, dtype=wp.mat33, device=device),
                          wp.array(poses[:, :3], dtype=wp.vec3, device=device),
                          boxes, spheres, FLOOR_ID, MAX_DEPTH, depth, rgb, ids, device, detail=detail)
    return depth.numpy(), rgb.numpy(), ids.numpy()


@dataclass
class Episode:
    root: str  # .../2025-challenge-demos
    task_id: int
    episode_id: int
    frames: int
    paths: Dict[str, str] = field(default_factory=dict)


RGB_OPTIONS = {"x265-params": "log-level=none"}
DEPTH_OPTIONS = {"x265-params": "lossless=1:log-level=none"}


def write_episode(data_folder: str, frames: int = 90, task_id: int = TASK_INDEX, episode_id: Optional[int] = None,
                  device: str = "cpu", preset: Optional[str] = "ultrafast", chunk: int = 30,
                  progress: bool = False, detail: float = 0.0) -> Episode:
    """Write a complete synthetic episode under ``data_folder/2025-challenge-demos``.

    Videos use BEHAVIOR's codecs and pixel formats (see warp_obs.behavior.video); ``preset``
    (x265 speed preset, "ultrafast" by default so generation is quick on small machines; None
    for x265's default) only changes compression, not what a decoder returns for depth
    (lossless) or the layout. ``progress`` shows a bar over the rendering and encoding.
    ``detail`` > 0 textures the surfaces (``render``): rgb frames that cost a decoder about what
    a rendered scene's do, where flat colours compress to a few kB. Returns the Episode with
    every written path.
    """
    if not (np.isfinite(detail) and 0.0 <= detail <= 1.0):
        raise ValueError(f"detail: expected a texture amplitude in [0, 1], got {detail}")
    if frames < 2:
        raise ValueError(f"frames: expected at least 2 (FFmpeg's MP4 muxer refuses a one-frame HEVC stream), "
                         f"got {frames}")
    episode_id = task_id * 10000 + 10 if episode_id is None else int(episode_id)
    paths = EpisodePaths.of(data_folder, task_id, episode_id)
    ep = Episode(paths.root, task_id, episode_id, frames)
    poses = camera_poses(frames)
    cams = ROBOT_CAMERA_NAMES["R1Pro"]
    bar = None
    if progress:
        from tqdm import tqdm

        # counts episode frames (the cameras' images at one time step), as the job's bar does
        bar = _CameraImages(tqdm(total=frames, unit=" episode frames", desc="writing a synthetic episode",
                                 smoothing=0, leave=False, dynamic_ncols=True), len(cams))
    unique = {}
    try:
        for cam in cams:
            unique[cam] = _write_camera_videos(ep, cam, poses[cam], device, preset, chunk, bar, detail)
        if bar is not None:
            bar.bar.refresh()
    finally:
        if bar is not None:
            bar.bar.close()
    ep.paths["parquet"] = _write_parquet(paths.parquet, poses, episode_id, task_id, frames)
    ep.paths["episode_meta"] = _write_meta(paths, unique, frames, task_id, episode_id)
    return ep


def copy_episode(data_folder: str, episode_id: int, new_ids: Sequence[int], task_id: int = TASK_INDEX) -> List[int]:
    """Copy an episode's parquet, videos and meta file under other ids (a many-episode task in
    seconds, where writing each would take minutes). The copies' files hold the source's
    episode index; the offline job reads its frames, poses and videos only. Returns ``new_ids``."""
    src = EpisodePaths.of(data_folder, task_id, episode_id)
    first = f"episode_{int(episode_id):08d}."
    copies = 0
    task = task_folder(task_id)
    for folder, _, files in os.walk(src.root):
        if task not in folder.split(os.sep):  # the same id in another task is another episode
            continue
        for f in files:
            if f.startswith(first):
                for ep in new_ids:
                    shutil.copyfile(os.path.join(folder, f), os.path.join(folder, f"episode_{int(ep):08d}." +
                                                                          f[len(first):]))
                copies += 1
    if not copies:
        raise FileNotFoundError(f"episode_id: no files of episode {episode_id} under {src.root}")
    return [int(ep) for ep in new_ids]


class _CameraImages:
    """A progress bar over episode frames fed camera images: the cameras are written one after
    another, so ``cameras`` images make one episode frame's worth of the work."""

    def __init__(self, bar, cameras: int):
        self.bar, self.cameras, self.images = bar, cameras, 0

    def update(self, images: int) -> None:
        self.images += images
        self.bar.update(self.images // self.cameras - self.bar.n)


def _writer(ep: Episode, key: str, cam: str, pix_fmt: str, options: dict, preset: Optional[str]):
    path = video_path(ep.root, ep.task_id, key, cam, ep.episode_id)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    options = dict(options, **({"preset": preset} if preset else {}))
    ep.paths[f"{key}.{cam}"] = path
    return create_video_writer(path, camera_resolution(cam), codec_name="libx265", pix_fmt=pix_fmt,
                               stream_options=options)


def _close(writer) -> None:
    container, stream = writer
    for packet in stream.encode():
        _valid_dts(packet)
        container.mux(packet)
    container.close()


# x265 reorders at most 16 B-frames: at any frame rate above 1/s a decode time a minute before
# the display time is no reordering
_MAX_REORDER_S = 60.0


def _valid_dts(packet) -> None:
    """Give a packet with an impossible decode timestamp (after its display time, or further
    before it than any reordering) its display time. libx265 leaves the decode timestamps of a
    stream too short for its B-frame delay estimate (two frames) uninitialised, at random; MP4's
    muxer then refuses the packet ("Not yet implemented in FFmpeg") or writes a garbage edit
    list. Such a stream is not reordered, so decode order is display order."""
    pts, dts = packet.pts, packet.dts
    if pts is None or dts is None or packet.time_base is None:
        return
    if dts > pts or (pts - dts) * packet.time_base > _MAX_REORDER_S:
        packet.dts = pts


def _write_camera_videos(ep: Episode, cam: str, poses: np.ndarray, device: str, preset: Optional[str], chunk: int,
                         bar, detail: float = 0.0) -> list:
    """Render the camera once, chunk by chunk: rgb and depth are encoded at once; the instance
    ids wait as uint8 codes (0.5 MB a 720 x 720 frame) because the seg video's palette is the
    sorted set of ids the camera saw (the episode meta's unique_ins_ids), known only at the end.
    Returns that list."""
    ids_known = np.array(sorted({0, 1, *SCENE}), dtype=np.int32)
    code_of = np.zeros(ids_known.max() + 1, dtype=np.uint8)
    code_of[ids_known] = np.arange(len(ids_known), dtype=np.uint8)
    rgb_w = _writer(ep, "rgb", cam, "yuv420p", RGB_OPTIONS, preset)
    depth_w = _writer(ep, "depth", cam, "yuv420p10le", DEPTH_OPTIONS, preset)
    codes, seen = [], np.zeros(len(ids_known), dtype=bool)
    for i in range(0, len(poses), chunk):
        depth, rgb, ids = render(poses[i:i + chunk], CAMERA_INTRINSICS["R1Pro"][cam], camera_resolution(cam), device,
                                 detail)
        write_video(rgb, rgb_w, mode="rgb")
        write_video(depth, depth_w, mode="depth")
        codes.append(code_of[ids])
        seen[np.unique(codes[-1])] = True
        if bar is not None:
            bar.update(len(ids))
    _close(rgb_w)
    _close(depth_w)
    unique = ids_known[seen | np.isin(ids_known, (0, 1))]
    seg_w = _writer(ep, "seg_instance_id", cam, "yuv420p", RGB_OPTIONS, preset)
    for c in codes:
        write_video(ids_known[c], seg_w, mode="seg", seg_ids=unique)
    _close(seg_w)
    return unique.tolist()


def _write_parquet(path: str, poses: Dict[str, np.ndarray], episode_id: int, task_id: int, T: int) -> str:
    rel = np.concatenate([poses[c] for c in ROBOT_CAMERA_NAMES["R1Pro"]], axis=1)  # (T, 21) in camera dict order
    g = np.random.default_rng(episode_id)
    df = pd.DataFrame({
        "index": np.arange(T, dtype=np.int64),
        "episode_index": np.full(T, episode_id, dtype=np.int64),
        "task_index": np.full(T, task_id, dtype=np.int64),
        "timestamp": np.arange(T, dtype=np.float64) / 30.0,
        "observation.state": list(g.normal(size=(T, 256)).astype(np.float32)),
        "observation.cam_rel_poses": list(rel.astype(np.float32)),
        "action": list(g.normal(size=(T, 23)).astype(np.float32)),
        "observation.task_info": list(g.normal(size=(T, 8)).astype(np.float32)),
    })
    os.makedirs(os.path.dirname(path), exist_ok=True)
    df.to_parquet(path, index=False)
    return path


def _write_meta(paths: EpisodePaths, unique: Dict[str, list], T: int, task_id: int, episode_id: int) -> str:
    """The episode's meta json (instance id mapping, unique_ins_ids per camera) and the dataset's
    info.json, episodes.jsonl and tasks.jsonl. Returns the episode meta's path."""
    cams = ROBOT_CAMERA_NAMES["R1Pro"]
    os.makedirs(os.path.dirname(paths.meta), exist_ok=True)
    mapping = {str(0): "background", str(1): "unlabelled", **{str(k): v[0] for k, v in SCENE.items()}}
    info = {"ins_id_mapping": json.dumps(mapping), "task_name": TASK_NAME}
    for cam, cam_name in cams.items():
        info[f"{cam_name}::unique_ins_ids"] = unique[cam]
    with open(paths.meta, "w") as f:
        json.dump(info, f)
    meta = os.path.join(paths.root, "meta")
    features = {f"observation.images.{k}.{c}": {"dtype": "video",
                                                "shape": list(camera_resolution(c)) + ([3] if k != "depth" else [1])}
                for c in cams for k in ("rgb", "depth", "seg_instance_id")}
    with open(os.path.join(meta, "info.json"), "w") as f:
        json.dump({
            "codebase_version": "v2.1", "robot_type": "R1Pro", "fps": 30, "total_episodes": 1, "total_frames": T,
            "total_tasks": 1, "data_path": "data/task-{episode_chunk:04d}/episode_{episode_index:08d}.parquet",
            "video_path": "videos/task-{episode_chunk:04d}/{video_key}/episode_{episode_index:08d}.mp4",
            "features": {
                "observation.cam_rel_poses": {"dtype": "float32", "shape": [21]},
                "observation.state": {"dtype": "float32", "shape": [256]},
                "action": {"dtype": "float32", "shape": [23]},
                **features,
            },
        }, f, indent=1)
    with open(os.path.join(meta, "episodes.jsonl"), "w") as f:
        f.write(json.dumps({"episode_index": episode_id, "tasks": [TASK_NAME], "length": T}) + "\n")
    with open(os.path.join(meta, "tasks.jsonl"), "w") as f:
        f.write(json.dumps({"task_index": task_id, "task": TASK_NAME}) + "\n")
    return paths.meta
