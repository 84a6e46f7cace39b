"""Ordering each cloud's sampling candidates by key with a counting sort.

The candidates of a cloud (``sampling.CAP`` slots, about k + 4 sqrt(k) of them filled) have
random keys uniform below the cloud's threshold, so ``NB`` equal buckets of the key range hold
one or two each: count them, scan the counts, scatter each key into its bucket, then sort each
bucket (a lane, insertion sort) by the full key (random part, then index). Every step is a
flat launch over the slots or the buckets, with kernel boundaries as the barriers; the result
is the candidates in key order, exactly as sorting the whole row would give, where the
shared-memory sort (``tilesort.py``) takes a 256-lane block per cloud through ~90 bitonic
stages of 8,192 slots (877 us for 500 clouds on an H100, session 5).

``sample_sorted_kernel`` does the candidate pass and these steps in the cloud's one block,
with barriers for the kernel boundaries: one launch, each key written once, but 2.8x slower
on an H100 (0.98 against 0.35 ms for 500 x 61,200 -> 4,096, session 10; not profiled: a
cloud's 4,096 buckets are walked by its one block, not by the whole GPU).
"""

from typing import Optional

import warp as wp

from .blockreduce import barrier
from .sampling import CAP, EMPTY_KEY, KEY_SHIFT, cloud_key, draw_at, first_limit, next_limit
from . import replay

BLOCK_DIM = 256

wp.set_module_options({"enable_backward": False, "block_dim": BLOCK_DIM})

NB = wp.constant(4096)  # buckets a cloud


