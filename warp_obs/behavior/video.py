"""Video I/O with BEHAVIOR's encodings (PyAV): writers, and loaders with the seed's iteration
semantics that decode in a background thread and finish each batch in a Warp kernel on the
target device.

How BEHAVIOR encodes: rgb libx265 yuv420p; depth libx265 yuv420p10le lossless fed
log-quantized uint16 as gray16le; seg_instance_id libx265 yuv420p fed palette colours as rgb24.
"""

from __future__ import annotations

import collections
import functools
import os
import queue
import sys
import threading
from typing import Dict, Generator, List, Optional, Sequence, Tuple, Union

import av
import numpy as np
import torch
import warp as wp

from .. import _torch as tb
from ..constants import DEPTH_BITS, DEPTH_SHIFT, MAX_DEPTH, MIN_DEPTH
from ..depth import dequantize_depth, quantize_depth
from ..kernels import color as kcolor
from ..kernels import depth as kdepth
from ..segmentation import generate_yuv_palette, palette_to_ids
from .layout import video_path

# ---------------------------------------------------------------------------------------
# writers
# ---------------------------------------------------------------------------------------


def create_video_writer(fpath: str, resolution: Tuple[int, int], codec_name: str = "libx264", rate: int = 30,
                        pix_fmt: str = "yuv420p", stream_options: Optional[dict] = None,
                        context_options: Optional[dict] = None) -> Tuple[av.container.OutputContainer, av.VideoStream]:
    """Open a PyAV container and video stream to write to.

    Parameters
    ----------
    fpath : str, ending in .mp4 or .mkv
    resolution : (height, width)
    codec_name, rate, pix_fmt : encoder, frame rate and pixel format
    stream_options, context_options : dict, optional
        Stream options (e.g. ``{"x265-params": "log-level=none"}``) and codec-context options.

    Returns
    -------
    (av.container.OutputContainer, av.video.stream.VideoStream)
    """
    fpath = os.fspath(fpath)
    if not (fpath.endswith(".mp4") or fpath.endswith(".mkv")):
        raise ValueError(f"fpath: video writer path must end with .mp4 or .mkv, got {fpath!r}")
    if len(resolution) != 2 or min(resolution) <= 0:
        raise ValueError(f"resolution: expected (height, width) > 0, got {resolution!r}")
    container = av.open(fpath, mode="w")
    stream = container.add_stream(codec_name, rate=rate)
    stream.height, stream.width = int(resolution[0]), int(resolution[1])
    stream.pix_fmt = pix_fmt
    if stream_options is not None:
        stream.options = stream_options
    if context_options is not None:
        stream.codec_context.options = context_options
    return container, stream


def _numpy(obs) -> np.ndarray:
    return obs.detach().cpu().numpy() if isinstance(obs, torch.Tensor) else np.asarray(obs)


def _encode(container, stream, frames: np.ndarray, fmt: str):
    for frame in frames:
        for packet in stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format=fmt)):
            container.mux(packet)


def write_video(obs: Union[np.ndarray, torch.Tensor], video_writer: tuple, mode: str = "rgb",
                batch_size: Optional[int] = None, **kwargs) -> None:
    """Encode frames into an open writer (``create_video_writer``); the caller closes it.

    Parameters
    ----------
    obs : (T, H, W, C) uint8 rgb | (T, H, W) float depth in metres | (T, H, W) int instance ids
        numpy or torch.
    video_writer : (container, stream)
    mode : "rgb", "depth" / "depth_linear" (log-quantized with ``bits``, default 14, fed as
        gray16le), "seg" (``seg_ids=``: the ids whose palette colours are written as rgb24) or
        "bbox" (rgb with ``bbox=``, ``instance_mapping=``, ``task_relevant_objects=`` overlays).
    batch_size : int, optional; frames converted per chunk.
    """
    container, stream = video_writer
    T = len(obs)
    batch_size = batch_size or max(T, 1)
    if mode == "rgb":
        for i in range(0, T, batch_size):
            _encode(container, stream, _numpy(obs[i:i + batch_size])[..., :3], "rgb24")
    elif mode in ("depth", "depth_linear"):
        bits = kwargs.get("bits", DEPTH_BITS)
        for i in range(0, T, batch_size):
            q = quantize_depth(_numpy(obs[i:i + batch_size]), kwargs.get("min_depth", MIN_DEPTH),
                               kwargs.get("max_depth", MAX_DEPTH), kwargs.get("shift", DEPTH_SHIFT), bits)
            _encode(container, stream, q, "gray16le")
    elif mode == "seg":
        if "seg_ids" not in kwargs:
            raise ValueError("write_video: mode 'seg' needs seg_ids= (the ids in palette order)")
        seg_ids = _numpy(kwargs["seg_ids"]).astype(np.int64).reshape(-1)
        palette = generate_yuv_palette(len(seg_ids))
        to_index = np.full(int(seg_ids.max()) + 1, -1, dtype=np.int64)
        to_index[seg_ids] = np.arange(len(seg_ids))
        for i in range(0, T, batch_size):
            ids = _numpy(obs[i:i + batch_size]).astype(np.int64)
            if ids.min() < 0 or ids.max() >= len(to_index) or (to_index[ids] < 0).any():
                raise ValueError("obs: seg frames hold ids that are not in seg_ids")
            _encode(container, stream, palette[to_index[ids]], "rgb24")
    elif mode == "bbox":
        from ..viz import overlay_bboxes_with_names

        for key in ("bbox", "instance_mapping", "task_relevant_objects"):
            if key not in kwargs:
                raise ValueError(f"write_video: mode 'bbox' needs {key}=")
        for i in range(0, T, batch_size):
            frames = _numpy(obs[i:i + batch_size])
            drawn = [overlay_bboxes_with_names(f, kwargs["bbox"][i + j], kwargs["instance_mapping"],
                                               kwargs["task_relevant_objects"]) for j, f in enumerate(frames)]
            _encode(container, stream, np.stack(drawn)[..., :3], "rgb24")
    else:
        raise ValueError(f"mode: unsupported video mode {mode!r} (rgb, depth, depth_linear, seg, bbox)")


