"""Exact greedy farthest point sampling with bucket pruning (in the spirit of QuickFPS).

Each cloud's points are sorted along a Morton curve and cut into buckets of ``bucket``
consecutive points with tight bounding boxes. Every step of the greedy loop:

- visits the buckets; a bucket whose box is farther from the newly chosen point than the
  bucket's largest running distance cannot change and is skipped (later steps touch only the
  few buckets near the new point);
- recomputes the visited buckets' running distances and their (max distance, argmax);
- reduces the bucket maxima to the next point: largest distance, ties to the lowest original
  index, so CPU and CUDA agree exactly.

One block per cloud (``launch_tiled``); a block's threads own fixed buckets, so the only
cross-thread traffic is the per-step block reduction. On the CPU backend a block is one lane,
which makes the same code the sequential pruned algorithm.

Chosen points get running distance -1 and are never chosen again while unchosen points
remain, so indices are distinct whenever N >= num_points even with duplicated points.
Points with non-finite coordinates have distance 0: they come last, in index order.
"""

from dataclasses import dataclass
from typing import Optional

import warp as wp

from . import replay

# 128 lanes: the greedy kernels need about 96 registers a lane (ptxas, sm_90), so 256-lane blocks
# fit 2 to an SM and 500 clouds take two waves on an H100's 132 SMs; 128-lane blocks fit 5
BLOCK_DIM = 128

# fuse_fp off in every FPS module: the running distance is rounded the same way on the CPU
# and on CUDA, so both choose the same points
wp.set_module_options({"enable_backward": False, "fuse_fp": False, "block_dim": BLOCK_DIM})

INF = wp.constant(3.0e38)
BIG_INDEX = wp.constant(wp.int64(9223372036854775807))


@dataclass
class FpsState:
    """The arrays of one bucketed FPS run over B clouds of N points (nb buckets, ns super-buckets).

    Sort: codes, local (2 * B * N,) int32 scratch; segments (B + 1,) int32 = k * N; lo, hi (B,)
    vec3 the clouds' boxes. Sorted clouds: pd (B, N) vec4 (xyz, running distance) in Morton
    order, orig (B, N) int32 their original indices, inv (B, N) int32 the inverse permutation,
    start (B,) int32 the sorted position of each cloud's first point. Buckets: box_lo/box_hi
    (B, nb) vec3, sbox_lo/sbox_hi (B, ns) vec3, bkey (B, nb) / skey (B, ns) int64. The lane
    kernel (``fps_kernel``) also needs bmax (B, nb) / smax (B, ns) float32; the block kernel
    (``fps_coop``) stamp (B, ns) int32 filled with -1 and todo (B, nb) int32.
    """

    codes: wp.array
    local: wp.array
    segments: wp.array
    lo: wp.array
    hi: wp.array
    pd: wp.array
    orig: wp.array
    inv: wp.array
    start: wp.array
    box_lo: wp.array
    box_hi: wp.array
    sbox_lo: wp.array
    sbox_hi: wp.array
    bkey: wp.array
    skey: wp.array
    bmax: Optional[wp.array] = None
    smax: Optional[wp.array] = None
    stamp: Optional[wp.array] = None
    todo: Optional[wp.array] = None


@wp.func
def spread_bits(x: wp.int32) -> wp.int32:
    # 10 bits -> every third bit of 30
    x = (x | (x << 16)) & 0x030000FF
    x = (x | (x << 8)) & 0x0300F00F
    x = (x | (x << 4)) & 0x030C30C3
    x = (x | (x << 2)) & 0x09249249
    return x


@wp.func
def finite3(p: wp.vec3) -> bool:
    return wp.isfinite(p[0]) and wp.isfinite(p[1]) and wp.isfinite(p[2])


@wp.func
def xyz_of(q: wp.vec4) -> wp.vec3:
    return wp.vec3(q[0], q[1], q[2])


