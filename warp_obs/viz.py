"""Bounding-box overlays. Drawing uses OpenCV, an optional extra: ``pip install warp-obs[viz]``."""

from __future__ import annotations

import colorsys
import hashlib
from typing import Dict, List, Sequence, Tuple

import numpy as np

_COLORS = (
    (52, 73, 94), (142, 68, 173), (39, 174, 96), (230, 126, 34), (231, 76, 60),
    (41, 128, 185), (155, 89, 182), (26, 188, 156), (241, 196, 15), (192, 57, 43),
    (46, 204, 113), (52, 152, 219), (155, 89, 182), (22, 160, 133), (243, 156, 18),
    (211, 84, 0), (154, 18, 179), (31, 81, 255), (20, 90, 50), (120, 40, 31),
)


def _stable_hash(value) -> int:
    # a signed 64-bit value like Python's hash(), but the same in every process
    return int.from_bytes(hashlib.md5(str(value).encode()).digest()[:8], "little", signed=True)


def get_consistent_color(instance_id: object) -> Tuple[int, int, int]:
    """An (r, g, b) colour for ``instance_id``: a base colour from a fixed 20-colour palette with
    small hue/saturation/value variations, all chosen by a hash of ``str(instance_id)``.

    The hash is md5-based, so an id gets the same colour in every process and on every machine
    (the seed uses Python's per-process randomised ``hash()``).
    """
    h = _stable_hash(instance_id)
    r, g, b = (c / 255.0 for c in _COLORS[h % len(_COLORS)])
    hue, sat, val = colorsys.rgb_to_hsv(r, g, b)
    hue = (hue + ((h >> 8) % 20 - 10) / 360.0) % 1.0
    sat = max(0.4, min(0.9, sat + ((h >> 16) % 20 - 10) / 200.0))
    val = max(0.3, min(0.7, val + ((h >> 24) % 20 - 10) / 200.0))
    r, g, b = colorsys.hsv_to_rgb(hue, sat, val)
    return int(r * 255), int(g * 255), int(b * 255)


def find_non_overlapping_text_position(x1: int, y1: int, x2: int, y2: int, text_size: Tuple[int, int],
                                       occupied_regions: List[Tuple[int, int, int, int]], img_height: int,
                                       img_width: int) -> Tuple[int, int, Tuple[int, int, int, int]]:
    """Where to put a box's label: the first of above, below, right, left, inside top-left and
    inside bottom-right that fits the image and overlaps no occupied region (padding 5), else
    above. Returns (text_x, text_y, text_rect) with text_rect = (x0, y0, x1, y1) padded."""
    text_w, text_h = text_size
    pad = 5
    candidates = [
        (x1, y1 - text_h - pad),
        (x1, y2 + text_h + pad),
        (x2 + pad, y1 + text_h),
        (x1 - text_w - pad, y1 + text_h),
        (x1 + pad, y1 + text_h + pad),
        (x2 - text_w - pad, y2 - pad),
    ]

    def rect(tx, ty):
        return (tx - pad, ty - text_h - pad, tx + text_w + pad, ty + pad)

    for tx, ty in candidates:
        if tx < 0 or ty < text_h or tx + text_w > img_width or ty > img_height:
            continue
        r = rect(tx, ty)
        if not any(r[0] < o[2] and r[2] > o[0] and r[1] < o[3] and r[3] > o[1] for o in occupied_regions):
            return tx, ty, r
    tx, ty = candidates[0]
    return tx, ty, rect(tx, ty)


def _cv2():
    try:
        import cv2
    except ImportError as exc:
        raise ImportError(
            "overlay_bboxes_with_names needs OpenCV: install the viz extra, pip install 'warp-obs[viz]'"
        ) from exc
    return cv2


def overlay_bboxes_with_names(
    img: np.ndarray,
    bbox_2d_data: Sequence[Tuple[int, int, int, int, int]],
    instance_mapping: Dict[int, str],
    task_relevant_objects: List[str],
) -> np.ndarray:
    """Draw the boxes of task-relevant objects with their names on a copy of ``img``.

    Parameters
    ----------
    img : np.ndarray, (H, W, 3|4) uint8 RGB
    bbox_2d_data : (x1, y1, x2, y2, instance_id) boxes
    instance_mapping : {instance_id: object name}
    task_relevant_objects : names to draw; other boxes are skipped

    Returns
    -------
    np.ndarray, same shape and dtype: 2-px box outlines in ``get_consistent_color(id)``, a filled
    label background placed by ``find_non_overlapping_text_position``, white text.
    """
    cv2 = _cv2()
    img = np.asarray(img)
    if img.ndim != 3 or img.dtype != np.uint8:
        raise ValueError(f"img: expected an (H, W, C) uint8 image, got {img.dtype} {img.shape}")
    out = np.ascontiguousarray(img).copy()
    height, width = img.shape[:2]
    occupied = []
    font, scale, thickness = cv2.FONT_HERSHEY_SIMPLEX, 0.5, 1
    for x1, y1, x2, y2, instance_id in bbox_2d_data:
        name = instance_mapping[instance_id]
        if name not in task_relevant_objects:
            continue
        color = get_consistent_color(instance_id)
        cv2.rectangle(out, (int(x1), int(y1)), (int(x2), int(y2)), color, 2)
        size = cv2.getTextSize(name, font, scale, thickness)[0]
        tx, ty, r = find_non_overlapping_text_position(x1, y1, x2, y2, size, occupied, height, width)
        occupied.append(r)
        cv2.rectangle(out, (int(r[0]), int(r[1])), (int(r[2]), int(r[3])), color, -1)
        cv2.putText(out, name, (int(tx), int(ty)), font, scale, (255, 255, 255), thickness, cv2.LINE_AA)
    return out
