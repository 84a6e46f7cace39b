"""The episode file says how it was made: attributes on the dataset, OmniGibson's layout as is."""

import os
import shutil

import h5py
import numpy as np
import pytest

import warp_obs as wo
from warp_obs.behavior.h5writer import EpisodeWriter
from warp_obs.behavior.offline import completed
from warp_obs.constants import ROBOT_CAMERA_NAMES, scaled_intrinsics

CAMS = ROBOT_CAMERA_NAMES["R1Pro"]
BOX = (-0.3, 1.1, -0.9, 0.9, -0.1, 1.4)  # not the default crop box: the attribute must be the job's


def _tree(f):
    names = []
    f.visit(names.append)
    return sorted(names)


def _video(key, cam):
    return f"videos/task-0000/observation.images.{key}.{cam}/episode_00000010.mp4"


def test_attributes_say_how_the_file_was_made(task, tmp_path, device):
    out = tmp_path / "out"
    res = wo.rgbd_vid_to_pcd(task, 0, 10, 10, pcd_range=BOX, pcd_num_points=512, use_fps=True, seed=7,
                             batch_size=2, downsample_ratio=4, device=device, out_dir=str(out), progress=False)
    with h5py.File(res["path"], "r") as f:
        # OmniGibson's layout, nothing added beside it; the attributes are on the dataset
        assert _tree(f) == ["data", "data/demo_10", "data/demo_10/robot_r1::fused_pcd"]
        assert not f.attrs and not f["data"].attrs and not f["data/demo_10"].attrs
        d = f["data/demo_10/robot_r1::fused_pcd"]
        assert d.shape == (3, 512, 6)
        a = dict(d.attrs)
    assert a["warp_obs_version"] == wo.__version__
    assert list(a["columns"]) == ["r", "g", "b", "x", "y", "z"]
    assert a["pcd_range"].dtype == np.float64 and a["pcd_range"].tolist() == list(BOX)
    assert a["num_points"] == 512
    assert a["sampling"] == "fps"
    assert a["seed"] == 7 and a["batch_size"] == 2
    assert a["downsample_ratio"] == 4
    assert a["frames"] == 3
    assert (a["task_id"], a["demo_id"], a["episode_id"]) == (0, 10, 10)
    assert a["parquet"] == "data/task-0000/episode_00000010.parquet"
    assert list(a["camera_ids"]) == list(CAMS)
    assert list(a["camera_names"]) == list(CAMS.values())
    assert a["camera_intrinsics"].shape == (3, 3, 3)
    for k, cam in enumerate(CAMS):
        np.testing.assert_array_equal(a["camera_intrinsics"][k], scaled_intrinsics(cam, 4))
    assert a["camera_image_sizes"].tolist() == [[120, 120], [120, 120], [180, 180]]
    assert list(a["rgb_videos"]) == [_video("rgb", cam) for cam in CAMS]
    assert list(a["depth_videos"]) == [_video("depth", cam) for cam in CAMS]
    root = os.path.join(task, "2025-challenge-demos")
    for rel in [a["parquet"], *a["rgb_videos"], *a["depth_videos"]]:
        assert os.path.isfile(os.path.join(root, rel)), rel
    assert set(a) == {"warp_obs_version", "columns", "pcd_range", "num_points", "sampling", "seed", "batch_size",
                      "downsample_ratio", "frames", "task_id", "demo_id", "episode_id", "parquet", "camera_ids",
                      "camera_names", "camera_intrinsics", "camera_image_sizes", "rgb_videos", "depth_videos"}
    # the done-check is unchanged: the file counts as complete for the job's point count
    assert completed(task, 0, 10, out_dir=str(out), pcd_num_points=512).status == "skipped"


def test_random_unseeded_and_every_point(task, tmp_path):
    out = tmp_path / "out"
    res = wo.rgbd_vid_to_pcd(task, 0, 10, 10, use_fps=False, device="cpu", out_dir=str(out), progress=False)
    with h5py.File(res["path"], "r") as f:
        a = dict(f["data/demo_10/robot_r1::fused_pcd"].attrs)
    assert a["sampling"] == "random" and "seed" not in a, "no seed given: none recorded"
    assert a["num_points"] == 4096 and a["pcd_range"].tolist() == [-0.2, 1.0, -1.0, 1.0, -0.2, 1.5]
    res = wo.rgbd_vid_to_pcd(task, 0, 10, 10, pcd_num_points=None, seed=0, downsample_ratio=8, device="cpu",
                             out_dir=str(out), progress=False)
    with h5py.File(res["path"], "r") as f:
        d = f["data/demo_10/robot_r1::fused_pcd"]
        a = dict(d.attrs)
        assert d.shape[1] == a["num_points"] == 60 * 60 * 2 + 90 * 90
    assert a["sampling"] == "none" and a["seed"] == 0 and a["downsample_ratio"] == 8
    assert a["camera_image_sizes"].tolist() == [[60, 60], [60, 60], [90, 90]]


def test_bad_attribute_refused_before_any_file(tmp_path):
    path = str(tmp_path / "x.h5")
    with pytest.raises(TypeError, match=r"attrs\['bad'\]"):
        EpisodeWriter(path, "data/x", (2, 4, 6), (1, 4, 6), attrs={"bad": None})
    assert not os.listdir(tmp_path)
    with EpisodeWriter(path, "data/x", (2, 4, 6), (1, 4, 6), attrs={"n": 3, "s": "a", "l": ["p", "q"]}) as w:
        w.write(0, np.ones((2, 4, 6), np.float32))
    with h5py.File(path, "r") as f:
        a = f["data/x"].attrs
        assert (a["n"], a["s"], list(a["l"])) == (3, "a", ["p", "q"])


def test_cli_output_has_the_attributes(task, tmp_path):
    from warp_obs.cli import main

    data = tmp_path / "data"
    shutil.copytree(task, data, ignore=shutil.ignore_patterns("pcd_vid"))
    assert main(["pcd", "--data", str(data), "--task", "0", "--episodes", "10", "--fps", "--seed", "3",
                 "--device", "cpu", "--quiet"]) == 0
    with h5py.File(data / "pcd_vid" / "task-0000" / "episode_00000010.hdf5", "r") as f:
        a = f["data/demo_10/robot_r1::fused_pcd"].attrs
        assert (a["sampling"], a["seed"], a["batch_size"], a["num_points"]) == ("fps", 3, 500, 4096)
