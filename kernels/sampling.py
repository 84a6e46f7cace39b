"""Random draws for downsampling: FPS start points, padding with replacement, and uniform
sampling without replacement. Every draw is a counter-based hash of (seed, cloud, counter),
so results depend only on the seed, never on the device or the launch configuration."""

from typing import Optional

import warp as wp

from . import replay

BLOCK_DIM = 256

wp.set_module_options({"enable_backward": False, "block_dim": BLOCK_DIM})

# odd 32-bit multipliers, as typed constants (a bare literal above 2**31 would be an int32)
M1 = wp.constant(wp.uint32(0x7FEB352D))
M2 = wp.constant(wp.uint32(0x846CA68B))
GOLDEN = wp.constant(wp.uint32(0x9E3779B9))
M3 = wp.constant(wp.uint32(0x85EBCA6B))


@wp.func
def mix32(x: wp.uint32) -> wp.uint32:
    # lowbias32 (Chris Wellons): a strong 32-bit integer finaliser
    x = x ^ (x >> wp.uint32(16))
    x = x * M1
    x = x ^ (x >> wp.uint32(15))
    x = x * M2
    x = x ^ (x >> wp.uint32(16))
    return x


@wp.func
def cloud_key(seed: wp.uint32, stream: wp.uint32, cloud: int) -> wp.uint32:
    return mix32(seed ^ mix32(stream + GOLDEN * wp.uint32(cloud + 1)))


@wp.func
def draw_at(key: wp.uint32, counter: int) -> wp.uint32:
    # draw() with the cloud's part computed once (a loop over a cloud's points hoists it)
    return mix32(key + wp.uint32(counter) * M3)


@wp.func
def draw(seed: wp.uint32, stream: wp.uint32, cloud: int, counter: int) -> wp.uint32:
    return draw_at(cloud_key(seed, stream, cloud), counter)


@wp.func
def below(r: wp.uint32, n: int) -> int:
    # r * n / 2**32: unbiased enough for n << 2**32 (bias < n / 2**32)
    return int((wp.uint64(r) * wp.uint64(n)) >> wp.uint64(32))


@wp.kernel
def random_start_kernel(
    # inputs
    seed: wp.uint32,
    n: int,
    # outputs
    start: wp.array(dtype=wp.int64),
):
    b = wp.tid()
    start[b] = wp.int64(below(draw(seed, wp.uint32(1), b, 0), n))


@wp.kernel
def pad_indices_kernel(
    # inputs
    seed: wp.uint32,
    n: int,
    # outputs
    idx: wp.array2d(dtype=wp.int64),
):
    # the seed's N <= num_points rule: all points in order, then uniform draws with replacement
    b, i = wp.tid()
    v = i
    if i >= n:
        v = below(draw(seed, wp.uint32(2), b, i), n)
    idx[b, i] = wp.int64(v)


def launch_random_start(seed: int, n: int, start: wp.array, device: wp.DeviceLike,
                        stream: Optional[wp.Stream] = None) -> None:
    replay.launch(random_start_kernel, dim=start.shape[0], inputs=[wp.uint32(seed), n], outputs=[start],
                  device=device, stream=stream, block_dim=BLOCK_DIM)


def launch_pad_indices(seed: int, n: int, idx: wp.array, device: wp.DeviceLike,
                       stream: Optional[wp.Stream] = None) -> None:
    replay.launch(pad_indices_kernel, dim=idx.shape, inputs=[wp.uint32(seed), n], outputs=[idx],
                  device=device, stream=stream, block_dim=BLOCK_DIM)


# ---- uniform sampling without replacement ------------------------------------------------
#
# Every point j of cloud b gets a 31-bit random key r_j = draw(seed, 3, b, j) >> 1. The sample
# is the num_points smallest keys (ties to the lower index), in key order: a uniformly random
# ordered subset, the distribution of the seed's randperm(N)[:num_points]. Instead of sorting
# all N keys, a first pass keeps the points whose key is below a threshold chosen so that
# comfortably more than num_points (and at most CAP) survive, and only the survivors are put in
# key order: on CUDA in the same launch (samplesort.py), on the CPU by torch's sort of the
# candidate rows (downsample.sample_without_replacement). The threshold is re-chosen in the
# kernel until the count fits, so the result is exact for every seed. See
# docs/design/sampling.md.

CAP = wp.constant(8192)  # a cloud's candidate slots
# the largest num_points whose expected survivors (first_limit's k + 4 sqrt(k) + 32) stay more
# than 7 standard deviations below CAP, so that the first threshold almost always fits; larger
# samples sort every point's key (launch_point_keys)
MAX_SAMPLE = 7168
KEY_SHIFT = wp.constant(wp.int64(4294967296))  # a key is r << 32 | j: random part, then index
EMPTY_KEY = wp.constant(wp.int64(9223372036854775807))  # a free slot: sorts after every key


@wp.func
def first_limit(n: int, k: int) -> wp.float64:
    # threshold on the 31-bit key: expect k + 4 sqrt(k) + 32 survivors (then bisect on the count)
    target = wp.float64(k) + wp.float64(4.0) * wp.sqrt(wp.float64(k)) + wp.float64(32.0)
    return wp.min(wp.float64(2147483648.0), wp.ceil(target / wp.float64(n) * wp.float64(2147483648.0)))


