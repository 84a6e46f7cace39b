"""The surface kernels the GPU decode path uses (NV12 -> RGB, P016 -> depth, a launch's worth of
frames at their own addresses), run here on the raw planes PyAV decodes on the CPU, laid out
as NVDEC hands them over, against the seed's loaders; and the swscale tables against swscale
itself on random frames."""

import av
import numpy as np
import pytest
import torch
import torch.nn.functional as F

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


def test_unique_rows_finds_each_distinct_row_once(rng, monkeypatch):
    from warp_obs.behavior.video import tables

    base = rng.integers(0, 256, (37, 256), dtype=np.uint8)
    base[5] = base[9]  # a duplicate among the distinct rows too
    rows = base[rng.integers(0, 37, 5000)]
    shapes, inverse = tables._unique_rows(rows)
    assert np.array_equal(shapes[inverse], rows)
    assert len(shapes) == len(np.unique(rows, axis=0)) == len({r.tobytes() for r in shapes})
    # every row hashed alike: the check sees rows that differ under one hash, and sorts the rows
    constant = np.zeros(len(rows), np.uint64)
    real_unique = np.unique
    calls = []

    def unique(a, *args, **kw):
        calls.append(kw.get("axis"))
        if len(calls) == 1:  # the hash's unique: one class for all rows
            return real_unique(constant, *args, **kw)
        return real_unique(a, *args, **kw)

    monkeypatch.setattr(tables.np, "unique", unique)
    shapes, inverse = tables._unique_rows(rows)
    assert calls == [None, 0]
    assert np.array_equal(shapes[inverse.reshape(-1)], rows) and len(shapes) == len(real_unique(rows, axis=0))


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


def _launches(n, step=5):
    """Frame ranges of surface-batch launches: ``step`` frames at a time, the last one short."""
    return [(k, min(n, k + step)) for k in range(0, n, step)]


@pytest.mark.parametrize("cam,size", [("head", (180, 180)), ("left_wrist", (53, 53))])
def test_nv12_frames_kernel_equals_the_seeds_rgb_loader(episode, device, cam, size):
    # NV12 surfaces as NVDEC hands them over (luma, then U and V interleaved, rows padded to a
    # pitch), each frame's planes at addresses of their own, in reverse order in memory so the
    # kernel cannot be reading one strided block
    root, ep = episode
    path = ep.paths[f"rgb.{cam}"]
    luts = [tb.as_warp(torch.from_numpy(t).to(device)) for t in yuv_rgb_tables()]
    want = _seed_rgb(path, size)
    with av.open(path) as c:
        frames = list(c.decode(video=0))
    H, W = frames[0].height, frames[0].width
    pitch = W + 32
    n = len(frames)
    surfaces = np.zeros((n, H + (H + 1) // 2, pitch), np.uint8)
    for k, fr in enumerate(frames):
        Y, U, V = _planes(fr)
        s = surfaces[n - 1 - k]
        s[:H, :W] = Y[:, :W]
        s[H:, 0:W:2], s[H:, 1:W:2] = U[:, :W // 2], V[:, :W // 2]
    mem = torch.from_numpy(surfaces).to(device)
    rows = torch.from_numpy(nearest_exact_index(H, size[0]).astype(np.int32)).to(device)
    cols = torch.from_numpy(nearest_exact_index(W, size[1]).astype(np.int32)).to(device)
    out = torch.full((n, 3, *size), 7, dtype=torch.uint8, device=device)
    for a, b in _launches(n):
        y = [mem[n - 1 - k].data_ptr() for k in range(a, b)]
        uv = [mem[n - 1 - k, H:].data_ptr() for k in range(a, b)]
        kcolor.launch_nv12_frames_pick_rgb(y, uv, pitch, H, tb.as_warp(rows), tb.as_warp(cols), luts, a,
                                           tb.as_warp(out), tb.wp_device(device), tb.wp_stream(device))
    assert n % 5 and torch.equal(out.cpu(), want)


@pytest.mark.parametrize("cam,size", [("head", (180, 180)), ("right_wrist", (43, 43))])
def test_p016_frames_kernel_equals_the_seeds_depth_loader(episode, device, cam, size):
    root, ep = episode
    path = ep.paths[f"depth.{cam}"]
    table = torch.from_numpy(wo.dequantize_depth(gray16_table("yuv420p10le")).astype(np.float32)).to(device)
    with av.open(path) as c:
        frames = list(c.decode(video=0))
        seed = [torch.from_numpy(wo.dequantize_depth(fr.reformat(format="gray16le").to_ndarray())).float()
                for fr in frames]
        want = torch.cat([F.interpolate(d[None, None], size=size, mode="nearest-exact")[0] for d in seed])
    H, W = frames[0].height, frames[0].width
    n, pitch = len(frames), W + 16  # samples a row
    # P016 of a 10-bit stream (NVDEC's output): the code in a sample's top bits
    lumas = np.zeros((n, H, pitch), np.uint16)
    for k, fr in enumerate(frames):
        lumas[k, :, :W] = _planes(fr)[0][:, :W].astype(np.uint16) << 6
    mem = torch.from_numpy(lumas.view(np.int16)).to(device)
    rows = torch.from_numpy(nearest_exact_index(H, size[0]).astype(np.int32)).to(device)
    cols = torch.from_numpy(nearest_exact_index(W, size[1]).astype(np.int32)).to(device)
    out = torch.full((n, *size), float("nan"), device=device)
    for a, b in _launches(n):
        kcolor.launch_p016_frames_pick_depth([mem[k].data_ptr() for k in range(a, b)], pitch, H, tb.as_warp(rows),
                                             tb.as_warp(cols), 6, tb.as_warp(table), a, tb.as_warp(out),
                                             tb.wp_device(device), tb.wp_stream(device))
    torch.testing.assert_close(out.cpu(), want, rtol=0, atol=0)


def test_frames_kernels_refuse_an_empty_or_oversized_launch(device):
    rows = tb.as_warp(torch.zeros(1, dtype=torch.int32, device=device))
    table = tb.as_warp(torch.zeros(4, device=device))
    out = tb.as_warp(torch.zeros((40, 1, 1), device=device))
    for ptrs in ([], [0] * (kcolor.FRAMES_A_LAUNCH + 1)):
        with pytest.raises(ValueError, match=f"1 to {kcolor.FRAMES_A_LAUNCH} frames"):
            kcolor.launch_p016_frames_pick_depth(ptrs, 1, 1, rows, rows, 6, table, 0, out, tb.wp_device(device))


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


def test_tables_are_read_once_while_other_threads_wait(monkeypatch):
    # a worker's episode threads open their rgb loaders at once: one reads the table, the rest wait
    import threading
    import time

    from warp_obs.behavior.video import tables

    calls = []

    def read(key):
        calls.append(key)
        time.sleep(0.2)
        return ("tables", key)

    monkeypatch.setattr(tables, "_RGB_TABLES", {})
    monkeypatch.setattr(tables, "_read_rgb_tables", read)
    got = []
    threads = [threading.Thread(target=lambda: got.append(tables.yuv_rgb_tables(1, 0))) for _ in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert calls == [(1, 0)] and got == [("tables", (1, 0))] * 6
