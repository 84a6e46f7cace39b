"""Load (compile or fetch from Warp's kernel cache) every kernel module once per process."""

from __future__ import annotations

import importlib
import time
from typing import Sequence

import warp as wp

from . import _torch as tb

KERNEL_MODULES = ("geometry", "pointcloud", "depth", "color", "segmentation", "fps", "fps_coop", "fps_grid",
                  "sampling", "tilesort")


def warmup(devices: Sequence[str] = ("cpu",)) -> float:
    """Load all warp-obs kernel modules on ``devices`` ("cpu", "cuda:0", ...).

    The first launch of a module in a process otherwise pays this cost (about 0.1-0.5 s a
    module from a warm on-disk cache; tens of seconds on CPU the first time on a machine,
    when Warp's LLVM backend compiles them). Returns the seconds spent.
    """
    tb._init()
    t0 = time.perf_counter()
    for name in KERNEL_MODULES:
        module = importlib.import_module(f"warp_obs.kernels.{name}")
        for device in devices:
            wp.load_module(module, device=device)
    return time.perf_counter() - t0
