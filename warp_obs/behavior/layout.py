"""BEHAVIOR-1K's episode layout (LeRobot v2.1 style, "2025-challenge-demos"), in one place:
where an episode's parquet, meta and videos are, and where its point clouds go.

    <data>/2025-challenge-demos/data/task-TTTT/episode_EEEEEEEE.parquet
    <data>/2025-challenge-demos/meta/episodes/task-TTTT/episode_EEEEEEEE.json
    <data>/2025-challenge-demos/videos/task-TTTT/observation.images.<key>.<camera id>/episode_EEEEEEEE.mp4
        (key: rgb, depth, seg_instance_id)
    <out, default <data>/pcd_vid>/task-TTTT/episode_EEEEEEEE.hdf5
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Dict, Optional, Tuple, Union

from ..constants import ROBOT_CAMERA_NAMES

DATASET_DIR = "2025-challenge-demos"
OUTPUT_DIR = "pcd_vid"
VIDEO_KEYS = {"rgb": "rgb", "depth_linear": "depth"}  # loader key -> video folder key


def task_folder(task_id: int) -> str:
    return f"task-{int(task_id):04d}"


def episode_name(episode_id: Union[int, str]) -> str:
    """``episode_00000010`` for 10; a string id (the seed's loaders take "00000010") is used as is."""
    return f"episode_{episode_id}" if isinstance(episode_id, str) else f"episode_{int(episode_id):08d}"


def video_path(root: str, task_id: int, key: str, camera_id: str, episode_id: Union[int, str]) -> str:
    """A video under the dataset root (``<data>/2025-challenge-demos``); ``key`` is the folder key
    (rgb, depth, seg_instance_id)."""
    return os.path.join(root, "videos", task_folder(task_id), f"observation.images.{key}.{camera_id}",
                        f"{episode_name(episode_id)}.mp4")


def task_data_folder(data_folder: str, task_id: int) -> str:
    return os.path.join(os.fspath(data_folder), DATASET_DIR, "data", task_folder(task_id))


@dataclass(frozen=True)
class EpisodePaths:
    """Where BEHAVIOR keeps one episode's files, and where its point clouds go."""

    root: str  # <data>/2025-challenge-demos
    parquet: str
    meta: str
    videos: Dict[Tuple[str, str], str] = field(hash=False)  # (camera id, "rgb" | "depth_linear") -> mp4
    out: str

    @classmethod
    def of(cls, data_folder: str, task_id: int, episode_id: int,
           camera_ids: Dict[str, str] = ROBOT_CAMERA_NAMES["R1Pro"], out_dir: Optional[str] = None) -> "EpisodePaths":
        data_folder = os.fspath(data_folder)
        root = os.path.join(data_folder, DATASET_DIR)
        task, name = task_folder(task_id), episode_name(episode_id)
        videos = {(cam, key): video_path(root, task_id, folder, cam, episode_id)
                  for cam in camera_ids for key, folder in VIDEO_KEYS.items()}
        out_root = os.fspath(out_dir) if out_dir is not None else os.path.join(data_folder, OUTPUT_DIR)
        return cls(root, os.path.join(task_data_folder(data_folder, task_id), f"{name}.parquet"),
                   os.path.join(root, "meta", "episodes", task, f"{name}.json"), videos,
                   os.path.join(out_root, task, f"{name}.hdf5"))
