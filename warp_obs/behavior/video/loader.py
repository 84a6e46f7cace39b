"""``VideoLoader``: the seed's loaders' batch iteration over a video decoded in a background
thread, on the CPU (FFmpeg's frame threads) or on NVDEC (``nvdec.py``), each batch finished by
a subclass (``loaders.py``) on the target device."""

from __future__ import annotations

import collections
import os
import queue
import threading
from typing import Generator, List, Optional, Sequence, Tuple, Union

import av
import numpy as np
import torch

from ... import _torch as tb
from .nvdec import FRAMES_IN_FLIGHT, _bind_primary_context, _cuda_index, hw_frame_planes, open_nvdec
from .resize import _as_slice, nearest_exact_index

_END = object()
DECODERS = ("cpu", "nvdec")


def _check_options(loader: str, args: tuple, kwargs: dict, *, batch_size, stride, downsample_factor,
                   decoder) -> None:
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


class VideoLoader:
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
    - unknown options raise TypeError (the seed ignores them, so a misspelt one went unnoticed).
    """

    def __init__(self, *args, path: str, batch_size: Optional[int] = None, stride: int = 1,
                 output_size: Optional[Tuple[int, int]] = None, start_idx: int = 0,
                 end_idx: Optional[int] = None, start_idx_is_keyframe: bool = False, fps: int = 30,
                 downsample_factor: int = 1, query_timestamps: Optional[Sequence[float]] = None,
                 tolerance_s: float = 1e-4, device: Union[str, torch.device, None] = None,
                 prefetch: Optional[int] = None, decoder: str = "cpu",
                 **kwargs):
        _check_options(type(self).__name__, args, kwargs, batch_size=batch_size, stride=stride,
                       downsample_factor=downsample_factor, decoder=decoder)
        # as the seed: BEHAVIOR names its files with "+" where camera names hold ":"
        self.path = os.fspath(path).replace(":", "+")
        if not os.path.isfile(self.path):
            raise FileNotFoundError(f"video not found: {self.path}")
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self._open(decoder)
        self.batch_size = batch_size
        self.stride = stride
        self.output_size = tuple(output_size) if output_size is not None else None
        self._start_frame = int(start_idx)
        self._end_frame = int(end_idx) if end_idx is not None else int(self.stream.frames)
        self._start_idx_is_keyframe = start_idx_is_keyframe
        self._time_base = self.stream.time_base
        self._fps = fps
        self._downsample_factor = int(downsample_factor)
        self._query = None if query_timestamps is None else [float(t) for t in query_timestamps]
        self._tolerance = float(tolerance_s)
        # decode up to two batches ahead, so a caller that drains several loaders in turn keeps
        # every decoding thread busy (0 = unbounded when the whole video is one batch)
        self._prefetch = prefetch if prefetch is not None else (2 * batch_size if batch_size else 0)
        self._thread = None
        self._queue = None
        self._stop = threading.Event()
        self._frames: List[np.ndarray] = []
        self._inflight: collections.deque = collections.deque()  # NVDEC frames held, in the decoding thread
        self._done = False
        try:
            self._plan_resize()
            self._check_stream()
            self.reset()
        except BaseException:
            self.close()  # a loader that fails its checks holds no file or thread
            raise

    def _open(self, decoder: str) -> None:
        """Open the container: on NVDEC when asked for and possible (else a notice), else on the
        CPU with FFmpeg's frame threads."""
        self.hw = False
        try:
            opened = open_nvdec(self.path, self.device, self._HW_FORMATS,
                                type(self).__name__) if decoder != "cpu" else None
            self.hw = opened is not None
            if self.hw:
                self.container, self._hw_stream = opened
            else:
                self.container = av.open(self.path)
            self.stream = self.container.streams.video[0]
        except (av.error.FFmpegError, IndexError) as exc:
            raise ValueError(f"{self.path}: not a readable video ({exc})") from exc
        if not self.hw:  # the hardware decoder runs on its own
            self.stream.thread_type = "AUTO"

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
    _HW_FORMATS: Tuple[str, ...] = ()  # the NVDEC surface formats a subclass converts on the GPU

    def _hw_planes(self, frame):
        """The frame's luma and chroma planes as torch views of GPU memory, once the decoder's
        copy into the surface is ordered before ``self._hw_stream``'s next work: FFmpeg copies
        on the context's legacy default stream (its CUDA device context has no stream of its
        own), so the loader's stream waits on that stream, on the GPU, rather than the thread
        on a device-wide synchronise, which would also wait for the other decoding threads' and
        the job's kernels."""
        self._hw_stream.wait_stream(torch.cuda.default_stream(self.device))
        return hw_frame_planes(frame, self.device, remember=True)

    def _hw_done(self, frame, out: torch.Tensor):
        """(``out``, the event of its plane kernel queued on ``self._hw_stream``): the frame is
        held until that event has completed, at most ``FRAMES_IN_FLIGHT`` a thread."""
        done = torch.cuda.Event()
        done.record(self._hw_stream)
        self._inflight.append((frame, done))
        while len(self._inflight) > FRAMES_IN_FLIGHT:
            self._inflight.popleft()[1].synchronize()
        return out, done

    def _hw_drain(self) -> None:
        """Release every frame still in flight (the thread's end, or a stop)."""
        if self._inflight:
            self._hw_stream.synchronize()
            self._inflight.clear()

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

    def _cat_hw(self, raw: List[Tuple[torch.Tensor, torch.cuda.Event]]) -> torch.Tensor:
        """The decoding thread's frames (GPU memory from its stream's pool) as one batch, made on
        the caller's stream: their memory is not handed back to the decoding thread until that
        stream is done reading it (a caller iterating under a stream of its own)."""
        stream = torch.cuda.current_stream(self.device)
        frames = []
        for t, done in raw:  # the frame's kernel may still run
            stream.wait_event(done)
            frames.append(t)
        out = torch.cat(frames)
        for t in frames:
            t.record_stream(stream)
        return out

    def _process_single_frame(self, frame: av.VideoFrame) -> torch.Tensor:
        return self._finish([self._decode(frame)])

    # -- decoding thread ----------------------------------------------------------------
    def _frame_index(self, frame) -> Optional[int]:
        if frame.pts is None:
            return None
        return round(float(frame.pts * self._time_base) * self._fps)

    def _seek(self, frame_idx: int):
        pts = int(frame_idx / self._fps / self._time_base)
        self.container.seek(pts, stream=self.stream, backward=True, any_frame=False)

    def _produce(self, q: "queue.Queue", stop: threading.Event):
        try:
            if self.hw:  # FFmpeg and the plane kernels run in torch's context on this thread too
                _bind_primary_context(_cuda_index(self.device))
            if self._query is not None:
                self._produce_queries(q, stop)
                return
            frames = self.container.decode(self.stream)
            if self._start_frame > 0 and not self._start_idx_is_keyframe:
                for frame in frames:
                    idx = self._frame_index(frame)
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
            for frame in frames:
                if stop.is_set():
                    return
                if n % self._downsample_factor == self._downsample_factor - 1:
                    q.put(self._decode(frame))
                n += 1
            self._hw_drain()
            q.put(_END)
        except BaseException as exc:  # handed to the consumer, which raises it
            q.put(exc)
        finally:
            self._hw_drain()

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
            for frame in self.container.decode(self.stream):
                if stop.is_set():
                    return
                if frame.pts is None:
                    continue
                t = float(frame.pts * self._time_base)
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

    def _stop_thread(self):
        if self._thread is not None:
            self._stop.set()
            while self._thread.is_alive():
                try:
                    self._queue.get_nowait()
                except queue.Empty:
                    self._thread.join(timeout=0.01)
            self._thread = None

    def reset(self) -> None:
        """Seek back to ``start_idx`` (or the first query) and restart the decoding thread."""
        self._stop_thread()
        self._stop = threading.Event()
        self._current_frame = self._start_frame
        self._frames = []
        self._done = False
        if self._query is None:
            start = self._start_frame if self._start_idx_is_keyframe else max(0, self._start_frame - 5)
            self._seek(start)
        self._queue = queue.Queue(maxsize=self._prefetch)
        self._thread = threading.Thread(target=self._produce, args=(self._queue, self._stop), daemon=True)
        self._thread.start()

    def _next_raw(self):
        item = self._queue.get()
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
        """Stop the decoding thread and close the file (idempotent)."""
        self._stop_thread()
        self.container.close()

    def __enter__(self) -> "VideoLoader":
        return self

    def __exit__(self, exc_type, exc, tb):
        self.close()
        return None

    def __del__(self):
        try:
            self._stop_thread()
        except Exception:
            pass
