import os
import shutil

import h5py
import numpy as np
import pandas as pd
import pytest

import warp_obs as wo
from warp_obs.demo.synthetic import SCENE, TABLE_TOP_Z

APPLE_CENTER, APPLE_R = SCENE[11][2]


def _copy(episode, tmp_path):
    root, ep = episode
    dst = tmp_path / "data"
    shutil.copytree(root, dst)
    return str(dst), ep


def _outputs(folder):
    out = os.path.join(folder, "pcd_vid")
    return sorted(os.listdir(os.path.join(out, "task-0000"))) if os.path.isdir(os.path.join(out, "task-0000")) else []


def test_rgbd_vid_to_pcd_layout_and_values(episode, tmp_path, device):
    folder, ep = _copy(episode, tmp_path)
    res = wo.rgbd_vid_to_pcd(folder, 0, ep.episode_id, ep.episode_id, batch_size=5, device=device, progress=False,
                             seed=0, timing=True)
    assert res["path"] == os.path.join(folder, "pcd_vid", "task-0000", f"episode_{ep.episode_id:08d}.hdf5")
    assert res["frames"] == 12
    t = res["timing"]
    assert set(t) == {"open", "decode_wait", "transfer", "kernels", "download", "hdf5_write"}
    assert all(v >= 0 for v in t.values()) and t["kernels"] > 0 and t["decode_wait"] > 0 and t["open"] > 0
    assert sum(t.values()) <= res["seconds"]
    with h5py.File(res["path"]) as f:
        d = f[f"data/demo_{ep.episode_id}/robot_r1::fused_pcd"]
        assert d.shape == (12, 4096, 6) and d.dtype == np.float32 and d.compression == "lzf"
        assert d.chunks[0] <= 10 and d.chunks[1:] == (4096, 6)
        cloud = d[:]
    assert _outputs(folder) == [f"episode_{ep.episode_id:08d}.hdf5"], "no temporary file left"
    kept = np.any(cloud != 0, -1)
    assert 0.2 < kept.mean() < 1.0
    pts = cloud[kept][:, 3:]
    lo, hi = np.array([-0.2, -1.0, -0.2]), np.array([1.0, 1.0, 1.5])
    assert np.all(pts >= lo - 1e-6) and np.all(pts <= hi + 1e-6)


def test_fused_cloud_recovers_the_scene(episode, tmp_path, device):
    folder, ep = _copy(episode, tmp_path)
    res = wo.rgbd_vid_to_pcd(folder, 0, ep.episode_id, ep.episode_id, pcd_num_points=None, device=device,
                             progress=False)
    assert res["timing"] is None, "timing is opt-in"
    with h5py.File(res["path"]) as f:
        cloud = f[f"data/demo_{ep.episode_id}/robot_r1::fused_pcd"][:]
    assert cloud.shape == (12, 61200, 6)
    # per camera slices, in camera order: left wrist, right wrist, head
    slices = {"left_wrist": slice(0, 14400), "right_wrist": slice(14400, 28800), "head": slice(28800, 61200)}
    # the table top: points coloured like the table, on the plane z = 0.70
    for cam, sl in slices.items():
        c = cloud[:, sl].reshape(-1, 6)
        # the table top's shaded colour: (0.55, 0.35, 0.2) * (0.35 + 0.65 n.l), n = +z
        shade = 0.35 + 0.65 / np.linalg.norm([0.3, 0.2, 1.0])
        table = np.abs(c[:, :3] - np.array([0.55, 0.35, 0.2]) * shade).max(-1) < 0.06
        top = c[table & (c[:, 5] > 0.5) & (np.abs(c[:, 3] - 0.65) < 0.25) & (np.abs(c[:, 4]) < 0.4)]
        assert len(top) > 100, cam
        assert abs(np.median(top[:, 5]) - TABLE_TOP_Z) < 0.01, (cam, np.median(top[:, 5]))
    # the apple (red) seen by each camera: its points lie on the sphere, and the cameras agree
    centers = []
    for cam, sl in slices.items():
        c = cloud[:, sl].reshape(-1, 6)
        near = np.abs(c[:, 3:] - APPLE_CENTER).max(-1) < 0.1
        red = c[(c[:, 0] > 0.35) & (c[:, 1] < 0.15) & (c[:, 2] < 0.15) & near]
        assert len(red) > 20, cam
        r = np.linalg.norm(red[:, 3:] - APPLE_CENTER, axis=1)
        assert np.median(np.abs(r - APPLE_R)) < 0.015, cam
        centers.append(red[:, 3:].mean(0))
    spread = np.max([np.linalg.norm(a - b) for a in centers for b in centers])
    assert spread < 0.05


