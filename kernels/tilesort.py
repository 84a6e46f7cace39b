"""Sorting each cloud's sampling candidates in shared memory (one block per cloud).

Its own module: it needs a large shared-memory tile, and a device that cannot provide it
must not take the other sampling kernels down with it (the caller falls back to torch's sort).
"""

from typing import Optional

import warp as wp

from .sampling import CAP
from . import replay

BLOCK_DIM = 256

wp.set_module_options({"enable_backward": False, "block_dim": BLOCK_DIM})

@wp.kernel
def sort_candidates_kernel(
    # inputs / outputs
    keys: wp.array(dtype=wp.int64),
    order: wp.array(dtype=wp.int32),
):
    b, lane = wp.tid()
    kt = wp.tile_load(keys, shape=CAP, offset=b * CAP, storage="shared")
    vt = wp.tile_load(order, shape=CAP, offset=b * CAP, storage="shared")
    wp.tile_sort(kt, vt)
    wp.tile_store(keys, kt, offset=b * CAP)


def launch_sort_candidates(keys: wp.array, order: wp.array, device: wp.DeviceLike,
                           stream: Optional[wp.Stream] = None) -> None:
    """Sorts each CAP-slot row of keys (B * CAP,) int64 in shared memory (order (B * CAP,) int32
    is scratch). Afterwards the first k keys of a row, low 32 bits, are that cloud's sample."""
    B = keys.shape[0] // CAP
    replay.launch_tiled(sort_candidates_kernel, dim=[B], inputs=[keys, order], device=device, stream=stream,
                        block_dim=BLOCK_DIM)
