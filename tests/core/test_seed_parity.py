"""Seed parity for the loaders and depth codes: resize indices at exact ties (torch's own
nearest-exact), quantize_depth's NumPy promotion, the "depth" loader alias, ':' -> '+' paths,
and depth videos of every bit depth the seed's reformat("gray16le") reads."""

import shutil

import av
import numpy as np
import pytest
import torch
import torch.nn.functional as F

import warp_obs as wo
from warp_obs.behavior.video import nearest_exact_index

# ---------------------------------------------------------------------------------------
# the seed's own expressions, written out here as the oracle (obs_utils, verbatim semantics)
# ---------------------------------------------------------------------------------------


def seed_quantize(depth, min_depth=0.0, max_depth=10.0, shift=3.5, bits=14):
    qmax = (1 << bits) - 1
    log_min, log_max = np.log(min_depth + shift), np.log(max_depth + shift)
    log_norm = (np.log(depth + shift) - log_min) / (log_max - log_min)
    return np.clip((log_norm * qmax).round(), 0, qmax).astype(np.uint16)


def seed_dequantize(q, min_depth=0.0, max_depth=10.0, shift=3.5, bits=14):
    qmax = (1 << bits) - 1
    log_min, log_max = np.log(min_depth + shift), np.log(max_depth + shift)
    return np.clip(np.exp(q / qmax * (log_max - log_min) + log_min) - shift, min_depth, max_depth)


def seed_depth_frames(path, size, **q):
    out = []
    with av.open(path) as c:
        for fr in c.decode(video=0):
            d = torch.from_numpy(seed_dequantize(fr.reformat(format="gray16le").to_ndarray(), **q))
            out.append(F.interpolate(d[None, None].float(), size=size, mode="nearest-exact")[0])
    return torch.cat(out)


def seed_rgb_frames(path, size):
    out = []
    with av.open(path) as c:
        for fr in c.decode(video=0):
            rgb = torch.from_numpy(fr.to_ndarray(format="rgb24")).to(torch.uint8).movedim(-1, -3).unsqueeze(0)
            out.append(F.interpolate(rgb, size=size, mode="nearest-exact"))
    return torch.cat(out)


# ---------------------------------------------------------------------------------------
# 1. nearest-exact indices at exact ties
# ---------------------------------------------------------------------------------------


def _torch_rows_rgb(n_in, n_out):
    # the seed's RGB construction: (H, W, 3) uint8 -> movedim -> (1, 3, H, W), channels-last
    img = np.zeros((n_in, 1, 3), np.uint8)
    img[:, 0, 0] = np.arange(n_in) % 256
    img[:, 0, 1] = np.arange(n_in) // 256
    y = F.interpolate(torch.from_numpy(img).movedim(-1, -3).unsqueeze(0), size=(n_out, 1), mode="nearest-exact")[0]
    return y[0, :, 0].numpy().astype(np.int64) + 256 * y[1, :, 0].numpy().astype(np.int64)


def test_nearest_exact_ties_named_in_the_issue():
    # float64 arithmetic reads 90 here; torch's float32 arithmetic reads 89
    assert nearest_exact_index(180, 77)[38] == 89
    for n_in, n_out in [(180, 77), (480, 53), (480, 43), (720, 180), (480, 120), (2, 141)]:
        assert np.array_equal(nearest_exact_index(n_in, n_out), _torch_rows_rgb(n_in, n_out)), (n_in, n_out)


def test_nearest_exact_every_pair_up_to_1024():
    # every (in, out) with in, out <= 1024 against torch's 2-D kernel on the seed's depth
    # construction, (1, 1, H, W) float32; a closed form in float32 misses some ties here
    for n_in in range(1, 1025):
        x = torch.arange(n_in, dtype=torch.float32).view(1, 1, n_in, 1)
        for n_out in range(1, 1025):
            want = F.interpolate(x, size=(n_out, 1), mode="nearest-exact").view(-1).numpy()
            got = nearest_exact_index(n_in, n_out)
            if not np.array_equal(got, want):
                pytest.fail(f"{n_in} -> {n_out}: first differing output index {int(np.argmax(got != want))}")


