"""What PyAV's CUDA hardware decoding gives on this machine, for BEHAVIOR's two HEVC encodings:
does the decoder open, do frames stay on the GPU (``is_hw_owned``), what do their planes export
through DLPack, is the 10-bit luma the same as libavcodec's CPU decode, and how fast is each path
(frames/s, one stream, and six streams in threads as an episode decodes, and in processes: one
CUDA context and decoding thread each). Each rate is given with the time to the first frame
(opening the decoder) apart from the steady rate after it, so that a slow open is not read as
slow decoding.

    python -m warp_obs.bench.nvdec_probe [--frames 240]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import tempfile
import threading
import time

import av
import numpy as np
import torch

# PyAV turns primary_ctx on for hardware-owned CUDA frames; FFmpeg refuses both (EINVAL)
OTHER = {"current_ctx": "primary_ctx", "primary_ctx": "current_ctx"}


def _write(path: str, kind: str, frames: int, size: int) -> None:
    g = np.random.default_rng(0)
    yy, xx = np.mgrid[0:size, 0:size]
    with av.open(path, mode="w") as c:
        s = c.add_stream("libx265", rate=30)
        s.width = s.height = size
        if kind == "depth":
            s.pix_fmt = "yuv420p10le"
            s.options = {"x265-params": "lossless=1:log-level=none", "preset": "ultrafast"}
        else:
            s.pix_fmt = "yuv420p"
            s.options = {"x265-params": "log-level=none", "preset": "ultrafast"}
        for t in range(frames):
            if kind == "depth":
                # smooth 14-bit codes with some noise, as log-quantized depth looks
                img = (8000 + 6000 * np.sin((xx + 3 * t) / 40.0) * np.cos(yy / 55.0)
                       + g.integers(0, 40, (size, size))).clip(0, 16383).astype(np.uint16)
                f = av.VideoFrame.from_ndarray(img, format="gray16le")
            else:
                img = np.stack([(xx + t) % 256, (yy * 2) % 256, ((xx + yy) // 2 + 5 * t) % 256], -1)
                img = (img + g.integers(0, 30, img.shape)).clip(0, 255).astype(np.uint8)
                f = av.VideoFrame.from_ndarray(img, format="rgb24")
            for p in s.encode(f):
                c.mux(p)
        for p in s.encode():
            c.mux(p)


def _cpu_luma(path: str) -> tuple[list[np.ndarray], float]:
    out = []
    t0 = time.perf_counter()
    with av.open(path) as c:
        s = c.streams.video[0]
        s.thread_type = "AUTO"
        for f in c.decode(s):
            out.append(np.frombuffer(f.planes[0], np.uint16 if "10" in f.format.name else np.uint8)
                       .reshape(f.height, -1)[:, : f.width].copy())
    return out, len(out) / (time.perf_counter() - t0)


def _hw_decode(path: str, hw_owned: bool, keep: bool, ctx: str = "current_ctx"):
    from av.codec.hwaccel import HWAccel

    from warp_obs.behavior.video import _open_on_device, hw_frame_planes

    # the loaders' settings: FFmpeg on torch's (primary) CUDA context, made current here
    def acc():
        return HWAccel(device_type="cuda", device="0", allow_software_fallback=False,
                       options={ctx: "1", OTHER[ctx]: "0"},
                       is_hw_owned=hw_owned)

    info = {}
    lumas = []
    n = 0
    dev = torch.device("cuda")
    t0 = time.perf_counter()
    with _open_on_device(path, acc, dev) as c:
        s = c.streams.video[0]
        for f in c.decode(s):
            if n == 0:
                info["first_frame_s"] = round(time.perf_counter() - t0, 3)
                t1 = time.perf_counter()
                info["format"] = f.format.name
                info["sw_format"] = getattr(getattr(f, "sw_format", None), "name", None)
                info["planes"] = len(f.planes)
                info["codec"] = s.codec_context.name
                if hw_owned:
                    try:
                        torch.from_dlpack(f.planes[0])
                        info["dlpack"] = "ok"
                    except Exception as e:  # the loaders read the planes' pointers instead
                        info["dlpack"] = f"{type(e).__name__}: {e}"
                    y, uv = hw_frame_planes(f, dev)
                    info["plane0"] = (tuple(y.shape), str(y.dtype), str(y.device), y.stride())
                    info["plane1"] = (tuple(uv.shape), str(uv.dtype), str(uv.device))
            if keep:
                if hw_owned:
                    torch.cuda.synchronize()
                    y = hw_frame_planes(f, dev)[0]
                    lumas.append(y.clone())
                else:
                    lumas.append(f.to_ndarray() if f.format.name != "p010le" else None)
            n += 1
    if hw_owned:
        torch.cuda.synchronize()
    end = time.perf_counter()
    info["steady_fps"] = round((n - 1) / max(end - t1, 1e-9)) if n > 1 else None
    return info, lumas, n / (end - t0)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--frames", type=int, default=240)
    a = p.parse_args(argv)
    from av.codec.hwaccel import hwdevices_available

    # as in a job: torch has made the device's primary context before any video is opened
    torch.cuda.synchronize()

    print("av", av.__version__, "| hw devices:", hwdevices_available(), "| cuvid decoders:",
          sorted(c for c in av.codecs_available if "cuvid" in c or "nvdec" in c))
    files = write_streams(a.frames)
    for kind, path in files.items():
        cpu, cpu_fps = _cpu_luma(path)
        print(f"[{kind}] CPU decode (threads AUTO): {cpu_fps:.0f} frames/s", flush=True)
        for owned, ctx in ((True, "current_ctx"), (True, "primary_ctx"), (False, "current_ctx")):
            try:
                info, lumas, fps = _hw_decode(path, owned, keep=True, ctx=ctx)
            except Exception as e:  # the probe reports, whatever breaks
                print(f"[{kind}] hwaccel cuda is_hw_owned={owned} {ctx}: FAILED {type(e).__name__}: {e}", flush=True)
                continue
            same = None
            if owned and lumas:
                shift = 6 if cpu[0].dtype == np.uint16 else 0
                # P010 holds code << 6 (int16 views here: the same bits as uint16)
                got = [(y[:, : cpu[0].shape[1]].cpu().numpy().view(cpu[0].dtype).astype(np.int64) >> shift)
                       for y in lumas]
                same = len(got) == len(cpu) and all(np.array_equal(g_, c_.astype(np.int64)) for g_, c_ in zip(got, cpu))
            print(f"[{kind}] hwaccel cuda is_hw_owned={owned} {ctx}: {info}, {len(lumas)} frames, "
                  f"luma equal to CPU: {same}", flush=True)
            info, _, fps = _hw_decode(path, owned, keep=False, ctx=ctx)
            print(f"[{kind}]   decode alone: {fps:.0f} frames/s (first frame after {info['first_frame_s']} s, "
                  f"then {info['steady_fps']} frames/s)", flush=True)
    # an episode's six streams at once, in threads (as the loaders decode), then in processes
    six = six_streams(files)
    six_in_threads(six, a.frames, "CPU", _cpu_luma)
    six_in_threads(six, a.frames, "NVDEC hw-owned", _hw_owned_info)
    six_in_processes(six, a.frames, "NVDEC hw-owned", _hw_owned_info)


def six_streams(files: dict) -> list:
    """An R1Pro episode's six streams: rgb and depth of the 720 x 720 head camera and of two
    480 x 480 wrist cameras (``files`` from ``write_streams``)."""
    return [files["rgb"], files["depth"], files["rgb480"], files["depth480"], files["rgb480"], files["depth480"]]


def write_streams(frames: int) -> dict:
    """The four kinds of stream BEHAVIOR encodes, ``frames`` long, in a new temporary folder."""
    tmp = tempfile.mkdtemp(prefix="nvdec-")
    files = {}
    for kind, size in (("depth", 720), ("rgb", 720), ("depth480", 480), ("rgb480", 480)):
        path = os.path.join(tmp, f"{kind}.mp4")
        t0 = time.perf_counter()
        _write(path, kind.rstrip("480"), frames, size)
        files[kind] = path
        print(f"wrote {kind} ({size}x{size}, {frames} frames) in {time.perf_counter() - t0:.1f} s", flush=True)
    return files


def _hw_owned_info(path: str) -> dict:
    return _hw_decode(path, True, keep=False)[0]


def six_in_threads(six: list, frames: int, label: str, decode) -> None:
    """Decode the ``six`` streams in six threads at once (``decode(path)``); print the episode's
    frames a second."""
    errors = []

    def guarded(pth):
        try:
            decode(pth)
        except Exception as e:  # reported below
            errors.append(f"{type(e).__name__}: {e}")

    t0 = time.perf_counter()
    ths = [threading.Thread(target=guarded, args=(pth,)) for pth in six]
    for t in ths:
        t.start()
    for t in ths:
        t.join()
    dt = time.perf_counter() - t0
    what = "six streams" if len(six) == 6 else f"{len(six)} streams"
    if errors:
        print(f"{what} in threads, {label}: FAILED ({errors[0]})", flush=True)
    else:
        print(f"{what} in threads, {label}: {frames / dt:.0f} episode frames/s "
              f"({len(six) * frames / dt:.0f} frames/s in all)", flush=True)


def scaling(path: str, frames: int, label: str, decode, counts=(1, 2, 4, 7, 14)) -> None:
    """The same stream decoded by 1, 2, 4, 7 and 14 threads at once: where the frames a second in
    all stop growing with the streams, a shared engine (or lock) is the limit, not the streams."""
    for n in counts:
        six_in_threads([path] * n, frames, f"{label} x {n}", decode)


def six_in_processes(six: list, frames: int, label: str, decode) -> None:
    """The ``six`` streams in six processes, started together after each has made its CUDA
    context: do NVDEC streams of separate contexts decode side by side where one context's did
    not? ``decode(path)`` (a module-level function) returns a dict with ``first_frame_s`` and
    ``steady_fps``."""
    ctx = mp.get_context("spawn")
    barrier = ctx.Barrier(len(six) + 1)
    results = ctx.Queue()
    procs = [ctx.Process(target=_decode_in_process, args=(pth, barrier, results, decode)) for pth in six]
    for pr in procs:
        pr.start()
    try:
        barrier.wait(timeout=30)
        t0 = time.perf_counter()
        got = [results.get(timeout=30) for _ in procs]
        dt = time.perf_counter() - t0
    except Exception as e:  # the probe reports, whatever breaks
        print(f"six streams in processes, {label}: FAILED {type(e).__name__}: {e}", flush=True)
    else:
        errors = [g for g in got if isinstance(g, str)]
        if errors:
            print(f"six streams in processes, {label}: FAILED ({errors[0]})", flush=True)
        else:
            firsts = ", ".join(f"{g['first_frame_s']}" for g in got)
            print(f"six streams in processes, {label}: {frames / dt:.0f} episode frames/s "
                  f"(first frames after {firsts} s; steady {', '.join(str(g['steady_fps']) for g in got)} frames/s)",
                  flush=True)
    for pr in procs:
        pr.join(timeout=30)
        if pr.is_alive():
            pr.kill()


def _decode_in_process(path: str, barrier, results, decode) -> None:
    # a process of its own: its own CUDA context (torch's primary one there), FFmpeg on it; it
    # meets the others at the barrier whatever happened, so that the parent never waits it out
    error = None
    try:
        torch.cuda.synchronize()
    except Exception as e:  # reported by the parent
        error = f"{type(e).__name__}: {e}"
    barrier.wait(timeout=30)
    if error is None:
        try:
            results.put(decode(path))
            return
        except Exception as e:  # reported by the parent
            error = f"{type(e).__name__}: {e}"
    results.put(error)

if __name__ == "__main__":
    main()
