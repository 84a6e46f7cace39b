"""The block kernel: the pruned greedy loop of ``lane.py`` for wide blocks (CUDA), the refresh
shared by the whole block. CUDA's kernel for batches that fill the GPU with a block a cloud.

In ``lane.py`` the lane owning a bucket refreshes its points one after another, so on a GPU a
step costs a bucket's worth of dependent memory round trips. Here a step is four phases:

1. lanes test their super-buckets and buckets against the new point (as ``lane.py``), keep the
   outcomes in a 64-bit mask, and write the buckets to refresh to a per-cloud list at offsets
   from a block scan;
2. the whole block refreshes the listed buckets, ``chunk`` consecutive points a lane, and
   folds each chunk's best into the bucket's packed key with one atomic max. A lane loads four
   points (and their original indices) before it stores any: a store may alias the next
   point, so loads after it would wait, one DRAM round trip a point (a batch of clouds does
   not fit in L2);
3. lanes fold the visited super-buckets' packed keys;
4. one block max of the packed keys gives the next point, whose coordinates (from the clouds
   in their original order) and sorted position load side by side.

A packed key holds the running distance's float bits (non-negative floats order as their
bits) above ``0xFFFFFFFF - original index``, so one integer max takes the largest distance
and, on ties, the lowest original index: the same choice as ``lane.py``, index for index.
Chosen points have key -1. The block scan, barriers and max are ``common``'s, one barrier each
on CUDA (Warp's tile operations on the CPU's cooperative blocks); each synchronises the block,
which makes the list and the atomics of one phase visible to the next. The sort and the
buckets' boxes are ``common.launch_sort`` and ``common.launch_bucket_bounds``.
"""

from typing import Optional

import warp as wp

from .. import replay
from .common import BLOCK_DIM, INF, FpsState, barrier, block_max, block_scan, finite3, native_reduce, near, relaxed

# fuse_fp off in every FPS module: the running distance is rounded the same way on the CPU
# and on CUDA, so both choose the same points
wp.set_module_options({"enable_backward": False, "fuse_fp": False, "block_dim": BLOCK_DIM})

SHIFT = wp.constant(wp.int64(4294967296))
LOW = wp.constant(wp.int64(4294967295))
NONE = wp.constant(wp.int64(-1))


@wp.func
def pack(d: wp.float32, o: wp.int32) -> wp.int64:
    if d < wp.float32(0.0):
        return NONE
    return wp.int64(wp.cast(d, wp.int32)) * SHIFT + (LOW - wp.int64(o))


