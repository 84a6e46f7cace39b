"""Nearest-exact resizing as the seed's loaders do it (``F.interpolate(..., mode="nearest-exact")``
on the CPU): the rows and columns a loader keeps, computed once per size pair."""

from __future__ import annotations

import functools

import numpy as np
import torch


@functools.lru_cache(maxsize=256)
def _nearest_exact_rows(n_in: int, n_out: int) -> np.ndarray:
    x = torch.arange(n_in, dtype=torch.float32).view(1, 1, n_in, 1)
    rows = torch.nn.functional.interpolate(x, size=(n_out, 1), mode="nearest-exact").view(-1).numpy().astype(np.int64)
    rows.flags.writeable = False  # shared by every loader of this size pair
    return rows


def nearest_exact_index(n_in: int, n_out: int) -> np.ndarray:
    """Source indices the seed's loaders read along one axis (``F.interpolate(...,
    mode="nearest-exact")`` of a (1, C, H, W) frame on the CPU).

    torch's CPU kernels compute ``floor(float32((i + 0.5) * float32(in / out)))`` but round
    some upsampling ties differently from that closed form (its 1-D and 2-D kernels disagree
    with each other too), so the table comes from torch's own 2-D kernel, once per size pair:
    it equals what the installed torch gives, ties included.
    """
    if n_in < 1 or n_out < 1:
        raise ValueError(f"nearest_exact_index: sizes must be positive, got {n_in} -> {n_out}")
    return _nearest_exact_rows(int(n_in), int(n_out))


def _as_slice(idx: np.ndarray):
    """``idx`` as a basic slice where it is an arithmetic progression (then numpy copies strided
    rows instead of gathering element by element: a resize by an integer factor), else ``idx``."""
    if len(idx) > 1:
        step = int(idx[1] - idx[0])
        if step > 0 and np.array_equal(idx, idx[0] + step * np.arange(len(idx))):
            return slice(int(idx[0]), int(idx[-1]) + 1, step)
    elif len(idx) == 1:
        return slice(int(idx[0]), int(idx[0]) + 1)
    return idx
