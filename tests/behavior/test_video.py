import json

import av
import numpy as np
import pytest
import torch
import torch.nn.functional as F

import warp_obs as wo
from warp_obs.constants import CAMERA_INTRINSICS
from warp_obs.demo.synthetic import camera_poses, render

import oracle

DEMO = "00000010"


def seed_frames(path, kind, size):
    """The seed's per-frame decode (PyAV on one thread + torch), for comparison."""
    out = []
    with av.open(path) as c:
        for fr in c.decode(video=0):
            if kind == "depth":
                d = torch.from_numpy(wo.dequantize_depth(fr.reformat(format="gray16le").to_ndarray())).float()
                out.append(F.interpolate(d[None, None], size=size, mode="nearest-exact")[0])
            else:
                rgb = torch.from_numpy(fr.to_ndarray(format="rgb24")).movedim(-1, -3)[None]
                out.append(F.interpolate(rgb, size=size, mode="nearest-exact"))
    return torch.cat(out)


@pytest.mark.parametrize("cam,size", [("head", (180, 180)), ("left_wrist", (120, 120)), ("right_wrist", (240, 240))])
def test_depth_loader_equals_seed_decode(episode, device, cam, size):
    root, ep = episode
    loader = wo.DepthVideoLoader(data_path=ep.root, task_id=0, camera_id=cam, demo_id=DEMO, output_size=size,
                                 batch_size=5, stride=5, device=device)
    got = torch.cat(list(loader)).cpu()
    want = seed_frames(ep.paths[f"depth.{cam}"], "depth", size)
    assert got.dtype == torch.float32 and got.shape == want.shape == (12, *size)
    torch.testing.assert_close(got, want, rtol=0, atol=0)
    # against the rendered truth: the 14-bit codes through 10-bit limited-range video
    full = (480, 480) if cam != "head" else (720, 720)
    depth, _, _ = render(camera_poses(12)[cam], CAMERA_INTRINSICS["R1Pro"][cam], full)
    rows = np.floor((np.arange(size[0]) + 0.5) * depth.shape[1] / size[0]).astype(int)
    truth = depth[:, rows][:, :, rows]
    err = np.abs(got.numpy() - truth)[truth < 9.9]
    assert err.mean() < 0.02 and err.max() < 0.07, (err.mean(), err.max())


@pytest.mark.parametrize("planes", [None, True, False])
def test_rgb_loader_equals_seed_decode(episode, device, monkeypatch, planes):
    # None: the device's rule (the kept pixels' planes for CUDA batches, swscale for CPU ones);
    # True / False: each form on every device
    root, ep = episode
    if planes is not None:
        monkeypatch.setattr(wo.RGBVideoLoader, "_planes_to_device", lambda self: planes)
    loader = wo.RGBVideoLoader(data_path=ep.root, task_id=0, camera_id="head", demo_id=DEMO, output_size=(180, 180),
                               device=device)
    assert (loader._yuv_key is not None) == (planes or (planes is None and torch.device(device).type == "cuda"))
    got = loader.frames.cpu()
    assert got.dtype == torch.uint8 and got.shape == (12, 3, 180, 180)
    assert torch.equal(got, seed_frames(ep.paths["rgb.head"], "rgb", (180, 180)))
    assert got.float().std() > 10