def test_nearest_exact_matches_the_rgb_construction_on_random_pairs(rng):
    # the RGB loader's uint8 channels-last construction goes through another torch kernel
    for n_in, n_out in rng.integers(1, 1025, size=(300, 2)):
        assert np.array_equal(nearest_exact_index(int(n_in), int(n_out)), _torch_rows_rgb(int(n_in), int(n_out)))


def test_loaders_equal_the_seed_at_ratio_9_and_11(episode, device):
    # rgbd_vid_to_pcd with downsample_ratio 9 / 11 resizes the wrists 480 -> 53 / 43
    root, ep = episode
    for size in [(53, 53), (43, 43), (77, 77)]:
        got = wo.RGBVideoLoader(data_path=ep.root, task_id=0, camera_id="left_wrist", demo_id="00000010",
                                output_size=size, device=device).frames.cpu()
        assert torch.equal(got, seed_rgb_frames(ep.paths["rgb.left_wrist"], size)), size
        got = wo.DepthVideoLoader(data_path=ep.root, task_id=0, camera_id="left_wrist", demo_id="00000010",
                                  output_size=size, device=device).frames.cpu()
        torch.testing.assert_close(got, seed_depth_frames(ep.paths["depth.left_wrist"], size), rtol=0, atol=0)


# ---------------------------------------------------------------------------------------
# 2. quantize_depth on float32 / float64 numpy input, under the installed NumPy
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_quantize_depth_numpy_promotion_as_the_seed(rng, dtype):
    d = rng.uniform(0.0, 10.0, 200_000).astype(dtype)
    got = wo.quantize_depth(d)
    want = seed_quantize(d)
    assert got.dtype == np.uint16
    assert np.array_equal(got, want), f"{(got != want).sum()} codes differ under NumPy {np.__version__}"
    assert np.array_equal(wo.dequantize_depth(want), seed_dequantize(want))


def test_depth_writer_feeds_the_seeds_codes(tmp_path, rng, monkeypatch):
    # what write_video hands the encoder, compared with the seed's quantization of the same frames
    # (comparing two encodes would not do: FFmpeg's encode-side gray16le -> yuv420p10le conversion
    # varies between runs here, 3 of 32 identical encodes differed)
    import warp_obs.behavior.video.writer as wv

    fed = []
    real = wv._encode
    def spy(c, s, frames, fmt):
        fed.append((frames.copy(), fmt))
        return real(c, s, frames, fmt)

    monkeypatch.setattr(wv, "_encode", spy)
    d = rng.uniform(0.2, 9.0, size=(3, 64, 64)).astype(np.float32)
    path = str(tmp_path / "d.mp4")
    c, s = wo.create_video_writer(path, (64, 64), codec_name="libx265", pix_fmt="yuv420p10le",
                                  stream_options={"x265-params": "lossless=1:log-level=none"})
    wo.write_video(d, (c, s), mode="depth")
    for p in s.encode():
        c.mux(p)
    c.close()
    assert [f for _, f in fed] == ["gray16le"]
    assert np.array_equal(fed[0][0], seed_quantize(d))
    with av.open(path) as f:
        assert sum(1 for _ in f.decode(video=0)) == 3


# ---------------------------------------------------------------------------------------
# 3. and 4. the "depth" alias; ':' in paths opens the '+' file
# ---------------------------------------------------------------------------------------


def test_obs_loader_map_has_upstreams_keys():
    assert set(wo.OBS_LOADER_MAP) == {"rgb", "depth", "depth_linear", "seg_instance_id"}
    assert wo.OBS_LOADER_MAP["depth"] is wo.OBS_LOADER_MAP["depth_linear"] is wo.DepthVideoLoader


def test_colon_in_path_opens_the_plus_file(episode, tmp_path):
    root, ep = episode
    plus = tmp_path / "robot_r1+zed_link+Camera+0.mp4"
    shutil.copy(ep.paths["rgb.head"], plus)
    loader = wo.RGBVideoLoader(data_path=ep.root, task_id=0, camera_id="head", demo_id="00000010",
                               path=str(tmp_path / "robot_r1:zed_link:Camera:0.mp4"), output_size=(90, 90))
    assert loader.path == str(plus) and loader.frames.shape == (12, 3, 90, 90)
    # only the '+' name is opened, as in the seed: a literal ':' file alone is not found
    colon = tmp_path / "a:b.mp4"
    shutil.copy(ep.paths["rgb.head"], colon)
    with pytest.raises(FileNotFoundError, match=r"a\+b\.mp4"):
        wo.RGBVideoLoader(data_path="", task_id=0, camera_id="head", demo_id="x", path=str(colon))


