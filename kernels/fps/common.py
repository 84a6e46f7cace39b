"""What the farthest point sampling kernels share (``warp_obs.kernels.fps``).

- The greedy step's arithmetic (every kernel): a point's running distance is its squared
  distance to the nearest chosen point, ``relaxed`` against each new pick; a chosen point has
  distance -1, a non-finite one 0. Every kernel computes it with these functions, with
  ``fuse_fp`` off in its module, so every kernel and every device rounds it the same way.
- The Morton sort and the buckets of the one-block kernels (``lane``, ``block``): each cloud's
  points sorted along a Morton curve (``launch_sort``), cut into buckets of consecutive sorted
  points and super-buckets of consecutive buckets, each with its bounding box
  (``launch_bucket_bounds``); ``near`` says whether a box must be visited after a pick.
- The keys and slots of the split kernels (``grid``, ``rounds``), whose blocks meet through
  tagged 64-bit words in global memory (``point_key``; ``load_volatile``, ``store_volatile``).
- Block reductions with one barrier each (``block``, ``rounds``).

Block reductions: the largest key with the point it belongs to, an exclusive scan, a plain
barrier; every lane gets the result. Warp's ``tile_max`` + ``tile_extract`` over a 256-lane
block costs four barriers, a shared-memory atomic and a serial pass of thread 0 over the warps'
partials. ``block_max_point`` is warp shuffles (every lane of a warp ends with the warp's best),
one partial a warp in shared memory, one barrier, then every lane reads the few partials itself.
A value is ``vec4l``: a key, then three payload words (a point's coordinates as float bits) that
travel with it; ties between equal keys keep the lowest lane's payload (keys of distinct points
never tie: they carry the point's index). The partials are double-buffered by ``parity``:
callers alternate 0 and 1 between consecutive reductions, so that a warp's write for the next
reduction cannot land before every lane has read this one's partials (it waits at the other
parity's barrier first). Every lane of the block calls together (uniform control flow;
blockDim a multiple of 32, at most 1,024). Where a block is one lane (Warp's CPU backend) the
value is already the block's: returned as is. Where it is not and there is no CUDA (the CPU's
cooperative blocks), ``max_point`` and ``barrier`` take Warp's tile operations instead, which
those blocks support.
"""

from dataclasses import dataclass
from typing import Optional

import warp as wp

from .. import replay

# the one-block kernels' width (lane, block) and their pre-passes' here: the greedy kernels are
# register-bound, and 128-lane blocks let more clouds share an SM (docs/design/fps.md)
BLOCK_DIM = 128
# the split kernels' width (grid, rounds): 256-lane blocks, measured faster than 128-lane ones
# for both (docs/design/fps.md)
SPLIT_BLOCK_DIM = 256

# fuse_fp off in every FPS module: the running distance is rounded the same way on the CPU
# and on CUDA, so both choose the same points
wp.set_module_options({"enable_backward": False, "fuse_fp": False, "block_dim": BLOCK_DIM})

INF = wp.constant(3.0e38)

vec4l = wp.types.vector(length=4, dtype=wp.int64)


def block_lanes(device: wp.DeviceLike, block_dim: int) -> int:
    """Lanes a block of ``block_dim`` has on ``device``: all of them on CUDA and on Warp's
    cooperative CPU blocks, else one (Warp's CPU backend runs a block as one lane)."""
    return block_dim if wp.get_device(device).is_cuda or wp.config.enable_cpu_blocks else 1


# ---- the greedy step


@wp.func
def finite3(p: wp.vec3) -> bool:
    return wp.isfinite(p[0]) and wp.isfinite(p[1]) and wp.isfinite(p[2])


@wp.func
def xyz_of(q: wp.vec4) -> wp.vec3:
    return wp.vec3(q[0], q[1], q[2])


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
def relax_value(q: wp.vec3, d: wp.float32, j: int, cur: int, c: wp.vec3, c_ok: bool) -> wp.float32:
    # relax on a point held apart from pd (registers, a slot's words): the same arithmetic, so
    # the same bits
    return relaxed(wp.vec4(q[0], q[1], q[2], d), j, cur, c, c_ok)


# ---- the Morton sort and the buckets of the one-block kernels