def test_overwrite_flag(episode, tmp_path):
    folder, ep = _copy(episode, tmp_path)
    wo.rgbd_vid_to_pcd(folder, 0, ep.episode_id, ep.episode_id, device="cpu", progress=False)
    with pytest.raises(FileExistsError):
        wo.rgbd_vid_to_pcd(folder, 0, ep.episode_id, ep.episode_id, device="cpu", progress=False, overwrite=False)


def test_frames_nvdec_loses_have_the_episode_converted_again_on_the_cpu(episode, tmp_path, monkeypatch, capfd):
    # NVDEC giving fewer frames than a stream holds (a gap, a stream ending short): the episode
    # is converted again with CPU decoding, one line saying so, its clouds CPU decoding's and no
    # temporary file of the first try left
    import warp_obs.behavior.offline as offline
    from warp_obs.behavior.video.nvdec import FramesLost

    folder, ep = _copy(episode, tmp_path)
    want = wo.rgbd_vid_to_pcd(folder, 0, ep.episode_id, ep.episode_id, device="cpu", progress=False, seed=0,
                              out_dir=str(tmp_path / "cpu"), batch_size=4)
    decoders, batches, reported = [], [], []
    open_loaders, next_batch = offline._open_loaders, offline._next_batch

    def opening(*a):
        decoders.append(a[7])
        return open_loaders(*a)

    def losing(loaders, *a):  # the loss found in the second batch, after the first was written
        batches.append(len(decoders))
        if batches.count(1) == 2 and len(decoders) == 1:
            raise FramesLost("v.mp4: NVDEC lost frames at frame 5: frames 5..6 lost (the decoder gave none)")
        return next_batch(loaders, *a)

    monkeypatch.setattr(offline, "_open_loaders", opening)
    monkeypatch.setattr(offline, "_next_batch", losing)
    got = wo.rgbd_vid_to_pcd(folder, 0, ep.episode_id, ep.episode_id, device="cpu", progress=False, seed=0,
                             decoder="nvdec", batch_size=4, on_batch=reported.append)
    assert decoders == ["nvdec", "cpu"] and sum(reported) == ep.frames  # each frame reported once
    assert f"NVDEC lost frames at frame 5: frames 5..6 lost (the decoder gave none); converting episode " \
           f"{ep.episode_id:08d} again with CPU decoding" in capfd.readouterr().err
    name = f"data/demo_{ep.episode_id}/robot_r1::fused_pcd"
    with h5py.File(got["path"]) as f, h5py.File(want["path"]) as g:
        assert np.array_equal(f[name][:], g[name][:])
    assert _outputs(folder) == [os.path.basename(got["path"])]


def _video(folder, ep, key):
    return ep.paths[key].replace(ep.root, os.path.join(folder, "2025-challenge-demos"))


def test_missing_video(episode, tmp_path):
    folder, ep = _copy(episode, tmp_path)
    os.remove(_video(folder, ep, "depth.head"))
    with pytest.raises(FileNotFoundError, match="observation.images.depth.head"):
        wo.rgbd_vid_to_pcd(folder, 0, ep.episode_id, ep.episode_id, device="cpu", progress=False)
    assert _outputs(folder) == []


