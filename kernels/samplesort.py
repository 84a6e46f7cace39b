"""The random sample in one launch (and a second for the tails): a block a cloud finds its
candidates and puts them in key order.

The same result as ``sampling.launch_sample_candidates`` followed by
``bucketsort.launch_sort_candidates`` (the k smallest random keys of each cloud, in key order),
by one block a cloud:

1. one pass over the cloud's points at the first threshold (``sampling.first_limit``): each
   lane keeps its survivors in its own column of the cloud's staging row (slot m * lanes +
   lane), so no second pass is needed to place them. Where a lane's column overflows, or the
   count misses [k, CAP] (both far out in the tails: ``stage_length``), the cloud is left to a
   second launch (``redo_kernel``: the threshold search and compact write of ``sampling``),
   which the other clouds leave at once;
2. the bucket counts (``bucketsort``'s buckets) in shared memory, then their offsets by a scan
   of each lane's run of buckets;
3. each lane scatters its survivors into their buckets (an atomic cursor a bucket);
4. a lane a run of buckets sorts each bucket (insertion, full key) and writes the indices of
   the first k ranks.

On an H100 the five launches it replaces took 274 us for 500 clouds of 61,200 points, 184 us of
them the four sorting launches, each sweeping 8,192 slots a cloud (session 20); the candidate
pass hashed every point twice (count, then write). A first one-launch form (session 21, H200)
scanned the bucket counts as one 4,096-element tile: 124 registers a lane and 37 KB of shared
memory, one block an SM, 231 us; a second (one hashing pass, lanes' runs scanned) still had 106
registers a lane with the threshold search inlined (274 us), which now has a launch of its own.
"""

import math
from typing import Any, Optional

import warp as wp

from . import replay
from .bucketsort import INDEX_MASK, NB, bucket_of
from .sampling import (CAP, KEY_SHIFT, candidate_limit, cloud_key, draw_at, expected_candidates, first_limit,
                       write_candidates)

# 512 lanes a cloud: on an H200 (session 21) 128, 256 and 512 lanes gave the indices in 0.343,
# 0.516 and 0.318 ms a call (bench/downsample.py's sweep)
BLOCK_DIM = 512

wp.set_module_options({"enable_backward": False, "block_dim": BLOCK_DIM})


@wp.func
def barrier(t: Any):
    # a scatter that adds nothing: only the block barrier that ends every tile_scatter_add,
    # which also makes the lanes' global writes visible to the block
    wp.tile_scatter_add(t, 0, 0, False)


@wp.func
def sort_into(row: wp.array(dtype=wp.int64), lane: int, width: int, mine: int, deepest: int, top: wp.int64, b: int,
              cursor: wp.array2d(dtype=wp.int32), ordered: wp.array2d(dtype=wp.int64),
              idx: wp.array2d(dtype=wp.int64)):
    """Steps 2-4 for cloud b: this lane's ``mine`` candidates at row[m * width + lane] (the
    deepest lane's ``deepest``), keys below ``top``."""
    k = idx.shape[1]
    counts = wp.tile_zeros(shape=(NB,), dtype=wp.int32, storage="shared")
    barrier(counts)  # the row is written, the counts zeroed
    for m in range(deepest):
        q = int(0)
        if m < mine:
            q = bucket_of(row[m * width + lane], top)
        wp.tile_scatter_add(counts, q, 1, m < mine)
    # bucket starts: each lane's run of buckets summed, the runs scanned across the block
    run = (NB + width - 1) // width
    q0 = wp.min(NB, lane * run)
    q1 = wp.min(NB, q0 + run)
    held = int(0)
    for q in range(q0, q1):
        held += counts[q]
    at = wp.untile(wp.tile_scan_exclusive(wp.tile(held)))
    for q in range(q0, q1):
        cursor[b, q] = at
        at += counts[q]
    barrier(counts)  # the starts are stored
    for m in range(mine):
        v = row[m * width + lane]
        ordered[b, int(wp.atomic_add(cursor, b, bucket_of(v, top), 1))] = v
    barrier(counts)  # every key is in its bucket, and the cursors are the buckets' ends
    for q in range(q0, q1):
        end = int(cursor[b, q])
        begin = end - counts[q]
        for i in range(begin + 1, end):
            v = ordered[b, i]
            j = i - 1
            while j >= begin and ordered[b, j] > v:
                ordered[b, j + 1] = ordered[b, j]
                j -= 1
            ordered[b, j + 1] = v
        # a bucket's slots are its keys' final ranks: the first k ranks are the sample, in order
        for i in range(begin, wp.min(end, k)):
            idx[b, i] = ordered[b, i] & INDEX_MASK