@wp.kernel
def cloud_bounds_kernel(
    # inputs
    xyz: wp.array2d(dtype=wp.vec3),
    # outputs
    lo: wp.array(dtype=wp.vec3),
    hi: wp.array(dtype=wp.vec3),
):
    # box of each cloud's finite points (zeros when none): a block per cloud
    b, lane = wp.tid()
    mn = wp.vec3(INF)
    mx = wp.vec3(-INF)
    for i in range(lane, xyz.shape[1], wp.block_dim()):
        p = xyz[b, i]
        if finite3(p):
            mn = wp.min(mn, p)
            mx = wp.max(mx, p)
    out_lo = wp.vec3(0.0)
    out_hi = wp.vec3(0.0)
    for a in range(3):
        m0 = wp.tile_extract(wp.tile_min(wp.tile(mn[a])), 0)
        m1 = wp.tile_extract(wp.tile_max(wp.tile(mx[a])), 0)
        if m0 <= m1:
            out_lo[a] = m0
            out_hi[a] = m1
    if lane == 0:
        lo[b] = out_lo
        hi[b] = out_hi


@wp.kernel
def morton_kernel(
    # inputs
    xyz: wp.array2d(dtype=wp.vec3),
    lo: wp.array(dtype=wp.vec3),
    hi: wp.array(dtype=wp.vec3),
    # outputs: flat (B * N) sort keys and values, laid out for wp.utils.segmented_sort_pairs
    codes: wp.array(dtype=wp.int32),
    local: wp.array(dtype=wp.int32),
):
    b, i = wp.tid()
    p = xyz[b, i]
    code = int(0)
    if finite3(p):
        ext = hi[b] - lo[b]
        q = int(0)
        for a in range(3):
            scale = wp.float32(0.0)
            if ext[a] > wp.float32(0.0):
                scale = wp.float32(1023.0) / ext[a]
            q = wp.clamp(int((p[a] - lo[b][a]) * scale), 0, 1023)
            code = code | (spread_bits(q) << a)
    else:
        code = 1 << 30  # after every finite point
    flat = b * xyz.shape[1] + i
    codes[flat] = code
    local[flat] = i


@wp.kernel
def gather_sorted_kernel(
    # inputs
    xyz: wp.array2d(dtype=wp.vec3),
    local: wp.array(dtype=wp.int32),
    start: wp.array(dtype=wp.int64),
    # outputs
    pd: wp.array2d(dtype=wp.vec4),
    orig: wp.array2d(dtype=wp.int32),
    inv: wp.array2d(dtype=wp.int32),
    start_sorted: wp.array(dtype=wp.int32),
):
    # pd packs each point with its running distance (one 16-byte load a point in the loop):
    # INF to start, 0 for non-finite points, which so come last
    b, j = wp.tid()
    i = local[b * xyz.shape[1] + j]
    p = xyz[b, i]
    d = INF
    if not finite3(p):
        d = wp.float32(0.0)
    pd[b, j] = wp.vec4(p[0], p[1], p[2], d)
    orig[b, j] = i
    inv[b, i] = j
    if wp.int64(i) == start[b]:
        start_sorted[b] = j


@wp.kernel
def group_bounds_kernel(
    # inputs
    box_lo: wp.array2d(dtype=wp.vec3),
    box_hi: wp.array2d(dtype=wp.vec3),
    group: int,
    # outputs
    sbox_lo: wp.array2d(dtype=wp.vec3),
    sbox_hi: wp.array2d(dtype=wp.vec3),
):
    b, g = wp.tid()
    lo = wp.vec3(INF)
    hi = wp.vec3(-INF)
    for k in range(g * group, wp.min(box_lo.shape[1], (g + 1) * group)):
        lo = wp.min(lo, box_lo[b, k])
        hi = wp.max(hi, box_hi[b, k])
    sbox_lo[b, g] = lo
    sbox_hi[b, g] = hi


@wp.kernel
def bucket_bounds_kernel(
    # inputs
    pd: wp.array2d(dtype=wp.vec4),
    bucket: int,
    # outputs
    box_lo: wp.array2d(dtype=wp.vec3),
    box_hi: wp.array2d(dtype=wp.vec3),
):
    b, k = wp.tid()
    n = pd.shape[1]
    lo = wp.vec3(INF)
    hi = wp.vec3(-INF)
    for j in range(k * bucket, wp.min(n, (k + 1) * bucket)):
        p = xyz_of(pd[b, j])
        if finite3(p):
            lo = wp.min(lo, p)
            hi = wp.max(hi, p)
    box_lo[b, k] = lo
    box_hi[b, k] = hi


@wp.func
def box_dist2(c: wp.vec3, lo: wp.vec3, hi: wp.vec3) -> wp.float32:
    d = wp.max(wp.max(lo - c, c - hi), wp.vec3(0.0))
    return wp.dot(d, d)


