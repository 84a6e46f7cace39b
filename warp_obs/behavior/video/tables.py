"""Lookup tables read off FFmpeg's own conversions, so that a Warp kernel reproduces them bit for
bit: swscale's yuv420p -> rgb24 (``yuv_rgb_tables``) and libavcodec's luma -> gray16le
(``gray16_table``); and ``luma_bits``, the pixel formats a depth video may have."""

from __future__ import annotations

import threading
from typing import Dict

import av
import numpy as np


_RGB_TABLES: Dict[tuple, tuple] = {}
# one thread reads a table off FFmpeg while the others wait for it: the episodes a worker converts
# in threads open their loaders at once, and each computing the same table (seconds of numpy under
# the interpreter lock) would hold every one of them up for all of those computations together
_TABLES_LOCK = threading.Lock()


def yuv_rgb_tables(colorspace: int = 2, color_range: int = 0) -> tuple:
    """Tables that reproduce swscale's yuv420p -> rgb24 conversion for frames of this
    colorspace and colour range: (R[Y * 256 + V], B[Y * 256 + U], class[U * 256 + V],
    G[class * 256 + Y]). Read off one conversion of a 4096 x 4096 frame that holds every
    (Y, U, V), once per process and colour setting."""
    return _once(_RGB_TABLES, (int(colorspace), int(color_range)), _read_rgb_tables)


def _once(cache: dict, key, read):
    """``cache[key]``, made by ``read(key)`` in one thread while any other asking waits."""
    value = cache.get(key)
    if value is None:
        with _TABLES_LOCK:
            value = cache.get(key)
            if value is None:
                value = cache[key] = read(key)
    return value


def _read_rgb_tables(key: tuple) -> tuple:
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
    shapes, g_class = _unique_rows(g)
    return lut_r, lut_b, g_class.astype(np.int32), np.ascontiguousarray(shapes).reshape(-1)


def _unique_rows(rows: np.ndarray) -> tuple:
    """The distinct rows of a uint8 matrix and each row's index among them. A 64-bit hash a row
    is sorted instead of the rows themselves (``np.unique(axis=0)`` sorts 256-byte records, about
    twenty times slower), and checked: equal hashes must be equal rows."""
    words = np.ascontiguousarray(rows).view(np.uint64)
    h = np.zeros(len(rows), np.uint64)
    with np.errstate(over="ignore"):
        for k in range(words.shape[1]):
            h = (h ^ words[:, k]) * np.uint64(0x100000001B3)
            h ^= h >> np.uint64(29)
    _, first, inverse = np.unique(h, return_index=True, return_inverse=True)
    shapes = rows[first]
    if not np.array_equal(shapes[inverse.reshape(-1)], rows):  # a collision: sort the rows themselves
        shapes, inverse = np.unique(rows, axis=0, return_inverse=True)
    return shapes, inverse.reshape(-1)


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
    return _once(_DEPTH_TABLES, pix_fmt, _read_gray16_table)


def _read_gray16_table(pix_fmt: str) -> np.ndarray:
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
    return np.frombuffer(gray.planes[0], np.uint16).reshape(-1, gw)[:, :W].reshape(-1).copy()
