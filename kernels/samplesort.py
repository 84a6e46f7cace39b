"""The random sample in one launch: a block a cloud finds its candidates and puts them in key order.

The same result as ``sampling.launch_sample_candidates`` followed by
``bucketsort.launch_sort_candidates`` (the k smallest random keys of each cloud, in key order),
with the counting sort's steps run by the block that found the candidates: the bucket counts
live in shared memory, the block's barriers stand where the kernel boundaries stood, and a step
visits the ~k + 4 sqrt(k) filled slots of the cloud's row rather than all ``CAP``.

CUDA's default since session 22 (``downsample.CUDA_SORT = "fused"``), with its registers capped
so that two 512-lane blocks share an SM (``LAUNCH_BOUNDS``), and with ``downsample_pcd``'s gather
of the sampled rows in the same launch. H100, session 22 (500 clouds of 61,200 points -> 4,096,
bench/downsample.py): the kernel alone 0.250 ms (indices) and 0.327 ms (with the gather), the
counting sort's five launches and the gather 0.37 ms of kernels (torch.profiler). What bounds it
(bench/RESULTS.md): the gather, ~2 M random 24-byte rows out of 734 MB, is at the DRAM's rate
(77-91 us in every form, a launch of its own or here), and the sort steps in a block a cloud are
latency-bound (global atomics, insertion sorts a lane a run of buckets). Session 21's two other
forms, one hashing pass into each lane's column of a staging row and that with the threshold
search in a launch of its own, were slower (275-302 us on an H200) and were removed.
"""

from typing import Any, Optional

import warp as wp

from . import replay
from .bucketsort import NB, bucket_of, sort_bucket
from .pointcloud import vec6
from .sampling import candidate_limit, cloud_key, write_candidates

# a block a cloud: 500 clouds of 256 lanes leave an H100's SMs about half full (session 20's
# ncu of the candidate pass: 35% occupancy), so the block is wider than the other modules'
# (H100, session 22, uncapped: 256 lanes 0.386 ms, 512 lanes 0.276 for the indices; 1,024 exceed
# the registers)
BLOCK_DIM = 512

wp.set_module_options({"enable_backward": False, "block_dim": BLOCK_DIM})


@wp.func
def barrier(t: Any):
    # a scatter that adds nothing: only the block barrier that ends every tile_scatter_add,
    # which also makes the lanes' global writes visible to the block
    wp.tile_scatter_add(t, 0, 0, False)


def sample_sorted(
    # inputs
    seed: wp.uint32,
    n: int,
    src: wp.array2d(dtype=vec6),  # (B, n) the clouds' rows, or (0, 0): indices only
    # scratch
    keys: wp.array2d(dtype=wp.int64),  # (B, CAP): the candidates, in the order found
    cursor: wp.array2d(dtype=wp.int32),  # (B, NB): bucket starts, then ends
    ordered: wp.array2d(dtype=wp.int64),  # (B, CAP): the candidates in key order
    # outputs
    limits: wp.array(dtype=wp.int64),  # (B,) each cloud's threshold
    idx: wp.array2d(dtype=wp.int64),  # (B, k): the point indices of the k smallest keys
    points: wp.array2d(dtype=vec6),  # (B, k): src's rows at idx, where src is given
):
    b, lane = wp.tid()
    width = wp.block_dim()
    k = idx.shape[1]
    key = cloud_key(seed, wp.uint32(3), b)
    row = keys[b]
    limit, total, mine, written = candidate_limit(key, n, k, lane, width, row, 0)
    if not written:
        write_candidates(key, n, lane, width, limit, mine, row, 0)
    top = wp.int64(limit)
    counts = wp.tile_zeros(shape=(NB,), dtype=wp.int32, storage="shared")
    barrier(counts)  # the row is written
    rounds = (total + width - 1) // width
    for r in range(rounds):
        s = r * width + lane
        q = int(0)
        if s < total:
            q = bucket_of(row[s], top)
        wp.tile_scatter_add(counts, q, 1, s < total)
    wp.tile_store(cursor[b], wp.tile_scan_exclusive(counts))
    barrier(counts)  # the starts are stored
    for r in range(rounds):
        s = r * width + lane
        if s < total:
            v = row[s]
            ordered[b, int(wp.atomic_add(cursor, b, bucket_of(v, top), 1))] = v
    barrier(counts)  # every key is in its bucket, and the cursors are the buckets' ends
    for q in range(lane, NB, width):
        end = int(cursor[b, q])
        begin = int(0)
        if q > 0:
            begin = int(cursor[b, q - 1])
        sort_bucket(b, begin, end, ordered, idx)
    if lane == 0:
        limits[b] = top
    if src.shape[0] > 0:
        # the gather in the same launch (a launch of its own took 70-87 us for 500 x 4,096
        # rows): a lane a rank, after the barrier that makes every bucket's indices visible
        barrier(counts)
        for i in range(lane, k, width):
            points[b, i] = src[b, int(idx[b, i])]


