"""The torch boundary: validation, devices, streams and zero-copy views for the kernels.

Every public function converts its tensors here and nowhere else. Conventions:

- Kernels read and write torch memory in place through ``wp.from_torch`` (no copies).
  Strided inputs are passed with their strides; only a batch flatten that torch cannot
  express as a view (``reshape``) copies, once.
- Outputs are allocated by torch on the input's device.
- On CUDA, kernels are launched on torch's *current* stream of that device, with no host
  synchronisation, so the calls order correctly under ``torch.cuda.stream(s)`` and can be
  captured in a CUDA graph.
- CPU tensors run the same kernels through Warp's CPU backend. The first call of each
  kernel module in a process compiles it (or loads it from Warp's kernel cache, far quicker);
  see ``warmup``.

See docs/design/torch-boundary.md.
"""

from __future__ import annotations

import collections
import contextlib
import ctypes
import math
import os
import sys
import tempfile
import threading
from typing import Iterable, Optional, Sequence, Union

import numpy as np
import torch
import warp as wp

# a library stays quiet: no init banner or per-module load lines (Warp 1.19 knows `quiet`,
# 1.20+ a log level)
wp.config.quiet = True
if hasattr(wp.config, "log_level"):
    wp.config.log_level = getattr(wp, "LOG_WARNING", 30)

_TORCH_TO_WARP = {
    torch.float32: wp.float32,
    torch.float64: wp.float64,
    torch.float16: wp.float16,
    torch.uint8: wp.uint8,
    torch.int16: wp.int16,
    torch.int32: wp.int32,
    torch.int64: wp.int64,
    torch.bool: wp.bool,
}
if hasattr(torch, "uint16"):
    _TORCH_TO_WARP[torch.uint16] = wp.uint16

_initialised = False
_quiet = False


def set_quiet(quiet: bool = True) -> None:
    """Silence Warp's start-up output, every line its native library prints while it
    initialises included. Takes effect at Warp's initialisation. (Its "could not find or load
    the NVIDIA CUDA driver" line is never shown: see ``_init``.)"""
    global _quiet
    _quiet = bool(quiet)
    wp.config.quiet = _quiet


def _writable(folder: str) -> bool:
    try:
        os.makedirs(folder, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=folder):
            return True
    except OSError:
        return False


def _kernel_cache_fallback():
    # Warp caches compiled kernels in ~/.cache/warp (or WARP_CACHE_PATH); with a read-only home
    # every launch would fail with a bare "Read-only file system"
    if wp.config.kernel_cache_dir is not None:
        return
    base = os.environ.get("WARP_CACHE_PATH") or os.path.join(os.path.expanduser("~"), ".cache", "warp")
    if not _writable(base):
        fallback = os.path.join(tempfile.gettempdir(), f"warp-obs-kernel-cache-{os.getuid()}")
        wp.config.kernel_cache_dir = fallback
        if not _quiet:
            print(f"warp-obs: {base} is not writable; Warp's kernel cache is {fallback} "
                  f"(set WARP_CACHE_PATH to choose)", file=sys.stderr)


# What Warp's native library prints at initialisation on every machine without an NVIDIA driver.
# There CPU execution is the expected case, so the line is not shown (it lands in the middle
# of progress bars); a CUDA device asked for later gets an error that quotes it (``wp_device``).
_NO_DRIVER = "Could not find or load the NVIDIA CUDA driver"
_no_cuda_note = ""  # that line, when Warp printed it
_cuda_available = False


def _init():
    global _initialised, _cuda_available
    if not _initialised:
        _kernel_cache_fallback()
        lines = _init_capturing_fd2()
        shown = [line for line in lines if _NO_DRIVER not in line]
        if shown and not _quiet:
            sys.stderr.write("".join(shown))
            sys.stderr.flush()
        _cuda_available = wp.is_cuda_available()
        _initialised = True


