"""The random sample in one launch: a block a cloud finds its candidates and puts them in key order.

The same result as ``sampling.launch_sample_candidates`` followed by
``bucketsort.launch_sort_candidates`` (the k smallest random keys of each cloud, in key order),
with the counting sort's steps run by the block that found the candidates: the bucket counts
live in shared memory, the block's barriers stand where the kernel boundaries stood, and a step
visits the ~k + 4 sqrt(k) filled slots of the cloud's row rather than all ``CAP``.

CUDA's default since session 22 (``downsample.CUDA_SORT = "fused"``), with its registers capped
so that two 512-lane blocks share an SM (``LAUNCH_BOUNDS``), and with ``downsample_pcd``'s gather
of the sampled rows in the same launch. Since session 23 the buckets come from a float32 scale
(``bucketsort.bucket_at``: an int64 division ran twice a key) and the bucket starts stay in shared
memory for the sort. H200, session 23 (500 clouds of 61,200 points -> 4,096,
bench/sample_phases.py): 0.274 ms with the gather (session 22's code 0.314-0.332), of which
the candidates (two hashing passes over every point) 106 us, count 14, scatter 41, sort 52,
gather 61. Tried and slower as a whole (bench/RESULTS.md, session 23): one hashing pass with a
block counter handing out the slots (candidates 127 us), a survivor mask so that the second pass
hashes only the survivors (candidates 97 us but the kernel 0.284-0.337 ms: its local memory), the
buckets sorted in shared memory (0.377), four gathered rows in flight a lane (0.297). Session
21's staging-row forms were slower too (275-302 us on an H200). Session 26, H100: two points a
lane an iteration in both hashing passes (``sampling.count_below``) took the candidates from 112
to 95 us and the kernel from 0.305 to 0.293 ms (the ``downsample_pcd`` call 0.312 -> 0.303 ms).
Session 28, H100, tried and not kept: the count's outcomes for a lane's first 128 points in two
64-bit words, so that the write hashes again only the survivors (found by their lowest set bit):
the candidates 102 -> 85-91 us, but the kernel 0.299 -> 0.296-0.302 ms and the call 0.310 ->
0.311 (`bench/gpu_session.sh sampling_ab`, new, old, new in one run): it took the capped
kernels from a 32- to a 624-byte stack and the uncapped one from 116 to 240 registers, past what a
512-lane launch may use.
"""

import functools
from typing import Any, Optional

import warp as wp

from . import replay
from .bucketsort import NB, bucket_at, bucket_scale, sort_bucket
from .pointcloud import vec6
from .sampling import candidate_limit, cloud_key, write_candidates

# a block a cloud: 500 clouds of 256 lanes leave an H100's SMs about half full (session 20's
# ncu of the candidate pass: 35% occupancy), so the block is wider than the other modules'
# (H100, session 22, uncapped: 256 lanes 0.386 ms, 512 lanes 0.276 for the indices; 1,024 exceed
# the registers)
BLOCK_DIM = 512

wp.set_module_options({"enable_backward": False, "block_dim": BLOCK_DIM})

# the kernel's steps, in order: a profile (bench/sample_phases.py) builds kernels that stop after
# any of them; the library's run them all
PHASES = ("candidates", "count", "scatter", "sort", "gather")


@wp.func
def barrier(t: Any):
    # a scatter that adds nothing: only the block barrier that ends every tile_scatter_add,
    # which also makes the lanes' global writes visible to the block
    wp.tile_scatter_add(t, 0, 0, False)


