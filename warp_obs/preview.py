"""A picture of one fused cloud a person can look at: top, front and side views, points
coloured by their rgb, written as PNG with the standard library (no imaging dependency)."""

from __future__ import annotations

import struct
import zlib

import numpy as np


def write_png(path: str, image: np.ndarray) -> None:
    """image (H, W, 3) uint8 -> an 8-bit RGB PNG."""
    image = np.ascontiguousarray(image, dtype=np.uint8)
    H, W, _ = image.shape
    raw = b"".join(b"\x00" + image[y].tobytes() for y in range(H))

    def chunk(tag: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)

    png = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", W, H, 8, 2, 0, 0, 0))
    png += chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b"")
    with open(path, "wb") as f:
        f.write(png)


def _view(points, colors, axes, depth_axis, flip_depth, bounds, size):
    img = np.full((size, size, 3), 24, dtype=np.uint8)
    (a, b), (lo_a, hi_a, lo_b, hi_b) = axes, bounds
    u = ((points[:, a] - lo_a) / (hi_a - lo_a) * (size - 1)).astype(int)
    v = ((hi_b - points[:, b]) / (hi_b - lo_b) * (size - 1)).astype(int)
    ok = (u >= 0) & (u < size) & (v >= 0) & (v < size)
    d = points[:, depth_axis] * (-1 if flip_depth else 1)
    order = np.argsort(d[ok])  # far first, near drawn last
    uu, vv, cc = u[ok][order], v[ok][order], colors[ok][order]
    for du in (0, 1):
        for dv in (0, 1):
            img[np.clip(vv + dv, 0, size - 1), np.clip(uu + du, 0, size - 1)] = cc
    return img


def render_preview(cloud: np.ndarray, path: str, pcd_range=(-0.2, 1.0, -1.0, 1.0, -0.2, 1.5), size: int = 360) -> None:
    """cloud (N, 6) [r, g, b (0-1), x, y, z]; zeroed (cropped) points are left out."""
    cloud = np.asarray(cloud, dtype=np.float64)
    keep = np.any(cloud != 0, axis=1)
    pts, cols = cloud[keep, 3:6], (np.clip(cloud[keep, :3], 0, 1) * 255).astype(np.uint8)
    x0, x1, y0, y1, z0, z1 = pcd_range
    views = [
        _view(pts, cols, (1, 0), 2, True, (y1, y0, x0, x1), size),  # top: y to the left, x up
        _view(pts, cols, (1, 2), 0, False, (y1, y0, z0, z1), size),  # front, from +x looking back
        _view(pts, cols, (0, 2), 1, True, (x0, x1, z0, z1), size),  # side, from -y
    ]
    gap = np.full((size, 6, 3), 255, dtype=np.uint8)
    write_png(path, np.concatenate([views[0], gap, views[1], gap, views[2]], axis=1))
