"""GPU decoding through PyAV's CUDA hwaccel (NVDEC): a container opened in torch's CUDA context
with frames kept in GPU memory, the frames' planes as torch views of that memory, and the
one-line notice a loader prints when it falls back to the CPU. Why it works this way, and what
was measured: docs/design/gpu-decoding.md.
"""

from __future__ import annotations

import functools
import os
import sys
from typing import List, Optional, Tuple

import av
import torch
import warp as wp

from ... import _torch as tb

# NVDEC frames a decoding thread holds while their plane kernels run. A frame (its decoder
# surface) goes back to FFmpeg once its kernel's event has completed, and the batch's stream
# waits on those events, so the thread never blocks on a kernel it has just queued; each frame
# held keeps one surface out of the decoder's pool, so only a few (docs/design/gpu-decoding.md).
FRAMES_IN_FLIGHT = 3

_NOTICES: set = set()
_DLPACK_FAILED = [False]  # set once both DLPack exports have failed in this process


def _cuda_index(device: torch.device) -> int:
    return device.index if device.index is not None else torch.cuda.current_device()


def _hw_accels(device: torch.device):
    """(label, HWAccel maker) to try in turn for NVDEC on ``device``. FFmpeg must decode in the
    CUDA context torch and Warp use (the device's primary context), or their kernels cannot
    read its surfaces. ``current_ctx`` goes first, with the primary context made current by the
    driver API (``_open_on_device``), then ``primary_ctx``. Each names the other off: PyAV
    (19.1) adds ``primary_ctx=1`` to a hardware-owned CUDA HWAccel's options, and FFmpeg
    refuses both at once with EINVAL ("Requested both primary and current CUDA context").
    FFmpeg's ``primary_ctx`` fails with ENOTSUP once torch has made that context (its flags are
    not FFmpeg's CU_CTX_SCHED_BLOCKING_SYNC). A fresh HWAccel for every open: one is bound to
    the codec it was created for."""
    from av.codec.hwaccel import HWAccel

    where = str(_cuda_index(device))
    return [(label, functools.partial(HWAccel, device_type="cuda", device=where, allow_software_fallback=False,
                                      options=options, is_hw_owned=True))
            for label, options in (("current_ctx", {"current_ctx": "1", "primary_ctx": "0"}),
                                   ("primary_ctx", {"primary_ctx": "1", "current_ctx": "0"}))]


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


def _open_on_device(path: str, make_accel, device: torch.device):
    """av.open on NVDEC with ``device``'s primary context current on this thread."""
    with torch.cuda.device(device):
        torch.cuda.synchronize(device)  # torch has made the primary context
        _bind_primary_context(torch.cuda.current_device())
        return av.open(path, hwaccel=make_accel())


def hw_frame_planes(frame, device: torch.device, remember: bool = False) -> List[torch.Tensor]:
    """[Y, UV] of an NVDEC frame (kept in GPU memory) as torch views, no copy: Y (H, W) uint8
    (NV12) or int16 holding P010's ``code << 6`` (P010), UV (ceil(H/2), W) uint8 interleaved
    pairs (NV12; P010: (ceil(H/2), W) int16). Through DLPack where PyAV's export works (torch's
    protocol, else PyAV's capsule with no stream: PyAV refuses a stream and leaves the ordering
    after the decoder's copy to the caller, which ``VideoLoader._hw_planes`` does), else through
    the planes' device pointers and pitches (PyAV 19.1's export fails on CUDA frames).
    ``remember``: skip the exports once they have failed in this process (two exceptions a
    frame otherwise)."""
    from torch.utils import dlpack

    H, W = frame.height, frame.width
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


def open_nvdec(path: str, device: torch.device, formats: Tuple[str, ...], loader: str,
               codec_options: Optional[dict] = None) -> Optional[Tuple[av.container.InputContainer,
                                                                       torch.cuda.Stream]]:
    """``path`` opened on NVDEC (frames stay in GPU memory) and a stream for the plane kernels,
    or None after a one-line notice when that cannot be: CPU device, no plane kernel for this
    loader (``formats``, the surface formats it converts on the GPU, empty), no CUDA hwaccel in
    this FFmpeg, a stream the hardware decoder refuses, or a surface format the kernels don't
    read. The first frame is decoded to check; the checked container is the one returned (the
    loader's seek back to its start flushes the decoder), so each stream's decoder is made once.
    ``codec_options`` (libavcodec's, e.g. the loader's error detection) are set before that
    first decode, which opens the decoder with them.
    """
    reason = None
    if device.type != "cuda":
        reason = f"device {device} is not CUDA"
    elif not formats:
        reason = f"{loader} has no GPU plane kernel"
    else:
        tried = []
        try:
            makers = _hw_accels(device)
        except ImportError as exc:  # a PyAV without hwaccel
            makers = []
            tried.append(f"ImportError: {exc}")
        for label, accel in makers:
            container = None
            try:
                container = _open_on_device(path, accel, device)
                if codec_options:
                    container.streams.video[0].codec_context.options = dict(codec_options)
                frames = container.decode(video=0)
                first = next(frames)
                frames.close()
                fmt = getattr(first.sw_format, "name", None)
                if first.format.name != "cuda" or fmt not in formats:
                    raise ValueError(f"frames come as {first.format.name}/{fmt}, "
                                     f"not cuda/{'|'.join(formats)}")
                hw_frame_planes(first, device)  # the planes can be read on the GPU
                del first  # its surface back to the decoder's pool
                return container, torch.cuda.Stream(device)
            except Exception as exc:  # any failure: the next setting, then the CPU
                if container is not None:
                    container.close()
                tried.append(f"{label}: {type(exc).__name__}: {exc}")
        reason = "; ".join(dict.fromkeys(tried))
    # once a process a reason: an episode's six loaders (and every later episode's) that fail
    # for the same reason give one line, not one each
    _notice_once(f"warp-obs: decoding {os.path.basename(os.path.dirname(path)) or path} on the CPU "
                 f"({reason}); other videos that NVDEC cannot open for this reason too", key=reason)
    return None