@wp.func
def bucket_of_draw(r: wp.int64, limit: wp.int64) -> int:
    # r * NB / limit for a random key r < limit: monotone in r, below NB
    return int(wp.min(wp.int64(NB - 1), r * wp.int64(NB) // wp.max(limit, wp.int64(1))))


@wp.func
def bucket_of(key: wp.int64, limit: wp.int64) -> int:
    return bucket_of_draw(key // KEY_SHIFT, limit)


@wp.func
def sort_slots(ordered: wp.array2d(dtype=wp.int64), b: int, begin: int, end: int):
    # insertion sort of row b's slots [begin, end): a bucket holds one or two keys
    for i in range(begin + 1, end):
        key = ordered[b, i]
        j = i - 1
        while j >= begin and ordered[b, j] > key:
            ordered[b, j + 1] = ordered[b, j]
            j -= 1
        ordered[b, j + 1] = key


@wp.kernel
def count_kernel(
    # inputs
    keys: wp.array2d(dtype=wp.int64),  # (B, CAP)
    limits: wp.array(dtype=wp.int64),
    # outputs
    counts: wp.array2d(dtype=wp.int32),  # (B, NB), zeroed
):
    b, i = wp.tid()
    key = keys[b, i]
    if key != EMPTY_KEY:
        wp.atomic_add(counts, b, bucket_of(key, limits[b]), 1)


@wp.kernel
def offsets_kernel(
    # inputs
    counts: wp.array2d(dtype=wp.int32),
    # outputs
    cursor: wp.array2d(dtype=wp.int32),  # (B, NB): where each bucket starts
):
    b, lane = wp.tid()
    t = wp.tile_load(counts[b], shape=NB)
    wp.tile_store(cursor[b], wp.tile_scan_exclusive(t))


@wp.kernel
def scatter_kernel(
    # inputs
    keys: wp.array2d(dtype=wp.int64),
    limits: wp.array(dtype=wp.int64),
    # state
    cursor: wp.array2d(dtype=wp.int32),  # advanced to each bucket's end
    # outputs
    ordered: wp.array2d(dtype=wp.int64),  # (B, CAP), filled with EMPTY_KEY
):
    b, i = wp.tid()
    key = keys[b, i]
    if key != EMPTY_KEY:
        ordered[b, int(wp.atomic_add(cursor, b, bucket_of(key, limits[b]), 1))] = key


@wp.kernel
def sort_buckets_kernel(
    # inputs
    counts: wp.array2d(dtype=wp.int32),
    cursor: wp.array2d(dtype=wp.int32),  # each bucket's end, after the scatter
    # outputs
    ordered: wp.array2d(dtype=wp.int64),  # each bucket sorted in place
):
    b, k = wp.tid()
    end = int(cursor[b, k])
    sort_slots(ordered, b, end - int(counts[b, k]), end)


@wp.kernel
def sample_sorted_kernel(
    # inputs
    seed: wp.uint32,
    n: int,
    k: int,
    # scratch
    ends: wp.array2d(dtype=wp.int32),  # (B, NB): counts, then starts, then ends of the buckets
    ordered: wp.array2d(dtype=wp.int64),  # (B, CAP)
    # outputs
    idx: wp.array2d(dtype=wp.int64),  # (B, k)
):
    # The whole sample of cloud b in one block: the threshold with the buckets' counts, a scan,
    # a scatter and each bucket's insertion sort, with barriers between the steps in place of
    # the five launches and two (B, CAP) intermediates of the candidate pass and
    # launch_sort_candidates. The draws are hashes: the scatter recomputes them rather than
    # reading them back.
    b, lane = wp.tid()
    width = wp.block_dim()
    key = cloud_key(seed, wp.uint32(3), b)
    for s in range(lane, NB, width):
        ends[b, s] = 0
    barrier()
    t = first_limit(n, k)
    lo = wp.float64(0.0)
    hi = wp.float64(-1.0)
    for _attempt in range(64):
        # count the survivors and their buckets in one pass: the first threshold almost always fits
        trial = wp.int64(t)
        mine = int(0)
        for j in range(lane, n, width):
            r = wp.int64(draw_at(key, j) >> wp.uint32(1))
            if r < trial:
                mine += 1
                wp.atomic_add(ends, b, bucket_of_draw(r, trial), 1)
        total = wp.tile_extract(wp.tile_sum(wp.tile(mine)), 0)
        if total >= k and total <= CAP:
            break
        for s in range(lane, NB, width):
            ends[b, s] = 0
        barrier()
        step = next_limit(total, k, t, lo, hi)
        t = step[0]
        lo = step[1]
        hi = step[2]
    limit = wp.int64(t)
    barrier()
    wp.tile_store(ends[b], wp.tile_scan_exclusive(wp.tile_load(ends[b], shape=NB)))
    barrier()
    for j in range(lane, n, width):
        r = wp.int64(draw_at(key, j) >> wp.uint32(1))
        if r < limit:
            ordered[b, int(wp.atomic_add(ends, b, bucket_of_draw(r, limit), 1))] = r * KEY_SHIFT + wp.int64(j)
    barrier()
    for q in range(lane, NB, width):
        end = int(ends[b, q])
        begin = int(0)
        if q > 0:
            begin = int(ends[b, q - 1])
        sort_slots(ordered, b, begin, end)
        for i in range(begin, wp.min(end, k)):
            idx[b, i] = ordered[b, i] % KEY_SHIFT


def launch_sort_candidates(keys: wp.array, limits: wp.array, counts: wp.array, cursor: wp.array, ordered: wp.array,
                           device: wp.DeviceLike, stream: Optional[wp.Stream] = None) -> None:
    """keys (B, CAP) int64 (``sampling.launch_sample_candidates``'s rows), limits (B,) int64 its
    thresholds -> ordered (B, CAP) int64, each row's keys in increasing order, then EMPTY_KEY.
    Scratch: counts and cursor (B, NB) int32; counts and ordered must come zeroed and filled
    with EMPTY_KEY."""
    B = keys.shape[0]
    common = dict(device=device, stream=stream, block_dim=BLOCK_DIM)
    replay.launch(count_kernel, dim=(B, CAP), inputs=[keys, limits], outputs=[counts], **common)
    replay.launch_tiled(offsets_kernel, dim=[B], inputs=[counts], outputs=[cursor], **common)
    replay.launch(scatter_kernel, dim=(B, CAP), inputs=[keys, limits, cursor], outputs=[ordered], **common)
    replay.launch(sort_buckets_kernel, dim=(B, NB), inputs=[counts, cursor], outputs=[ordered], **common)


def launch_sample_sorted(seed: int, n: int, k: int, ends: wp.array, ordered: wp.array, idx: wp.array,
                         device: wp.DeviceLike, stream: Optional[wp.Stream] = None) -> None:
    """idx (B, k) int64: per cloud, the indices of the k smallest of n random keys, in key order
    (``sampling.launch_sample_candidates`` then ``launch_sort_candidates``, in one launch).
    Scratch: ends (B, NB) int32 and ordered (B, CAP) int64, any contents; k <= MAX_SAMPLE."""
    replay.launch_tiled(sample_sorted_kernel, dim=[idx.shape[0]], inputs=[wp.uint32(seed), n, k],
                    outputs=[ends, ordered, idx], device=device, stream=stream, block_dim=BLOCK_DIM)