# ---------------------------------------------------------------------------------------
# 5. depth videos of other bit depths and quantizations
# ---------------------------------------------------------------------------------------


def _write_depth(path, codes, codec, pix_fmt, options, fed):
    T, H, W = codes.shape
    with av.open(path, mode="w") as c:
        s = c.add_stream(codec, rate=30)
        s.height, s.width, s.pix_fmt = H, W, pix_fmt
        if options:
            s.options = options
        for q in codes:
            for p in s.encode(av.VideoFrame.from_ndarray(q, format=fed)):
                c.mux(p)
        for p in s.encode():
            c.mux(p)


DEPTH_FORMATS = [
    # (file, codec, stream pix_fmt, options, frames fed as, code bits written, loader quantization, bound)
    # BEHAVIOR: 14-bit codes fed as gray16le into 10-bit limited-range video (about 220 levels)
    ("behavior.mp4", "libx265", "yuv420p10le", {"x265-params": "lossless=1:log-level=none"}, "gray16le", 14,
     {}, 0.07),
    # HEVC Main 12 with 12-bit codes fed as gray12le: gray16le then holds 16-bit-scaled codes, so
    # the seed's dequantize reads them with bits=16
    ("main12.mp4", "libx265", "yuv420p12le", {"x265-params": "lossless=1:log-level=none"}, "gray12le", 12,
     dict(bits=16, min_depth=0.01, max_depth=10.0, shift=3.5), 0.012),
    ("gray12.mp4", "libx265", "gray12le", {"x265-params": "lossless=1:log-level=none"}, "gray12le", 12,
     dict(bits=16, min_depth=0.0, max_depth=6.0, shift=1.0), 0.01),
    ("gray16.mkv", "ffv1", "gray16le", None, "gray16le", 16, dict(bits=16, min_depth=0.01, max_depth=10.0, shift=3.5),
     0.001),
]


@pytest.mark.parametrize("name,codec,pix_fmt,options,fed,code_bits,quant,bound", DEPTH_FORMATS,
                         ids=[f[0] for f in DEPTH_FORMATS])
def test_depth_loader_reads_every_bit_depth(tmp_path, rng, device, name, codec, pix_fmt, options, fed, code_bits,
                                            quant, bound):
    H, W = 48, 64
    lo, hi = quant.get("min_depth", 0.0), quant.get("max_depth", 10.0)
    truth = rng.uniform(lo + 0.05, hi - 0.05, size=(4, H, W))
    codes = wo.quantize_depth(truth, **{**quant, "bits": code_bits})
    path = str(tmp_path / name)
    _write_depth(path, codes, codec, pix_fmt, options, fed)
    with av.open(path) as c:
        assert c.streams.video[0].codec_context.pix_fmt == pix_fmt
    size = (20, 30)
    got = wo.DepthVideoLoader(data_path="", task_id=0, camera_id="x", demo_id="x", path=path,
                              output_size=size, device=device, **quant).frames.cpu()
    want = seed_depth_frames(path, size, **quant)
    assert got.shape == (4, *size) and got.dtype == torch.float32
    torch.testing.assert_close(got, want, rtol=0, atol=0)
    # and the values are depth: within what the format's levels allow of the written truth
    rows, cols = nearest_exact_index(H, size[0]), nearest_exact_index(W, size[1])
    err = np.abs(got.numpy() - truth[:, rows][:, :, cols])
    assert err.max() < bound, (name, err.max())


def test_depth_loader_refuses_what_holds_no_depth(tmp_path):
    path = str(tmp_path / "rgb.mp4")
    with av.open(path, mode="w") as c:
        s = c.add_stream("libx264rgb" if "libx264rgb" in av.codecs_available else "ffv1", rate=30)
        s.height = s.width = 16
        s.pix_fmt = "bgr0" if s.codec_context.name == "ffv1" else "rgb24"
        for _ in range(2):
            for p in s.encode(av.VideoFrame.from_ndarray(np.zeros((16, 16, 3), np.uint8), format="rgb24")):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
    with pytest.raises(ValueError, match="cannot read depth"):
        wo.DepthVideoLoader(data_path="", task_id=0, camera_id="x", demo_id="x", path=path)
