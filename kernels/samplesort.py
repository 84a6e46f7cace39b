"""Uniform sampling without replacement in one launch: a block a cloud finds its candidates, puts
them in key order and, for ``downsample_pcd``, gathers the sampled rows (CUDA's path).

The result is ``sampling``'s rule, the k smallest random keys of each cloud in key order, the
same as the CPU's path (``sampling.launch_sample_candidates``, then torch's sort of the
candidate rows). The block's steps, separated by block barriers:

1. threshold pass (``sampling.candidate_limit``, ``sampling.write_candidates``): the cloud's
   k <= total <= CAP candidates (about k + 4 sqrt(k)) in its row of ``keys``;
2. count: the candidates' random keys are uniform below the threshold, so ``NB`` equal buckets
   of that range hold about one each; their counts live in shared memory;
3. scan the counts: each bucket's first slot, kept in shared memory;
4. scatter each key into its bucket of ``ordered``;
5. sort each bucket (a lane a bucket, insertion sort by the full key): every key is then at
   its rank, and the first k ranks are the sample;
6. gather (``downsample_pcd``): the sampled rows, a lane a rank.

Each step visits the row's ``total`` filled slots, not all ``CAP``. Why this form, and the forms
measured against it: docs/design/sampling.md.
"""

from typing import Any, Optional

import warp as wp

from . import replay
from .pointcloud import vec6
from .sampling import candidate_limit, cloud_key, write_candidates

# a block a cloud: a batch of clouds (500 of them) in narrower blocks leaves the SMs part idle,
# hence wider blocks than the other modules'; 1,024 lanes exceed the registers
BLOCK_DIM = 512
# the registers capped (__launch_bounds__: 64 a lane) so that two blocks share an SM (uncapped,
# one block fills an SM's register file). A change to the kernel must keep it free of spills at
# this cap (cuobjdump --dump-resource-usage); see docs/design/sampling.md
LAUNCH_BOUNDS = (BLOCK_DIM, 2)

wp.set_module_options({"enable_backward": False, "block_dim": BLOCK_DIM})

# buckets a cloud: at most CAP = 2 NB uniform candidates, so on average at most two a bucket and
# every insertion sort short; their counts (int32) fit a block's shared memory
NB = wp.constant(4096)
INDEX_MASK = wp.constant(wp.int64(0xFFFFFFFF))  # a key's low 32 bits: its point index


@wp.func
def bucket_scale(limit: wp.int64) -> wp.float32:
    # NB / limit, for bucket_at (a cloud's threshold, computed once where a lane visits many keys)
    return wp.float32(NB) / wp.float32(wp.max(limit, wp.int64(1)))


@wp.func
def bucket_at(key: wp.int64, scale: wp.float32) -> int:
    # about r * NB / limit for the key's random part r < limit, below NB. Rounding to float32 and
    # truncating are monotone, so a bucket's keys all come before the next bucket's, which is all
    # the sort needs; an int64 division (a long instruction sequence on a GPU) would run twice a key
    return wp.min(NB - 1, int(wp.float32(key >> wp.int64(32)) * scale))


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


@wp.func
def barrier(t: Any):
    # a scatter that adds nothing: only the block barrier that ends every tile_scatter_add,
    # which also makes the lanes' global writes visible to the block
    wp.tile_scatter_add(t, 0, 0, False)


@wp.kernel(launch_bounds=LAUNCH_BOUNDS)
def sample_sorted_kernel(
    # inputs
    seed: wp.uint32,
    n: int,
    src: wp.array2d(dtype=vec6),  # (B, n) the clouds' rows, or (0, 0): indices only
    # scratch
    keys: wp.array2d(dtype=wp.int64),  # (B, CAP): the candidates, in the order found
    cursor: wp.array2d(dtype=wp.int32),  # (B, NB): the buckets' write cursors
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
    if lane == 0:
        limits[b] = top
    scale = bucket_scale(top)
    rounds = (total + width - 1) // width
    # the bucket counts, and after the scan each bucket's first slot
    counts = wp.tile_zeros(shape=(NB,), dtype=wp.int32, storage="shared")
    barrier(counts)  # the row is written
    for r in range(rounds):
        s = r * width + lane
        q = int(0)
        if s < total:
            q = bucket_at(row[s], scale)
        wp.tile_scatter_add(counts, q, 1, s < total)
    starts = wp.tile_scan_exclusive(counts)
    wp.tile_store(cursor[b], starts)
    wp.tile_assign(counts, starts)
    barrier(counts)  # the starts are stored, and kept in shared memory
    for r in range(rounds):
        s = r * width + lane
        if s < total:
            v = row[s]
            ordered[b, int(wp.atomic_add(cursor, b, bucket_at(v, scale), 1))] = v
    barrier(counts)  # every key is in its bucket
    for q in range(lane, NB, width):
        end = total
        if q + 1 < NB:
            end = int(wp.tile_extract(counts, q + 1))
        sort_bucket(b, int(wp.tile_extract(counts, q)), end, ordered, idx)
    if src.shape[0] > 0:
        # the gather in the same launch, a lane a rank, after the barrier that makes every
        # bucket's indices visible
        barrier(counts)
        for i in range(lane, k, width):
            points[b, i] = src[b, int(idx[b, i])]


_NO_ROWS: dict = {}


def launch_sample_sorted(seed: int, n: int, keys: wp.array, cursor: wp.array, ordered: wp.array,
                         limits: wp.array, idx: wp.array, device: wp.DeviceLike,
                         stream: Optional[wp.Stream] = None, src: Optional[wp.array] = None,
                         points: Optional[wp.array] = None) -> None:
    """idx (B, k) int64: per cloud of n points, the point indices of its k smallest random keys
    (``sampling``'s keys for ``seed``), in key order; k <= ``sampling.MAX_SAMPLE`` < n.

    Scratch, filled by the call: keys and ordered (B, CAP) int64, cursor (B, NB) int32. limits
    (B,) int64: each cloud's threshold. ``src`` (B, n) and ``points`` (B, k) vec6, both or
    neither: points[b, i] = src[b, idx[b, i]], the sampled rows, in the same launch.

    Raises:
        ValueError: one of ``src`` and ``points`` given without the other.
    """
    B = idx.shape[0]
    if (src is None) != (points is None):
        raise ValueError("src, points: give both (the rows to gather and where they go) or neither")
    if src is None:
        dev = wp.get_device(stream.device if stream is not None else device)
        src = points = _NO_ROWS.get(dev.alias)
        if src is None:
            src = points = _NO_ROWS[dev.alias] = wp.empty((0, 0), dtype=vec6, device=dev)
    replay.launch_tiled(sample_sorted_kernel, dim=[B], inputs=[wp.uint32(seed), n, src],
                        outputs=[keys, cursor, ordered, limits, idx, points], device=device, stream=stream,
                        block_dim=BLOCK_DIM)