# the kernel with no register cap, at any block_dim the registers allow (the tuning benchmark's
# widths): 120 registers a lane, so one 512-lane block fills an SM's register file (ncu, H100,
# session 22: 25% occupancy)
sample_sorted_kernel = wp.kernel(sample_sorted, name="sample_sorted_kernel")
# the same kernel with its registers capped by __launch_bounds__(lanes, blocks an SM), so that
# more blocks share an SM. H100, session 22 (500 x 61,200 -> 4,096, the kernel alone, indices /
# with the gather): uncapped 512 lanes 0.276 / 0.363 ms; (512, 2) 64 registers 0.250 / 0.327;
# (256, 3) 80 registers 0.316 / 0.396; (256, 4) 64 registers 0.286 / 0.373
BOUNDED = {bounds: wp.kernel(sample_sorted, name=f"sample_sorted_{bounds[0]}x{bounds[1]}_kernel", launch_bounds=bounds)
           for bounds in ((512, 2), (1024, 1), (256, 3), (256, 4))}
LAUNCH_BOUNDS = (512, 2)  # what a launch that names neither block_dim nor bounds takes

_NO_ROWS: dict = {}


def launch_sample_sorted(seed: int, n: int, keys: wp.array, cursor: wp.array, ordered: wp.array,
                         limits: wp.array, idx: wp.array, device: wp.DeviceLike,
                         stream: Optional[wp.Stream] = None, block_dim: Optional[int] = None,
                         src: Optional[wp.array] = None, points: Optional[wp.array] = None,
                         bounds: Optional[tuple] = None) -> None:
    """idx (B, k) int64: per cloud of n points, the point indices of its k smallest random keys
    (``sampling``'s keys for ``seed``), in key order; k <= ``sampling.MAX_SAMPLE`` < n.

    Scratch, filled by the call: keys and ordered (B, CAP) int64, cursor (B, NB) int32. limits
    (B,) int64: each cloud's threshold. ``block_dim``: the lanes a cloud on CUDA of the kernel
    without a register cap (the tuning benchmarks sweep it). ``src`` (B, n) and ``points`` (B, k) vec6, both or neither:
    points[b, i] = src[b, idx[b, i]], the sampled rows, in the same launch. ``bounds``: a key of
    ``BOUNDED`` (the kernel with capped registers, at its lanes). Neither block_dim nor bounds:
    ``BOUNDED[LAUNCH_BOUNDS]``."""
    B = idx.shape[0]
    if (src is None) != (points is None):
        raise ValueError("src, points: give both (the rows to gather and where they go) or neither")
    if src is None:
        dev = wp.get_device(stream.device if stream is not None else device)
        src = points = _NO_ROWS.get(dev.alias)
        if src is None:
            src = points = _NO_ROWS[dev.alias] = wp.empty((0, 0), dtype=vec6, device=dev)
    if block_dim is None and bounds is None:
        bounds = LAUNCH_BOUNDS
    kernel = sample_sorted_kernel
    if bounds is not None:
        kernel, block_dim = BOUNDED[tuple(bounds)], bounds[0]
    replay.launch_tiled(kernel, dim=[B], inputs=[wp.uint32(seed), n, src],
                        outputs=[keys, cursor, ordered, limits, idx, points], device=device, stream=stream,
                        block_dim=block_dim)
