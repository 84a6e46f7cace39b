"""The NVDEC path's batch iteration on its own, on the CPU: a decoder stand-in hands over frames
by time stamp (with gaps where frames are lost), and the batches must be those the seed's loop
makes of the same frames (stand-ins for lost ones included), whatever the batch size, stride,
end, downsampling and gaps; launches never exceed FRAMES_A_LAUNCH frames."""

import contextlib
import warnings
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from warp_obs.behavior.video import CorruptVideoWarning
from warp_obs.behavior.video.nvdec import FRAMES_A_LAUNCH, NvdecIteration

STEP = 512  # time-base units a frame (30 fps at 1/15360, as BEHAVIOR's videos)


class _Frame:
    def __init__(self, index):
        self.timestamp = index * STEP


class _Decoder:
    """Frames of the given stream indices, handed over as a decoder's batches."""

    def __init__(self, indices):
        self.frames, self.at = [_Frame(i) for i in indices], 0

    def take(self, n):
        assert 1 <= n <= FRAMES_A_LAUNCH
        out = self.frames[self.at:self.at + n]
        self.at += len(out)
        return out

    def hold(self, frames):
        pass

    def close(self, ended=False):
        pass


class _Loader(NvdecIteration):
    """The iteration with a CPU tensor a frame's stream index, in place of converted pixels."""

    def __init__(self, indices, frames, batch_size, stride, start=0, end=None, downsample=1, on_corrupt="warn"):
        self.path, self._on_corrupt, self._frame_pts = "v.mp4", on_corrupt, STEP
        self.batch_size, self.stride, self._downsample_factor = batch_size, stride, downsample
        self._start_frame, self._end_frame = start, frames if end is None else end
        self.stream = SimpleNamespace(frames=frames, start_time=0)
        self._indices = indices
        self.launches = []

    def _hw_open(self):
        return _Decoder(self._indices)

    def _hw_alloc(self, n):
        return torch.full((n,), -1, dtype=torch.int64)

    def _hw_convert(self, frames, first, out):
        self.launches.append(len(frames))
        out[first:first + len(frames)] = torch.tensor([f.timestamp // STEP for f in frames])

    def _hw_on_decoder(self):
        return contextlib.nullcontext()

    def _hw_decoder_waits(self):
        pass

    def _hw_caller_waits(self):
        pass

    def _hw_used_on_decoder(self, t):
        pass

    def _stream_index(self, pts):
        return None if pts is None else pts // STEP

    def _at(self, pts, last=None):
        return "" if pts is None else f" at frame {pts // STEP}"

    def batches(self):
        self._current_frame, self._done = self._start_frame, False
        self._hw_reset()
        out = []
        while True:
            try:
                out.append(self._hw_next().tolist())
            except StopIteration:
                return out


def _seed(indices, frames, batch_size, stride, start=0, end=None, downsample=1):
    """The seed's loop over the frames CPU decoding hands it from ``start`` (``VideoLoader.
    _produce``): each lost frame stood in for by the next one, and those lost at the end of a
    stream decoded from its start by the last frame kept (ValueError where none was)."""
    end = frames if end is None else end
    stream = []
    expect = start if start == 0 else None
    for i in indices:
        if expect is not None:
            stream += [i] * (i - expect)
        stream.append(i)
        expect = i + 1
    kept = [v for k, v in enumerate(stream) if k % downsample == downsample - 1]
    if start == 0 and indices:
        tail = [k for k in range(len(stream), frames) if k % downsample == downsample - 1]
        if tail and not kept:
            raise ValueError("no decoded frame to stand in for the lost ones")
        kept += [kept[-1]] * len(tail) if tail else []
    out, held, current = [], [], start
    for v in kept:
        held.append(v)
        current += 1
        done = current == end
        if (batch_size and len(held) == batch_size) or done:
            out.append(list(held))
            held = held[stride:]
            if done:
                return out
    if held:
        out.append(held)
    return out


def test_batches_are_the_seeds_for_every_layout_and_gap(rng):
    for trial in range(300):
        frames = int(rng.integers(2, 120))
        start = 0 if trial % 3 else int(rng.integers(0, frames - 1))
        lost = rng.random(frames) < (0.3 if trial % 2 else 0.0)
        lost[start] = False  # a later start's first frame is what the decoder seeks to
        if trial % 5 == 0:
            lost[start + 1:start + 1 + int(rng.integers(0, 70))] = True  # a long gap: more than a launch
        if trial % 7 == 0:
            lost[int(rng.integers(start + 1, frames)):] = True  # the stream ends short
        indices = [i for i in range(start, frames) if not lost[i]]
        batch_size = None if trial % 11 == 0 else int(rng.integers(1, 40))
        stride = int(rng.integers(1, 2 * (batch_size or 4)))
        end = None if trial % 4 else int(rng.integers(start + 1, frames + 1))
        downsample = 1 if trial % 3 else int(rng.integers(1, 4))
        args = (indices, frames, batch_size, stride, start, end, downsample)
        loader = _Loader(*args)
        try:
            want = _seed(*args)
        except ValueError as exc:
            want = exc
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", CorruptVideoWarning)
            if isinstance(want, ValueError):
                with pytest.raises(ValueError, match="no decoded frame to stand in"):
                    loader.batches()
                continue
            got = loader.batches()
        assert got == want, (trial, args)
        assert all(1 <= k <= FRAMES_A_LAUNCH for k in loader.launches)


def test_a_batch_the_streams_last_frame_fills_is_followed_by_what_its_stride_keeps():
    # the seed hands that batch out, then finds the stream's end and hands out the frames its
    # stride kept of it (end_idx is never reached: it counts kept frames against all of them)
    for args in ((list(range(39)), 39, 7, 2, 0, None, 3),  # a whole stream, every third frame kept
                 (list(range(38)), 118, 7, 2, 0, None, 3)):  # a stream that ends short, stood in for
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", CorruptVideoWarning)
            got = _Loader(*args).batches()
        assert got == _seed(*args) and len(got[-2]) == 7 and len(got[-1]) == 5


def test_lost_frames_raise_naming_them_and_warn_once_a_gap():
    with pytest.raises(ValueError, match=r"v\.mp4: corrupt video at frame 0: frames 0\.\.2 lost"):
        _Loader([3, 4, 5], 6, 4, 4, on_corrupt="raise").batches()  # lost at the start
    with pytest.raises(ValueError, match=r"the stream ends after 4 of its 10 frames \(frames 4\.\.9 lost\)"):
        _Loader([0, 1, 2, 3], 10, 4, 4, on_corrupt="raise").batches()
    indices = [i for i in range(100) if not 10 <= i < 60]  # 50 lost: a batch of more than a launch
    with pytest.warns(CorruptVideoWarning) as caught:
        got = _Loader(indices, 100, 64, 64).batches()
    assert [str(w.message) for w in caught] == ["v.mp4: corrupt video at frame 10: frames 10..59 lost (the decoder "
                                                "gave none); frame 60 stands in for them"]
    assert np.concatenate(got).tolist() == list(range(10)) + [60] * 51 + list(range(61, 100))


def test_drop_idle_ends_the_processs_idle_decoders(monkeypatch):
    # a job's idle decoders end with it; one that fails to end keeps its stream (it may still use it)
    from warp_obs.behavior.video import nvdec

    given, ended = [], []

    class Decoder:
        def __init__(self, fails):
            self.fails = fails

        def end(self):
            ended.append(self)
            if self.fails:
                raise RuntimeError("cannot end")

    class Stream:
        def synchronize(self):
            pass

    monkeypatch.setattr(nvdec.tb, "give_stream", given.append)
    a, b = (Decoder(False), Stream()), (Decoder(True), Stream())
    monkeypatch.setattr(nvdec, "_IDLE", {("k",): [a], ("j",): [b]})
    nvdec.drop_idle()
    assert ended == [a[0], b[0]] and given == [a[1]] and nvdec._IDLE == {}