# ---------------------------------------------------------------------------------------
# loaders
# ---------------------------------------------------------------------------------------


@functools.lru_cache(maxsize=256)
def _nearest_exact_rows(n_in: int, n_out: int) -> np.ndarray:
    x = torch.arange(n_in, dtype=torch.float32).view(1, 1, n_in, 1)
    rows = torch.nn.functional.interpolate(x, size=(n_out, 1), mode="nearest-exact").view(-1).numpy().astype(np.int64)
    rows.flags.writeable = False  # shared by every loader of this size pair
    return rows


def nearest_exact_index(n_in: int, n_out: int) -> np.ndarray:
    """Source indices the seed's loaders read along one axis (``F.interpolate(...,
    mode="nearest-exact")`` of a (1, C, H, W) frame on the CPU).

    torch's CPU kernels compute ``floor(float32((i + 0.5) * float32(in / out)))`` but round
    some upsampling ties differently from that closed form (its 1-D and 2-D kernels disagree
    with each other too), so the table comes from torch's own 2-D kernel, once per size pair:
    it equals what the installed torch gives, ties included.
    """
    if n_in < 1 or n_out < 1:
        raise ValueError(f"nearest_exact_index: sizes must be positive, got {n_in} -> {n_out}")
    return _nearest_exact_rows(int(n_in), int(n_out))


def _as_slice(idx: np.ndarray):
    """``idx`` as a basic slice where it is an arithmetic progression (then numpy copies strided
    rows instead of gathering element by element: a resize by an integer factor), else ``idx``."""
    if len(idx) > 1:
        step = int(idx[1] - idx[0])
        if step > 0 and np.array_equal(idx, idx[0] + step * np.arange(len(idx))):
            return slice(int(idx[0]), int(idx[-1]) + 1, step)
    elif len(idx) == 1:
        return slice(int(idx[0]), int(idx[0]) + 1)
    return idx


_END = object()
DECODERS = ("cpu", "nvdec")
_NOTICES: set = set()


def _hw_accels(device: torch.device):
    """(label, HWAccel maker) to try in turn for NVDEC on ``device``. FFmpeg must decode in the
    CUDA context torch and Warp use (the device's primary context), or their kernels cannot
    read its surfaces. ``current_ctx`` goes first, with the primary context made current by the
    driver API (``_open_on_device``), then ``primary_ctx``. Each names the other off: PyAV
    (19.1) adds ``primary_ctx=1`` to a hardware-owned CUDA HWAccel's options, and FFmpeg
    refuses both at once with EINVAL ("Requested both primary and current CUDA context"), what
    an H100 node gave in sessions 5 and 8 while ``current_ctx`` alone was asked for. FFmpeg's
    ``primary_ctx`` fails with ENOTSUP once torch has made that context (its flags are not
    FFmpeg's CU_CTX_SCHED_BLOCKING_SYNC). A fresh HWAccel for every open: one is bound to the
    codec it was created for."""
    from av.codec.hwaccel import HWAccel

    where = str(_cuda_index(device))
    return [(label, functools.partial(HWAccel, device_type="cuda", device=where, allow_software_fallback=False,
                                      options=options, is_hw_owned=True))
            for label, options in (("current_ctx", {"current_ctx": "1", "primary_ctx": "0"}),
                                   ("primary_ctx", {"primary_ctx": "1", "current_ctx": "0"}))]


