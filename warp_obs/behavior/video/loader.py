"""``VideoLoader``: the seed's loaders' batch iteration over a video decoded on the CPU in a
background thread (FFmpeg's frame threads), or on NVDEC (``nvdec.py``), each batch finished by a
subclass (``loaders.py``) on the target device.

Decoding on the CPU, a corrupt stream is never decoded into plausible frames unnoticed: libavcodec's error detection
is on (``DETECT_OPTIONS``: it reports what it would otherwise conceal), frames it flags corrupt
and frames it drops (a gap in the time stamps, a stream that ends short of its frame count) are
caught, and ``on_corrupt`` decides: "raise" (the default) fails naming the file and the frame;
"warn" warns (``CorruptVideoWarning``) and decodes on with libavcodec's error concealment, the
next decoded frame standing in for a lost one. Damage that decodes as valid syntax (HEVC's
entropy-coded data carries no checksum) cannot be told from real data by any decoder. NVDEC
catches lost frames and short streams only: it conceals damage inside a frame and reports nothing.
"""

from __future__ import annotations

import os
import queue
import threading
import warnings
from typing import Generator, Iterator, List, Literal, Optional, Sequence, Tuple, Union

import av
import numpy as np
import torch

from ... import _torch as tb
from ..h5writer import signals_held
from . import nvdec
from .nvdec import _frames_text
from .resize import _as_slice, nearest_exact_index

_END = object()
DECODERS = ("cpu", "nvdec")
ON_CORRUPT = ("raise", "warn")
# libavcodec reports the errors it detects instead of concealing them ("explode"), checks the
# checksums a stream carries ("crccheck": FFV1's slice CRCs, HEVC's picture hash SEI) and hands
# out the frames it flags corrupt (a lost reference) instead of dropping them silently
DETECT_OPTIONS = {"err_detect": "crccheck+bitstream+buffer+explode", "flags": "+output_corrupt"}
# on_corrupt="warn" after a reported error: libavcodec's own concealment (the detecting decoder
# stops at its first error)
CONCEAL_OPTIONS = {"flags": "+output_corrupt"}


class CorruptVideoWarning(UserWarning):
    """A corrupt video decoded with the decoder's error concealment (``on_corrupt="warn"``)."""


class _Handoff(queue.Queue):
    """The decoding thread's queue to the caller. A put waits for room only while the thread is
    not told to stop: a loader closed, reset or collected never leaves its thread blocked on a
    full queue (the wait wakes as soon as a batch is taken; its timeout only bounds how late the
    stop is seen)."""

    def __init__(self, maxsize: int, stop: threading.Event):
        super().__init__(maxsize=maxsize)
        self.stop = stop

    def put(self, item, block=True, timeout=None):
        while not self.stop.is_set():
            try:
                return super().put(item, timeout=0.05)
            except queue.Full:
                pass

    # The caller's side takes items with SIGINT and SIGTERM held (``signals_held``), in steps
    # between which their handlers run: a handler that raises (KeyboardInterrupt, the job's
    # Interrupted) inside the queue's lock would leave the lock held, and the caller's next
    # get, or its close's, would wait on it forever.
    def take(self):
        """The next item, waiting as long as it takes."""
        while True:
            with signals_held():
                try:
                    return super().get(timeout=0.05)
                except queue.Empty:
                    pass

    def take_nowait(self):
        """The next item if there is one (else queue.Empty)."""
        with signals_held():
            return super().get_nowait()


class _Notice:
    """A warning from the decoding thread, raised in the caller's thread in stream order."""

    __slots__ = ("text",)

    def __init__(self, text: str):
        self.text = text


