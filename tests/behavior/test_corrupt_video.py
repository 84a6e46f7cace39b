"""A corrupt video stream never becomes a plausible conversion unnoticed: real corrupt files (a
synthetic episode's rgb video with a few hundred bytes overwritten inside one frame, made at run
time) fail the loaders and the offline job naming the file and the frame, or, with
on_corrupt="warn", convert with a CorruptVideoWarning naming them."""

import os
import re
import shutil
import threading

import av
import h5py
import numpy as np
import pytest
import torch

import warp_obs as wo
from warp_obs.behavior.video import CorruptVideoWarning
from warp_obs.cli import main

# libavcodec's error detection as the loaders ask for it: errors reported instead of concealed,
# frames with a lost reference handed out flagged instead of dropped
LIBAV_DETECTS = {"err_detect": "crccheck+bitstream+buffer+explode", "flags": "+output_corrupt"}


def _decode(path, options=None):
    """{pts: frame as rgb24} decoded with frame threads (as the loaders decode), whether the
    decoder reported an error, and whether it flagged a frame corrupt."""
    frames, failed, flagged = {}, False, False
    with av.open(path) as c:
        s = c.streams.video[0]
        s.thread_type = "AUTO"
        if options:
            s.codec_context.options = dict(options)
        try:
            for packet in c.demux(s):
                for f in packet.decode():
                    frames[f.pts] = f.to_ndarray(format="rgb24")
                    flagged |= f.is_corrupt
        except av.error.FFmpegError:
            failed = True
    return frames, failed, flagged


def _packets(path):
    with av.open(path) as c:
        s = c.streams.video[0]
        return [(p.pos, p.size, round(float(p.pts * s.time_base) * 30)) for p in c.demux(s) if p.size]