def _cuda_index(device: torch.device) -> int:
    return device.index if device.index is not None else torch.cuda.current_device()


def _bind_primary_context(index: int) -> None:
    """Make device ``index``'s primary CUDA context (torch's) current on this thread, through
    the driver API: what FFmpeg's ``current_ctx`` reads with cuCtxGetCurrent."""
    import ctypes

    cuda = ctypes.CDLL("libcuda.so.1")
    dev, ctx = ctypes.c_int(), ctypes.c_void_p()
    for name, call in (("cuDeviceGet", lambda: cuda.cuDeviceGet(ctypes.byref(dev), ctypes.c_int(index))),
                       ("cuDevicePrimaryCtxRetain", lambda: cuda.cuDevicePrimaryCtxRetain(ctypes.byref(ctx), dev)),
                       ("cuCtxSetCurrent", lambda: cuda.cuCtxSetCurrent(ctx))):
        err = call()
        if err != 0:
            raise RuntimeError(f"{name} returned CUDA error {err}")
    # the retain is not released: torch holds the same context for the process's lifetime


# cuda.h's CU_CTX_SCHED_*: how a host thread waits for the GPU in a context
CUDA_SCHED = {"auto": 0x0, "spin": 0x1, "yield": 0x2, "blocking": 0x4}
_SCHED_MASK = 0x7


def set_cuda_sched(index: int, mode: str) -> int:
    """How this process's host threads wait for device ``index``: in its primary context, the
    one torch, Warp and the NVDEC decoders (``current_ctx``) share. ``"auto"`` is the driver's
    default, which spins while a process has fewer contexts than the node has CPUs; a spinning
    wait holds a CPU, and K workers each with six decoding threads waiting on their frames
    spin on more CPUs than a node has. ``"blocking"`` sleeps on an OS primitive instead, as
    FFmpeg's own CUDA contexts do. Works before or after torch has made the context (the
    live context's flags through ``cuCtxSetFlags``). Returns the flags read back."""
    import ctypes

    if mode not in CUDA_SCHED:
        raise ValueError(f"mode (WARP_OBS_CUDA_SCHED): expected one of {sorted(CUDA_SCHED)}, got {mode!r}")
    cuda = ctypes.CDLL("libcuda.so.1")

    def check(name, err):
        if err != 0:
            raise RuntimeError(f"{name} returned CUDA error {err}")

    check("cuInit", cuda.cuInit(0))
    dev, flags, active = ctypes.c_int(), ctypes.c_uint(), ctypes.c_int()
    check("cuDeviceGet", cuda.cuDeviceGet(ctypes.byref(dev), ctypes.c_int(index)))
    check("cuDevicePrimaryCtxGetState", cuda.cuDevicePrimaryCtxGetState(dev, ctypes.byref(flags), ctypes.byref(active)))
    want = (flags.value & ~_SCHED_MASK) | CUDA_SCHED[mode]
    check("cuDevicePrimaryCtxSetFlags_v2", cuda.cuDevicePrimaryCtxSetFlags_v2(dev, ctypes.c_uint(want)))
    if active.value:  # the stored flags reach a live context only through cuCtxSetFlags (CUDA 12.1)
        ctx = ctypes.c_void_p()
        check("cuDevicePrimaryCtxRetain", cuda.cuDevicePrimaryCtxRetain(ctypes.byref(ctx), dev))
        try:
            check("cuCtxPushCurrent_v2", cuda.cuCtxPushCurrent_v2(ctx))
            try:
                check("cuCtxSetFlags", cuda.cuCtxSetFlags(ctypes.c_uint(want)))
                check("cuCtxGetFlags", cuda.cuCtxGetFlags(ctypes.byref(flags)))
            finally:
                cuda.cuCtxPopCurrent_v2(ctypes.byref(ctypes.c_void_p()))
        finally:
            cuda.cuDevicePrimaryCtxRelease_v2(dev)
        return flags.value
    check("cuDevicePrimaryCtxGetState", cuda.cuDevicePrimaryCtxGetState(dev, ctypes.byref(flags), ctypes.byref(active)))
    return flags.value


def apply_cuda_sched(device: torch.device) -> Optional[int]:
    """``set_cuda_sched`` with ``WARP_OBS_CUDA_SCHED`` (unset: the driver's default, untouched)
    on a CUDA ``device``; the flags, or None where nothing was set."""
    mode = os.environ.get("WARP_OBS_CUDA_SCHED")
    if not mode or device.type != "cuda":
        return None
    return set_cuda_sched(_cuda_index(device), mode)


