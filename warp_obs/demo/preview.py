"""A picture of one fused cloud a person can look at: top, front and side views, points
coloured by their rgb, written as PNG with the standard library (no imaging dependency)."""

from __future__ import annotations

import struct
import zlib
from typing import Sequence, Tuple

import numpy as np

from ..constants import DEFAULT_PCD_RANGE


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


# A 5x7 bitmap font for the labels (capitals, digits, a few signs): no imaging dependency.
_GLYPHS = {
    "A": "01110 10001 10001 11111 10001 10001 10001", "B": "11110 10001 10001 11110 10001 10001 11110",
    "C": "01110 10001 10000 10000 10000 10001 01110", "D": "11110 10001 10001 10001 10001 10001 11110",
    "E": "11111 10000 10000 11110 10000 10000 11111", "F": "11111 10000 10000 11110 10000 10000 10000",
    "G": "01110 10001 10000 10111 10001 10001 01111", "H": "10001 10001 10001 11111 10001 10001 10001",
    "I": "01110 00100 00100 00100 00100 00100 01110", "J": "00111 00010 00010 00010 00010 10010 01100",
    "K": "10001 10010 10100 11000 10100 10010 10001", "L": "10000 10000 10000 10000 10000 10000 11111",
    "M": "10001 11011 10101 10101 10001 10001 10001", "N": "10001 10001 11001 10101 10011 10001 10001",
    "O": "01110 10001 10001 10001 10001 10001 01110", "P": "11110 10001 10001 11110 10000 10000 10000",
    "Q": "01110 10001 10001 10001 10101 10010 01101", "R": "11110 10001 10001 11110 10100 10010 10001",
    "S": "01111 10000 10000 01110 00001 00001 11110", "T": "11111 00100 00100 00100 00100 00100 00100",
    "U": "10001 10001 10001 10001 10001 10001 01110", "V": "10001 10001 10001 10001 10001 01010 00100",
    "W": "10001 10001 10001 10101 10101 10101 01010", "X": "10001 10001 01010 00100 01010 10001 10001",
    "Y": "10001 10001 01010 00100 00100 00100 00100", "Z": "11111 00001 00010 00100 01000 10000 11111",
    "0": "01110 10001 10011 10101 11001 10001 01110", "1": "00100 01100 00100 00100 00100 00100 01110",
    "2": "01110 10001 00001 00010 00100 01000 11111", "3": "11111 00010 00100 00010 00001 10001 01110",
    "4": "00010 00110 01010 10010 11111 00010 00010", "5": "11111 10000 11110 00001 00001 10001 01110",
    "6": "00110 01000 10000 11110 10001 10001 01110", "7": "11111 00001 00010 00100 01000 01000 01000",
    "8": "01110 10001 10001 01110 10001 10001 01110", "9": "01110 10001 10001 01111 00001 00010 01100",
    ".": "00000 00000 00000 00000 00000 01100 01100", "-": "00000 00000 00000 11111 00000 00000 00000",
    ":": "00000 01100 01100 00000 01100 01100 00000", ",": "00000 00000 00000 00000 01100 00100 01000",
    "(": "00010 00100 01000 01000 01000 00100 00010", ")": "01000 00100 00010 00010 00010 00100 01000",
    "+": "00000 00100 00100 11111 00100 00100 00000", "/": "00001 00010 00010 00100 01000 01000 10000",
    "=": "00000 00000 11111 00000 11111 00000 00000", " ": "00000 00000 00000 00000 00000 00000 00000",
}
_FONT = {k: np.array([[c == "1" for c in row] for row in v.split()], dtype=bool) for k, v in _GLYPHS.items()}


def draw_text(img: np.ndarray, x: int, y: int, text: str, color: Tuple[int, int, int] = (235, 235, 235),
              scale: int = 1) -> None:
    """Write ``text`` (capitals, digits, .-:,()+/=) with its top-left corner at (x, y)."""
    for ch in text.upper():
        glyph = _FONT.get(ch, _FONT[" "])
        if scale > 1:
            glyph = np.kron(glyph, np.ones((scale, scale), dtype=bool))
        h, w = glyph.shape
        y0, x0 = max(y, 0), max(x, 0)
        y1, x1 = min(y + h, img.shape[0]), min(x + w, img.shape[1])
        if y1 > y0 and x1 > x0:
            img[y0:y1, x0:x1][glyph[y0 - y:y1 - y, x0 - x:x1 - x]] = color
        x += w + scale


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