@dataclass
class FpsState:
    """The arrays of one bucketed FPS run over B clouds of N points (nb buckets, ns super-buckets).

    Sort: codes, local (2 * B * N,) int32 scratch; segments (B + 1,) int32 = k * N; lo, hi (B,)
    vec3 the clouds' boxes. Sorted clouds: pd (B, N) vec4 (xyz, running distance) in Morton
    order, orig (B, N) int32 their original indices, inv (B, N) int32 the inverse permutation,
    start (B,) int32 the sorted position of each cloud's first point. Buckets: box_lo/box_hi
    (B, nb) vec3, sbox_lo/sbox_hi (B, ns) vec3, bkey (B, nb) / skey (B, ns) int64. The lane
    kernel (``lane.py``) also needs bmax (B, nb) / smax (B, ns) float32; the block kernel
    (``block.py``) stamp (B, ns) int32 filled with -1 and todo (B, nb) int32.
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


def launch_sort(xyz: wp.array, start: wp.array, state: FpsState, device: wp.DeviceLike,
                stream: Optional[wp.Stream] = None) -> None:
    """Morton-sort every cloud of xyz (B, N) vec3 into ``state``'s pd, orig, inv and start
    (the sorted position of start (B,) int64)."""
    replay.launch_tiled(cloud_bounds_kernel, dim=[xyz.shape[0]], inputs=[xyz], outputs=[state.lo, state.hi],
                        device=device, stream=stream, block_dim=BLOCK_DIM)
    replay.launch(morton_kernel, dim=xyz.shape, inputs=[xyz, state.lo, state.hi], outputs=[state.codes, state.local],
                  device=device, stream=stream, block_dim=BLOCK_DIM)
    # a stable radix sort per cloud (Warp's; faster than torch.sort on the CPU)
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


# ---- the keys and slots of the split kernels
#
# A key is one int64: the running distance's float bits plus one (non-negative floats order as
# their bits), then MAX_INDEX - index (ties go to the lowest index), then TAG_BITS bits for the
# step or round that published it. One integer max so takes the largest distance and, on ties,
# the lowest index; a reader knows a slot's word is this step's by its tag, so the blocks need no
# fence or barrier counter. Non-negative keys sit below LOST and 0 is below every candidate.

TAG_BITS = 12
MAX_POINTS = 1 << 20  # points a cloud may have here: the index field of a key
TAG_MASK = wp.constant(wp.int64((1 << TAG_BITS) - 1))
MAX_INDEX = wp.constant(wp.int64(MAX_POINTS - 1))
INDEX_SHIFT = wp.constant(wp.int64(1 << TAG_BITS))
DIST_SHIFT = wp.constant(wp.int64(1 << 32))
# above every key (a key's distance field is below 2**31): a poll gave up
LOST = wp.constant(wp.int64(9223372036854775807))
# initial slot values: buffer 0 carries even steps, buffer 1 odd ones, so an odd tag in
# buffer 0 (an even one in buffer 1) never matches a step
SLOT_INIT = (1, 0)


@wp.func
def point_key(d: wp.float32, j: int) -> wp.int64:
    # 0 (below every candidate) for a chosen point (d = -1)
    if d < wp.float32(0.0):
        return wp.int64(0)
    return (wp.int64(wp.cast(d, wp.int32)) + wp.int64(1)) * DIST_SHIFT + (MAX_INDEX - wp.int64(j)) * INDEX_SHIFT


@wp.func
def key_index(k: wp.int64) -> int:
    return int(MAX_INDEX - (k % DIST_SHIFT) // INDEX_SHIFT)


@wp.func
def key_dist(k: wp.int64) -> wp.float32:
    return wp.cast(wp.int32(k // DIST_SHIFT - wp.int64(1)), wp.float32)


# The blocks read and write their slots with volatile accesses: one plain 8-byte load or store
# that the compiler neither caches nor elides. On CUDA it goes to L2 (coherent across SMs), as an
# atomic would, without an atomic's read-modify-write in L2's atomic units, which every block of
# a cloud would hammer on the same few lines each step (docs/design/fps.md). A key and its tag
# share the word, so a reader never sees half an update.
@wp.func_native("return *((volatile wp::int64*)wp::address(slots, buf, b, q));")
def load_volatile(slots: wp.array3d(dtype=wp.int64), buf: int, b: int, q: int) -> wp.int64: ...


@wp.func_native("*((volatile wp::int64*)wp::address(slots, buf, b, q)) = v;")
def store_volatile(slots: wp.array3d(dtype=wp.int64), buf: int, b: int, q: int, v: wp.int64): ...


# ---- block reductions with one barrier each


@wp.func_native("""
#if defined(__CUDA_ARCH__)
    return true;
#else
    return WP_TILE_BLOCK_DIM == 1;
