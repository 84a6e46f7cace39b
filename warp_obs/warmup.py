"""Load (compile, or fetch from Warp's kernel cache) the kernel modules the library launches,
once per process."""

from __future__ import annotations

import importlib
import time
from typing import Sequence, Union

import warp as wp

from . import _torch as tb

# every module of warp_obs.kernels that holds a kernel the library launches, one group a line
# (tests/kernels/test_cuda_compile.py checks the list against the package)
KERNEL_MODULES = (
    "geometry", "pointcloud", "pointcloud_vjp", "depth", "color", "segmentation",
    "fps.common", "fps.lane", "fps.block", "fps.grid", "fps.rounds",
    "sampling", "samplesort",
)


def warmup(devices: Union[str, Sequence[str]] = ("cpu",)) -> float:
    """Load every warp-obs kernel module on ``devices``.

    The first launch of a module in a process otherwise pays this cost: a fraction of a second
    a module from Warp's on-disk kernel cache, far longer the first time on a machine, when Warp
    compiles them. Each module is loaded for the block size its kernels launch with
    (``BLOCK_DIM``): on CUDA a module is built per block size, so loading another would leave the
    first launch (or a CUDA graph capture) to build it.

    Parameters
    ----------
    devices : str or sequence of str
        A Warp device ("cpu", "cuda", "cuda:0", ...) or several.

    Returns
    -------
    float: the seconds spent.

    Raises
    ------
    TypeError
        ``devices`` is neither a device nor a sequence of devices.
    ValueError
        A device this process does not have (Warp's "Invalid device identifier"), raised
        before any module is loaded.
    """
    if isinstance(devices, (str, wp.Device)):
        devices = (devices,)
    try:
        devices = tuple(devices)
    except TypeError:
        raise TypeError(f"devices: expected a Warp device string or a sequence of them, got {devices!r}") from None
    for device in devices:
        if not isinstance(device, (str, wp.Device)):
            raise TypeError(f"devices: expected Warp device strings ('cpu', 'cuda:0', ...), got {device!r}")
    tb._init()
    targets = [wp.get_device(device) for device in devices]
    t0 = time.perf_counter()
    for name in KERNEL_MODULES:
        module = importlib.import_module(f"warp_obs.kernels.{name}")
        for device in targets:
            wp.load_module(module, device=device, block_dim=module.BLOCK_DIM)
    return time.perf_counter() - t0
