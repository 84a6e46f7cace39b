"""The seed's three loaders, each finishing its batches on the target device: RGB
(``RGBVideoLoader``), depth in metres (``DepthVideoLoader``) and instance ids
(``SegVideoLoader``); ``OBS_LOADER_MAP`` names them by observation key."""

from __future__ import annotations

import numpy as np
import torch
import warp as wp

from ... import _torch as tb
from ...constants import DEPTH_BITS, DEPTH_SHIFT, MAX_DEPTH, MIN_DEPTH
from ...depth import dequantize_depth
from ...kernels import color as kcolor
from ...kernels import depth as kdepth
from ...segmentation import generate_yuv_palette, palette_to_ids
from ..layout import video_path
from . import nvdec
from .loader import VideoLoader
from .tables import gray16_table, luma_bits, yuv_rgb_tables


def _episode_video(data_path, task_id, camera_id, demo_id, key) -> str:
    return video_path(data_path, task_id, key, camera_id, str(demo_id))


class RGBVideoLoader(VideoLoader):
    """RGB batches (B, 3, H, W) uint8, equal to the seed's ``to_ndarray("rgb24")`` then
    nearest-exact resize.

    - CPU decoding, batches on the CPU (and frames that are not yuv420p): swscale converts the
      whole frame in the decoding thread, which keeps the resize's pixels.
    - CPU decoding, batches on CUDA: the decoding thread copies only the kept pixels' Y, U and V
      out of a yuv420p frame (a fraction of swscale's whole-frame work, and the thread's work is
      serial), and a Warp kernel converts the batch on the GPU through tables read off
      swscale's own conversion (``yuv_rgb_tables``): the same bytes.
    - NVDEC (``decoder="nvdec"``, yuv420p streams): frames stay in GPU memory and one kernel
      a launch's worth of frames reads the kept pixels straight from their NV12 planes,
      through the same tables.
    """

    _HW_FORMATS = ("yuv420p",)

    def __init__(self, data_path: str, task_id: int, camera_id: str, demo_id: str, *args, **kwargs):
        path = kwargs.pop("path", None) or _episode_video(data_path, task_id, camera_id, demo_id, "rgb")
        super().__init__(*args, path=path, **kwargs)

    def _planes_to_device(self) -> bool:
        """Whether CPU decoding hands the batch the kept pixels' planes to convert on the device:
        on CUDA. On a CPU device swscale's SIMD conversion in the decoding threads is faster than
        the table kernel in the caller's thread (docs/design/gpu-decoding.md)."""
        return self.device.type == "cuda"

    def _check_stream(self):
        cc = self.stream.codec_context
        # CPU decoding of yuv420p (BEHAVIOR's rgb videos): the frames' colour settings the tables are for
        planes = not self.hw and self._planes_to_device() and cc.pix_fmt == "yuv420p"
        self._yuv_key = (int(cc.colorspace), int(cc.color_range)) if planes else None
        if self.hw or self._yuv_key is not None:
            self._luts = [torch.from_numpy(t).to(self.device) for t in yuv_rgb_tables(int(cc.colorspace),
                                                                                       int(cc.color_range))]

    def _decode(self, frame):
        if self._yuv_key is not None and frame.format.name == "yuv420p" \
                and (int(frame.colorspace), int(frame.color_range)) == self._yuv_key:
            out = np.empty((3, len(self._rows), len(self._cols)), np.uint8)
            for k, plane in enumerate(frame.planes):
                rows, cols = self._take if k == 0 else self._take_uv
                out[k] = np.frombuffer(plane, np.uint8).reshape(plane.height, plane.line_size)[rows][:, cols]
            return out, False
        return np.ascontiguousarray(self._pick(frame.to_ndarray(format="rgb24")).transpose(2, 0, 1)), True

    def _hw_alloc(self, n: int) -> torch.Tensor:
        return torch.empty((n, 3, len(self._rows), len(self._cols)), dtype=torch.uint8, device=self.device)

    def _hw_convert(self, frames, first: int, out: torch.Tensor) -> None:
        H, W = self.stream.height, self.stream.width
        (y, uv), pitch = nvdec.frame_planes(frames, 2, H, W, self.path)
        rows, cols = self._hw_indices()
        kcolor.launch_nv12_frames_pick_rgb(y, uv, pitch, H, rows, cols, [tb.as_warp(t) for t in self._luts], first,
                                           tb.as_warp(out), tb.wp_device(self.device),
                                           tb.warp_stream(self._nv.stream))

    def _finish(self, raw):
        flags = [is_rgb for _, is_rgb in raw]
        frames = torch.from_numpy(np.stack([a for a, _ in raw])).to(self.device)
        if all(flags):
            return frames
        out = torch.empty_like(frames)
        is_rgb = torch.tensor(flags, dtype=torch.int32).to(self.device)
        kcolor.launch_yuv_pick_rgb(tb.as_warp(frames), tb.as_warp(is_rgb), [tb.as_warp(t) for t in self._luts],
                                   tb.as_warp(out), tb.wp_device(self.device), tb.wp_stream(self.device))
        return out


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
        fmt = self.stream.codec_context.pix_fmt
        try:
            self._luma_dtype = np.uint16 if luma_bits(fmt) > 8 else np.uint8
            gray = gray16_table(fmt)
        except ValueError as exc:
            raise ValueError(f"{self.path}: cannot read depth from this video ({exc})") from None
        # the seed decodes gray16le values as codes of `bits` bits: dequantize clips what lies above
        table = dequantize_depth(gray, self.min_depth, self.max_depth, self.shift, self.bits)
        self._table = torch.from_numpy(table.astype(np.float32)).to(self.device)

    # NVDEC's P016 holds a 10-bit code in a sample's top bits
    _HW_FORMATS = ("yuv420p10le",)

    def _hw_alloc(self, n: int) -> torch.Tensor:
        return torch.empty((n, len(self._rows), len(self._cols)), dtype=torch.float32, device=self.device)

    def _hw_convert(self, frames, first: int, out: torch.Tensor) -> None:
        H, W = self.stream.height, self.stream.width
        (y,), pitch = nvdec.frame_planes(frames, 1, H, 2 * W, self.path)
        rows, cols = self._hw_indices()
        kcolor.launch_p016_frames_pick_depth(y, pitch // 2, H, rows, cols, 6, tb.as_warp(self._table), first,
                                             tb.as_warp(out), tb.wp_device(self.device),
                                             tb.warp_stream(self._nv.stream))

    def _decode(self, frame):
        plane = frame.planes[0]
        item = np.dtype(self._luma_dtype).itemsize
        y = np.frombuffer(plane, dtype=self._luma_dtype).reshape(frame.height, plane.line_size // item)
        return np.ascontiguousarray(self._pick(y), dtype=np.uint16)

    def _finish(self, raw):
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