#endif
""")
def native_reduce() -> bool: ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
    __shared__ long long wo_part[2][32][4];
    const int par = parity & 1;
    const int lane = threadIdx.x & 31;
    const int warp = threadIdx.x >> 5;
    const long long key = v.c[0];
    long long best = key;
    for (int o = 16; o > 0; o >>= 1) {
        const long long u = __shfl_xor_sync(0xffffffffu, best, o);
        best = u > best ? u : best;
    }
    // the lowest lane holding the warp's best hands its payload to lane 0
    const unsigned int holders = __ballot_sync(0xffffffffu, key == best);
    const int src = __ffs(holders) - 1;
    const long long p1 = __shfl_sync(0xffffffffu, (long long)v.c[1], src);
    const long long p2 = __shfl_sync(0xffffffffu, (long long)v.c[2], src);
    const long long p3 = __shfl_sync(0xffffffffu, (long long)v.c[3], src);
    if (lane == 0) {
        wo_part[par][warp][0] = best;
        wo_part[par][warp][1] = p1;
        wo_part[par][warp][2] = p2;
        wo_part[par][warp][3] = p3;
    }
    __syncthreads();
    const int warps = (blockDim.x + 31) >> 5;
    int w_best = 0;
    best = wo_part[par][0][0];
    for (int w = 1; w < warps; ++w) {
        const long long u = wo_part[par][w][0];
        if (u > best) { best = u; w_best = w; }
    }
    wp::vec_t<4, wp::int64> r;
    r.c[0] = best;
    r.c[1] = wo_part[par][w_best][1];
    r.c[2] = wo_part[par][w_best][2];
    r.c[3] = wo_part[par][w_best][3];
    return r;
#else
    return v;
#endif
""")
def block_max_point(v: vec4l, parity: int) -> vec4l: ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
    return wp::int64(__float_as_uint(f));
#else
    unsigned int u; memcpy(&u, &f, 4);
    return wp::int64(u);
#endif
""")
def float_bits(f: wp.float32) -> wp.int64: ...


@wp.func_native("""
    const unsigned int u = (unsigned int)(b & 0xffffffffll);
#if defined(__CUDA_ARCH__)
    return __uint_as_float(u);
#else
    float f; memcpy(&f, &u, 4);
    return f;
#endif
""")
def bits_float(b: wp.int64) -> wp.float32: ...


@wp.func
def point_value(key: wp.int64, p: wp.vec3) -> vec4l:
    return vec4l(key, float_bits(p[0]), float_bits(p[1]), float_bits(p[2]))


@wp.func
def value_point(v: vec4l) -> wp.vec3:
    return wp.vec3(bits_float(v[1]), bits_float(v[2]), bits_float(v[3]))


@wp.func
def max_point(v: vec4l, parity: int) -> vec4l:
    """The block's largest ``v[0]`` with its payload, in every lane."""
    if native_reduce():
        return block_max_point(v, parity)
    top = wp.tile_extract(wp.tile_max(wp.tile(v[0])), 0)
    # keys of distinct points never tie: one lane holds top (or all hold 0, the same payload
    # then being irrelevant: the caller reads no point for key 0)
    out = vec4l(top, wp.int64(0), wp.int64(0), wp.int64(0))
    for w in range(1, 4):
        mine = wp.int64(-1)
        if v[0] == top:
            mine = v[w]
        out[w] = wp.tile_extract(wp.tile_max(wp.tile(mine)), 0)
    return out


@wp.func_native("""
#if defined(__CUDA_ARCH__)
    __shared__ int wo_scan[2][32];
    const int par = parity & 1;
    const int lane = threadIdx.x & 31;
    const int warp = threadIdx.x >> 5;
    int v = x;  // the warp's inclusive scan
    for (int o = 1; o < 32; o <<= 1) {
        const int u = __shfl_up_sync(0xffffffffu, v, o);
        if (lane >= o) v += u;
    }
    if (lane == 31) wo_scan[par][warp] = v;
    __syncthreads();
    const int warps = (blockDim.x + 31) >> 5;
    int before = 0, total = 0;
    for (int w = 0; w < warps; ++w) {
        const int s = wo_scan[par][w];
        before += w < warp ? s : 0;
        total += s;
    }
    wp::vec_t<2, wp::int32> r;
    r.c[0] = before + v - x;
    r.c[1] = total;
    return r;
#else
    wp::vec_t<2, wp::int32> r;
    r.c[0] = 0;
    r.c[1] = x;
    return r;
#endif
""")
def block_scan(x: wp.int32, parity: int) -> wp.vec2i:
    """The block's exclusive prefix sum of ``x`` at this lane, and the block's total, in every
    lane (where ``native_reduce()``; callers take Warp's tile scan elsewhere, in their own
    function: called through a function of this module, that tile scan failed on the CPU's
    cooperative blocks, out-of-bounds writes, Warp 1.20.1)."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
    __syncthreads();
#endif
""")
def block_sync(): ...


@wp.func
def barrier():
    """Every lane of the block waits here for the others (their memory writes visible after)."""
    if native_reduce():
        block_sync()
    else:
        wp.tile_sum(wp.tile(int(0)))


@wp.func
def block_max(x: wp.int64, parity: int) -> wp.int64:
    """The block's largest ``x``, in every lane."""
    return max_point(vec4l(x, wp.int64(0), wp.int64(0), wp.int64(0)), parity)[0]