@wp.kernel
def sample_sorted_kernel(
    # inputs
    seed: wp.uint32,
    n: int,
    # scratch
    stage: wp.array2d(dtype=wp.int64),  # (B, S): the candidates, slot m * lanes + lane
    cursor: wp.array2d(dtype=wp.int32),  # (B, NB): bucket starts, then ends
    ordered: wp.array2d(dtype=wp.int64),  # (B, CAP): the candidates in key order
    # outputs
    redo: wp.array(dtype=wp.int32),  # (B,) 1 where the cloud is left to redo_kernel
    limits: wp.array(dtype=wp.int64),  # (B,) each cloud's threshold
    idx: wp.array2d(dtype=wp.int64),  # (B, k): the point indices of the k smallest keys
):
    b, lane = wp.tid()
    width = wp.block_dim()
    k = idx.shape[1]
    key = cloud_key(seed, wp.uint32(3), b)
    row = stage[b]
    depth = row.shape[0] // width  # slots in a lane's column
    limit = wp.uint32(wp.int64(first_limit(n, k)))
    mine = int(0)
    for j in range(lane, n, width):
        r = draw_at(key, j) >> wp.uint32(1)
        if r < limit:
            if mine < depth:
                row[mine * width + lane] = wp.int64(r) * KEY_SHIFT + wp.int64(j)
            mine += 1
    total = wp.tile_extract(wp.tile_sum(wp.tile(mine)), 0)
    deepest = wp.tile_extract(wp.tile_max(wp.tile(mine)), 0)
    ok = total >= k and total <= CAP and deepest <= depth
    if lane == 0:
        redo[b] = wp.where(ok, 0, 1)
        limits[b] = wp.int64(limit)
    if ok:
        sort_into(row, lane, width, mine, deepest, wp.int64(limit), b, cursor, ordered, idx)


@wp.kernel
def redo_kernel(
    # inputs
    seed: wp.uint32,
    n: int,
    redo: wp.array(dtype=wp.int32),
    # scratch
    stage: wp.array2d(dtype=wp.int64),
    cursor: wp.array2d(dtype=wp.int32),
    ordered: wp.array2d(dtype=wp.int64),
    # outputs
    limits: wp.array(dtype=wp.int64),
    idx: wp.array2d(dtype=wp.int64),
):
    # the tails, in a launch of their own so that the threshold search's registers do not
    # weigh on the first kernel: search, write the survivors compactly (slot s: lane s % lanes)
    b, lane = wp.tid()
    if redo[b] == 0:
        return
    width = wp.block_dim()
    key = cloud_key(seed, wp.uint32(3), b)
    row = stage[b]
    limit, total, mine, written = candidate_limit(key, n, idx.shape[1], lane, width, row, 0)
    if not written:
        write_candidates(key, n, lane, width, limit, mine, row, 0)
    if lane == 0:
        limits[b] = wp.int64(limit)
    sort_into(row, lane, width, wp.max(0, (total - lane + width - 1) // width), (total + width - 1) // width,
              wp.int64(limit), b, cursor, ordered, idx)


def stage_length(n: int, k: int, lanes: int = BLOCK_DIM) -> int:
    """Slots of a cloud's staging row for n points, a sample of k and ``lanes`` lanes a block:
    columns deep enough that a lane overflows its own (about n / lanes points, each kept with
    probability ~ (k + 4 sqrt(k)) / n) about once in 10^9 lanes, and never fewer than CAP (the
    fallback writes up to CAP survivors compactly; one-lane CPU blocks use the row whole)."""
    mean = expected_candidates(n, k) / lanes
    depth = math.ceil(mean + 6.0 * math.sqrt(mean) + 8.0)
    return max(int(CAP), depth * lanes)


def launch_sample_sorted(seed: int, n: int, stage: wp.array, cursor: wp.array, ordered: wp.array, redo: wp.array,
                         limits: wp.array, idx: wp.array, device: wp.DeviceLike,
                         stream: Optional[wp.Stream] = None, block_dim: int = BLOCK_DIM) -> None:
    """idx (B, k) int64: per cloud of n points, the point indices of its k smallest random keys
    (``sampling``'s keys for ``seed``), in key order; k <= ``sampling.MAX_SAMPLE`` < n.

    Scratch, filled by the call: stage (B, S) int64 with S >= CAP (``stage_length``: its
    columns, S // lanes deep, hold the lanes' survivors), ordered (B, CAP) int64, cursor
    (B, NB) int32, redo (B,) int32 (the clouds the second launch finishes). limits (B,) int64:
    each cloud's threshold. ``block_dim``: the lanes a cloud on CUDA (the tuning benchmark
    sweeps it)."""
    B = idx.shape[0]
    common = dict(device=device, stream=stream, block_dim=block_dim)
    replay.launch_tiled(sample_sorted_kernel, dim=[B], inputs=[wp.uint32(seed), n],
                        outputs=[stage, cursor, ordered, redo, limits, idx], **common)
    replay.launch_tiled(redo_kernel, dim=[B], inputs=[wp.uint32(seed), n, redo],
                        outputs=[stage, cursor, ordered, limits, idx], **common)