@wp.func
def near(always: bool, c: wp.vec3, c_ok: bool, lo: wp.vec3, hi: wp.vec3, bound: wp.float32) -> bool:
    # whether a box must be visited: it may hold a point whose running distance drops below
    # `bound` (its largest) now that c is chosen
    if always:
        return True
    if not c_ok:
        return False
    return box_dist2(c, lo, hi) < bound


@wp.func
def relaxed(q: wp.vec4, j: int, cur: int, c: wp.vec3, c_ok: bool) -> wp.float32:
    # the running distance of point q (sorted position j) once c (at cur) is chosen; -1 marks chosen
    d = q[3]
    if j == cur:
        d = wp.float32(-1.0)
    elif d > wp.float32(0.0) and c_ok:
        d = wp.min(d, wp.length_sq(xyz_of(q) - c))
    return d


@wp.func
def relax(b: int, j: int, cur: int, c: wp.vec3, c_ok: bool, pd: wp.array2d(dtype=wp.vec4)) -> wp.float32:
    # relaxed, stored back where it changed
    q = pd[b, j]
    d = relaxed(q, j, cur, c, c_ok)
    if d != q[3]:
        pd[b, j] = wp.vec4(q[0], q[1], q[2], d)
    return d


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
def fps_kernel(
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


def launch_sort(xyz: wp.array, start: wp.array, state: FpsState, device: wp.DeviceLike,
                stream: Optional[wp.Stream] = None) -> None:
    """Morton-sort every cloud of xyz (B, N) vec3 into ``state``'s pd, orig, inv and start
    (the sorted position of start (B,) int64)."""
    replay.launch_tiled(cloud_bounds_kernel, dim=[xyz.shape[0]], inputs=[xyz], outputs=[state.lo, state.hi],
                        device=device, stream=stream, block_dim=BLOCK_DIM)
    replay.launch(morton_kernel, dim=xyz.shape, inputs=[xyz, state.lo, state.hi], outputs=[state.codes, state.local],
                  device=device, stream=stream, block_dim=BLOCK_DIM)
    # a stable radix sort per cloud: about 6x torch.sort on the CPU
    with wp.ScopedStream(stream) if stream is not None else wp.ScopedDevice(device):
        wp.utils.segmented_sort_pairs(state.codes, state.local, xyz.shape[0] * xyz.shape[1], state.segments)
    replay.launch(gather_sorted_kernel, dim=xyz.shape, inputs=[xyz, state.local, start],
                  outputs=[state.pd, state.orig, state.inv, state.start], device=device, stream=stream,
                  block_dim=BLOCK_DIM)


def launch_bucket_bounds(state: FpsState, bucket: int, group: int, device: wp.DeviceLike,
                         stream: Optional[wp.Stream] = None) -> None:
    """Boxes of ``bucket`` consecutive sorted points and of ``group`` consecutive buckets."""
    replay.launch(bucket_bounds_kernel, dim=state.box_lo.shape, inputs=[state.pd, bucket],
                  outputs=[state.box_lo, state.box_hi], device=device, stream=stream, block_dim=BLOCK_DIM)
    replay.launch(group_bounds_kernel, dim=state.sbox_lo.shape, inputs=[state.box_lo, state.box_hi, group],
                  outputs=[state.sbox_lo, state.sbox_hi], device=device, stream=stream, block_dim=BLOCK_DIM)


def launch_fps(state: FpsState, num_points: int, bucket: int, group: int, out_idx: wp.array, out_dist: wp.array,
               device: wp.DeviceLike, stream: Optional[wp.Stream] = None, block_dim: int = BLOCK_DIM) -> None:
    """The greedy loop, a lane refreshing its own buckets. Updates ``state`` (pd, bmax, bkey,
    smax, skey) in place; writes out_idx (B, M) int64 original indices and out_dist (B, M)
    float32, the running distance of each chosen point (INF for the first)."""
    s = state
    replay.launch_tiled(
        fps_kernel, dim=[s.pd.shape[0]],
        inputs=[s.orig, s.box_lo, s.box_hi, s.sbox_lo, s.sbox_hi, s.start, num_points, bucket, group],
        outputs=[s.pd, s.bmax, s.bkey, s.smax, s.skey, out_idx, out_dist], device=device, stream=stream,
        block_dim=block_dim,
    )
