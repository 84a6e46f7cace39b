"""The plane kernels the GPU decode path uses (NV12 -> RGB, P010 -> depth), run here on the raw
planes PyAV decodes on the CPU, against the seed's loaders; and the swscale tables against
swscale itself on random frames."""

import av
import numpy as np
import pytest
import torch
import torch.nn.functional as F
import warp as wp

import warp_obs as wo
from warp_obs import _torch as tb
from warp_obs.kernels import color as kcolor
from warp_obs.behavior.video import gray16_table, nearest_exact_index, yuv_rgb_tables


def _planes(fr):
    return [np.frombuffer(p, np.uint8 if "10" not in fr.format.name else np.uint16).reshape(p.height, -1)
            for p in fr.planes]


def _frame(Y, U, V):
    f = av.VideoFrame(Y.shape[1], Y.shape[0], "yuv420p")
    for p, a in zip(f.planes, (Y, U, V)):
        buf = np.zeros((p.height, p.line_size), np.uint8)
        buf[:a.shape[0], :a.shape[1]] = a
        p.update(buf.tobytes())
    return f


@pytest.mark.parametrize("H,W", [(720, 720), (480, 480), (90, 64)])
def test_tables_equal_swscale_on_random_frames(rng, H, W):
    lut_r, lut_b, g_class, lut_g = yuv_rgb_tables()
    Y = rng.integers(0, 256, (H, W), dtype=np.uint8)
    U = rng.integers(0, 256, (H // 2, W // 2), dtype=np.uint8)
    V = rng.integers(0, 256, (H // 2, W // 2), dtype=np.uint8)
    want = _frame(Y, U, V).to_ndarray(format="rgb24")
    Uf = np.repeat(np.repeat(U, 2, 0), 2, 1).astype(np.int64)
    Vf = np.repeat(np.repeat(V, 2, 0), 2, 1).astype(np.int64)
    y = Y.astype(np.int64)
    got = np.stack([lut_r[y * 256 + Vf], lut_g[g_class[Uf * 256 + Vf] * 256 + y], lut_b[y * 256 + Uf]], -1)
    assert np.array_equal(got, want)
    assert len(lut_g) // 256 < 1024  # G over Y takes few shapes: the tables stay in cache


def test_yuv_kernel_converts_picked_planes_and_passes_rgb_frames_through(rng, device):
    lut_r, lut_b, g_class, lut_g = yuv_rgb_tables()
    luts = [tb.as_warp(torch.from_numpy(t).to(device)) for t in (lut_r, lut_b, g_class, lut_g)]
    H, W, n = 46, 30, 4
    rows, cols = nearest_exact_index(H, 13), nearest_exact_index(W, 11)
    yuv = np.empty((n, 3, 13, 11), np.uint8)
    want = np.empty_like(yuv)
    is_rgb = np.array([0, 1, 0, 1], np.int32)
    for k in range(n):
        Y = rng.integers(0, 256, (H, W), dtype=np.uint8)
        U = rng.integers(0, 256, (H // 2, W // 2), dtype=np.uint8)
        V = rng.integers(0, 256, (H // 2, W // 2), dtype=np.uint8)
        if is_rgb[k]:  # a frame the decoding thread converted with swscale already
            yuv[k] = want[k] = rng.integers(0, 256, (3, 13, 11), dtype=np.uint8)
            continue
        yuv[k] = np.stack([Y[np.ix_(rows, cols)], U[np.ix_(rows // 2, cols // 2)], V[np.ix_(rows // 2, cols // 2)]])
        want[k] = _frame(Y, U, V).to_ndarray(format="rgb24")[np.ix_(rows, cols)].transpose(2, 0, 1)
    src = torch.from_numpy(yuv).to(device)
    out = torch.full_like(src, 7)
    kcolor.launch_yuv_pick_rgb(tb.as_warp(src), tb.as_warp(torch.from_numpy(is_rgb).to(device)), luts,
                               tb.as_warp(out), tb.wp_device(device), tb.wp_stream(device))
    assert np.array_equal(out.cpu().numpy(), want) and want.std() > 30


def _seed_rgb(path, size):
    out = []
    with av.open(path) as c:
        for fr in c.decode(video=0):
            rgb = torch.from_numpy(fr.to_ndarray(format="rgb24")).movedim(-1, -3).unsqueeze(0)
            out.append(F.interpolate(rgb, size=size, mode="nearest-exact"))
    return torch.cat(out)


@pytest.mark.parametrize("cam,size", [("head", (180, 180)), ("left_wrist", (53, 53))])
def test_nv12_kernel_equals_the_seeds_rgb_loader(episode, device, cam, size):
    root, ep = episode
    path = ep.paths[f"rgb.{cam}"]
    luts = [tb.as_warp(torch.from_numpy(t).to(device)) for t in yuv_rgb_tables()]
    want = _seed_rgb(path, size)
    with av.open(path) as c:
        frames = list(c.decode(video=0))
    H, W = frames[0].height, frames[0].width
    rows = torch.from_numpy(nearest_exact_index(H, size[0]).astype(np.int32)).to(device)
    cols = torch.from_numpy(nearest_exact_index(W, size[1]).astype(np.int32)).to(device)
    out = torch.full((len(frames), 3, *size), 7, dtype=torch.uint8, device=device)
    for k, fr in enumerate(frames):
        Y, U, V = _planes(fr)
        # NV12, as NVDEC returns: the luma plane, then U and V interleaved, rows padded
        pitch = W + 32
        y_plane = np.zeros((H, pitch), np.uint8)
        y_plane[:, :W] = Y[:, :W]
        uv = np.zeros((H // 2, pitch), np.uint8)
        uv[:, 0:W:2], uv[:, 1:W:2] = U[:, :W // 2], V[:, :W // 2]
        kcolor.launch_nv12_pick_rgb(tb.as_warp(torch.from_numpy(y_plane).to(device)),
                                    tb.as_warp(torch.from_numpy(uv).to(device)), tb.as_warp(rows), tb.as_warp(cols),
                                    luts, k, tb.as_warp(out), tb.wp_device(device), tb.wp_stream(device))
    assert torch.equal(out.cpu(), want)


@pytest.mark.parametrize("cam,size", [("head", (180, 180)), ("right_wrist", (43, 43))])
def test_p010_kernel_equals_the_seeds_depth_loader(episode, device, cam, size):
    root, ep = episode
    path = ep.paths[f"depth.{cam}"]
    table = torch.from_numpy(wo.dequantize_depth(gray16_table("yuv420p10le")).astype(np.float32)).to(device)
    with av.open(path) as c:
        frames = list(c.decode(video=0))
        seed = [torch.from_numpy(wo.dequantize_depth(fr.reformat(format="gray16le").to_ndarray())).float()
                for fr in frames]
        want = torch.cat([F.interpolate(d[None, None], size=size, mode="nearest-exact")[0] for d in seed])
    H, W = frames[0].height, frames[0].width
    rows = torch.from_numpy(nearest_exact_index(H, size[0]).astype(np.int32)).to(device)
    cols = torch.from_numpy(nearest_exact_index(W, size[1]).astype(np.int32)).to(device)
    out = torch.full((len(frames), *size), float("nan"), device=device)
    for k, fr in enumerate(frames):
        y10 = _planes(fr)[0]
        p010 = (y10.astype(np.uint16) << 6)  # NVDEC's P010: the 10-bit code in the top bits
        y_plane = tb.as_warp(torch.from_numpy(p010.view(np.int16)).to(device), dtype=wp.uint16)
        kcolor.launch_p010_pick_depth(y_plane,
                                      tb.as_warp(rows), tb.as_warp(cols), 6, tb.as_warp(table), k, tb.as_warp(out),
                                      tb.wp_device(device), tb.wp_stream(device))
    torch.testing.assert_close(out.cpu(), want, rtol=0, atol=0)


def test_nvdec_request_falls_back_with_one_notice(episode, capsys):
    root, ep = episode
    from warp_obs.behavior import video

    video._NOTICES.clear()
    kw = dict(data_path="", task_id=0, camera_id="head", demo_id="", output_size=(90, 90), device="cpu")
    want = wo.RGBVideoLoader(path=ep.paths["rgb.head"], **kw).frames
    for _ in range(2):
        loader = wo.RGBVideoLoader(path=ep.paths["rgb.head"], decoder="nvdec", **kw)
        assert not loader.hw and torch.equal(loader.frames, want)
    # another video refused for the same reason: no second line
    depth = wo.DepthVideoLoader(path=ep.paths["depth.head"], decoder="nvdec", **kw)
    assert not depth.hw
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "observation.images.rgb.head on the CPU (device cpu is not CUDA)" in err[0]
    with pytest.raises(ValueError, match="decoder: expected one of cpu, nvdec"):
        wo.RGBVideoLoader(path=ep.paths["rgb.head"], decoder="gpu", **kw)
