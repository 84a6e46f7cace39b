"""Ordering each cloud's sampling candidates by key with a counting sort (CUDA's default).

The candidates of a cloud (``sampling.CAP`` slots, about k + 4 sqrt(k) of them filled) have
random keys uniform below the cloud's threshold, so ``NB`` equal buckets of the key range hold
one or two each: count them, scan the counts, scatter each key into its bucket, then sort each
bucket (a lane, insertion sort) by the full key (random part, then index), which puts every
key at its rank, and write the point indices of the first k ranks: the sample, in key order,
exactly as sorting the whole row would give it. Every step is a flat launch over the slots or
the buckets, with kernel boundaries as the barriers, where the shared-memory sort
(``tilesort.py``) takes a 256-lane block per cloud through ~90 bitonic stages of 8,192 slots
(877 us for 500 clouds on an H100, session 5).
"""

from typing import Optional

import warp as wp

from . import replay
from .sampling import CAP, EMPTY_KEY

BLOCK_DIM = 256

wp.set_module_options({"enable_backward": False, "block_dim": BLOCK_DIM})

NB = wp.constant(4096)  # buckets a cloud
INDEX_MASK = wp.constant(wp.int64(0xFFFFFFFF))  # a key's low 32 bits: its point index


@wp.func
def bucket_scale(limit: wp.int64) -> wp.float32:
    # NB / limit, for bucket_at (a cloud's threshold, computed once where a lane visits many keys)
    return wp.float32(NB) / wp.float32(wp.max(limit, wp.int64(1)))


@wp.func
def bucket_at(key: wp.int64, scale: wp.float32) -> int:
    # about r * NB / limit for the key's random part r < limit, below NB. Rounding to float32 and
    # truncating are monotone, so a bucket's keys all come before the next bucket's, which is all
    # the sort needs; an int64 division (a long instruction sequence on a GPU) ran twice a key
    return wp.min(NB - 1, int(wp.float32(key >> wp.int64(32)) * scale))


@wp.func
def bucket_of(key: wp.int64, limit: wp.int64) -> int:
    return bucket_at(key, bucket_scale(limit))


@wp.func
def sort_bucket(b: int, begin: int, end: int, ordered: wp.array2d(dtype=wp.int64), idx: wp.array2d(dtype=wp.int64)):
    """Sort cloud b's bucket ordered[b, begin:end] in place (insertion, full key) and write the
    point indices of its slots below k = idx.shape[1] to idx[b]."""
    for i in range(begin + 1, end):
        key = ordered[b, i]
        j = i - 1
        while j >= begin and ordered[b, j] > key:
            ordered[b, j + 1] = ordered[b, j]
            j -= 1
        ordered[b, j + 1] = key
    # a bucket's slots are its keys' final ranks: the first k ranks are the sample, in order
    for i in range(begin, wp.min(end, idx.shape[1])):
        idx[b, i] = ordered[b, i] & INDEX_MASK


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
    ordered: wp.array2d(dtype=wp.int64),  # (B, CAP)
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
    # state
    ordered: wp.array2d(dtype=wp.int64),  # each bucket sorted in place
    # outputs
    idx: wp.array2d(dtype=wp.int64),  # (B, k): the point indices of the k smallest keys
):
    b, bucket = wp.tid()
    end = int(cursor[b, bucket])
    sort_bucket(b, end - int(counts[b, bucket]), end, ordered, idx)


def launch_sort_candidates(keys: wp.array, limits: wp.array, counts: wp.array, cursor: wp.array, ordered: wp.array,
                           idx: wp.array, device: wp.DeviceLike, stream: Optional[wp.Stream] = None) -> None:
    """keys (B, CAP) int64 (``sampling.launch_sample_candidates``'s rows, at least k of them
    filled), limits (B,) int64 their thresholds -> idx (B, k) int64, each row's point indices of
    its k smallest keys, in key order. Scratch: counts and cursor (B, NB) int32, ordered
    (B, CAP) int64 (each row's keys in key order, then slots left as they came); counts must
    come zeroed."""
    B = keys.shape[0]
    common = dict(device=device, stream=stream, block_dim=BLOCK_DIM)
    replay.launch(count_kernel, dim=(B, CAP), inputs=[keys, limits], outputs=[counts], **common)
    replay.launch_tiled(offsets_kernel, dim=[B], inputs=[counts], outputs=[cursor], **common)
    replay.launch(scatter_kernel, dim=(B, CAP), inputs=[keys, limits, cursor], outputs=[ordered], **common)
    replay.launch(sort_buckets_kernel, dim=(B, NB), inputs=[counts, cursor], outputs=[ordered, idx], **common)