def _check_options(loader: str, args: tuple, kwargs: dict, *, batch_size, stride, downsample_factor,
                   decoder, on_corrupt, output_size, start_idx, end_idx) -> None:
    if batch_size is not None and batch_size < 1:
        raise ValueError(f"batch_size: expected a positive integer or None, got {batch_size}")
    if stride < 1:
        raise ValueError(f"stride: expected a positive integer, got {stride}")
    if downsample_factor < 1:
        raise ValueError(f"downsample_factor: expected a positive integer, got {downsample_factor}")
    # the seed swallows unknown options; a misspelt one (batchsize=...) would then be ignored
    if args:
        raise TypeError(f"{loader}: unexpected positional arguments {args!r} (options are keywords)")
    if kwargs:
        raise TypeError(f"{loader}: unexpected keyword arguments {sorted(kwargs)}")
    if decoder not in DECODERS:
        raise ValueError(f"decoder: expected one of {', '.join(DECODERS)}, got {decoder!r}")
    if not isinstance(on_corrupt, str) or on_corrupt not in ON_CORRUPT:
        raise ValueError(f"on_corrupt: expected one of {', '.join(map(repr, ON_CORRUPT))}, got {on_corrupt!r}")
    if output_size is not None:
        try:
            valid = len(output_size) == 2 and all(int(v) == v and v >= 1 and not isinstance(v, bool)
                                                  for v in output_size)
        except (TypeError, ValueError, OverflowError):
            valid = False
        if not valid:
            raise ValueError(f"output_size: expected (height, width), two positive integers, got {output_size!r}")
    for name, value in (("start_idx", start_idx), ("end_idx", end_idx)):
        try:
            valid = value is None or (not isinstance(value, (bool, str)) and int(value) == value and value >= 0)
        except (TypeError, ValueError, OverflowError):
            valid = False
        if not valid:
            raise ValueError(f"{name}: expected a frame index >= 0, got {value!r}")
    if end_idx is not None and end_idx <= start_idx:
        raise ValueError(f"end_idx: expected a frame after start_idx (end_idx is exclusive), got "
                         f"start_idx={start_idx}, end_idx={end_idx}")