def test_missing_parquet(episode, tmp_path):
    folder, ep = _copy(episode, tmp_path)
    os.remove(ep.paths["parquet"].replace(ep.root, os.path.join(folder, "2025-challenge-demos")))
    with pytest.raises(FileNotFoundError, match="parquet"):
        wo.rgbd_vid_to_pcd(folder, 0, ep.episode_id, ep.episode_id, device="cpu", progress=False)


def test_frame_count_differs_from_parquet(episode, tmp_path):
    folder, ep = _copy(episode, tmp_path)
    pq = ep.paths["parquet"].replace(ep.root, os.path.join(folder, "2025-challenge-demos"))
    df = pd.read_parquet(pq)
    pd.concat([df, df.iloc[:3]]).to_parquet(pq, index=False)
    with pytest.raises(ValueError, match=r"12 video frames, but .*15 rows"):
        wo.rgbd_vid_to_pcd(folder, 0, ep.episode_id, ep.episode_id, device="cpu", progress=False)
    assert _outputs(folder) == []


def test_truncated_video_leaves_nothing(episode, tmp_path):
    folder, ep = _copy(episode, tmp_path)
    path = _video(folder, ep, "rgb.right_wrist")
    data = open(path, "rb").read()
    open(path, "wb").write(data[: len(data) // 2])
    with pytest.raises((ValueError, OSError), match="rgb.right_wrist"):
        wo.rgbd_vid_to_pcd(folder, 0, ep.episode_id, ep.episode_id, batch_size=4, device="cpu", progress=False)
    assert _outputs(folder) == []


def _reencode(src, dst, pix_fmt, size=None, fmt="gray16le"):
    import av

    with av.open(src) as c:
        frames = [f.reformat(format=fmt).to_ndarray() for f in c.decode(video=0)]
    if size:
        frames = [f[: size[0], : size[1]] for f in frames]
    h, w = frames[0].shape[:2]
    cont, st = wo.create_video_writer(dst, (h, w), codec_name="libx265", pix_fmt=pix_fmt,
                                      stream_options={"x265-params": "log-level=none", "preset": "ultrafast"})
    for f in frames:
        for p in st.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(f), format=fmt)):
            cont.mux(p)
    for p in st.encode():
        cont.mux(p)
    cont.close()


def test_depth_pix_fmt_and_size_checked(episode, tmp_path):
    folder, ep = _copy(episode, tmp_path)
    path = _video(folder, ep, "depth.left_wrist")
    # planar RGB holds no luma plane to read codes from (8-bit yuv is read, as the seed does)
    _reencode(ep.paths["depth.left_wrist"], path, "gbrp")
    with pytest.raises(ValueError, match=r"depth.left_wrist.*cannot read depth"):
        wo.rgbd_vid_to_pcd(folder, 0, ep.episode_id, ep.episode_id, device="cpu", progress=False)
    _reencode(ep.paths["depth.left_wrist"], path, "yuv420p10le", size=(400, 400))
    with pytest.raises(ValueError, match=r"depth.left_wrist.*480x480"):
        wo.rgbd_vid_to_pcd(folder, 0, ep.episode_id, ep.episode_id, device="cpu", progress=False)
    assert _outputs(folder) == []


def test_cli_pcd_and_demo(episode, tmp_path, capsys, device):
    from warp_obs.cli import main

    folder, ep = _copy(episode, tmp_path)
    assert main(["pcd", "--data", folder, "--task", "0", "--device", "cpu", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert f"episode {ep.episode_id:08d}: 12 frames" in out and "frames/s" in out
    assert main(["pcd", "--data", folder, "--task", "0", "--device", "cpu", "--quiet"]) == 0
    assert "done already" in capsys.readouterr().out
    assert main(["pcd", "--data", folder, "--task", "0", "--episodes", "99", "--quiet"]) == 1
    assert "FAILED" in capsys.readouterr().err
    demo = tmp_path / "demo"
    assert main(["demo", "--out", str(demo), "--frames", "6", "--device", str(device), "--quiet"]) == 0
    png = (demo / "preview.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 2000
    assert (demo / "pcd_vid" / "task-0000" / "episode_00000010.hdf5").exists()