def _rgb_video(path, rng, codec, pix_fmt, H, W, color_range=1, colorspace=None, n=6):
    with av.open(path, "w") as c:
        s = c.add_stream(codec, rate=30)
        s.width, s.height, s.pix_fmt = W, H, pix_fmt
        s.codec_context.color_range = color_range
        if colorspace is not None:
            s.codec_context.colorspace = colorspace
        if codec == "libx265":
            s.options = {"x265-params": "log-level=none"}
        for _ in range(n):
            img = np.repeat(np.repeat(rng.integers(0, 256, (H // 8 + 1, W // 8 + 1, 3), dtype=np.uint8), 8, 0), 8, 1)
            fr = av.VideoFrame.from_ndarray(np.ascontiguousarray(img[:H, :W]), format="rgb24")
            fr = fr.reformat(format=pix_fmt, dst_color_range=color_range)
            if colorspace is not None:
                fr.colorspace = colorspace
            for packet in s.encode(fr):
                c.mux(packet)
        for packet in s.encode():
            c.mux(packet)


@pytest.mark.parametrize("codec,pix_fmt,color_range,colorspace,H,W,size,planes", [
    ("libx264", "yuv420p", 1, None, 90, 64, (37, 29), True),  # odd sizes, a resize that is not a stride
    ("libx265", "yuv420p", 1, 1, 64, 96, (16, 24), True),  # BT.709: the tables of its colour settings
    ("libx264", "yuv444p", 1, None, 64, 64, (16, 16), False),  # other formats: swscale, as the seed
    ("libx264", "yuv420p", 2, None, 64, 64, (32, 16), False),  # full range decodes as yuvj420p
])
def test_rgb_loader_equals_seed_decode_on_other_videos(tmp_path, rng, device, monkeypatch, codec, pix_fmt,
                                                        color_range, colorspace, H, W, size, planes):
    path = str(tmp_path / "rgb.mp4")
    _rgb_video(path, rng, codec, pix_fmt, H, W, color_range, colorspace)
    monkeypatch.setattr(wo.RGBVideoLoader, "_planes_to_device", lambda self: True)  # CUDA batches' way
    loader = wo.RGBVideoLoader(data_path="", task_id=0, camera_id="", demo_id="", path=path, output_size=size,
                               batch_size=4, stride=4, device=device)
    assert (loader._yuv_key is not None) == planes  # the kept pixels' planes, or swscale's whole frame
    got = torch.cat(list(loader)).cpu()
    loader.close()
    want = seed_frames(path, "rgb", size)
    assert got.shape == want.shape == (6, 3, *size) and want.float().std() > 20
    assert torch.equal(got, want)


def test_seg_loader_recovers_ids(episode, device):
    root, ep = episode
    meta = json.load(open(ep.paths["episode_meta"]))
    ids = meta["robot_r1::robot_r1:zed_link:Camera:0::unique_ins_ids"]
    got = wo.SegVideoLoader(data_path=ep.root, task_id=0, camera_id="head", demo_id=DEMO, output_size=(180, 180),
                            id_list=torch.tensor(ids), device=device).frames.cpu()
    _, _, truth = render(camera_poses(12)["head"], CAMERA_INTRINSICS["R1Pro"]["head"], (720, 720))
    truth = torch.from_numpy(truth[:, 2::4, 2::4].astype(np.int64))
    assert got.dtype == torch.int64 and (got == truth).float().mean() > 0.95
    assert set(got.unique().tolist()) <= set(ids)


def _loader(ep, **kw):
    return wo.DepthVideoLoader(data_path=ep.root, task_id=0, camera_id="left_wrist", demo_id=DEMO,
                               output_size=(30, 30), **kw)


def test_batches_stride_start_end_downsample(episode):
    root, ep = episode
    full = _loader(ep).frames
    assert full.shape[0] == 12
    windows = list(_loader(ep, batch_size=4, stride=2))
    assert [w.shape[0] for w in windows] == [4, 4, 4, 4, 4]
    for k, w in enumerate(windows):
        assert torch.equal(w, full[2 * k: 2 * k + 4])
    part = list(_loader(ep, batch_size=3, stride=3, start_idx=5, end_idx=10))
    assert torch.equal(torch.cat(part), full[5:10]) and [p.shape[0] for p in part] == [3, 2]
    key = list(_loader(ep, batch_size=2, stride=2, start_idx=0, start_idx_is_keyframe=True))
    assert torch.equal(torch.cat(key), full)
    every2 = _loader(ep, downsample_factor=2).frames
    assert torch.equal(every2, full[1::2])
    loader = _loader(ep, batch_size=6, stride=6)
    assert torch.equal(torch.cat(list(loader)), torch.cat(list(loader)))  # iterating again restarts
    with pytest.raises(ValueError, match="batch_size"):
        _loader(ep, batch_size=4).frames


def test_query_timestamps(episode):
    root, ep = episode
    full = _loader(ep).frames
    got = _loader(ep, query_timestamps=[0.1, 0.0, 11 / 30, 5 / 30 + 1e-5], tolerance_s=1e-4).frames
    assert torch.equal(got, full[[3, 0, 11, 5]])
    with pytest.raises(ValueError, match="tolerance_s"):
        _loader(ep, query_timestamps=[0.05], tolerance_s=1e-3).frames
    with pytest.raises(ValueError, match="tolerance_s"):
        _loader(ep, query_timestamps=[2.0], tolerance_s=0.01).frames
    near = _loader(ep, query_timestamps=[0.05], tolerance_s=0.02).frames
    assert torch.equal(near, full[[2]])  # frames 1 and 2 are equally near: the later one


def test_writers_and_bad_files(tmp_path, rng):
    with pytest.raises(ValueError, match="fpath"):
        wo.create_video_writer(str(tmp_path / "x.avi"), (16, 16))
    path = str(tmp_path / "seg.mp4")
    ids = np.array([0, 1, 7, 40, 41])
    seg = rng.choice(ids, size=(3, 32, 32))
    w = wo.create_video_writer(path, (32, 32), codec_name="libx265", stream_options={"x265-params": "log-level=none"})
    with pytest.raises(ValueError, match="seg_ids"):
        wo.write_video(seg, w, mode="seg")
    with pytest.raises(ValueError, match="mode"):
        wo.write_video(seg, w, mode="nope")
    wo.write_video(np.repeat(np.repeat(seg, 8, 1), 8, 2)[:, :32, :32], w, mode="seg", seg_ids=ids)
    for packet in w[1].encode():
        w[0].mux(packet)
    w[0].close()
    back = wo.SegVideoLoader(data_path="", task_id=0, camera_id="", demo_id="", path=path, id_list=ids).frames
    assert back.shape == (3, 32, 32) and set(back.unique().tolist()) <= set(ids.tolist())
    with pytest.raises(FileNotFoundError, match="nope.mp4"):
        wo.RGBVideoLoader(data_path="", task_id=0, camera_id="", demo_id="", path=str(tmp_path / "nope.mp4"))
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"\x00" * 1000)
    with pytest.raises(ValueError, match="junk.mp4"):
        wo.RGBVideoLoader(data_path="", task_id=0, camera_id="", demo_id="", path=str(junk))
    # an 8-bit video read as depth: the seed reads it through gray16le, and so does warp-obs
    depth = wo.DepthVideoLoader(data_path="", task_id=0, camera_id="", demo_id="", path=path).frames
    torch.testing.assert_close(depth, seed_frames(path, "depth", (32, 32)), rtol=0, atol=0)


def test_unknown_loader_options_are_refused(episode):
    root, ep = episode
    with pytest.raises(TypeError, match=r"unexpected keyword arguments \['batchsize'\]"):
        wo.RGBVideoLoader(data_path=ep.root, task_id=0, camera_id="head", demo_id=DEMO, batchsize=4)
    with pytest.raises(TypeError, match="positional"):
        wo.DepthVideoLoader(ep.root, 0, "head", DEMO, 4)
    # what each loader knows is taken: depth quantization, seg ids
    wo.DepthVideoLoader(data_path=ep.root, task_id=0, camera_id="head", demo_id=DEMO, bits=14, shift=3.5).close()


class _FakeView:
    """A decoded plane as PyNvVideoCodec hands it over: its CUDA array interface (here over
    host memory: the addresses are only read, never dereferenced, by ``frame_planes``)."""

    def __init__(self, buf, shape=None, strides=True):
        shape = shape or buf.shape
        self.__cuda_array_interface__ = dict(shape=shape, typestr=f"|u{buf.itemsize}", version=3,
                                             data=(buf.ctypes.data, False),
                                             strides=buf.strides if strides else None)


class _FakeFrame:
    def __init__(self, *views):
        self.views = list(views)

    def cuda(self):
        return self.views


def test_frame_planes_reads_addresses_and_pitch_off_the_array_interface(rng):
    from warp_obs.behavior.video.nvdec import frame_planes

    H, W, pitch = 7, 10, 32  # odd height: the chroma plane has ceil(H / 2) rows
    ys = [np.zeros((H, pitch), np.uint8) for _ in range(3)]
    uvs = [np.zeros(((H + 1) // 2, pitch), np.uint8) for _ in range(3)]
    frames = [_FakeFrame(_FakeView(y), _FakeView(uv)) for y, uv in zip(ys, uvs)]
    (y, uv), got = frame_planes(frames, 2, H, W, "v.mp4")
    assert y == [a.ctypes.data for a in ys] and uv == [a.ctypes.data for a in uvs] and got == pitch
    # a tight plane without strides (C order): its rows are its shape's
    tight = np.zeros((H, W, 1), np.uint16)
    assert frame_planes([_FakeFrame(_FakeView(tight, strides=False))], 1, H, 2 * W, "v.mp4")[1] == 2 * W
    # one view of a whole NV12 surface: the chroma rows follow the luma rows
    whole = np.zeros((H + (H + 1) // 2, pitch), np.uint8)
    (y, uv), _ = frame_planes([_FakeFrame(_FakeView(whole))], 2, H, W, "v.mp4")
    assert y == [whole.ctypes.data] and uv == [whole.ctypes.data + H * pitch]
    with pytest.raises(ValueError, match="holds no chroma below its 7 luma rows"):
        frame_planes([_FakeFrame(_FakeView(np.zeros((H, pitch), np.uint8)))], 2, H, W, "v.mp4")
    with pytest.raises(ValueError, match="v.mp4: NVDEC plane pitch 8 bytes"):
        frame_planes([_FakeFrame(_FakeView(np.zeros((H, 8), np.uint8)))], 1, H, W, "v.mp4")
    with pytest.raises(ValueError, match="v.mp4: NVDEC frame of 6 rows, the stream has 7"):
        frame_planes([_FakeFrame(_FakeView(np.zeros((6, pitch), np.uint8)))], 1, H, W, "v.mp4")
    with pytest.raises(ValueError, match="NVDEC plane pitch 64 bytes \\(expected 32 or more\\)"):
        frame_planes(frames[:1] + [_FakeFrame(_FakeView(np.zeros((H, 64), np.uint8)))], 1, H, W, "v.mp4")


def test_nvdec_is_refused_for_what_it_cannot_decode(episode, tmp_path, rng, monkeypatch):
    # on a CUDA device with the binding present, a loader still decodes on the CPU what the
    # NVDEC path does not convert: a SegVideoLoader, timestamp queries, other pixel formats
    from warp_obs.behavior.video import loader as vloader

    root, ep = episode
    monkeypatch.setattr(vloader.nvdec, "unavailable", lambda device: None)

    def refusal(cls, path, **more):
        obj = cls.__new__(cls)
        obj.device, obj._query = torch.device("cpu"), more.get("query_timestamps")
        with av.open(path) as c:
            obj.stream = c.streams.video[0]
            return obj._nvdec_refusal()

    assert refusal(wo.RGBVideoLoader, ep.paths["rgb.head"]) is None
    assert refusal(wo.DepthVideoLoader, ep.paths["depth.head"]) is None
    assert "query_timestamps" in refusal(wo.RGBVideoLoader, ep.paths["rgb.head"], query_timestamps=[0.0])
    assert "has no GPU conversion" in refusal(wo.SegVideoLoader, ep.paths["rgb.head"])
    assert "hevc yuv420p10le video, not hevc/h264 yuv420p" in refusal(wo.RGBVideoLoader, ep.paths["depth.head"])
    other = str(tmp_path / "rgb444.mp4")
    _rgb_video(other, rng, "libx264", "yuv444p", 16, 16)
    assert "h264 yuv444p video" in refusal(wo.RGBVideoLoader, other)


def test_render_detail_textures_surfaces_only():
    # the benchmarks' textured episodes: the same geometry and ids, the surfaces' shading scaled
    # by 1 + detail * t with t in [-0.75, 0.75), the background (no hit) left alone
    poses, K = camera_poses(6)["head"][[0, 5]], CAMERA_INTRINSICS["R1Pro"]["head"]
    depth0, rgb0, ids0 = render(poses, K, (720, 720))
    depth1, rgb1, ids1 = render(poses, K, (720, 720), detail=0.4)
    assert np.array_equal(depth0, depth1) and np.array_equal(ids0, ids1)
    sky = ids0 == 0
    assert np.array_equal(rgb0[sky], rgb1[sky]) and (~sky).mean() > 0.5
    flat, tex = rgb0[~sky].astype(np.float64), rgb1[~sky].astype(np.float64)
    bright = flat > 40  # where 8-bit rounding is small against the ratio
    ratio = tex[bright] / flat[bright]
    assert ratio.min() > 1 - 0.75 * 0.4 - 0.03 and ratio.max() < 1 + 0.75 * 0.4 + 0.03, (ratio.min(), ratio.max())
    assert ratio.std() > 0.05 and (rgb0 != rgb1).mean() > 0.3
    # the texture is the surfaces' (a float64 oracle of the hashed lattice at each pixel's hit
    # point, the ray scaled by the depth), away from cell boundaries, where float32 may differ
    from warp_obs.transforms import quat2mat

    R = quat2mat(torch.tensor(poses[:, 3:], dtype=torch.float64)).numpy() @ np.diag([1.0, -1.0, -1.0])
    v, u = np.mgrid[0:720, 0:720]
    rays = np.einsum("fij,hwj->fhwi", R @ np.linalg.inv(np.asarray(K, np.float64)),
                     np.stack([u, v, np.ones_like(u)], -1).astype(np.float64))
    hit = poses[:, None, None, :3] + depth0[..., None].astype(np.float64) * rays
    clear = ~sky & (rgb0.min(-1) > 40)
    for scale in (50.0, 200.0):
        frac = hit * scale + 0.37 - np.floor(hit * scale + 0.37)
        clear &= (np.abs(frac - 0.5) < 0.45).all(-1)
    assert clear.sum() > 10000, clear.sum()
    want = np.minimum(255, rgb0[clear].astype(np.float64) * (1 + 0.4 * oracle.texture(hit[clear]))[:, None])
    assert np.abs(rgb1[clear] - want).max() < 2.5, np.abs(rgb1[clear] - want).max()
    with pytest.raises(ValueError, match="detail"):
        from warp_obs.demo.synthetic import write_episode

        write_episode("/nonexistent", frames=2, detail=1.5)


def test_loader_size_and_range_errors_name_the_arguments(episode):
    root, ep = episode
    kw = dict(data_path=ep.root, task_id=0, camera_id="head", demo_id=DEMO)
    for size in ((0, 0), (16, -2), (16,), (16, 2.5), "16x16", (True, 4)):
        with pytest.raises(ValueError, match=r"output_size: expected \(height, width\), two positive integers"):
            wo.RGBVideoLoader(**kw, output_size=size)
    with pytest.raises(ValueError, match=r"end_idx: .*start_idx=6, end_idx=3"):
        wo.DepthVideoLoader(**kw, start_idx=6, end_idx=3)
    with pytest.raises(ValueError, match=r"end_idx: .*start_idx=4, end_idx=4"):  # end_idx is exclusive: empty
        wo.DepthVideoLoader(**kw, start_idx=4, end_idx=4)
    with pytest.raises(ValueError, match=r"start_idx: expected a frame index >= 0, got -1"):
        wo.DepthVideoLoader(**kw, start_idx=-1)
    with wo.DepthVideoLoader(**kw, start_idx=4, end_idx=5, output_size=(8, 8)) as one:
        assert one.frames.shape == (1, 8, 8)


def test_write_video_refuses_frames_of_another_size(tmp_path):
    path = str(tmp_path / "size.mp4")
    # (x265 itself corrupts its heap at widths below 64)
    w = wo.create_video_writer(path, (64, 96), codec_name="libx265", stream_options={"x265-params": "log-level=none"})
    with pytest.raises(ValueError, match=r"obs: expected frames of the writer's size \(height, width\) = \(64, 96\), "
                                         r"got frames of shape \(32, 96, 3\)"):
        wo.write_video(np.zeros((3, 32, 96, 3), np.uint8), w)
    with pytest.raises(ValueError, match=r"\(64, 96\), got frames of shape \(96, 64\)"):
        wo.write_video(np.ones((2, 96, 64), np.float32), w, mode="depth")
    wo.write_video(list(np.zeros((3, 64, 96, 3), np.uint8)), w)  # a list of frames, as before
    from warp_obs.behavior.video import close_video_writer

    close_video_writer(w)
    with av.open(path) as c:
        assert [f.to_ndarray(format="rgb24").shape for f in c.decode(video=0)] == [(64, 96, 3)] * 3


@pytest.mark.parametrize("codec,pix_fmt,resolution,step", [
    ("libx264", "yuv420p", (33, 48), (2, 2)), ("libx264", "yuv420p", (32, 47), (2, 2)),
    ("h264", "yuv422p", (32, 47), (1, 2)), ("libx265", "yuv420p10le", (31, 31), (2, 2)),
])
def test_odd_sizes_an_encoder_refuses_name_resolution(tmp_path, codec, pix_fmt, resolution, step):
    path = tmp_path / "odd.mp4"
    with pytest.raises(ValueError, match=rf"resolution: libx26[45] with {pix_fmt} needs a height divisible by "
                                         rf"{step[0]} and a width divisible by {step[1]}, got \(height, width\) = "
                                         rf"\({resolution[0]}, {resolution[1]}\)"):
        wo.create_video_writer(str(path), resolution, codec_name=codec, pix_fmt=pix_fmt)
    assert not path.exists(), "nothing created"
    for bad, match in ((dict(codec_name="nope264"), "codec_name: no encoder 'nope264'"),
                       (dict(pix_fmt="yuv999p"), "pix_fmt: unknown pixel format 'yuv999p'"),
                       (dict(resolution=(0, 16)), r"resolution: expected \(height, width\), two positive"),
                       (dict(resolution=(16.5, 16)), r"resolution: expected \(height, width\), two positive")):
        args = dict(dict(resolution=(32, 32)), **bad)
        with pytest.raises(ValueError, match=match):
            wo.create_video_writer(str(path), args.pop("resolution"), **args)
        assert not path.exists()
    # what these encoders take: odd sizes without chroma subsampling, and other encoders' odd sizes
    for codec_name, fmt in (("libx264", "yuv444p"), ("mpeg4", "yuv420p")):
        w = wo.create_video_writer(str(tmp_path / f"{codec_name}.mp4"), (33, 47), codec_name=codec_name, pix_fmt=fmt)
        wo.write_video(np.zeros((2, 33, 47, 3), np.uint8), w)
        from warp_obs.behavior.video import close_video_writer

        close_video_writer(w)


def test_two_frame_x265_videos_close_and_decode(tmp_path, rng):
    # libx265 leaves a two-frame stream's decode time stamps uninitialised about one time in
    # three: MP4's muxer refused them ("Not yet implemented in FFmpeg") before the writer gave an
    # impossible one its display time
    from warp_obs.behavior.video import close_video_writer

    for i in range(16):
        path = str(tmp_path / f"two{i}.mp4")
        w = wo.create_video_writer(path, (64, 64), codec_name="libx265",
                                   stream_options={"x265-params": "log-level=none", "preset": "ultrafast"})
        frames = rng.integers(0, 256, (2, 64, 64, 3), dtype=np.uint8)
        wo.write_video(frames, w)
        close_video_writer(w)
        with av.open(path) as c:
            assert len(list(c.decode(video=0))) == 2, i
