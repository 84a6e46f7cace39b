"""GPU decoding through PyNvVideoCodec (NVIDIA's binding of NVDEC, the ``[nvdec]`` extra): a
video's decoder runs in a native thread of its own in torch's CUDA context and hands over
batches of frames kept in GPU memory (NV12 for 8-bit streams, P016 for 10-bit ones), which
the loaders convert a batch at a launch (``kernels/color.py``). Why this binding and this
layout, and what was measured: docs/design/gpu-decoding.md.
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
import threading
from typing import List, Optional, Sequence, Tuple

import torch

from ... import _torch as tb
from ...kernels.color import FRAMES_A_LAUNCH

# frames a decoder's native thread decodes ahead of the loader: two launches' worth, so one
# batch is decoded while the loader converts the one before
BUFFER_FRAMES = 2 * FRAMES_A_LAUNCH

# the codecs the NVDEC path takes (their 4:2:0 streams: NV12 from 8-bit ones, P016 from 10-bit)
CODECS = ("hevc", "h264")

_NOTICES: set = set()


def _notice_once(line: str, key: Optional[str] = None) -> None:
    """Print ``line`` to stderr the first time this process meets ``key`` (default: the line)."""
    key = line if key is None else key
    if key not in _NOTICES:
        _NOTICES.add(key)
        print(line, file=sys.stderr, flush=True)


def _binding():
    import PyNvVideoCodec as nvc  # the [nvdec] extra

    return nvc


def unavailable(device: torch.device) -> Optional[str]:
    """Why videos cannot be decoded on NVDEC for batches on ``device`` (None: they can)."""
    if device.type != "cuda":
        return f"device {device} is not CUDA"
    try:
        _binding()
    except Exception as exc:  # ImportError, or a binding that cannot load its libraries here
        return (f"PyNvVideoCodec is not importable ({type(exc).__name__}: {exc}); "
                f"pip install 'warp-obs[nvdec]'")
    return None


def _plane(view) -> Tuple[int, int, int]:
    """(address, rows, bytes a row) of a decoded plane, read off its CUDA array interface."""
    cai = view.__cuda_array_interface__
    shape = tuple(cai["shape"])
    item = int(cai["typestr"][2:])
    strides = cai.get("strides")
    row = item * math.prod(shape[1:])
    if not strides:
        return int(cai["data"][0]), int(shape[0]), row
    # PyNvVideoCodec 2.2 gives a P016 plane's strides in samples, not bytes: its innermost
    # stride is then 1 for samples of 2 bytes
    pitch = int(strides[0]) * (item if int(strides[-1]) < item else 1)
    return int(cai["data"][0]), int(shape[0]), pitch


# idle decoders of this process, by (device, codec, width, height, pixel format): the driver
# makes decoders one at a time, each taking as long as many frames' decoding, so a video takes
# over an idle decoder of its kind (one whose video was decoded to its end), whichever of the
# process's episode threads last used it
_IDLE: dict = {}
_IDLE_LOCK = threading.Lock()
# idle decoders kept of one kind, at most: more than the episodes a GPU decodes at once use
IDLE_A_KIND = 64


# decoders are made an episode at a time: the driver makes them one after another, and an
# episode's first batch needs all six of its decoders, so episodes opening at once (a worker's
# first round) would each wait for nearly every decoder of the round; in turn, the first
# episode decodes while the next one's decoders are made
_MAKING = threading.Lock()
_TURN = threading.local()


@contextlib.contextmanager
def decoders_in_turn():
    """Decoders this thread makes inside the block (an episode's videos opening) are made in
    this process's turn, held from the first one made until each has decoded its first frame;
    decoders taken over idle need no turn."""
    _TURN.made, _TURN.held = [], False
    try:
        yield
        for nv in _TURN.made:
            nv._first_frame()
    finally:
        if _TURN.held:
            _MAKING.release()
        _TURN.made, _TURN.held = None, False


def _idle_take(key):
    with _IDLE_LOCK:
        idle = _IDLE.get(key)
        return idle.pop() if idle else None


def drop_idle() -> None:
    """End this process's idle decoders (a job's, once it is done: they hold GPU memory)."""
    with _IDLE_LOCK:
        entries = [e for idle in _IDLE.values() for e in idle]
        _IDLE.clear()
    for decoder, stream in entries:
        with contextlib.suppress(Exception):  # the others are ended all the same
            _end_decoder(decoder, stream)


def _end_decoder(decoder, stream: "torch.cuda.ExternalStream") -> None:
    """End a decoder and hand its stream back once the stream's work is done; a decoder that
    fails to end may still use its stream, which is then not handed back."""
    decoder.end()
    stream.synchronize()
    tb.give_stream(stream)


def _idle_keep(key, entry) -> bool:
    with _IDLE_LOCK:
        idle = _IDLE.setdefault(key, [])
        if len(idle) >= IDLE_A_KIND:
            return False
        idle.append(entry)
        return True


class NvdecVideo:
    """One video on NVDEC from ``start_frame``: its decoder's native thread decodes up to
    ``BUFFER_FRAMES`` ahead into GPU memory, in ``device``'s primary context, with its copies on
    ``stream`` (a stream of this video's own, ``_torch.take_stream``), where the loader's
    conversions of its frames run too, so they follow the copies without a wait in any thread.

    ``take(n)`` gives the next up to ``n`` frames (fewer at the end of the stream, none after
    it; the first frame alone after the decoder's making turn, ``decoders_in_turn``); the frames
    of the call before are released first, once their conversion (``hold``) has completed on the
    GPU. ``kind`` (the stream's codec, width, height and pixel format) lets a
    video take over an idle decoder of the same kind in this process, one whose video was decoded
    to its end (``close(ended=True)``).
    """

    def __init__(self, path: str, device: torch.device, start_frame: int = 0, kind: Optional[tuple] = None):
        nvc = _binding()
        index = tb.cuda_index(device)
        self.path = path
        self.device = torch.device("cuda", index)
        self._key = None if kind is None else (index, *kind)
        self._held = None
        self._first = self._first_error = None  # the first frame, decoded in this decoder's making turn
        self._decoder = None
        idle = _idle_take(self._key) if self._key is not None else None
        taken = None
        try:
            if idle is not None:
                self._decoder, self.stream = idle
                try:
                    self._decoder.reconfigure_decoder(path, int(start_frame))
                except BaseException:
                    self._end()
                    raise
                return
            turn = getattr(_TURN, "made", None)
            if turn is not None and not _TURN.held:
                from ..h5writer import signals_held

                while True:  # a signal between an acquire and the mark would keep the turn
                    with signals_held():
                        if _MAKING.acquire(timeout=0.2):
                            _TURN.held = True
                            break
            with torch.cuda.device(self.device):
                torch.cuda.current_stream().synchronize()  # torch has made the primary context
                # a stream no other video or episode shares
                self.stream = taken = tb.take_stream(self.device, "decoder")
                self._decoder = nvc.ThreadedDecoder(path, BUFFER_FRAMES, gpu_id=index,
                                                    cuda_context=tb.primary_context(index),
                                                    cuda_stream=self.stream.cuda_stream, use_device_memory=True,
                                                    decoder_cache_size=1,
                                                    output_color_type=nvc.OutputColorType.NATIVE,
                                                    start_frame=int(start_frame))
            if turn is not None:
                turn.append(self)
        except BaseException as exc:  # the binding's errors are bare Exceptions
            if taken is not None and self._decoder is None:  # made no decoder: the stream goes back
                tb.give_stream(taken)
            self._decoder = None
            if not isinstance(exc, Exception):  # an interrupt
                raise
            raise ValueError(f"{path}: NVDEC cannot decode this video ({exc})") from exc

    def _first_frame(self) -> None:
        """Wait until the decoder is made and has decoded its first frame, kept for ``take``."""
        try:
            self._first = list(self._decoder.get_batch_frames(1))
        except Exception as exc:  # raised where the frames are taken, as any decoding error
            self._first_error = exc

    def take(self, n: int) -> list:
        self.release()
        first, error, self._first, self._first_error = self._first, self._first_error, None, None
        if first is not None:
            return first
        try:
            if error is not None:
                raise error
            return list(self._decoder.get_batch_frames(int(n)))
        except Exception as exc:
            raise ValueError(f"{self.path}: NVDEC failed to decode ({exc})") from exc

    def hold(self, frames: list) -> None:
        """Keep ``frames`` until the work queued on ``stream`` so far (their conversion) is done."""
        done = torch.cuda.Event()
        done.record(self.stream)
        self._held = (frames, done)

    def release(self) -> None:
        if self._held is not None:
            self._held[1].synchronize()
            self._held = None

    def close(self, ended: bool = False) -> None:
        """Stop decoding; ``ended``: the video was decoded to its end, so its decoder waits idle
        for the next video of its kind in this process."""
        self._first = self._first_error = None
        if self._decoder is not None:
            self.release()
            self.stream.synchronize()  # every copy queued on it (a batch's overlap, stand-ins) is done
            if ended and self._key is not None and _idle_keep(self._key, (self._decoder, self.stream)):
                self._decoder = None
            else:
                self._end()

    def _end(self) -> None:
        decoder, self._decoder = self._decoder, None
        _end_decoder(decoder, self.stream)


def frame_planes(frames: Sequence, planes: int, height: int, row_bytes: int, path: str) -> Tuple[List[List[int]], int]:
    """The addresses of the first ``planes`` planes of each frame ([luma...], [chroma...]) and
    the bytes a row, checked: every frame's luma ``height`` rows, its rows at least
    ``row_bytes`` and the same pitch throughout (one launch converts them all). A frame handed
    over as one view of its whole surface (luma rows, then the interleaved chroma rows) has its
    chroma ``height`` rows after its luma."""
    addrs: List[List[int]] = [[] for _ in range(planes)]
    pitch = None
    for f in frames:
        views = f.cuda()
        for k in range(planes):
            if k < len(views):
                ptr, rows, p = _plane(views[k])
            else:  # one view of the whole surface
                ptr, rows, p = _plane(views[0])
                if rows < height + (height + 1) // 2:
                    raise ValueError(f"{path}: NVDEC frame of {rows} rows holds no chroma below its {height} "
                                     f"luma rows")
                ptr, rows = ptr + height * p, rows - height
            if k == 0 and rows < height:
                raise ValueError(f"{path}: NVDEC frame of {rows} rows, the stream has {height}")
            if p < row_bytes or (pitch is not None and p != pitch):
                raise ValueError(f"{path}: NVDEC plane pitch {p} bytes (expected {pitch or row_bytes} or more)")
            pitch = p
            addrs[k].append(ptr)
    return addrs, int(pitch or row_bytes)


def frame_pts(frame) -> Optional[int]:
    ts = getattr(frame, "timestamp", None)
    return None if ts is None else int(ts)



class FramesLost(ValueError):
    """NVDEC gave fewer frames than the stream holds (a gap in their time stamps, a stream that
    ends short), raised for a caller that redoes the video with CPU decoding (``redo_on_loss``)."""


class NvdecIteration:
    """``VideoLoader``'s batch iteration (the seed's: ``batch_size``, ``stride``, ``end_idx``,
    ``downsample_factor``) over a video decoded on NVDEC (``self.hw``), in the caller's thread:
    no Python thread a video, since the decoder's own thread decodes. ``_hw_step`` converts the
    frames of the decoder's next batch into the pending frames, so a caller holding several
    videos (``rgbd_vid_to_pcd``'s six) takes a step of each in turn while every decoder decodes.

    The pending frames are those the seed's loop holds (a batch being filled, what overlapping
    batches share) and, since a decoder's frames are recycled by its next batch, every frame of
    the last batch taken, converted at once: a batch is handed out once ``batch_size`` are
    pending, or when no more will come (``end_idx`` reached, the stream ended).

    A subclass gives ``_hw_alloc(n)`` (a tensor of n frames) and ``_hw_convert(frames, first,
    out)`` (one launch of at most ``FRAMES_A_LAUNCH`` frames on the decoder's stream). The
    decoder's stream waits for the caller's before it writes memory the caller's stream
    allocated; the caller's waits for the decoder's before a batch is handed out.

    Corrupt streams (``on_corrupt``): frames the decoder drops (a gap in the time stamps, from
    the stream's start on; a stream that ends short of its frame count) are caught; ``"warn"``
    has the next frame (the last one, at the end) stand in; with ``redo_on_loss`` set they raise
    ``FramesLost`` instead, for the caller to decode the video on the CPU. NVDEC conceals damage
    inside a frame and reports nothing a binding passes on: only CPU decoding's detection finds
    that.
    """

    _nv: Optional[NvdecVideo] = None
    # set by a caller that converts the whole video again with CPU decoding when NVDEC loses
    # frames (the offline job): the loss then raises FramesLost, whatever ``on_corrupt`` says
    redo_on_loss = False

    # -- the decoder's stream against the caller's (overridden where there is no GPU) ----------
    def _hw_on_decoder(self):
        return torch.cuda.stream(self._nv.stream)

    def _hw_decoder_waits(self) -> None:
        self._nv.stream.wait_stream(torch.cuda.current_stream(self.device))

    def _hw_caller_waits(self) -> None:
        torch.cuda.current_stream(self.device).wait_stream(self._nv.stream)

    def _hw_used_on_decoder(self, t: torch.Tensor) -> None:
        t.record_stream(self._nv.stream)

    def _hw_buffer(self, n: int) -> torch.Tensor:
        """n frames' memory from the caller's stream, written by the decoder's after the caller's
        work queued so far (the memory may be a block the caller has just freed)."""
        buf = self._hw_alloc(n)
        self._hw_decoder_waits()
        return buf

    # -- decoding ----------------------------------------------------------------------------
    def _hw_close(self, pool: bool = True) -> None:
        if self._nv is not None:
            # decoded from the start to the end of the stream: its decoder may serve the next video
            ended = pool and self._start_frame == 0 and self._hw_taken == int(self.stream.frames or -1)
            self._nv.close(ended=ended)
            self._nv = None

    def _hw_open(self) -> NvdecVideo:
        cc = self.stream.codec_context
        return NvdecVideo(self.path, self.device, self._start_frame, kind=(cc.name, cc.width, cc.height, cc.pix_fmt))

    def _hw_reset(self) -> None:
        self._hw_close()
        self._nv = self._hw_open()
        self._hw_decoder_waits()  # the loader's tables and indices were uploaded on the caller's stream
        self._hw_taken = 0  # frames the decoder gave
        self._hw_decoded = 0  # frames of the stream decoded or stood in for, from the start
        # the next frame's time stamp: from the stream's start, where decoding starts there
        self._hw_expect = (self.stream.start_time or 0) if self._start_frame == 0 else None
        self._hw_finished = False  # no more frames will come: end_idx reached or the stream ended
        self._hw_last = None  # the last converted frame: it stands in for frames lost at the end
        self._hw_buf = self._hw_buffer(self.batch_size or max(1, self._end_frame - self._start_frame))
        self._hw_n = 0  # pending frames

    def _hw_complete(self) -> bool:
        return self._hw_finished or bool(self.batch_size and self._hw_n >= self.batch_size)

    def _hw_room(self, k: int) -> None:
        """Room for ``k`` more pending frames (stand-ins may bring more than a batch)."""
        n = self._hw_n
        if n + k > self._hw_buf.shape[0]:
            buf = self._hw_buffer(max(n + k, 2 * self._hw_buf.shape[0]))
            if n:
                with self._hw_on_decoder():
                    buf[:n].copy_(self._hw_buf[:n])
                # the old buffer's block, freed below, waits for that copy before its next use
                self._hw_used_on_decoder(self._hw_buf)
            self._hw_buf = buf

    def _hw_step(self) -> bool:
        """Convert the decoder's next batch into the pending frames; True once a batch is ready."""
        if self._hw_complete():
            return True
        f = self._downsample_factor
        need = self._end_frame - self._current_frame
        if self.batch_size:
            need = min(need, self.batch_size - self._hw_n)
        phase = self._hw_decoded % f
        frames = self._nv.take(min(FRAMES_A_LAUNCH, (f - 1 - phase) + (need - 1) * f + 1))
        self._hw_taken += len(frames)
        if not frames:
            self._hw_stream_end()
            return self._hw_complete()
        slots = self._hw_slots(frames)
        keep = [fr for k, fr in enumerate(slots) if (self._hw_decoded + k) % f == f - 1]
        keep = keep[:self._end_frame - self._current_frame]  # past end_idx: never in a batch
        self._hw_decoded += len(slots)
        if keep:
            self._hw_room(len(keep))
            for a in range(0, len(keep), FRAMES_A_LAUNCH):
                self._hw_convert(keep[a:a + FRAMES_A_LAUNCH], self._hw_n + a, self._hw_buf)
            self._nv.hold(frames)
            self._hw_n += len(keep)
            self._hw_last = self._hw_buf[self._hw_n - 1:self._hw_n]
            self._current_frame += len(keep)
        if self._current_frame >= self._end_frame:
            self._hw_finished = True
        return self._hw_complete()

    def _hw_slots(self, frames: list) -> list:
        """``frames`` with a stand-in (the next frame) for each frame lost before it. The
        decoder's time stamps are the stream's (PyNvVideoCodec 2.2, measured)."""
        step = self._frame_pts
        slots = []
        for fr in frames:
            pts = frame_pts(fr)
            if pts is not None and self._hw_expect is not None and step and pts - self._hw_expect > step // 2:
                lost = list(range(self._hw_expect, pts - step // 2, step))
                self._hw_corrupt(*self._lost_texts(lost, pts))
                slots.extend([fr] * len(lost))
            slots.append(fr)
            self._hw_expect = pts + step if pts is not None and step else None
        return slots

    def _hw_stream_end(self) -> None:
        """The decoder has no more frames: short of the stream's frame count (decoding from the
        start) it lost frames at the end, for which the last frame stands in."""
        self._hw_finished = True
        frames = int(self.stream.frames or 0)
        if self._start_frame == 0 and frames > self._hw_decoded and (self._hw_decoded or self.redo_on_loss):
            lost = frames - self._hw_decoded
            self._hw_corrupt(self._at(self._hw_expect), f"the stream ends after {self._hw_decoded} of its {frames} "
                             f"frames ({_frames_text(self._hw_decoded, frames - 1)} lost)", "the last frame stands in")
            f = self._downsample_factor
            kept = sum(1 for k in range(lost) if (self._hw_decoded + k) % f == f - 1)
            kept = min(kept, self._end_frame - self._current_frame)
            self._hw_decoded = frames
            if kept and self._hw_last is None:  # as CPU decoding: only a kept frame stands in
                raise ValueError(f"{self.path}: corrupt video: no decoded frame to stand in for the lost ones")
            if kept:
                self._hw_room(kept)
                last = self._hw_last
                with self._hw_on_decoder():
                    self._hw_buf[self._hw_n:self._hw_n + kept].copy_(last.expand(kept, *last.shape[1:]))
                self._hw_n += kept
                self._current_frame += kept

    # -- corrupt streams: the words both decoders use ------------------------------------------
    def _corrupt_notice(self, at: str, what: str, then: str) -> str:
        """A corrupt stream (``at``: where, ``_at``): ValueError naming the file and the frame
        (on_corrupt="raise"), else the warning's text."""
        if self._on_corrupt == "raise":
            raise ValueError(f"{self.path}: corrupt video{at}: {what} (on_corrupt='warn' converts it with the "
                             f"decoder's error concealment)")
        return f"{self.path}: corrupt video{at}: {what}; {then}"

    def _lost_texts(self, lost: Sequence[int], pts: int) -> Tuple[str, str, str]:
        """(where, what, then) of the frames stamped ``lost`` that the decoder gave none of,
        the frame stamped ``pts`` standing in for them."""
        first, last = self._stream_index(lost[0]), self._stream_index(lost[-1])
        return (self._at(lost[0]), f"{_frames_text(first, last)} lost (the decoder gave none)",
                f"frame {self._stream_index(pts)} stands in for {'it' if len(lost) == 1 else 'them'}")

    def _hw_corrupt(self, at: str, what: str, then: str) -> None:
        import warnings

        from .loader import CorruptVideoWarning

        if self.redo_on_loss:
            raise FramesLost(f"{self.path}: NVDEC lost frames{at}: {what}")
        warnings.warn(self._corrupt_notice(at, what, then), CorruptVideoWarning, stacklevel=4)

    def _hw_next(self) -> torch.Tensor:
        if self._done:
            raise StopIteration
        try:
            while not self._hw_step():
                pass
        except Exception:
            self._done = True
            raise
        n = self._hw_n
        if n == 0:
            self._done = True
            raise StopIteration
        size = min(n, self.batch_size) if self.batch_size else n
        batch = self._hw_buf[:size]
        # the seed hands out a batch its last frame fills before it sees the stream end, then (an
        # end short of end_idx) what its stride keeps of it; at end_idx it is done
        full = bool(self.batch_size) and n == self.batch_size and self._current_frame < self._end_frame
        if self._hw_finished and n <= size and not full:
            self._done = True
        else:  # the seed keeps a batch's frames from `stride` on (none past its end), then the
            # frames that follow it: those converted past the batch
            skip = min(self.stride, size)
            rest = n - skip
            buf = self._hw_buffer(max(rest, self.batch_size or 1))
            if rest:
                with self._hw_on_decoder():
                    buf[:rest].copy_(self._hw_buf[skip:n])
            self._hw_buf, self._hw_n = buf, rest
        self._hw_caller_waits()
        return batch


def _frames_text(first: int, last: int) -> str:
    return f"frame {first}" if first == last else f"frames {first}..{last}"


def notice_cpu(path: str, reason: str) -> None:
    """The one line a loader prints when it decodes on the CPU though NVDEC was asked for: once
    a process a reason (an episode's six loaders, and every later episode's, give one line)."""
    _notice_once(f"warp-obs: decoding {os.path.basename(os.path.dirname(path)) or path} on the CPU "
                 f"({reason}); other videos that NVDEC cannot open for this reason too", key=reason)