@wp.func
def count_below(key: wp.uint32, n: int, lane: int, width: int, limit: wp.uint32) -> int:
    # this lane's points (lane, lane + width, ...) whose key is below limit, two an iteration:
    # their hashes are independent chains the SM can overlap (one chain a lane stalls on each
    # multiply's fixed latency); four an iteration gain nothing more (docs/design/sampling.md)
    mine = int(0)
    j = lane
    while j + width < n:
        r0 = draw_at(key, j) >> wp.uint32(1)
        r1 = draw_at(key, j + width) >> wp.uint32(1)
        mine += wp.where(r0 < limit, 1, 0) + wp.where(r1 < limit, 1, 0)
        j += 2 * width
    if j < n:
        if (draw_at(key, j) >> wp.uint32(1)) < limit:
            mine += 1
    return mine


@wp.func
def candidate_limit(key: wp.uint32, n: int, k: int, lane: int, width: int,
                    keys: wp.array(dtype=wp.int64), base: int):
    """The block's search for a cloud's threshold: (limit, total, mine, written). ``limit``
    lets k <= total <= CAP of the cloud's n keys through; ``mine`` of them are this lane's
    points (lane, lane + width, ...); ``written``: a one-lane block wrote them to
    keys[base:base + total] while counting (a wider block writes them afterwards)."""
    full = wp.float64(2147483648.0)
    t = first_limit(n, k)
    lo = wp.float64(0.0)
    hi = full
    hi_set = int(0)
    mine = int(0)
    total = int(0)
    written = bool(False)
    for _attempt in range(64):
        limit = wp.uint32(wp.int64(t))
        mine = int(0)
        if width == 1:
            for j in range(n):
                r = draw_at(key, j) >> wp.uint32(1)
                if r < limit:
                    if mine < CAP:
                        # one lane (the CPU): write while counting, saving the second pass
                        keys[base + mine] = wp.int64(r) * KEY_SHIFT + wp.int64(j)
                    mine += 1
        else:
            mine = count_below(key, n, lane, width, limit)
        total = wp.tile_extract(wp.tile_sum(wp.tile(mine)), 0)
        if total >= k and total <= CAP:
            written = width == 1
            break
        if total < k:
            lo = t
            if hi_set == 1:
                t = wp.floor((lo + hi) * wp.float64(0.5))
            else:
                t = wp.min(full, t * wp.float64(2.0))
        else:
            hi = t
            hi_set = 1
            t = wp.floor((lo + hi) * wp.float64(0.5))
    return wp.uint32(wp.int64(t)), total, mine, written


@wp.func
def write_candidates(key: wp.uint32, n: int, lane: int, width: int, limit: wp.uint32, mine: int,
                     keys: wp.array(dtype=wp.int64), base: int):
    """Each lane writes its survivors after those of the lanes before it (cooperative)."""
    offset = wp.untile(wp.tile_scan_exclusive(wp.tile(mine)))
    # two points an iteration, in the order of the one-at-a-time loop (see count_below)
    j = lane
    while j + width < n:
        r0 = draw_at(key, j) >> wp.uint32(1)
        r1 = draw_at(key, j + width) >> wp.uint32(1)
        if r0 < limit:
            keys[base + offset] = wp.int64(r0) * KEY_SHIFT + wp.int64(j)
            offset += 1
        if r1 < limit:
            keys[base + offset] = wp.int64(r1) * KEY_SHIFT + wp.int64(j + width)
            offset += 1
        j += 2 * width
    if j < n:
        r = draw_at(key, j) >> wp.uint32(1)
        if r < limit:
            keys[base + offset] = wp.int64(r) * KEY_SHIFT + wp.int64(j)


@wp.kernel
def sample_candidates_kernel(
    # inputs
    seed: wp.uint32,
    n: int,
    k: int,
    # outputs
    keys: wp.array(dtype=wp.int64),  # (B * CAP,)
    limits: wp.array(dtype=wp.int64),  # (B,) the final threshold: every survivor's key is below it
):
    b, lane = wp.tid()
    width = wp.block_dim()
    key = cloud_key(seed, wp.uint32(3), b)
    base = b * CAP
    limit, total, mine, written = candidate_limit(key, n, k, lane, width, keys, base)
    if not written:
        write_candidates(key, n, lane, width, limit, mine, keys, base)
    for s in range(total + lane, CAP, width):
        keys[base + s] = EMPTY_KEY
    if lane == 0:
        limits[b] = wp.int64(limit)


def launch_sample_candidates(seed: int, n: int, k: int, keys: wp.array, limits: wp.array, device: wp.DeviceLike,
                             stream: Optional[wp.Stream] = None) -> None:
    """keys (B * CAP,) int64: row b gets cloud b's candidate keys (random key << 32 | index),
    k <= count <= CAP of them, then EMPTY_KEY padding (the CPU's path: torch's sort of each row
    puts its first k keys in key order). limits (B,) int64: each cloud's final threshold (its
    candidates' random keys are below it)."""
    B = keys.shape[0] // CAP
    replay.launch_tiled(sample_candidates_kernel, dim=[B], inputs=[wp.uint32(seed), n, k], outputs=[keys, limits],
                        device=device, stream=stream, block_dim=BLOCK_DIM)


@wp.kernel
def point_keys_kernel(
    # inputs
    seed: wp.uint32,
    # outputs
    keys: wp.array2d(dtype=wp.int64),
):
    b, j = wp.tid()
    r = draw(seed, wp.uint32(3), b, j) >> wp.uint32(1)
    keys[b, j] = wp.int64(r) * KEY_SHIFT + wp.int64(j)


def launch_point_keys(seed: int, keys: wp.array, device: wp.DeviceLike, stream: Optional[wp.Stream] = None) -> None:
    """keys (B, N) int64: every point's sampling key (the same keys the candidate pass uses)."""
    replay.launch(point_keys_kernel, dim=keys.shape, inputs=[wp.uint32(seed)], outputs=[keys],
                  device=device, stream=stream, block_dim=BLOCK_DIM)
