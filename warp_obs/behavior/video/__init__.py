"""Video I/O with BEHAVIOR's encodings (PyAV): writers, and loaders with the seed's iteration
semantics that decode in a background thread and finish each batch in a Warp kernel on the
target device.

- ``writer``: ``create_video_writer``, ``write_video``, ``close_video_writer`` (BEHAVIOR's
  encodings).
- ``loader``: ``VideoLoader``, the background decoding thread and the seed's batch iteration;
  corrupt streams (``on_corrupt``, ``CorruptVideoWarning``).
- ``loaders``: ``RGBVideoLoader``, ``DepthVideoLoader``, ``SegVideoLoader``, ``OBS_LOADER_MAP``.
- ``nvdec``: GPU decoding (PyNvVideoCodec's threaded decoders in torch's context, frames in GPU
  memory converted a launch of frames at a time, the fallback notice); see
  docs/design/gpu-decoding.md.
- ``tables``: the tables that reproduce FFmpeg's conversions (swscale's yuv420p -> rgb24,
  luma -> gray16le) in Warp kernels.
- ``resize``: nearest-exact resizing as the seed's ``F.interpolate`` does it.
"""

from .loader import DECODERS, ON_CORRUPT, CorruptVideoWarning, VideoLoader
from .loaders import OBS_LOADER_MAP, DepthVideoLoader, RGBVideoLoader, SegVideoLoader
from .nvdec import _NOTICES as _NOTICES
from .resize import nearest_exact_index
from .tables import gray16_table, luma_bits, yuv_rgb_tables
from .writer import close_video_writer, create_video_writer, write_video

__all__ = [
    "CorruptVideoWarning",
    "DECODERS",
    "OBS_LOADER_MAP",
    "ON_CORRUPT",
    "DepthVideoLoader",
    "RGBVideoLoader",
    "SegVideoLoader",
    "VideoLoader",
    "close_video_writer",
    "create_video_writer",
    "gray16_table",
    "luma_bits",
    "nearest_exact_index",
    "write_video",
    "yuv_rgb_tables",
]