def _open_on_device(path: str, make_accel, device: torch.device):
    """av.open on NVDEC with ``device``'s primary context current on this thread."""
    with torch.cuda.device(device):
        torch.cuda.synchronize(device)  # torch has made the primary context
        _bind_primary_context(torch.cuda.current_device())
        return av.open(path, hwaccel=make_accel())


_DLPACK_FAILED = [False]  # set once both DLPack exports failed in this process (PyAV 19.1's CUDA frames)


def hw_frame_planes(frame, device: torch.device, remember: bool = False) -> List[torch.Tensor]:
    """[Y, UV] of an NVDEC frame (kept in GPU memory) as torch views, no copy: Y (H, W) uint8
    (NV12) or int16 holding P010's ``code << 6`` (P010), UV (ceil(H/2), W) uint8 interleaved
    pairs (NV12; P010: (ceil(H/2), W) int16). Through DLPack where PyAV's export works (torch's
    protocol, else PyAV's capsule with no stream: PyAV refuses a stream and leaves the ordering
    after the decoder's copy to the caller, which ``_hw_planes`` does), else through the planes' device pointers and
    pitches (PyAV 19.1's export failed on CUDA frames in session 5)."""
    from torch.utils import dlpack

    H, W = frame.height, frame.width
    # remember: skip the exports once they have failed in this process (two exceptions a frame)
    exports = () if remember and _DLPACK_FAILED[0] else (torch.from_dlpack,
                                                         lambda p: dlpack.from_dlpack(p.__dlpack__(stream=None)))
    for export in exports:
        try:
            planes = []
            for p in frame.planes[:2]:
                t = export(p)
                t = t.flatten(-2) if t.dim() == 3 else t  # NV12's UV as (h/2, w/2, 2) -> (h/2, w)
                planes.append(t.view(torch.int16) if t.dtype == torch.uint16 else t)
            # PyAV's export gives chroma floor(H / 2) rows: an odd H reads the pointers below
            if (len(planes) == 2 and planes[0].shape == (H, W) and planes[1].shape == ((H + 1) // 2, W)
                    and all(t.device.type == "cuda" and t.device.index == _cuda_index(device) for t in planes)):
                return planes
        except Exception:  # noqa: S110 (the next way reads the same memory)
            pass
    from av.video.plane import VideoPlane

    _DLPACK_FAILED[0] = True
    item = 2 if getattr(frame.sw_format, "name", "") == "p010le" else 1
    wdev = tb.wp_device(device)
    planes = []
    for i, rows in ((0, H), (1, (H + 1) // 2)):
        plane = frame.planes[i] if i < len(frame.planes) else VideoPlane(frame, i)
        pitch = plane.line_size
        if pitch < W * item:
            raise ValueError(f"NVDEC plane {i}: pitch {pitch} bytes is below a row of {W * item}")
        raw = wp.to_torch(wp.array(ptr=plane.buffer_ptr, dtype=wp.uint8, shape=(rows, pitch), device=wdev))
        row = raw[:, : W * item]  # a chroma row holds W / 2 (U, V) pairs: W samples, as a luma row
        planes.append(row.view(torch.int16) if item == 2 else row)
    return planes


def _notice_once(line: str, key: Optional[str] = None) -> None:
    """Print ``line`` to stderr the first time this process meets ``key`` (default: the line)."""
    key = line if key is None else key
    if key not in _NOTICES:
        _NOTICES.add(key)
        print(line, file=sys.stderr, flush=True)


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
        self._inflight: collections.deque = collections.deque()  # hw_inflight's frames, in the decoding thread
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
            self.container = self._open_hw() if decoder != "cpu" else None
            self.hw = self.container is not None
            if not self.hw:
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

    def _open_hw(self):
        """The container opened on NVDEC (frames stay in GPU memory), or None after a one-line
        notice when that cannot be: CPU device, no plane kernel for this loader, no CUDA
        hwaccel in this FFmpeg, a stream the hardware decoder refuses, or a surface format the
        kernels don't read. The first frame is decoded to check."""
        reason = None
        if self.device.type != "cuda":
            reason = f"device {self.device} is not CUDA"
        elif not self._HW_FORMATS:
            reason = f"{type(self).__name__} has no GPU plane kernel"
        else:
            if self.hw_wait not in self.HW_WAITS:  # checked once an open, not every frame
                raise ValueError(f"hw_wait (WARP_OBS_NVDEC_WAIT): expected one of {self.HW_WAITS}, "
                                 f"got {self.hw_wait!r}")
            tried = []
            try:
                makers = _hw_accels(self.device)
            except ImportError as exc:  # a PyAV without hwaccel
                makers = []
                tried.append(f"ImportError: {exc}")
            for label, accel in makers:
                container = None
                try:
                    container = _open_on_device(self.path, accel, self.device)
                    frames = container.decode(video=0)
                    first = next(frames)
                    frames.close()
                    fmt = getattr(first.sw_format, "name", None)
                    if first.format.name != "cuda" or fmt not in self._HW_FORMATS:
                        raise ValueError(f"frames come as {first.format.name}/{fmt}, "
                                         f"not cuda/{'|'.join(self._HW_FORMATS)}")
                    hw_frame_planes(first, self.device)  # the planes can be read on the GPU
                    del first  # its surface back to the decoder's pool
                    self._hw_stream = torch.cuda.Stream(self.device)
                    # the checked container is the loader's: reset() seeks back to the start
                    # (which flushes the decoder), so each stream's decoder is made once
                    return container
                except Exception as exc:  # any failure: the next setting, then the CPU
                    if container is not None:
                        container.close()
                    tried.append(f"{label}: {type(exc).__name__}: {exc}")
            reason = "; ".join(dict.fromkeys(tried))
        # once a process a reason: an episode's six loaders (and every later episode's) that fail
        # for the same reason give one line, not one each
        _notice_once(f"warp-obs: decoding {os.path.basename(os.path.dirname(self.path)) or self.path} on the CPU "
                     f"({reason}); other videos that NVDEC cannot open for this reason too", key=reason)
        return None

    # How a decoding thread orders its kernel after FFmpeg's copy of the decoded picture into the
    # frame's surface. "event": FFmpeg copies on the context's legacy default stream (its CUDA
    # device context has no stream of its own), so the loader's stream waits on an event
    # recorded there, on the GPU; "device": a device-wide synchronise, which also waits for every
    # other thread's and the job's kernels (six decoding threads and the job's FPS contending).
    # WARP_OBS_NVDEC_WAIT overrides it.
    HW_WAITS = ("event", "device")
    hw_wait = os.environ.get("WARP_OBS_NVDEC_WAIT", "event")

    def _hw_planes(self, frame):
        """The frame's luma and chroma planes as torch views of GPU memory, once the decoder's
        copy into the surface is ordered before ``self._hw_stream``'s next work."""
        if self.hw_wait == "device":
            torch.cuda.synchronize(self.device)
        else:
            self._hw_stream.wait_stream(torch.cuda.default_stream(self.device))
        return hw_frame_planes(frame, self.device, remember=self.hw_inflight > 0)

    # NVDEC frames in flight a decoding thread. 0: a synchronise after each frame's plane kernel,
    # then the frame (its decoder surface) goes back to FFmpeg. N > 0 (3, the default): an event
    # a frame instead; a frame is released once its kernel's event has completed, at most N wait,
    # and the consumer's stream waits on the event. H100, session 22: an episode's six streams
    # 1,318 frames/s in all against 1,029 with a synchronise a frame (bench/nvdec_loaders.py, the
    # same warm process), tests/test_nvdec.py passing both ways; the job's timed runs were level
    # (bench/e2e.py, bench/RESULTS.md). WARP_OBS_NVDEC_INFLIGHT overrides it.
    hw_inflight = int(os.environ.get("WARP_OBS_NVDEC_INFLIGHT", "3"))

    def _hw_done(self, frame, out: torch.Tensor):
        """A frame's converted pixels ``out``, its plane kernel queued on ``self._hw_stream``:
        ``out`` once the kernel is done (hw_inflight 0), else (out, the kernel's event)."""
        if self.hw_inflight <= 0:
            self._hw_stream.synchronize()  # the surface goes back to FFmpeg's pool with the frame
            return out
        done = torch.cuda.Event()
        done.record(self._hw_stream)
        self._inflight.append((frame, done))
        while len(self._inflight) > self.hw_inflight:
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

    def _cat_hw(self, raw: List[torch.Tensor]) -> torch.Tensor:
        """The decoding thread's frames (GPU memory from its stream's pool) as one batch, made on
        the caller's stream: their memory is not handed back to the decoding thread until that
        stream is done reading it (a caller iterating under a stream of its own)."""
        stream = torch.cuda.current_stream(self.device)
        frames = []
        for t in raw:
            if isinstance(t, tuple):  # hw_inflight: the frame's kernel may still run
                t, done = t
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


def _episode_video(data_path, task_id, camera_id, demo_id, key) -> str:
    return video_path(data_path, task_id, key, camera_id, str(demo_id))


class RGBVideoLoader(VideoLoader):
    """RGB batches (B, 3, H, W) uint8, equal to the seed's ``to_ndarray("rgb24")`` then
    nearest-exact resize.

    - CPU decoding, batches on the CPU (and frames that are not yuv420p): swscale converts the
      whole frame in the decoding thread, which keeps the resize's pixels.
    - CPU decoding, batches on CUDA: the decoding thread copies only the kept pixels' Y, U and V
      out of a yuv420p frame (0.15 ms a 720 x 720 frame, against 1.0 ms for swscale's rgb24 and
      the pick: the thread's serial work a frame), and a Warp kernel converts the batch on the
      GPU through tables read off swscale's own conversion (``yuv_rgb_tables``): the same bytes.
    - NVDEC (``decoder="nvdec"``): frames stay in GPU memory and the kernel reads the kept
      pixels straight from the NV12 planes, through the same tables.
    """

    _HW_FORMATS = ("nv12",)
    # CPU decoding, batches on a GPU: the kept pixels' planes, converted there. On a CPU device
    # swscale's SIMD conversion in the decoding threads beats the table kernel in the caller's
    # thread (2-core CPU, 300 frames: 176 against 160 episode frames/s), so None (auto) takes
    # the planes on CUDA only; True or False forces one way (tests, bench/e2e.py cpu-swscale)
    cpu_planes: Optional[bool] = None

    def __init__(self, data_path: str, task_id: int, camera_id: str, demo_id: str, *args, **kwargs):
        path = kwargs.pop("path", None) or _episode_video(data_path, task_id, camera_id, demo_id, "rgb")
        super().__init__(*args, path=path, **kwargs)

    def _check_stream(self):
        cc = self.stream.codec_context
        # CPU decoding of yuv420p (BEHAVIOR's rgb videos): the frames' colour settings the tables are for
        wanted = self.device.type == "cuda" if self.cpu_planes is None else self.cpu_planes
        planes = not self.hw and wanted and cc.pix_fmt == "yuv420p"
        self._yuv_key = (int(cc.colorspace), int(cc.color_range)) if planes else None
        if self.hw or self._yuv_key is not None:
            self._luts = [torch.from_numpy(t).to(self.device) for t in yuv_rgb_tables(int(cc.colorspace),
                                                                                       int(cc.color_range))]

    def _decode(self, frame):
        if not self.hw:
            if self._yuv_key is not None and frame.format.name == "yuv420p" \
                    and (int(frame.colorspace), int(frame.color_range)) == self._yuv_key:
                out = np.empty((3, len(self._rows), len(self._cols)), np.uint8)
                for k, plane in enumerate(frame.planes):
                    rows, cols = self._take if k == 0 else self._take_uv
                    out[k] = np.frombuffer(plane, np.uint8).reshape(plane.height, plane.line_size)[rows][:, cols]
                return out, False
            return np.ascontiguousarray(self._pick(frame.to_ndarray(format="rgb24")).transpose(2, 0, 1)), True
        y, uv = self._hw_planes(frame)
        out = torch.empty((1, 3, len(self._rows), len(self._cols)), dtype=torch.uint8, device=self.device)
        rows, cols = self._hw_indices()
        kcolor.launch_nv12_pick_rgb(tb.as_warp(y), tb.as_warp(uv), rows, cols, [tb.as_warp(t) for t in self._luts],
                                    0, tb.as_warp(out), tb.wp_device(self.device),
                                    tb.warp_stream(self._hw_stream))
        return self._hw_done(frame, out)

    def _finish(self, raw):
        if self.hw:
            return self._cat_hw(raw)
        flags = [is_rgb for _, is_rgb in raw]
        frames = torch.from_numpy(np.stack([a for a, _ in raw])).to(self.device)
        if all(flags):
            return frames
        out = torch.empty_like(frames)
        is_rgb = torch.tensor(flags, dtype=torch.int32).to(self.device)
        kcolor.launch_yuv_pick_rgb(tb.as_warp(frames), tb.as_warp(is_rgb), [tb.as_warp(t) for t in self._luts],
                                   tb.as_warp(out), tb.wp_device(self.device), tb.wp_stream(self.device))
        return out


_RGB_TABLES: Dict[tuple, tuple] = {}


def yuv_rgb_tables(colorspace: int = 2, color_range: int = 0) -> tuple:
    """Tables that reproduce swscale's yuv420p -> rgb24 conversion for frames of this
    colorspace and colour range: (R[Y * 256 + V], B[Y * 256 + U], class[U * 256 + V],
    G[class * 256 + Y]). Read off one conversion of a 4096 x 4096 frame that holds every
    (Y, U, V) (about a second, once per process and colour setting)."""
    key = (int(colorspace), int(color_range))
    if key not in _RGB_TABLES:
        u = np.arange(256, dtype=np.uint8)
        uv = np.stack(np.meshgrid(u, u, indexing="ij"), -1).reshape(-1, 2)  # every (U, V) pair
        U = np.repeat(uv[:, 0], 64).reshape(2048, 2048)  # each pair 64 times: 64 x 4 luma values
        V = np.repeat(uv[:, 1], 64).reshape(2048, 2048)
        quarter = np.tile(np.arange(64, dtype=np.uint8), 65536).reshape(2048, 2048)
        Y = np.empty((4096, 4096), np.uint8)
        for dy in (0, 1):
            for dx in (0, 1):
                Y[dy::2, dx::2] = 4 * quarter + 2 * dy + dx
        frame = av.VideoFrame(4096, 4096, "yuv420p")
        frame.colorspace, frame.color_range = key
        for plane, values in zip(frame.planes, (Y, U, V)):
            buf = np.zeros((plane.height, plane.line_size), np.uint8)
            buf[:, :values.shape[1]] = values
            plane.update(buf.tobytes())
        rgb = frame.to_ndarray(format="rgb24")
        Uf = np.repeat(np.repeat(U, 2, 0), 2, 1)
        Vf = np.repeat(np.repeat(V, 2, 0), 2, 1)
        lut_r = np.zeros(65536, np.uint8)
        lut_b = np.zeros(65536, np.uint8)
        lut_r[Y.astype(np.int64) * 256 + Vf] = rgb[..., 0]
        lut_b[Y.astype(np.int64) * 256 + Uf] = rgb[..., 2]
        g = np.zeros((65536, 256), np.uint8)  # (U, V) -> G over Y
        g[Uf.astype(np.int64) * 256 + Vf, Y] = rgb[..., 1]
        shapes, g_class = np.unique(g, axis=0, return_inverse=True)
        _RGB_TABLES[key] = (lut_r, lut_b, g_class.reshape(-1).astype(np.int32),
                            np.ascontiguousarray(shapes).reshape(-1))
    return _RGB_TABLES[key]


_DEPTH_TABLES: Dict[str, np.ndarray] = {}


def luma_bits(pix_fmt: str) -> int:
    """Bits of the first (luma or gray) component of a little-endian planar or gray format,
    the only plane a depth video needs; ValueError for formats the depth loader can't read."""
    try:
        fmt = av.VideoFormat(pix_fmt)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"unknown pixel format {pix_fmt!r}") from exc
    name = fmt.name
    planar_luma = name.startswith(("yuv", "yuvj", "gray")) and not name.endswith("be") and "f" not in name[4:]
    bits = fmt.components[0].bits if fmt.components else 0
    if not planar_luma or not 8 <= bits <= 16 or (bits > 8 and not name.endswith("le")):
        raise ValueError(f"pixel format {pix_fmt}: depth needs a planar YUV or gray format of 8 to 16 "
                         f"bits, little-endian (yuv420p10le, yuv420p12le, gray12le, gray16le, ...)")
    return bits


def gray16_table(pix_fmt: str = "yuv420p10le") -> np.ndarray:
    """What ``frame.reformat(format="gray16le")`` gives for each luma code of ``pix_fmt``
    (2**bits entries: 1,024 for 10-bit, 4,096 for 12-bit, 65,536 for gray16le): the conversion
    depends on the code alone, so one frame holding every code reproduces FFmpeg's conversion
    exactly, limited-range scaling included."""
    if pix_fmt not in _DEPTH_TABLES:
        bits = luma_bits(pix_fmt)
        n = 1 << bits
        W = 256 if n >= 1 << 14 else 64
        frame = av.VideoFrame(W, n // W, pix_fmt)
        dtype = np.uint16 if bits > 8 else np.uint8
        width = frame.planes[0].line_size // np.dtype(dtype).itemsize
        y = np.zeros((n // W, width), dtype=dtype)
        y[:, :W] = np.arange(n, dtype=dtype).reshape(n // W, W)
        frame.planes[0].update(y.tobytes())
        for p in frame.planes[1:]:
            p.update(np.full(p.buffer_size // np.dtype(dtype).itemsize, n // 2, dtype=dtype).tobytes())
        gray = frame.reformat(format="gray16le")
        gw = gray.planes[0].line_size // 2
        _DEPTH_TABLES[pix_fmt] = np.frombuffer(gray.planes[0], np.uint16).reshape(-1, gw)[:, :W].reshape(-1).copy()
    return _DEPTH_TABLES[pix_fmt]


class DepthVideoLoader(VideoLoader):
    """Depth batches (B, H, W) float32 in metres.

    Reads any depth video the seed's ``reformat("gray16le")`` reads: BEHAVIOR's yuv420p10le
    (HEVC Main 10, lossless), 12-bit yuv420p12le / gray12le (HEVC Main 12, as LeRobot writes
    depth), gray16le (FFV1), 8-bit yuv/gray. The decoding thread keeps only the luma codes of
    the nearest-exact pixels; one Warp kernel on ``device`` maps them through a per-code table
    = dequantize_depth(gray16le(code)), so values equal the seed's
    ``dequantize_depth(frame.reformat("gray16le"))`` bit for bit.

    Keyword options: ``min_depth``, ``max_depth``, ``shift`` and ``bits`` (the quantization the
    codes were written with; defaults are the seed's: 0, 10, 3.5 and 14).
    """

    def __init__(self, data_path: str, task_id: int, camera_id: str, demo_id: str, *args, **kwargs):
        self.min_depth = kwargs.pop("min_depth", MIN_DEPTH)
        self.max_depth = kwargs.pop("max_depth", MAX_DEPTH)
        self.shift = kwargs.pop("shift", DEPTH_SHIFT)
        self.bits = kwargs.pop("bits", DEPTH_BITS)
        path = kwargs.pop("path", None) or _episode_video(data_path, task_id, camera_id, demo_id, "depth")
        super().__init__(*args, path=path, **kwargs)

    def _check_stream(self):
        # on NVDEC the codec reports its hardware format: the codes are the 10-bit stream's
        fmt = "yuv420p10le" if self.hw else self.stream.codec_context.pix_fmt
        try:
            self._luma_dtype = np.uint16 if luma_bits(fmt) > 8 else np.uint8
            gray = gray16_table(fmt)
        except ValueError as exc:
            raise ValueError(f"{self.path}: cannot read depth from this video ({exc})") from None
        # the seed decodes gray16le values as codes of `bits` bits: dequantize clips what lies above
        table = dequantize_depth(gray, self.min_depth, self.max_depth, self.shift, self.bits)
        self._table = torch.from_numpy(table.astype(np.float32)).to(self.device)

    _HW_FORMATS = ("p010le",)

    def _decode(self, frame):
        if self.hw:
            (y, _) = self._hw_planes(frame)
            out = torch.empty((1, len(self._rows), len(self._cols)), dtype=torch.float32, device=self.device)
            rows, cols = self._hw_indices()
            kcolor.launch_p010_pick_depth(tb.as_warp(y.view(torch.int16), dtype=wp.uint16), rows, cols, 6,
                                          tb.as_warp(self._table), 0, tb.as_warp(out), tb.wp_device(self.device),
                                          tb.warp_stream(self._hw_stream))
            return self._hw_done(frame, out)
        plane = frame.planes[0]
        item = np.dtype(self._luma_dtype).itemsize
        y = np.frombuffer(plane, dtype=self._luma_dtype).reshape(frame.height, plane.line_size // item)
        return np.ascontiguousarray(self._pick(y), dtype=np.uint16)

    def _finish(self, raw):
        if self.hw:
            return self._cat_hw(raw)
        codes = torch.from_numpy(np.stack(raw).view(np.int16)).to(self.device)
        out = torch.empty(codes.shape, dtype=torch.float32, device=self.device)
        if out.numel():
            kdepth.launch_lookup(tb.as_warp(codes.view(-1), dtype=wp.uint16), tb.as_warp(self._table),
                                 tb.as_warp(out.view(-1)), tb.wp_device(self.device), tb.wp_stream(self.device))
        return out


class SegVideoLoader(VideoLoader):
    """Instance-id batches (B, H, W) int64: the nearest-exact pixels' colours are mapped to
    ``id_list[i]`` of the nearest ``generate_yuv_palette`` colour by a Warp kernel (the seed
    maps every full-size pixel first; picking pixels first gives the same ids, 16x cheaper)."""

    def __init__(self, data_path: str, task_id: int, camera_id: str, demo_id: str, *args, **kwargs):
        id_list = kwargs.pop("id_list", None)
        if id_list is None:
            raise ValueError("id_list must be provided for SegVideoLoader")
        self.id_list = torch.as_tensor(id_list).to(torch.int64).reshape(-1)
        self.palette = generate_yuv_palette(len(self.id_list))
        path = kwargs.pop("path", None) or _episode_video(data_path, task_id, camera_id, demo_id, "seg_instance_id")
        super().__init__(*args, path=path, **kwargs)
        self.id_list = self.id_list.to(self.device)

    def _decode(self, frame):
        return np.ascontiguousarray(self._pick(frame.to_ndarray(format="rgb24")))

    def _finish(self, raw):
        return palette_to_ids(torch.from_numpy(np.stack(raw)).to(self.device), self.id_list, self.palette)


OBS_LOADER_MAP = {
    "rgb": RGBVideoLoader,
    "depth": DepthVideoLoader,  # upstream's alias of depth_linear
    "depth_linear": DepthVideoLoader,
    "seg_instance_id": SegVideoLoader,
}
