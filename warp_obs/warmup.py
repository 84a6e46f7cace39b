"""Load (compile or fetch from Warp's kernel cache) every kernel module once per process."""

from __future__ import annotations

import importlib
import time
from typing import Sequence

import warp as wp

from . import _torch as tb

KERNEL_MODULES = ("geometry", "pointcloud", "depth", "color", "segmentation", "fps", "fps_coop", "fps_grid",
                  "fps_rounds", "fps_warp", "sampling", "tilesort", "bucketsort",
                  "samplesort")


def warmup(devices: Sequence[str] = ("cpu",)) -> float:
    """Load all warp-obs kernel modules on ``devices`` ("cpu", "cuda:0", ...).

    The first launch of a module in a process otherwise pays this cost (about 0.1-0.5 s a
    module from a warm on-disk cache; tens of seconds on CPU the first time on a machine,
    when Warp's LLVM backend compiles them). Each module is loaded for the block size its
    kernels launch with (``BLOCK_DIM``): on CUDA a module is built per block size, so loading
    another would leave the first launch (or a CUDA graph capture) to build it. Returns the
    seconds spent.
    """
    tb._init()
    t0 = time.perf_counter()
    for name in KERNEL_MODULES:
        module = importlib.import_module(f"warp_obs.kernels.{name}")
        for device in devices:
            wp.load_module(module, device=device, block_dim=module.BLOCK_DIM)
    return time.perf_counter() - t0
