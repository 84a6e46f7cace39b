"""Can torch read NVDEC's frames in place? A check without Warp (for a node where only PyAV
and torch are installed): encode two short streams as BEHAVIOR does (HEVC Main 10 lossless
depth, HEVC Main rgb), make torch's CUDA context, bind it on this thread (driver API), open the
streams with PyAV's CUDA hwaccel (frames kept in GPU memory) under each FFmpeg context option,
and compare the luma read in GPU memory (DLPack, else the plane's device pointer through
CuPy) with the CPU decoder's.

    python -m warp_obs.bench.nvdec_context
"""

from __future__ import annotations

import ctypes
import os
import tempfile
import threading

import av
import numpy as np
import torch

# PyAV turns primary_ctx on for hardware-owned CUDA frames; FFmpeg refuses both (EINVAL)
OTHER = {"current_ctx": "primary_ctx", "primary_ctx": "current_ctx"}


def _write(path: str, depth: bool, n: int = 24, size: int = 240) -> None:
    g = np.random.default_rng(0)
    with av.open(path, "w") as c:
        s = c.add_stream("libx265", rate=30)
        s.width = s.height = size
        s.pix_fmt = "yuv420p10le" if depth else "yuv420p"
        s.options = {"x265-params": ("lossless=1:" if depth else "") + "log-level=none", "preset": "ultrafast"}
        for _ in range(n):
            if depth:
                f = av.VideoFrame.from_ndarray(g.integers(0, 16384, (size, size)).astype(np.uint16), format="gray16le")
            else:
                f = av.VideoFrame.from_ndarray(g.integers(0, 256, (size, size, 3)).astype(np.uint8), format="rgb24")
            for p in s.encode(f):
                c.mux(p)
        for p in s.encode():
            c.mux(p)


def _bind(index: int = 0) -> None:
    cuda = ctypes.CDLL("libcuda.so.1")
    dev, ctx = ctypes.c_int(), ctypes.c_void_p()
    assert cuda.cuDeviceGet(ctypes.byref(dev), index) == 0
    assert cuda.cuDevicePrimaryCtxRetain(ctypes.byref(ctx), dev) == 0
    assert cuda.cuCtxSetCurrent(ctx) == 0


def _luma_cpu(path: str) -> list:
    with av.open(path) as c:
        out = []
        for f in c.decode(video=0):
            item = 2 if "10" in f.format.name else 1
            y = np.frombuffer(f.planes[0], np.uint16 if item == 2 else np.uint8)
            out.append(y.reshape(f.height, -1)[:, : f.width].copy())
        return out


def _luma_gpu(frame) -> tuple[torch.Tensor, str]:
    p = frame.planes[0]
    try:
        t = torch.from_dlpack(p)
        return t, "dlpack"
    except Exception as e:  # PyAV 19.1: 'itsDeviceId'
        how = f"pointer (dlpack: {type(e).__name__}: {e})"
    import cupy

    sw = getattr(frame.sw_format, "name", "")
    item = 2 if sw == "p010le" else 1
    mem = cupy.cuda.UnownedMemory(p.buffer_ptr, p.line_size * frame.height, frame)
    arr = cupy.ndarray((frame.height, p.line_size), cupy.uint8, cupy.cuda.MemoryPointer(mem, 0))
    t = torch.from_dlpack(arr)[:, : frame.width * item]
    return (t.view(torch.int16) if item == 2 else t), how


def check(path: str, ctx: str, thread: bool) -> str:
    from av.codec.hwaccel import HWAccel

    want = _luma_cpu(path)
    result = {}

    def run():
        try:
            _bind()
            acc = HWAccel(device_type="cuda", device="0", allow_software_fallback=False,
                          options={ctx: "1", OTHER[ctx]: "0"},
                          is_hw_owned=True)
            got, how = [], None
            with av.open(path, hwaccel=acc) as c:
                for f in c.decode(video=0):
                    torch.cuda.synchronize()
                    y, how = _luma_gpu(f)
                    got.append(y.clone())
                    fmt = f"{f.format.name}/{getattr(f.sw_format, 'name', None)}"
            torch.cuda.synchronize()
            shift = 6 if want[0].dtype == np.uint16 else 0
            same = len(got) == len(want) and all(
                np.array_equal(g.cpu().numpy().view(w.dtype).astype(np.int64) >> shift, w.astype(np.int64))
                for g, w in zip(got, want))
            result["line"] = f"{len(got)} frames {fmt}, read by {how}, luma equal to the CPU's: {same}"
        except Exception as e:
            result["line"] = f"FAILED {type(e).__name__}: {e}"

    if thread:
        th = threading.Thread(target=run)
        th.start()
        th.join()
    else:
        run()
    return result["line"]


def main() -> None:
    torch.cuda.synchronize()  # torch's context first, as in a job
    tmp = tempfile.mkdtemp(prefix="nvdec-ctx-")
    print("av", av.__version__, "torch", torch.__version__, torch.cuda.get_device_name(), flush=True)
    for kind in ("depth", "rgb"):
        path = os.path.join(tmp, f"{kind}.mp4")
        _write(path, kind == "depth")
        for ctx in ("current_ctx", "primary_ctx"):
            for thread in (False, True):
                print(f"[{kind}] {ctx}{' in a new thread' if thread else ''}: {check(path, ctx, thread)}", flush=True)


if __name__ == "__main__":
    main()