def _sample_sorted(upto: int = len(PHASES)):
    """The kernel's body, running the first ``upto`` of ``PHASES``."""

    def sample_sorted(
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
        if wp.static(upto > 1):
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
        if wp.static(upto > 2):
            barrier(counts)  # the starts are stored, and kept in shared memory
            for r in range(rounds):
                s = r * width + lane
                if s < total:
                    v = row[s]
                    ordered[b, int(wp.atomic_add(cursor, b, bucket_at(v, scale), 1))] = v
            if wp.static(upto > 3):
                barrier(counts)  # every key is in its bucket
                for q in range(lane, NB, width):
                    end = total
                    if q + 1 < NB:
                        end = int(wp.tile_extract(counts, q + 1))
                    sort_bucket(b, int(wp.tile_extract(counts, q)), end, ordered, idx)
        if wp.static(upto > 4):
            if src.shape[0] > 0:
                # the gather in the same launch (a launch of its own took 70-87 us for 500 x 4,096
                # rows): a lane a rank, after the barrier that makes every bucket's indices visible
                barrier(counts)
                for i in range(lane, k, width):
                    points[b, i] = src[b, int(idx[b, i])]

    return sample_sorted


# the kernel with no register cap, at any block_dim the registers allow (the tuning benchmark's
# widths): 120 registers a lane, so one 512-lane block fills an SM's register file (ncu, H100,
# session 22: 25% occupancy)
sample_sorted_kernel = wp.kernel(_sample_sorted(), name="sample_sorted_kernel")
# the same kernel with its registers capped by __launch_bounds__(lanes, blocks an SM), so that
# more blocks share an SM. H100, session 22 (500 x 61,200 -> 4,096, the kernel alone, indices /
# with the gather): uncapped 512 lanes 0.276 / 0.363 ms; (512, 2) 64 registers 0.250 / 0.327;
# (256, 3) 80 registers 0.316 / 0.396; (256, 4) 64 registers 0.286 / 0.373
BOUNDED = {bounds: wp.kernel(_sample_sorted(), name=f"sample_sorted_{bounds[0]}x{bounds[1]}_kernel",
                             launch_bounds=bounds)
           for bounds in ((512, 2), (1024, 1), (256, 3), (256, 4))}
LAUNCH_BOUNDS = (512, 2)  # what a launch that names neither block_dim nor bounds takes


@functools.lru_cache(maxsize=None)
def profile_kernel(upto: int) -> wp.Kernel:
    """The kernel at ``LAUNCH_BOUNDS`` running the first ``upto`` of ``PHASES``, in a module of its
    own (compiled only where launched): bench/sample_phases.py times each step by the difference."""
    return wp.kernel(_sample_sorted(upto), name=f"sample_sorted_{upto}_kernel", launch_bounds=LAUNCH_BOUNDS,
                     module="unique", enable_backward=False)


_NO_ROWS: dict = {}


def launch_sample_sorted(seed: int, n: int, keys: wp.array, cursor: wp.array, ordered: wp.array,
                         limits: wp.array, idx: wp.array, device: wp.DeviceLike,
                         stream: Optional[wp.Stream] = None, block_dim: Optional[int] = None,
                         src: Optional[wp.array] = None, points: Optional[wp.array] = None,
                         bounds: Optional[tuple] = None, kernel: Optional[wp.Kernel] = None) -> None:
    """idx (B, k) int64: per cloud of n points, the point indices of its k smallest random keys
    (``sampling``'s keys for ``seed``), in key order; k <= ``sampling.MAX_SAMPLE`` < n.

    Scratch, filled by the call: keys and ordered (B, CAP) int64, cursor (B, NB) int32. limits
    (B,) int64: each cloud's threshold. ``block_dim``: the lanes a cloud on CUDA of the kernel
    without a register cap (the tuning benchmarks sweep it). ``src`` (B, n) and ``points`` (B, k) vec6, both or neither:
    points[b, i] = src[b, idx[b, i]], the sampled rows, in the same launch. ``bounds``: a key of
    ``BOUNDED`` (the kernel with capped registers, at its lanes). Neither block_dim nor bounds:
    ``BOUNDED[LAUNCH_BOUNDS]``. ``kernel``: one of ``profile_kernel``'s instead."""
    B = idx.shape[0]
    if (src is None) != (points is None):
        raise ValueError("src, points: give both (the rows to gather and where they go) or neither")
    if src is None:
        dev = wp.get_device(stream.device if stream is not None else device)
        src = points = _NO_ROWS.get(dev.alias)
        if src is None:
            src = points = _NO_ROWS[dev.alias] = wp.empty((0, 0), dtype=vec6, device=dev)
    if kernel is not None:
        block_dim = LAUNCH_BOUNDS[0]
    else:
        if block_dim is None and bounds is None:
            bounds = LAUNCH_BOUNDS
        kernel = sample_sorted_kernel
        if bounds is not None:
            kernel, block_dim = BOUNDED[tuple(bounds)], bounds[0]
    replay.launch_tiled(kernel, dim=[B], inputs=[wp.uint32(seed), n, src],
                        outputs=[keys, cursor, ordered, limits, idx, points], device=device, stream=stream,
                        block_dim=block_dim)