def _init_capturing_fd2() -> list:
    """``wp.init()`` with file descriptor 2 captured (Warp's native library prints straight to
    it, past ``sys.stderr``); returns the lines it printed there."""
    global _no_cuda_note
    sys.stderr.flush()
    try:
        saved = os.dup(2)
    except OSError:  # no fd 2 to capture (a daemon): nothing of Warp's can be shown anyway
        wp.init()
        return []
    with tempfile.TemporaryFile() as captured:
        try:
            os.dup2(captured.fileno(), 2)
            wp.init()
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
        captured.seek(0)
        lines = captured.read().decode(errors="replace").splitlines(keepends=True)
    _no_cuda_note = next((line.strip() for line in lines if _NO_DRIVER in line), "")
    return lines


def cuda_index(device: torch.device) -> int:
    """The ordinal of a CUDA device (torch's current one for a bare ``"cuda"``)."""
    return device.index if device.index is not None else torch.cuda.current_device()


def wp_device(device: torch.device) -> str:
    """Warp device string for a torch device (``"cpu"`` or ``"cuda:N"``)."""
    _init()
    if device.type == "cpu":
        if not wp.is_cpu_available():
            # e.g. a CUDA-only Warp install without warp-clang: name the fix, not a NoneType error
            raise RuntimeError("warp-obs got CPU tensors, but this Warp install has no CPU backend "
                               "(warp/bin/warp-clang.so is missing): move the inputs to CUDA or pass device='cuda'")
        return "cpu"
    if device.type == "cuda":
        if not _cuda_available:
            # torch reaches a GPU that Warp cannot (a Warp build without CUDA, no driver it can load)
            raise RuntimeError(f"warp-obs got tensors on {device}, but Warp cannot run on CUDA here"
                               f"{f' ({_no_cuda_note})' if _no_cuda_note else ''}: use CPU tensors or fix "
                               f"the NVIDIA driver install")
        return f"cuda:{cuda_index(device)}"
    raise ValueError(f"device {device} is not supported: warp-obs runs on CPU and CUDA tensors")


class Kept:
    """At most ``size`` values by key, the least recently used dropped first."""

    def __init__(self, size: int, on_drop=None):
        self.size = size
        self.on_drop = on_drop  # called with each value dropped
        self.items: "collections.OrderedDict" = collections.OrderedDict()

    def get(self, key, make):
        """The value kept for ``key``, made by ``make()`` (and kept) the first time; nothing is
        kept when ``make`` raises."""
        value = self.items.get(key)
        if value is None:
            value = self.items[key] = make()
            if len(self.items) > self.size:
                _, dropped = self.items.popitem(last=False)
                if self.on_drop is not None:
                    self.on_drop(dropped)
        else:
            self.items.move_to_end(key)
        return value

    def __len__(self) -> int:
        return len(self.items)


def _device_wide_sync(t: torch.Tensor) -> None:
    # a dropped copy's block returns to the stream that made it, while other streams (episodes in
    # threads) may still have reads of it queued: they finish first
    if t.device.type == "cuda":
        torch.cuda.synchronize(t.device)


# host arrays copied to a device, by value (intrinsics, id tables: the same every call of a
# policy loop); read-only
_HOST_COPIES = Kept(64, on_drop=_device_wide_sync)


def device_copy(array: np.ndarray, device: torch.device, check=None) -> torch.Tensor:
    """``array`` on ``device``, copied once per value and shared (never write to it). A copy
    from pageable memory per call would wait for the stream's queued work each time; the one
    copy is waited for, so any stream may read it. ``check(array)`` runs before a first copy."""
    device = torch.device(device)
    array = np.ascontiguousarray(array)

    def make():
        if check is not None:
            check(array)
        out = torch.from_numpy(array.copy()).to(device)  # never the caller's memory
        if out.device.type == "cuda":
            torch.cuda.current_stream(out.device).synchronize()
        return out

    return _HOST_COPIES.get((str(device), array.dtype.str, array.shape, array.tobytes()), make)


def wp_stream(device: torch.device) -> Optional[wp.Stream]:
    """Warp view of torch's current stream on ``device`` (None on CPU)."""
    if device.type != "cuda":
        return None
    return warp_stream(torch.cuda.current_stream(device))


# one Warp view per torch stream, kept: Warp registers a stream when a view is made and, when
# a view is collected, unregisters it (its event destroyed, its radix-sort scratch freed, for
# every view of that stream). A view per call would free and reallocate FPS's sort scratch on
# every call, and one collected view would unregister the stream under the others.
_STREAMS = Kept(64)


