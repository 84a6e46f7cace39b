"""PyNvVideoCodec (NVIDIA's own Python binding of NVDEC) on BEHAVIOR's two HEVC encodings,
beside PyAV's CUDA hwaccel (``bench/nvdec_probe.py``): does it open, are its frames in GPU
memory with the 10-bit luma libavcodec's, how fast is one stream, and do an episode's six
streams add up (threads; processes) where PyAV's did not (session 10, H100: six streams in six
threads 441 episode frames/s against 1,330-2,812 frames/s a stream alone).

    python -m warp_obs.bench.pynvc_probe [--frames 240] [--scaling]

PyNvVideoCodec is not a dependency of warp-obs: on the GPU node it comes unpacked from
.gpu-extra/pynvc.tar.xz (``bench/gpu_session.sh``), the 2.2.4 wheel for Python 3.12 less its
FFmpeg sources, samples and duplicate libraries.
"""

from __future__ import annotations

import argparse
import ctypes
import time

import numpy as np
import torch

from .nvdec_probe import (_cpu_luma, _hw_owned_info, scaling, six_in_processes, six_in_threads, six_streams,
                          write_streams)


def _current_context() -> int:
    # torch's primary context, current on this thread once torch has initialised CUDA here
    torch.cuda.synchronize()
    ctx = ctypes.c_void_p()
    rc = ctypes.CDLL("libcuda.so.1").cuCtxGetCurrent(ctypes.byref(ctx))
    if rc != 0:
        raise RuntimeError(f"cuCtxGetCurrent: CUDA error {rc}")
    return int(ctx.value or 0)


def _frame_tensor(frame) -> torch.Tensor:
    # a decoded frame in device memory, zero-copy: DLPack, else its CUDA array interface
    try:
        return torch.from_dlpack(frame)
    except Exception:  # the interface the samples of 2.2.4 document as well
        return torch.as_tensor(frame, device="cuda")


def decode(path: str, keep: bool = False, torch_context: bool = True) -> tuple[dict, list, float]:
    """Decode ``path`` with PyNvVideoCodec into device memory: on torch's primary context and a
    torch stream of its own (``torch_context``), or on the decoder's defaults. Returns facts
    about the frames, the luma planes (cloned, where ``keep``) and the frames a second."""
    import PyNvVideoCodec as nvc

    info = {}
    lumas = []
    n = 0
    t0 = time.perf_counter()
    t1 = t0
    stream = torch.cuda.Stream() if torch_context else None
    ctx = _current_context() if torch_context else 0
    dmx = nvc.CreateDemuxer(filename=path)
    height = None
    with torch.cuda.stream(stream) if stream is not None else torch.cuda.device(0):
        dec = nvc.CreateDecoder(gpuid=0, codec=dmx.GetNvCodecId(), cudacontext=ctx,
                                cudastream=stream.cuda_stream if stream is not None else 0, usedevicememory=True)
        for packet in dmx:
            for f in dec.Decode(packet):
                if n == 0:
                    info["first_frame_s"] = round(time.perf_counter() - t0, 3)
                    t1 = time.perf_counter()
                    info["format"] = str(getattr(f, "format", "?"))
                    info["bit_depth"] = dmx.BitDepth()
                    height = dmx.Height()
                    t = _frame_tensor(f)
                    info["tensor"] = (tuple(t.shape), str(t.dtype), str(t.device))
                if keep:
                    torch.cuda.synchronize()
                    lumas.append(_frame_tensor(f)[:height].clone())
                n += 1
    torch.cuda.synchronize()
    end = time.perf_counter()
    info["frames"] = n
    info["steady_fps"] = round((n - 1) / max(end - t1, 1e-9)) if n > 1 else None
    return info, lumas, n / (end - t0)


def _decode_info(path: str) -> dict:
    return decode(path)[0]


def same_luma(lumas: list, cpu: list) -> bool:
    """Whether NVDEC's luma planes hold libavcodec's codes: P016 holds a 10-bit code << 6 (read
    through an unsigned view of the same bits); 8-bit planes as they are."""
    if len(lumas) != len(cpu):
        return False
    ref = cpu[0]
    for y, c in zip(lumas, cpu):
        g = y.cpu().numpy()
        if ref.dtype == np.uint16:
            g = g.view(np.uint16).astype(np.int64) >> 6
        g = g[: c.shape[0], : c.shape[1]]
        if g.shape != c.shape or not np.array_equal(g.astype(np.int64), c.astype(np.int64)):
            return False
    return True


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--frames", type=int, default=240)
    p.add_argument("--scaling", action="store_true",
                   help="only the scaling: one stream of each size in 1-14 threads, by both NVDEC bindings")
    a = p.parse_args(argv)
    try:
        import PyNvVideoCodec as nvc
    except Exception as e:  # the probe reports, whatever breaks
        print(f"PyNvVideoCodec: not importable here ({type(e).__name__}: {e})", flush=True)
        return
    torch.cuda.synchronize()
    print("PyNvVideoCodec", getattr(nvc, "__version__", "?"), "| GPU", torch.cuda.get_device_name(0), flush=True)
    files = write_streams(a.frames)
    if a.scaling:
        for kind in ("depth", "rgb480"):
            scaling(files[kind], a.frames, f"PyNvVideoCodec, {kind}", _decode_info)
            scaling(files[kind], a.frames, f"PyAV NVDEC hw-owned, {kind}", _hw_owned_info)
        scaling(files["depth"], a.frames, "CPU decoding, depth", _cpu_luma, counts=(1, 2, 4))
        return
    for kind, path in files.items():
        cpu, cpu_fps = _cpu_luma(path)
        print(f"[{kind}] CPU decode (threads AUTO): {cpu_fps:.0f} frames/s", flush=True)
        for torch_context in (True, False):
            label = "torch's context, own stream" if torch_context else "decoder's defaults"
            try:
                info, lumas, _ = decode(path, keep=True, torch_context=torch_context)
                info_alone, _, fps = decode(path, torch_context=torch_context)
            except Exception as e:  # the probe reports, whatever breaks
                print(f"[{kind}] PyNvVideoCodec, {label}: FAILED {type(e).__name__}: {e}", flush=True)
                continue
            print(f"[{kind}] PyNvVideoCodec, {label}: {info}, luma equal to CPU: {same_luma(lumas, cpu)}; "
                  f"decode alone {fps:.0f} frames/s (first frame after {info_alone['first_frame_s']} s, "
                  f"then {info_alone['steady_fps']} frames/s)", flush=True)
    six = six_streams(files)
    six_in_threads(six, a.frames, "PyNvVideoCodec", _decode_info)
    six_in_processes(six, a.frames, "PyNvVideoCodec", _decode_info)


if __name__ == "__main__":
    main()
