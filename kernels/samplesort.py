"""The random sample in one launch: a block a cloud finds its candidates and puts them in key order.

The same result as ``sampling.launch_sample_candidates`` followed by
``bucketsort.launch_sort_candidates`` (the k smallest random keys of each cloud, in key order),
with the counting sort's steps run by the block that found the candidates: the bucket counts
live in shared memory, the block's barriers stand where the kernel boundaries stood, and a step
visits the ~k + 4 sqrt(k) filled slots of the cloud's row rather than all ``CAP``.

It is not the default (``downsample.CUDA_SORT`` stays "bucket"). On an H200 (session 21, 500
clouds of 61,200 points, torch.profiler) its kernel took 231 us at 512 lanes against 258 us for
the five launches it replaces (85 + 34 + 28 + 58 + 54 us), but the call as a whole was no
faster by the benchmark's timings (indices 0.377 against 0.354 ms; the call 0.398 against
0.435), and 231 us with the gather's 70 leave the 0.3 ms goal missed: 124 registers a lane and
37 KB of shared memory (the 4,096-bucket scan as one tile) hold it to one block an SM. Two later
forms were slower (bench/RESULTS.md, session 21): one hashing pass, survivors in each lane's
column of a staging row, the bucket offsets by a scan of the lanes' runs (106 registers, 275
us), and that with the threshold search in a launch of its own (80 registers, 275-302 us): their
sort steps, a lane a run of buckets, are latency-bound where the flat launches spread them over
16,000 blocks.
"""

from typing import Any, Optional

import warp as wp

from . import replay
from .bucketsort import NB, bucket_of, sort_bucket
from .sampling import candidate_limit, cloud_key, write_candidates

# a block a cloud: 500 clouds of 256 lanes leave an H100's SMs about half full (session 20's
# ncu of the candidate pass: 35% occupancy), so the block is wider than the other modules'
# (H200, session 21: 256 lanes 0.393 ms, 512 lanes 0.377 for the indices; 1,024 exceed the registers)
BLOCK_DIM = 512

wp.set_module_options({"enable_backward": False, "block_dim": BLOCK_DIM})


@wp.func
def barrier(t: Any):
    # a scatter that adds nothing: only the block barrier that ends every tile_scatter_add,
    # which also makes the lanes' global writes visible to the block
    wp.tile_scatter_add(t, 0, 0, False)


@wp.kernel
def sample_sorted_kernel(
    # inputs
    seed: wp.uint32,
    n: int,
    # scratch
    keys: wp.array2d(dtype=wp.int64),  # (B, CAP): the candidates, in the order found
    cursor: wp.array2d(dtype=wp.int32),  # (B, NB): bucket starts, then ends
    ordered: wp.array2d(dtype=wp.int64),  # (B, CAP): the candidates in key order
    # outputs
    limits: wp.array(dtype=wp.int64),  # (B,) each cloud's threshold
    idx: wp.array2d(dtype=wp.int64),  # (B, k): the point indices of the k smallest keys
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


def launch_sample_sorted(seed: int, n: int, keys: wp.array, cursor: wp.array, ordered: wp.array,
                         limits: wp.array, idx: wp.array, device: wp.DeviceLike,
                         stream: Optional[wp.Stream] = None, block_dim: int = BLOCK_DIM) -> None:
    """idx (B, k) int64: per cloud of n points, the point indices of its k smallest random keys
    (``sampling``'s keys for ``seed``), in key order; k <= ``sampling.MAX_SAMPLE`` < n.

    Scratch, filled by the call: keys and ordered (B, CAP) int64, cursor (B, NB) int32. limits
    (B,) int64: each cloud's threshold. ``block_dim``: the lanes a cloud on CUDA (the
    tuning benchmarks sweep it)."""
    B = idx.shape[0]
    replay.launch_tiled(sample_sorted_kernel, dim=[B], inputs=[wp.uint32(seed), n],
                        outputs=[keys, cursor, ordered, limits, idx], device=device, stream=stream,
                        block_dim=block_dim)