def warp_stream(stream: "torch.cuda.Stream") -> wp.Stream:
    """The Warp view of a torch CUDA stream (the same object for the same stream); it holds
    the torch stream, so the handle stays that stream's."""
    key = (stream.device_index, stream.cuda_stream)
    view = _OWN_VIEWS.get(key)
    if view is not None:
        return view
    return _STREAMS.get(key, lambda: wp.stream_from_torch(stream))


# CUDA ordinal -> its primary context (torch's and Warp's), retained once a process
_CONTEXTS: dict = {}
# (CUDA ordinal, use) -> streams of their own handed back for reuse (never destroyed: a process
# makes only as many as it runs at once). Kept apart by use: torch's caching allocator keeps the
# blocks freed on a stream for that stream, so an episode's stream handed to a decoder (which
# allocates nothing) would strand the episode's cached memory
_FREE_STREAMS: dict = {}
_STREAM_USE: dict = {}  # (ordinal, handle) -> the use it was made for
# (ordinal, handle) -> the one Warp view of a stream of take_stream, kept as long as the stream:
# a second view, once collected, would unregister the stream under the first
_OWN_VIEWS: dict = {}
_STREAMS_LOCK = threading.RLock()  # give_stream may run in a collector's call inside take_stream


def _driver():
    return ctypes.CDLL("libcuda.so.1")


def _check(name: str, err: int) -> None:
    if err != 0:
        raise RuntimeError(f"{name} returned CUDA error {err}")


def primary_context(index: int) -> int:
    """Device ``index``'s primary CUDA context, the one torch and Warp use (so memory made or
    mapped in it is memory their kernels can read), retained through the driver API once a
    process (torch holds the same context for the process's lifetime)."""
    with _STREAMS_LOCK:
        ctx = _CONTEXTS.get(index)
        if ctx is None:
            cuda, dev, handle = _driver(), ctypes.c_int(), ctypes.c_void_p()
            _check("cuDeviceGet", cuda.cuDeviceGet(ctypes.byref(dev), ctypes.c_int(index)))
            _check("cuDevicePrimaryCtxRetain", cuda.cuDevicePrimaryCtxRetain(ctypes.byref(handle), dev))
            ctx = _CONTEXTS[index] = int(handle.value)
    return ctx


STREAM_USES = ("episode", "decoder")


def take_stream(device: torch.device, use: str = "episode") -> "torch.cuda.ExternalStream":
    """A non-blocking CUDA stream on ``device`` that no other holder uses until ``give_stream``;
    ``use`` (``STREAM_USES``) keeps streams of different uses apart.

    torch's own streams come from a small pool shared round robin by every caller, and its
    default stream is the legacy one that every blocking stream synchronises with: work of
    independent holders (episodes in threads, NVDEC decoders) on either would wait on each
    other's."""
    if use not in STREAM_USES:
        raise ValueError(f"use: expected one of {', '.join(map(repr, STREAM_USES))}, got {use!r}")
    index = cuda_index(device)
    with _STREAMS_LOCK:
        free = _FREE_STREAMS.setdefault((index, use), [])
        if free:
            return free.pop()
    _init()
    ctx = primary_context(index)
    cuda, handle, popped = _driver(), ctypes.c_void_p(), ctypes.c_void_p()
    _check("cuCtxPushCurrent", cuda.cuCtxPushCurrent_v2(ctypes.c_void_p(ctx)))
    try:
        _check("cuStreamCreate", cuda.cuStreamCreate(ctypes.byref(handle), ctypes.c_uint(1)))  # CU_STREAM_NON_BLOCKING
    finally:
        cuda.cuCtxPopCurrent_v2(ctypes.byref(popped))
    stream = torch.cuda.ExternalStream(int(handle.value), device=torch.device("cuda", index))
    with _STREAMS_LOCK:
        _OWN_VIEWS[(index, stream.cuda_stream)] = wp.stream_from_torch(stream)
        _STREAM_USE[(index, stream.cuda_stream)] = use
    return stream


