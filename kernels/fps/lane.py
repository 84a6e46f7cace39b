"""The lane kernel: exact greedy farthest point sampling with bucket pruning (in the spirit of
QuickFPS), one block a cloud, each lane refreshing the buckets it owns.

Each cloud's points are sorted along a Morton curve and cut into buckets of ``bucket``
consecutive points with tight bounding boxes. Every step of the greedy loop:

- visits the buckets; a bucket whose box is farther from the newly chosen point than the
  bucket's largest running distance cannot change and is skipped (later steps touch only the
  few buckets near the new point);
- recomputes the visited buckets' running distances and their (max distance, argmax);
- reduces the bucket maxima to the next point: largest distance, ties to the lowest original
  index, so CPU and CUDA agree exactly.

One block per cloud (``launch_tiled``); a block's threads own fixed super-buckets, so the only
cross-thread traffic is the per-step block reduction. On the CPU backend a block is one lane,
which makes the same code the sequential pruned algorithm: the CPU's kernel. The sort and the
buckets' boxes are ``common.launch_sort`` and ``common.launch_bucket_bounds``.

Chosen points get running distance -1 and are never chosen again while unchosen points
remain, so indices are distinct whenever N >= num_points even with duplicated points.
Points with non-finite coordinates have distance 0: they come last, in index order.
"""

from typing import Optional

import warp as wp

from .. import replay
from .common import BLOCK_DIM, INF, FpsState, finite3, near, relax, xyz_of

# fuse_fp off in every FPS module: the running distance is rounded the same way on the CPU
# and on CUDA, so both choose the same points
wp.set_module_options({"enable_backward": False, "fuse_fp": False, "block_dim": BLOCK_DIM})

BIG_INDEX = wp.constant(wp.int64(9223372036854775807))


@wp.func
def refresh_bucket(
    b: int, k: int, bucket: int, cur: int, c: wp.vec3, c_ok: bool,
    pd: wp.array2d(dtype=wp.vec4), orig: wp.array2d(dtype=wp.int32),
    bmax: wp.array2d(dtype=wp.float32), bkey: wp.array2d(dtype=wp.int64),
):
    n = pd.shape[1]
    nm = wp.float32(-1.0)
    nk = BIG_INDEX
    for j in range(k * bucket, wp.min(n, (k + 1) * bucket)):
        d = relax(b, j, cur, c, c_ok, pd)
        if d >= nm:
            # key: original index (ties -> lowest) above the sorted position
            key = wp.int64(orig[b, j]) * wp.int64(4294967296) + wp.int64(j)
            if d > nm or key < nk:
                nm = d
                nk = key
    bmax[b, k] = nm
    bkey[b, k] = nk


@wp.kernel
def fps_lane_kernel(
    # inputs
    orig: wp.array2d(dtype=wp.int32),
    box_lo: wp.array2d(dtype=wp.vec3),
    box_hi: wp.array2d(dtype=wp.vec3),
    sbox_lo: wp.array2d(dtype=wp.vec3),
    sbox_hi: wp.array2d(dtype=wp.vec3),
    start: wp.array(dtype=wp.int32),
    num_points: int,
    bucket: int,
    group: int,
    # state
    pd: wp.array2d(dtype=wp.vec4),
    bmax: wp.array2d(dtype=wp.float32),
    bkey: wp.array2d(dtype=wp.int64),
    smax: wp.array2d(dtype=wp.float32),
    skey: wp.array2d(dtype=wp.int64),
    # outputs
    out_idx: wp.array2d(dtype=wp.int64),
    out_dist: wp.array2d(dtype=wp.float32),
):
    # two levels: `group` buckets form a super-bucket with its own box and (max, key), so a
    # step skips far regions a group at a time; lanes own fixed super-buckets
    b, lane = wp.tid()
    nb = box_lo.shape[1]
    ns = sbox_lo.shape[1]
    width = wp.block_dim()
    cur = start[b]
    chosen_dist = INF
    for i in range(num_points):
        if lane == 0:
            out_idx[b, i] = wp.int64(orig[b, cur])
            out_dist[b, i] = chosen_dist
        c = xyz_of(pd[b, cur])
        c_ok = finite3(c)
        cur_bucket = cur // bucket
        cur_group = cur_bucket // group
        best_d = wp.float32(-2.0)
        best_key = BIG_INDEX
        for g in range(lane, ns, width):
            m = smax[b, g]
            if near(i == 0 or g == cur_group, c, c_ok, sbox_lo[b, g], sbox_hi[b, g], m):
                gm = wp.float32(-1.0)
                gk = BIG_INDEX
                for k in range(g * group, wp.min(nb, (g + 1) * group)):
                    if near(i == 0 or k == cur_bucket, c, c_ok, box_lo[b, k], box_hi[b, k], bmax[b, k]):
                        refresh_bucket(b, k, bucket, cur, c, c_ok, pd, orig, bmax, bkey)
                    bm = bmax[b, k]
                    if bm >= gm:
                        bk = bkey[b, k]
                        if bm > gm or bk < gk:
                            gm = bm
                            gk = bk
                smax[b, g] = gm
                skey[b, g] = gk
                m = gm
            if m >= best_d:
                key = skey[b, g]
                if m > best_d or key < best_key:
                    best_d = m
                    best_key = key
        top = wp.tile_extract(wp.tile_max(wp.tile(best_d)), 0)
        mine = BIG_INDEX
        if best_d == top and top >= wp.float32(0.0):
            mine = best_key
        key = wp.tile_extract(wp.tile_min(wp.tile(mine)), 0)
        chosen_dist = top
        if key != BIG_INDEX:
            cur = int(key % wp.int64(4294967296))


def launch_fps(state: FpsState, num_points: int, bucket: int, group: int, out_idx: wp.array, out_dist: wp.array,
               device: wp.DeviceLike, stream: Optional[wp.Stream] = None) -> None:
    """The greedy loop, a lane refreshing its own buckets. Updates ``state`` (pd, bmax, bkey,
    smax, skey) in place; writes out_idx (B, M) int64 original indices and out_dist (B, M)
    float32, the running distance of each chosen point (INF for the first)."""
    s = state
    replay.launch_tiled(
        fps_lane_kernel, dim=[s.pd.shape[0]],
        inputs=[s.orig, s.box_lo, s.box_hi, s.sbox_lo, s.sbox_hi, s.start, num_points, bucket, group],
        outputs=[s.pd, s.bmax, s.bkey, s.smax, s.skey, out_idx, out_dist], device=device, stream=stream,
        block_dim=BLOCK_DIM,
    )