@wp.func
def packed_dist(p: wp.int64) -> wp.float32:
    if p < wp.int64(0):
        return wp.float32(-1.0)
    return wp.cast(wp.int32(p // SHIFT), wp.float32)


@wp.func
def packed_index(p: wp.int64) -> wp.int32:
    return wp.int32(LOW - (p - (p // SHIFT) * SHIFT))


@wp.func
def relax4(b: int, j: int, j1: int, cur: int, c: wp.vec3, c_ok: bool, pd: wp.array2d(dtype=wp.vec4),
           orig: wp.array2d(dtype=wp.int32)) -> wp.int64:
    # common.relax on points j .. min(j + 4, j1) - 1, every load first; past j1 the last point
    # repeats, which stores the same value and leaves the max unchanged
    last = j1 - 1
    j_1 = wp.min(j + 1, last)
    j_2 = wp.min(j + 2, last)
    j_3 = wp.min(j + 3, last)
    q0 = pd[b, j]
    q1 = pd[b, j_1]
    q2 = pd[b, j_2]
    q3 = pd[b, j_3]
    o0 = orig[b, j]
    o1 = orig[b, j_1]
    o2 = orig[b, j_2]
    o3 = orig[b, j_3]
    d0 = relaxed(q0, j, cur, c, c_ok)
    d1 = relaxed(q1, j_1, cur, c, c_ok)
    d2 = relaxed(q2, j_2, cur, c, c_ok)
    d3 = relaxed(q3, j_3, cur, c, c_ok)
    if d0 != q0[3]:
        pd[b, j] = wp.vec4(q0[0], q0[1], q0[2], d0)
    if d1 != q1[3]:
        pd[b, j_1] = wp.vec4(q1[0], q1[1], q1[2], d1)
    if d2 != q2[3]:
        pd[b, j_2] = wp.vec4(q2[0], q2[1], q2[2], d2)
    if d3 != q3[3]:
        pd[b, j_3] = wp.vec4(q3[0], q3[1], q3[2], d3)
    return wp.max(wp.max(pack(d0, o0), pack(d1, o1)), wp.max(pack(d2, o2), pack(d3, o3)))


@wp.func
def scan(x: int) -> wp.vec2i:
    # the block's exclusive prefix sum of x and its total: common's one-barrier scan, or Warp's
    # tile scan on the CPU's cooperative blocks, which must be called from this module (through
    # a function of common's it failed there: out-of-bounds writes, Warp 1.20.1)
    if native_reduce():
        return block_scan(x, 0)
    s = wp.tile_scan_inclusive(wp.tile(x))
    return wp.vec2i(wp.untile(s) - x, wp.tile_extract(s, wp.block_dim() - 1))


@wp.kernel
def fps_block_kernel(
    # inputs
    xyz: wp.array2d(dtype=wp.vec3),
    orig: wp.array2d(dtype=wp.int32),
    inv: wp.array2d(dtype=wp.int32),
    box_lo: wp.array2d(dtype=wp.vec3),
    box_hi: wp.array2d(dtype=wp.vec3),
    sbox_lo: wp.array2d(dtype=wp.vec3),
    sbox_hi: wp.array2d(dtype=wp.vec3),
    start: wp.array(dtype=wp.int32),
    num_points: int,
    bucket: int,
    group: int,
    chunk: int,
    # state
    pd: wp.array2d(dtype=wp.vec4),
    bkey: wp.array2d(dtype=wp.int64),
    skey: wp.array2d(dtype=wp.int64),
    stamp: wp.array2d(dtype=wp.int32),
    todo: wp.array2d(dtype=wp.int32),
    # outputs
    out_idx: wp.array2d(dtype=wp.int64),
    out_dist: wp.array2d(dtype=wp.float32),
):
    b, lane = wp.tid()
    n = pd.shape[1]
    nb = box_lo.shape[1]
    ns = sbox_lo.shape[1]
    width = wp.block_dim()
    units = (bucket + chunk - 1) // chunk
    cur = start[b]
    o = orig[b, cur]
    low = ~wp.uint64(0) >> wp.uint64(64 - wp.min(group, 64))  # a super-bucket's bits in `marks`
    turns = 64 // group  # the super-buckets a lane's `marks` holds
    chosen_dist = INF
    for i in range(num_points):
        if lane == 0:
            out_idx[b, i] = wp.int64(o)
            out_dist[b, i] = chosen_dist
        c = xyz[b, o]
        c_ok = finite3(c)
        cur_bucket = cur // bucket
        cur_group = cur_bucket // group
        # 1. which buckets change: tested once, counted, scanned, then listed. A lane keeps its
        # tests' outcomes in `marks`, a bit a bucket, group bits a super-bucket in its turn,
        # for as many turns as 64 bits hold; past them the tests run again and the visited
        # super-buckets are stamped in memory
        count = int(0)
        marks = wp.uint64(0)
        turn = int(0)
        for g in range(lane, ns, width):
            kept = turn < turns
            if near(i == 0 or g == cur_group, c, c_ok, sbox_lo[b, g], sbox_hi[b, g], packed_dist(skey[b, g])):
                for k in range(g * group, wp.min(nb, (g + 1) * group)):
                    if near(i == 0 or k == cur_bucket, c, c_ok, box_lo[b, k], box_hi[b, k],
                            packed_dist(bkey[b, k])):
                        count += 1
                        if kept:
                            marks = marks | (wp.uint64(1) << wp.uint64(turn * group + k - g * group))
            turn += 1
        prefix = scan(count)
        slot = prefix[0]
        total = prefix[1]
        turn = int(0)
        for g in range(lane, ns, width):
            if turn < turns:
                for k in range(g * group, wp.min(nb, (g + 1) * group)):
                    if (marks >> wp.uint64(turn * group + k - g * group)) & wp.uint64(1) != wp.uint64(0):
                        todo[b, slot] = k
                        bkey[b, k] = NONE
                        slot += 1
            elif near(i == 0 or g == cur_group, c, c_ok, sbox_lo[b, g], sbox_hi[b, g], packed_dist(skey[b, g])):
                stamp[b, g] = i
                for k in range(g * group, wp.min(nb, (g + 1) * group)):
                    if near(i == 0 or k == cur_bucket, c, c_ok, box_lo[b, k], box_hi[b, k],
                            packed_dist(bkey[b, k])):
                        todo[b, slot] = k
                        bkey[b, k] = NONE
                        slot += 1
            turn += 1
        barrier()  # the list and the resets are written
        # 2. refresh the listed buckets, a chunk of points a lane
        for t in range(lane, total * units, width):
            k = todo[b, t // units]
            j0 = k * bucket + (t % units) * chunk
            j1 = wp.min(wp.min(j0 + chunk, (k + 1) * bucket), n)
            best = NONE
            for j in range(j0, j1, 4):
                best = wp.max(best, relax4(b, j, j1, cur, c, c_ok, pd, orig))
            if best > NONE:
                wp.atomic_max(bkey, b, k, best)
        barrier()  # the buckets' keys are final
        # 3. super-buckets visited this step; 4. the block's best
        best = NONE
        turn = int(0)
        for g in range(lane, ns, width):
            key = skey[b, g]
            visited = False
            if turn < turns:
                visited = (marks >> wp.uint64(turn * group)) & low != wp.uint64(0)
            else:
                visited = stamp[b, g] == i
            turn += 1
            if visited:
                key = NONE
                for k in range(g * group, wp.min(nb, (g + 1) * group)):
                    key = wp.max(key, bkey[b, k])
                skey[b, g] = key
            best = wp.max(best, key)
        top = block_max(best, 1)
        if top > NONE:
            chosen_dist = packed_dist(top)
            o = packed_index(top)
            cur = inv[b, o]


def launch_fps_block(state: FpsState, xyz: wp.array, num_points: int, bucket: int, group: int, chunk: int,
                     out_idx: wp.array, out_dist: wp.array, device: wp.DeviceLike,
                     stream: Optional[wp.Stream] = None) -> None:
    """As ``lane.launch_fps``, the block refreshing the changed buckets together, ``chunk``
    points a lane in a row; uses ``state``'s inv, stamp and todo (bkey/skey hold packed keys)
    and xyz (B, N) vec3, the clouds ``state`` was sorted from."""
    s = state
    replay.launch_tiled(
        fps_block_kernel, dim=[s.pd.shape[0]],
        inputs=[xyz, s.orig, s.inv, s.box_lo, s.box_hi, s.sbox_lo, s.sbox_hi, s.start, num_points, bucket, group,
                chunk],
        outputs=[s.pd, s.bkey, s.skey, s.stamp, s.todo, out_idx, out_dist], device=device, stream=stream,
        block_dim=BLOCK_DIM,
    )