class VideoLoader(nvdec.NvdecIteration):
    """Sequentially load a video in (possibly overlapping) batches.

    Same arguments and iteration as the seed: ``batch_size`` frames a batch (all frames when
    None), consecutive batches start ``stride`` frames apart, ``end_idx`` is exclusive, the start
    is reached by seeking and decoding forward (``start_idx_is_keyframe`` skips that), and
    ``downsample_factor`` keeps every n-th frame. Additions:

    - decoding runs in a background thread (FFmpeg frame threading on), so batches are ready
      while the caller computes;
    - ``query_timestamps`` (seconds): yield the frames nearest these times instead, in the given
      order, raising ValueError when the nearest frame is farther than ``tolerance_s``;
    - ``device``: where batches are finished (dequantized, decoded to ids) and returned;
    - ``decoder="nvdec"``: decode on the GPU's video engines (see ``rgbd_vid_to_pcd``);
    - ``on_corrupt``: what a corrupt stream does (see the module's notes): ``"raise"`` (default)
      ValueError naming the file and the frame; ``"warn"`` a ``CorruptVideoWarning`` each time,
      decoding on with the decoder's error concealment;
    - unknown options raise TypeError (the seed ignores them, so a misspelt one went unnoticed);
      so do an ``output_size`` that is not two positive integers and an ``end_idx`` not after
      ``start_idx``.
    """

    def __init__(self, *args, path: str, batch_size: Optional[int] = None, stride: int = 1,
                 output_size: Optional[Tuple[int, int]] = None, start_idx: int = 0,
                 end_idx: Optional[int] = None, start_idx_is_keyframe: bool = False, fps: int = 30,
                 downsample_factor: int = 1, query_timestamps: Optional[Sequence[float]] = None,
                 tolerance_s: float = 1e-4, device: Union[str, torch.device, None] = None,
                 prefetch: Optional[int] = None, decoder: str = "cpu",
                 on_corrupt: Literal["raise", "warn"] = "raise", **kwargs):
        _check_options(type(self).__name__, args, kwargs, batch_size=batch_size, stride=stride,
                       downsample_factor=downsample_factor, decoder=decoder, on_corrupt=on_corrupt,
                       output_size=output_size, start_idx=start_idx, end_idx=end_idx)
        # as the seed: BEHAVIOR names its files with "+" where camera names hold ":"
        self.path = os.fspath(path).replace(":", "+")
        if not os.path.isfile(self.path):
            raise FileNotFoundError(f"video not found: {self.path}")
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self._on_corrupt = on_corrupt
        self._decoder = decoder
        self._concealing = False  # decoding with CONCEAL_OPTIONS (on_corrupt="warn", after an error)
        self._seek_pts = 0  # where the decoding thread's container was sought to
        self._query = None if query_timestamps is None else [float(t) for t in query_timestamps]
        self._open(decoder)
        self.batch_size = batch_size
        self.stride = stride
        self.output_size = tuple(int(v) for v in output_size) if output_size is not None else None
        self._start_frame = int(start_idx)
        self._end_frame = int(end_idx) if end_idx is not None else int(self.stream.frames)
        self._start_idx_is_keyframe = start_idx_is_keyframe
        self._fps = fps
        self._downsample_factor = int(downsample_factor)
        self._tolerance = float(tolerance_s)
        # decode up to two batches ahead, so a caller that drains several loaders in turn keeps
        # every decoding thread busy (0 = unbounded when the whole video is one batch)
        self._prefetch = prefetch if prefetch is not None else (2 * batch_size if batch_size else 0)
        self._thread = None
        self._queue = None
        self._stop = threading.Event()
        self._frames: List[np.ndarray] = []
        self._done = False
        try:
            self._plan_resize()
            self._check_stream()
            self.reset()
        except BaseException:
            self.close()  # a loader that fails its checks holds no file or thread
            raise

    def _open(self, decoder: str) -> None:
        """Open the container (its metadata; and the frames, decoding on the CPU with FFmpeg's
        frame threads and libavcodec's error detection, ``DETECT_OPTIONS``). ``decoder="nvdec"``
        decodes on NVDEC where it can (``_nvdec_refusal``), else on the CPU after a notice."""
        try:
            self.container = av.open(self.path)
            self.stream = self.container.streams.video[0]
        except (av.error.FFmpegError, IndexError) as exc:
            raise ValueError(f"{self.path}: not a readable video ({exc})") from exc
        reason = self._nvdec_refusal() if decoder == "nvdec" else None
        self.hw = decoder == "nvdec" and reason is None
        self._hw_opened = False  # a decoder of this video has opened on NVDEC
        if reason is not None:
            nvdec.notice_cpu(self.path, reason)
        self.stream.thread_type = "AUTO"
        self.stream.codec_context.options = dict(DETECT_OPTIONS)
        self._time_base = self.stream.time_base
        rate = self.stream.average_rate or self.stream.guessed_rate
        # a frame's length in time-base units where the container gives none
        self._frame_pts = round(1 / (rate * self._time_base)) if rate else None
        self._rate = float(rate) if rate else None

    def _plan_resize(self) -> None:
        """The rows and columns nearest-exact resizing keeps (torch's own choice, see
        ``nearest_exact_index``)."""
        H, W = self.stream.height, self.stream.width
        oh, ow = self.output_size if self.output_size is not None else (H, W)
        self._rows, self._cols = nearest_exact_index(H, oh), nearest_exact_index(W, ow)
        self._take = (_as_slice(self._rows), _as_slice(self._cols))
        # chroma of 4:2:0 frames: each kept pixel's 2 x 2 block
        self._take_uv = (_as_slice(self._rows // 2), _as_slice(self._cols // 2))

    # -- GPU decoding ---------------------------------------------------------------------
    # the pixel formats a subclass converts from NVDEC's frames (NV12 from yuv420p, P016 from
    # yuv420p10le); none: it decodes on the CPU
    _HW_FORMATS: Tuple[str, ...] = ()

    def _nvdec_refusal(self) -> Optional[str]:
        """Why this video decodes on the CPU though NVDEC was asked for (None: it need not)."""
        reason = nvdec.unavailable(self.device)
        if reason is None and not self._HW_FORMATS:
            reason = f"{type(self).__name__} has no GPU conversion"
        elif reason is None and self._query is not None:
            reason = "query_timestamps reads frames by time, which the NVDEC path does not"
        elif reason is None and not self.stream.frames:
            reason = "the container gives no frame count, which the NVDEC path ends by"
        elif reason is None and (self.stream.codec_context.name not in nvdec.CODECS
                                 or self.stream.codec_context.pix_fmt not in self._HW_FORMATS):
            reason = (f"{self.stream.codec_context.name} {self.stream.codec_context.pix_fmt} video, not "
                      f"{'/'.join(nvdec.CODECS)} {'/'.join(self._HW_FORMATS)}")
        return reason

    def _hw_indices(self):
        if not hasattr(self, "_hw_rows"):
            self._hw_rows = torch.from_numpy(self._rows.astype(np.int32)).to(self.device)
            self._hw_cols = torch.from_numpy(self._cols.astype(np.int32)).to(self.device)
        return tb.as_warp(self._hw_rows), tb.as_warp(self._hw_cols)

    # -- subclass hooks -----------------------------------------------------------------
    def _check_stream(self):
        pass

    def _decode(self, frame: av.VideoFrame) -> np.ndarray:
        """Per frame, in the decoding thread: the raw resized array (cheap numpy work only)."""
        raise NotImplementedError("Subclasses must implement this method")

    def _finish(self, raw: List) -> torch.Tensor:
        """Per batch, in the caller: the n frames ``_decode`` gave -> the batch tensor on ``device``."""
        raise NotImplementedError("Subclasses must implement this method")

    def _pick(self, image: np.ndarray) -> np.ndarray:
        """The nearest-exact pixels of an (H, W, ...) image at ``output_size``."""
        return image[self._take[0]][:, self._take[1]]

    def _process_single_frame(self, frame: av.VideoFrame) -> torch.Tensor:
        return self._finish([self._decode(frame)])

    # -- decoding thread ----------------------------------------------------------------
    def _frame_index(self, frame) -> Optional[int]:
        return self._pts_index(frame.pts)

    def _pts_index(self, pts) -> Optional[int]:
        # the seed's frame number of a time stamp: at the loader's fps
        if pts is None:
            return None
        return round(float(pts * self._time_base) * self._fps)

    def _stream_index(self, pts) -> Optional[int]:
        """The frame number a time stamp has in the stream (its own frame rate): what a message
        names."""
        if pts is None:
            return None
        start = self.stream.start_time or 0
        return round(float((pts - start) * self._time_base) * (self._rate or self._fps))

    def _seek(self, frame_idx: int):
        pts = int(frame_idx / self._fps / self._time_base)
        self._seek_pts = pts
        self.container.seek(pts, stream=self.stream, backward=True, any_frame=False)

    def _at(self, pts, last_pts=None) -> str:
        """Where in the stream: " at frame i", or " in frames i..j" up to ``last_pts``."""
        first, last = self._stream_index(pts), self._stream_index(last_pts)
        if first is None:
            return ""
        return f" at frame {first}" if last is None or last <= first else f" in frames {first}..{last}"

    def _corrupt(self, q: "queue.Queue", at: str, what: str, then: str) -> None:
        """A corrupt stream (``at``: where, ``_at``): ValueError naming the file and the frame
        (on_corrupt="raise"), else a warning queued ahead of the frames that follow."""
        q.put(_Notice(self._corrupt_notice(at, what, then)))

    def _conceal_from(self, pts) -> Iterator:
        """Packets of a decoder with libavcodec's error concealment (``CONCEAL_OPTIONS``), from
        the keyframe at or before ``pts``: on_corrupt="warn" after the detecting decoder
        reported an error (it gives no frame after one). The caller drops what it has given."""
        old = self.container
        self.container = av.open(self.path)
        old.close()
        self.stream = self.container.streams.video[0]
        self.stream.thread_type = "AUTO"
        self.stream.codec_context.options = dict(CONCEAL_OPTIONS)
        self._concealing = True
        self.container.seek(int(pts), stream=self.stream, backward=True, any_frame=False)
        return iter(self.container.demux(self.stream))

    def _decoded(self, q: "queue.Queue", from_start: bool) -> Iterator[Tuple[Optional[av.VideoFrame], Optional[int]]]:
        """(frame, pts) in display order from where the container was sought, ``pts`` the time
        stamp of the frame it is or stands for. Every sign of a corrupt stream goes to
        ``_corrupt``: a decoding error, a frame or packet flagged corrupt, a gap in the time
        stamps (frames the decoder dropped) and, decoding ``from_start``, a first frame later
        than the stream's start or fewer frames than the container holds. With
        on_corrupt="warn" decoding goes on: after an error with libavcodec's concealment
        (``_conceal_from``), a lost frame stood in for by the next one, or at the end (frame
        None) by the last one the caller has."""
        packets = iter(self.container.demux(self.stream))
        expect = self.stream.start_time if from_start else None  # the next frame's time stamp
        skip_below = None  # frames before this were given before a reopening
        given = discarded = 0
        flagged = False  # in a run of frames flagged corrupt (one warning a run)
        step = self._frame_pts
        # the latest time stamp sent to the decoder: an error it reports (frame threads report
        # it a few packets late) lies in a frame between the next one due and this one
        sent = None
        while True:
            try:
                packet = next(packets)
            except StopIteration:
                break
            except av.error.FFmpegError as exc:  # the container itself: nothing to read past
                self._unreadable(expect, exc)
            if packet.is_discard:
                discarded += 1
            if packet.is_corrupt:
                self._corrupt(q, self._at(packet.pts), "the container flags this frame's packet corrupt",
                              "decoded as it is")
            if packet.pts is not None:
                sent = packet.pts if sent is None else max(sent, packet.pts)
            try:
                decoded = packet.decode()
            except av.error.FFmpegError as exc:
                at = self._at(expect, sent) if expect is not None else self._at(sent)
                if self._concealing:
                    self._corrupt(q, at, f"the decoder failed ({exc})", "decoding goes on")
                    continue
                self._corrupt(q, at, f"the decoder failed ({exc})",
                              "decoding goes on with the decoder's error concealment")
                packets = self._conceal_from(expect if expect is not None else self._seek_pts)
                skip_below = expect
                continue
            for frame in decoded:
                pts = frame.pts
                if pts is None:
                    yield frame, None
                    continue
                if skip_below is not None and pts < skip_below:
                    continue
                dur = frame.duration or step
                if expect is not None and dur and pts - expect > dur // 2:
                    lost = list(range(expect, pts - dur // 2, dur))
                    self._corrupt(q, *self._lost_texts(lost, pts))
                    for t in lost:
                        given += 1
                        yield frame, t
                if frame.is_corrupt:
                    if not flagged:
                        self._corrupt(q, self._at(pts), "the decoder flags this frame corrupt (it references a "
                                      "lost or damaged frame)", "kept as the decoder concealed it, as are the flagged "
                                      "frames right after it")
                    flagged = True
                else:
                    flagged = False
                given += 1
                yield frame, pts
                expect = pts + dur if dur else None
        frames = self.stream.frames - discarded
        if from_start and frames > given and given:
            lost = frames - given
            first = self._stream_index(expect) if expect is not None else given
            self._corrupt(q, self._at(expect), f"the stream ends after {given} of its {frames} frames "
                          f"({_frames_text(first, first + lost - 1)} lost)", "the last frame stands in")
            for i in range(lost):
                yield None, (expect + i * step if expect is not None and step else None)

    def _unreadable(self, pts, exc) -> None:
        # the container cannot be read past this point: nothing to decode on, in either mode
        raise ValueError(f"{self.path}: corrupt video{self._at(pts)}: the file cannot be read on ({exc})") from exc

    def _produce(self, q: "queue.Queue", stop: threading.Event):
        try:
            if self._query is not None:
                self._produce_queries(q, stop)
                return
            frames = self._decoded(q, from_start=self._seek_pts == 0)
            if self._start_frame > 0 and not self._start_idx_is_keyframe:
                for _frame, pts in frames:
                    idx = self._pts_index(pts)
                    if idx is None:
                        continue
                    if idx == self._start_frame - 1:
                        break
                    if idx > self._start_frame - 1:
                        raise ValueError(f"Start frame {self._start_frame} is beyond the video length. "
                                         f"Current frame: {idx}")
                else:
                    raise ValueError(f"Start frame {self._start_frame} is beyond the video length of {self.path}")
            n = 0
            last = None  # the last frame queued: it stands in for frames lost at the end
            for frame, _ in frames:
                if stop.is_set():
                    return
                if n % self._downsample_factor == self._downsample_factor - 1:
                    if frame is not None:
                        last = self._decode(frame)
                    if last is None:
                        raise ValueError(f"{self.path}: corrupt video: no decoded frame to stand in for the lost ones")
                    q.put(last)
                n += 1
            q.put(_END)
        except BaseException as exc:  # handed to the consumer, which raises it
            q.put(exc)

    def _produce_queries(self, q, stop):
        times = self._query
        order = sorted(range(len(times)), key=lambda i: times[i])
        results = [None] * len(times)

        def take(i, t, frame):
            err = abs(t - times[i])
            if err > self._tolerance:
                raise ValueError(f"{self.path}: no frame within tolerance_s={self._tolerance} of "
                                 f"t={times[i]:.6f}s (nearest is {err:.6f}s away)")
            results[i] = self._decode(frame)

        k, prev = 0, None
        if order:
            self._seek(max(0, int(np.floor(times[order[0]] * self._fps)) - 1))
            for frame, pts in self._decoded(q, from_start=False):
                if stop.is_set():
                    return
                if frame is None or pts is None:
                    continue
                t = float(pts * self._time_base)
                while k < len(order) and times[order[k]] <= t:
                    target = times[order[k]]
                    if prev is not None and abs(prev[0] - target) < abs(t - target):
                        take(order[k], *prev)
                    else:
                        take(order[k], t, frame)
                    k += 1
                if k == len(order):
                    break
                prev = (t, frame)
            while k < len(order):  # past the last frame: the last frame is the nearest
                if prev is None:
                    raise ValueError(f"{self.path}: no frames to answer t={times[order[k]]:.6f}s")
                take(order[k], *prev)
                k += 1
        for r in results:
            q.put(r)
        q.put(_END)

    def _stop_thread(self, wait: bool = True):
        """Tell the decoding thread to stop and drop what it queued; ``wait``: until it has
        ended (``close``, ``reset``), not from ``__del__``, which the garbage collector may run
        in any thread at any point, where waiting for another thread can deadlock."""
        if self._thread is not None:
            self._stop.set()
            while True:
                try:
                    self._queue.take_nowait()
                except queue.Empty:
                    if not wait or not self._thread.is_alive():
                        break
                    self._thread.join(timeout=0.01)
            self._thread = None

    def reset(self) -> None:
        """Seek back to ``start_idx`` (or the first query) and restart the decoding thread (on
        NVDEC: the decoder)."""
        self._stop_thread()
        self._current_frame = self._start_frame
        self._done = False
        if self.hw:
            if self._nv is not None and self._hw_taken == 0:
                return  # the decoder made by the loader's first reset, nothing taken from it yet
            if self._start_frame >= self.stream.frames:
                raise ValueError(f"Start frame {self._start_frame} is beyond the video length of {self.path}")
            try:
                self._hw_reset()
                return
            except ValueError as exc:
                if self._hw_opened:  # it decoded this video before: not a matter of the hardware
                    raise
                # one line a reason, not one a video: the binding's words, without the path
                nvdec.notice_cpu(self.path, f"NVDEC cannot decode it: {exc.__cause__ or exc}")
                self.hw = False
            finally:
                self._hw_opened = self._hw_opened or self.hw
        if self._concealing:  # a new pass detects errors again
            self.container.close()
            self._open(self._decoder)
            self._concealing = False
        self._stop = threading.Event()
        self._current_frame = self._start_frame
        self._frames = []
        self._done = False
        if self._query is None:
            start = self._start_frame if self._start_idx_is_keyframe else max(0, self._start_frame - 5)
            self._seek(start)
        self._queue = _Handoff(self._prefetch, self._stop)
        self._thread = threading.Thread(target=self._produce, args=(self._queue, self._stop), daemon=True)
        self._thread.start()

    def _next_raw(self):
        item = self._queue.take()
        while isinstance(item, _Notice):
            warnings.warn(item.text, CorruptVideoWarning, stacklevel=3)
            item = self._queue.take()
        if item is _END:
            raise StopIteration
        if isinstance(item, BaseException):
            if isinstance(item, av.error.FFmpegError):
                raise ValueError(f"{self.path}: corrupt or truncated video ({item})") from item
            raise item
        return item

    # -- iteration (the seed's state machine) ---------------------------------------------
    def __iter__(self) -> Generator[torch.Tensor, None, None]:
        self.reset()
        return self

    def __next__(self) -> torch.Tensor:
        if self.hw:
            return self._hw_next()
        if self._done:
            raise StopIteration
        try:
            while True:
                self._frames.append(self._next_raw())
                self._current_frame += 1
                if self._query is None and self._current_frame == self._end_frame:
                    self._done = True
                if (self.batch_size and len(self._frames) == self.batch_size) or self._done:
                    batch = self._finish(self._frames)
                    self._frames = self._frames[self.stride:]
                    return batch
        except StopIteration:
            self._done = True
            if self._frames:
                batch = self._finish(self._frames)
                self._frames = []
                return batch
            raise
        except Exception:
            self._done = True
            raise

    @property
    def frames(self) -> torch.Tensor:
        """All frames at once (only without ``batch_size``)."""
        if self.batch_size:
            raise ValueError("Cannot get all frames at once when batch_size is set")
        return next(iter(self))

    def close(self) -> None:
        """Stop the decoding thread (NVDEC: the decoder) and close the file (idempotent)."""
        self._stop_thread()
        self._hw_close()
        self.container.close()

    def __enter__(self) -> "VideoLoader":
        return self

    def __exit__(self, exc_type, exc, tb):
        self.close()
        return None

    def __del__(self):
        try:
            self._stop_thread(wait=False)
            # a loader dropped unclosed, collected in whatever thread at whatever moment: its
            # decoder is ended, not kept idle for the next video
            self._hw_close(pool=False)
        except Exception:
            pass