def give_stream(stream: "torch.cuda.ExternalStream") -> None:
    """Hand back a stream of ``take_stream`` once the holder's work is queued on it (a later
    holder's work follows it)."""
    with _STREAMS_LOCK:
        key = (stream.device_index, stream.cuda_stream)
        _FREE_STREAMS.setdefault((key[0], _STREAM_USE[key]), []).append(stream)


@contextlib.contextmanager
def stream_of_its_own(device: torch.device):
    """Run the block on a stream of ``take_stream`` (CUDA; nothing on CPU), synchronised at the
    end: a job converting episodes in threads of one process keeps each episode's work off the
    others'."""
    if device.type != "cuda":
        yield None
        return
    stream = take_stream(device, "episode")
    try:
        with torch.cuda.stream(stream):
            yield stream
    finally:
        try:
            stream.synchronize()
        finally:
            give_stream(stream)


# Warp views by what they describe (address, shape, strides, dtypes, device): a view is
# metadata, so an equal key is an equal view. The kept template holds no tensor (it keeps no
# memory alive); each call returns a shallow copy that holds its tensor, as ``from_torch``'s
# view does. A policy loop's or a batch job's tensors come back at the same addresses from
# torch's caching allocator, so a call's views are found, not converted again (see
# docs/design/torch-boundary.md). A plain dict, emptied when full: its get and set are atomic
# under the GIL (writer and decode threads).
_VIEWS: dict = {}
_VIEWS_MAX = 1024


def as_warp(t: torch.Tensor, dtype: Optional[type] = None, name: str = "tensor") -> wp.array:
    """Zero-copy Warp view of ``t`` (it keeps ``t`` alive); ``dtype`` may be a Warp
    vector/matrix type whose length matches the innermost (contiguous) dimension."""
    key = (t.data_ptr(), t.shape, t.stride(), t.dtype, dtype, t.device)
    template = _VIEWS.get(key)
    if template is None:
        _init()
        try:
            if getattr(torch, "uint16", None) is not None and t.dtype == torch.uint16:
                # Warp's torch interop has no uint16 mapping: reinterpret the same bytes
                template = wp.from_torch(t.view(torch.int16), dtype=dtype or wp.uint16, requires_grad=False)
            else:
                # requires_grad=False: Warp would otherwise allocate .grad of a tensor that requires one
                template = wp.from_torch(t, dtype=dtype, requires_grad=False)
        except Exception as exc:  # pragma: no cover - message forwarding
            raise TypeError(f"{name}: cannot view dtype {t.dtype} with shape {tuple(t.shape)} in Warp: {exc}") from exc
        template._tensor = None
        template.__ctype__()  # the kernel-argument descriptor, made once and shared by the copies
        if len(_VIEWS) >= _VIEWS_MAX:
            _VIEWS.clear()
        _VIEWS[key] = template
    view = wp.array.__new__(wp.array)
    view.__dict__.update(template.__dict__)
    view._tensor = t
    return view


def warp_dtype(t: torch.Tensor) -> type:
    return _TORCH_TO_WARP[t.dtype]


# ---------------------------------------------------------------------------------------
# validation
# ---------------------------------------------------------------------------------------