_MARGIN = 34  # room for tick labels left of and below each view


def _ticks(lo: float, hi: float) -> np.ndarray:
    step = 0.5 if abs(hi - lo) > 1.2 else 0.25
    return np.arange(np.ceil(min(lo, hi) / step) * step, max(lo, hi) + 1e-9, step)


def _panel(view: np.ndarray, name: str, h_axis: str, h_range, v_axis: str, v_range) -> np.ndarray:
    """A view framed by the crop box, with its name, axis names and ticks in metres."""
    size = view.shape[0]
    panel = np.full((size + 2 * _MARGIN, size + 2 * _MARGIN, 3), 255, dtype=np.uint8)
    panel[_MARGIN:_MARGIN + size, _MARGIN:_MARGIN + size] = view
    box = (200, 60, 60)
    panel[_MARGIN - 1, _MARGIN - 1:_MARGIN + size + 1] = box  # the crop box is the view's frame
    panel[_MARGIN + size, _MARGIN - 1:_MARGIN + size + 1] = box
    panel[_MARGIN - 1:_MARGIN + size + 1, _MARGIN - 1] = box
    panel[_MARGIN - 1:_MARGIN + size + 1, _MARGIN + size] = box
    ink = (40, 40, 40)
    draw_text(panel, _MARGIN, 6, name, ink, scale=2)
    (h0, h1), (v0, v1) = h_range, v_range
    for t in _ticks(h0, h1):
        u = _MARGIN + int(round((t - h0) / (h1 - h0) * (size - 1)))
        panel[_MARGIN + size + 1:_MARGIN + size + 5, u] = ink
        draw_text(panel, u - 8, _MARGIN + size + 7, f"{t:.2f}".rstrip("0").rstrip(".") if t else "0", ink)
    for t in _ticks(v0, v1):
        v = _MARGIN + int(round((v1 - t) / (v1 - v0) * (size - 1)))
        panel[v, _MARGIN - 5:_MARGIN - 1] = ink
        draw_text(panel, 2, v - 3, f"{t:.2f}".rstrip("0").rstrip(".") if t else "0", ink)
    draw_text(panel, _MARGIN + size // 2 - 16, _MARGIN + size + 20, f"{h_axis} (M)", ink)
    draw_text(panel, _MARGIN + size - 2, _MARGIN - 12, f"{v_axis} UP" if v_axis else "", ink)
    return panel


def render_preview(cloud: np.ndarray, path: str, pcd_range: Sequence[float] = DEFAULT_PCD_RANGE, size: int = 360,
                   title: str = "") -> None:
    """cloud (N, 6) [r, g, b (0-1), x, y, z] in the robot base frame -> a PNG of three views
    (top, front, side), each framed by the crop box ``pcd_range`` with axis ticks in metres
    and named; ``title`` (e.g. the episode and frame) goes above. Zeroed (cropped) points are
    left out."""
    cloud = np.asarray(cloud, dtype=np.float64)
    keep = np.any(cloud != 0, axis=1)
    pts, cols = cloud[keep, 3:6], (np.clip(cloud[keep, :3], 0, 1) * 255).astype(np.uint8)
    x0, x1, y0, y1, z0, z1 = pcd_range
    panels = [
        # top: looking down, y to the left, x up
        _panel(_view(pts, cols, (1, 0), 2, True, (y1, y0, x0, x1), size), "TOP (LOOKING DOWN)", "Y", (y1, y0), "X",
               (x0, x1)),
        # front: from +x looking back at the robot
        _panel(_view(pts, cols, (1, 2), 0, False, (y1, y0, z0, z1), size), "FRONT (FROM +X)", "Y", (y1, y0), "Z",
               (z0, z1)),
        # side: from -y
        _panel(_view(pts, cols, (0, 2), 1, True, (x0, x1, z0, z1), size), "SIDE (FROM -Y)", "X", (x0, x1), "Z",
               (z0, z1)),
    ]
    body = np.concatenate(panels, axis=1)
    head = np.full((30, body.shape[1], 3), 255, dtype=np.uint8)
    caption = f"{title}  -  {int(keep.sum())} POINTS, CROP BOX (RED) X {x0}..{x1} Y {y0}..{y1} Z {z0}..{z1} M"
    draw_text(head, 8, 10, caption.strip(" -"), (40, 40, 40))
    write_png(path, np.concatenate([head, body], axis=0))