def _concealed_corruption(path: str) -> int:
    """Overwrite a few hundred bytes inside one frame's packet of ``path`` such that plain
    decoding (what the seed does) gives every frame, without an error, some of them wrong,
    while libavcodec's error detection reports the damage; return the damaged frame's index.
    Random bytes inside entropy-coded data decode as valid syntax often enough to be missed by
    any decoder, so the damage is drawn until one is detectable."""
    clean, _, _ = _decode(path)
    original = open(path, "rb").read()
    packets = _packets(path)
    rng = np.random.default_rng(0)
    for _ in range(200):
        pos, size, frame = packets[int(rng.integers(2, len(packets)))]
        skip = int(rng.integers(16, max(17, size // 2)))
        n = min(300, size - skip)
        if n < 32:
            continue
        data = bytearray(original)
        data[pos + skip:pos + skip + n] = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        with open(path, "wb") as f:
            f.write(data)
        plain, failed, flagged = _decode(path)
        concealed = (not failed and not flagged and plain.keys() == clean.keys()
                     and any(not np.array_equal(plain[t], clean[t]) for t in clean))
        if concealed:
            detected, failed, flagged = _decode(path, LIBAV_DETECTS)
            if failed or flagged or detected.keys() != clean.keys():
                return frame
    with open(path, "wb") as f:
        f.write(original)
    raise AssertionError(f"no corruption of {path} that libavcodec detects and conceals found")


@pytest.fixture(scope="module")
def corrupt(episode, tmp_path_factory):
    """(dataset folder, episode, the corrupt rgb video, its damaged frame, the clean original)"""
    root, ep = episode
    folder = tmp_path_factory.mktemp("corrupt") / "data"
    shutil.copytree(root, folder)
    path = ep.paths["rgb.head"].replace(ep.root, os.path.join(folder, "2025-challenge-demos"))
    frame = _concealed_corruption(path)
    return str(folder), ep, path, frame, ep.paths["rgb.head"]


def _rgb(path, **kw):
    return wo.RGBVideoLoader(data_path="", task_id=0, camera_id="", demo_id="", path=path, **kw)


def _named_frames(message: str):
    m = re.search(r": corrupt video (?:at frame (\d+)|in frames (\d+)\.\.(\d+))", message)
    assert m, message
    first = int(m.group(1) or m.group(2))
    return first, int(m.group(3) or first)


def test_plain_decoding_conceals_the_damage(corrupt):
    # what the seed's loaders (and warp-obs before) returned: 12 plausible frames, some wrong
    _, _, path, _, clean_path = corrupt
    plain, clean = _decode(path)[0], _decode(clean_path)[0]
    assert len(plain) == len(clean) == 12
    assert 0 < sum(not np.array_equal(plain[t], clean[t]) for t in clean) < 12


@pytest.mark.parametrize("batch_size", [None, 5])
def test_loader_fails_naming_the_file_and_frame(corrupt, batch_size):
    _, _, path, damaged, _ = corrupt
    with pytest.raises(ValueError, match=re.escape(path) + r": corrupt video") as err:
        with _rgb(path, batch_size=batch_size, stride=batch_size or 1) as loader:
            list(loader)
    first, last = _named_frames(str(err.value))
    assert 0 <= first <= last < 12 and "on_corrupt='warn'" in str(err.value)


def test_loader_warn_converts_with_concealment_and_warns(corrupt):
    _, _, path, _, clean_path = corrupt
    with pytest.warns(CorruptVideoWarning, match=re.escape(path) + r": corrupt video") as record:
        got = _rgb(path, on_corrupt="warn").frames
    clean = _rgb(clean_path).frames
    assert got.shape == clean.shape == (12, 3, 720, 720)
    first, _ = _named_frames(str(record[0].message))
    assert torch.equal(got[:first], clean[:first]), "the frames before the damage are the clean ones"
    with pytest.raises(ValueError, match=re.escape(path)):  # a new pass detects again
        _rgb(path, on_corrupt="raise").frames


def test_loader_queries_fail_too(corrupt):
    _, _, path, _, _ = corrupt
    with pytest.raises(ValueError, match=re.escape(path) + r": corrupt video"):
        _rgb(path, query_timestamps=[i / 30 for i in range(12)]).frames


def test_a_lost_frame_fails_naming_it(episode, tmp_path):
    # the header of one frame's packet zeroed: plain decoding drops frames without a word (the
    # loaders returned a shorter video); now a gap in the time stamps names the frame
    src = episode[1].paths["rgb.head"]
    path = str(tmp_path / "lost.mp4")
    data = bytearray(open(src, "rb").read())
    pos, size, _ = _packets(src)[3]
    data[pos + 4:pos + 4 + min(300, size - 4)] = bytes(min(300, size - 4))
    open(path, "wb").write(data)
    assert len(_decode(path)[0]) < 12
    with pytest.raises(ValueError, match=re.escape(path) + r": corrupt video at frame \d+: "):
        _rgb(path).frames
    with pytest.warns(CorruptVideoWarning, match=re.escape(path) + r": corrupt video at frame \d+"):
        assert _rgb(path, on_corrupt="warn").frames.shape == (12, 3, 720, 720)


def test_on_corrupt_is_validated(corrupt):
    folder, ep, path, _, _ = corrupt
    for bad in ("ignore", "RAISE", None, True):
        with pytest.raises(ValueError, match="on_corrupt: expected one of 'raise', 'warn'"):
            _rgb(path, on_corrupt=bad)
        with pytest.raises(ValueError, match="on_corrupt: expected one of 'raise', 'warn'"):
            wo.rgbd_vid_to_pcd(folder, 0, ep.episode_id, ep.episode_id, device="cpu", progress=False,
                               on_corrupt=bad)


def _outputs(out):
    return sorted(os.listdir(out / "task-0000")) if (out / "task-0000").is_dir() else []


def test_job_fails_the_episode_naming_the_file_and_frame(corrupt, tmp_path):
    folder, ep, path, _, _ = corrupt
    out = tmp_path / "out"
    with pytest.raises(ValueError, match=re.escape(path) + r": corrupt video (at|in) frames? \d+"):
        wo.rgbd_vid_to_pcd(folder, 0, ep.episode_id, ep.episode_id, device="cpu", progress=False, out_dir=str(out),
                           batch_size=5, seed=0)
    assert _outputs(out) == [], "nothing half-written"


def test_job_warn_converts_and_warns(corrupt, episode, tmp_path):
    folder, ep, path, _, _ = corrupt
    kw = dict(device="cpu", progress=False, batch_size=5, seed=0)
    with pytest.warns(CorruptVideoWarning, match=re.escape(path) + r": corrupt video") as record:
        res = wo.rgbd_vid_to_pcd(folder, 0, ep.episode_id, ep.episode_id, out_dir=str(tmp_path / "warn"),
                                 on_corrupt="warn", **kw)
    clean = wo.rgbd_vid_to_pcd(episode[0], 0, ep.episode_id, ep.episode_id, out_dir=str(tmp_path / "clean"), **kw)
    key = f"data/demo_{ep.episode_id}/robot_r1::fused_pcd"
    with h5py.File(res["path"]) as f, h5py.File(clean["path"]) as g:
        got, want = f[key][:], g[key][:]
    assert got.shape == want.shape == (12, 4096, 6)
    first, _ = _named_frames(str(record[0].message))
    np.testing.assert_array_equal(got[:first], want[:first])


def test_cli_on_corrupt(corrupt, tmp_path, capsys):
    folder, _, path, _, _ = corrupt
    argv = ["pcd", "--data", folder, "--task", "0", "--device", "cpu", "--quiet"]
    assert main([*argv, "--out", str(tmp_path / "a")]) == 1
    captured = capsys.readouterr()
    assert f"{path}: corrupt video" in captured.out + captured.err
    with pytest.warns(CorruptVideoWarning, match=re.escape(path)):
        assert main([*argv, "--out", str(tmp_path / "b"), "--on-corrupt", "warn"]) == 0
    assert "summary: 1 done" in capsys.readouterr().out
    assert main([*argv, "--on-corrupt", "ignore"]) == 2


@pytest.mark.skipif(not torch.cuda.is_available(), reason="NVDEC needs CUDA")
@pytest.mark.parametrize("on_corrupt", ["raise", "warn"])
def test_nvdec_does_not_hang_on_a_corrupt_stream(corrupt, on_corrupt):
    # decoded in a thread with a deadline: a corrupt stream must end the iteration, not block it.
    # NVDEC conceals damage inside a frame (PyNvVideoCodec 2.2 logs the decode error and passes
    # nothing on: docs/design/gpu-decoding.md), so every frame comes, as the hardware concealed it
    _, _, path, _, _ = corrupt
    result = {}

    def run():
        try:
            with _rgb(path, device="cuda", decoder="nvdec", on_corrupt=on_corrupt, batch_size=4,
                      stride=4) as loader:
                assert loader.hw, "the NVDEC path did not open"
                result["frames"] = torch.cat(list(loader))
        except BaseException as exc:  # noqa: B036 (handed to the test's thread)
            result["error"] = exc

    t = threading.Thread(target=run, daemon=True)
    t.start()
    t.join(timeout=120)
    assert not t.is_alive(), "NVDEC decoding of a corrupt stream hangs"
    assert "error" not in result, result
    assert result["frames"].shape == (12, 3, 720, 720)


class _Stamped:
    def __init__(self, pts):
        self.timestamp = pts


def _stepper(on_corrupt, frames=10):
    """The NVDEC iteration's corrupt-stream checks, on their own: frames 512 time-base units
    apart (30 fps at 1/15360, as BEHAVIOR's videos)."""
    from types import SimpleNamespace

    from warp_obs.behavior.video.nvdec import NvdecIteration

    it = NvdecIteration()
    it.path, it._on_corrupt, it._frame_pts, it._start_frame = "v.mp4", on_corrupt, 512, 0
    it._hw_stamps = it._hw_expect = None
    it._hw_decoded, it._hw_last = 0, None
    it.stream = SimpleNamespace(frames=frames)
    it._stream_index = lambda pts: None if pts is None else pts // 512
    it._at = lambda pts, last=None: "" if pts is None else f" at frame {pts // 512}"
    return it


def test_nvdec_iteration_names_frames_the_decoder_lost():
    it = _stepper("raise")
    with pytest.raises(ValueError, match=r"v\.mp4: corrupt video at frame 3: frames 3\.\.4 lost \(the decoder gave"):
        it._hw_slots([_Stamped(t * 512) for t in (0, 1, 2, 5, 6)])
    # warn: the next frame stands in for each lost one, and the warning names them
    it = _stepper("warn")
    frames = [_Stamped(t * 512) for t in (0, 1, 2, 5, 6)]
    with pytest.warns(CorruptVideoWarning, match=r"frames 3\.\.4 lost .*frame 5 stands in for them"):
        slots = it._hw_slots(frames)
    assert [f.timestamp // 512 for f in slots] == [0, 1, 2, 5, 5, 5, 6]
    # a caller that redoes the video on the CPU (the offline job): the loss raises, whatever on_corrupt
    from warp_obs.behavior.video.nvdec import FramesLost

    it = _stepper("warn")
    it.redo_on_loss = True
    with pytest.raises(FramesLost, match=r"v\.mp4: NVDEC lost frames at frame 3: frames 3\.\.4 lost"):
        it._hw_slots([_Stamped(t * 512) for t in (0, 1, 2, 5, 6)])
    it = _stepper("warn")  # a stream NVDEC gives no frame of, redone as well
    it.redo_on_loss, it._hw_expect = True, 0
    with pytest.raises(FramesLost, match=r"the stream ends after 0 of its 10 frames"):
        it._hw_stream_end()
    # stamps that are not the stream's (not one frame apart from the start): no gap is read off them
    it = _stepper("raise")
    assert len(it._hw_slots([_Stamped(t) for t in (0, 1, 2, 90)])) == 4
    # a stream that ends short of its frame count, decoded from the start
    it = _stepper("raise")
    it._hw_decoded, it._hw_expect = 7, 7 * 512
    with pytest.raises(ValueError, match=r"v\.mp4: corrupt video at frame 7: the stream ends after 7 of its 10 frames "
                                         r"\(frames 7\.\.9 lost\)"):
        it._hw_stream_end()