def check_tensor(
    name: str,
    t: object,
    *,
    ndim: int | Sequence[int] | None = None,
    min_ndim: int | None = None,
    dtypes: Iterable[torch.dtype] | None = None,
    floating: bool = False,
    integer: bool = False,
    last_dim: int | None = None,
) -> torch.Tensor:
    """Raise TypeError/ValueError naming ``name`` unless ``t`` fits; returns ``t``."""
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(t).__name__}")
    if t.device.type not in ("cpu", "cuda"):
        raise ValueError(f"{name}: expected a CPU or CUDA tensor, got device {t.device}")
    if t.layout != torch.strided:
        raise TypeError(f"{name}: expected a dense (strided) tensor, got layout {t.layout}")
    if ndim is not None:
        allowed = (ndim,) if isinstance(ndim, int) else tuple(ndim)
        if t.dim() not in allowed:
            want = " or ".join(str(a) for a in allowed)
            raise ValueError(f"{name}: expected {want} dimensions, got shape {tuple(t.shape)}")
    if min_ndim is not None and t.dim() < min_ndim:
        raise ValueError(f"{name}: expected at least {min_ndim} dimensions, got shape {tuple(t.shape)}")
    if dtypes is not None:
        dtypes = tuple(dtypes)
        if t.dtype not in dtypes:
            raise TypeError(f"{name}: expected dtype in {[str(d) for d in dtypes]}, got {t.dtype}")
    if floating and not t.is_floating_point():
        raise TypeError(f"{name}: expected a floating-point tensor, got {t.dtype}")
    if integer and (t.is_floating_point() or t.is_complex() or t.dtype == torch.bool):
        raise TypeError(f"{name}: expected an integer tensor, got {t.dtype}")
    if last_dim is not None and (t.dim() == 0 or t.shape[-1] != last_dim):
        raise ValueError(f"{name}: expected last dimension {last_dim}, got shape {tuple(t.shape)}")
    return t


def check_same_device(reference_name: str, reference: torch.Tensor, **others: torch.Tensor) -> None:
    for name, t in others.items():
        if t.device != reference.device:
            raise ValueError(
                f"{name}: expected device {reference.device} (the device of {reference_name}), got {t.device}"
            )


def check_intrinsics(name: str, K: Union[torch.Tensor, np.ndarray], device: torch.device) -> torch.Tensor:
    """K as a (3, 3) float32 tensor on ``device``. numpy arrays are accepted too. A host K is
    checked and copied once per value (``device_copy``)."""
    if not isinstance(K, torch.Tensor):
        try:
            K = torch.as_tensor(K)
        except Exception as exc:
            raise TypeError(f"{name}: expected a (3, 3) tensor of intrinsics, got {type(K).__name__}") from exc
    if K.shape != (3, 3):
        raise ValueError(f"{name}: expected shape (3, 3), got {tuple(K.shape)}")
    if not K.is_floating_point():
        K = K.to(torch.float32)

    def check(k: np.ndarray) -> None:
        k = k.astype(np.float64)
        scale = float(np.abs(k).max()) if np.isfinite(k).all() else float("nan")
        if not math.isfinite(scale) or abs(float(np.linalg.det(k))) <= 1e-9 * max(scale, 1e-30) ** 3:
            raise ValueError(f"{name}: expected finite, invertible intrinsics, got {k.tolist()}")

    if K.device.type == "cpu":
        return device_copy(K.detach().to(torch.float32).numpy(), device, check)
    if host_checks_allowed(K.device):
        check(K.detach().to("cpu", torch.float64).numpy())
    # all-device inputs stay sync-free while a graph is captured
    return K.to(device=device, dtype=torch.float32).contiguous()


def host_checks_allowed(device: torch.device) -> bool:
    """Whether validation may read values on the host: always for CPU memory; for CUDA memory
    (one synchronisation) except while a CUDA graph is being captured."""
    return device.type != "cuda" or not torch.cuda.is_current_stream_capturing()


def check_range(name: str, pcd_range: Sequence[float]) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in pcd_range)
    except Exception as exc:
        raise TypeError(f"{name}: expected 6 numbers (x_min, x_max, y_min, y_max, z_min, z_max)") from exc
    if len(values) != 6:
        raise ValueError(f"{name}: expected 6 numbers (x_min, x_max, y_min, y_max, z_min, z_max), got {len(values)}")
    if any(math.isnan(v) for v in values):
        raise ValueError(f"{name}: NaN bound in {values}")
    for axis, (lo, hi) in zip("xyz", (values[0:2], values[2:4], values[4:6])):
        if lo > hi:
            raise ValueError(f"{name}: {axis}_min {lo} > {axis}_max {hi}")
    return values


def flatten_batch(t: torch.Tensor, keep: int) -> torch.Tensor:
    """(B, [T], *inner) -> (B*T, *inner) keeping the last ``keep`` dims; a view when torch can."""
    if t.dim() == keep + 1:
        return t  # already (B, *inner): a reshape would only make an equal view
    inner = t.shape[t.dim() - keep:]
    return t.reshape(-1, *inner)
