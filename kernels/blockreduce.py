"""Block reductions with one barrier each (CUDA): the largest key with the point it belongs to,
an exclusive scan, a plain barrier; every lane gets the result.

Warp's ``tile_max`` + ``tile_extract`` over a 256-lane block costs four barriers, a
shared-memory atomic and a serial pass of thread 0 over the warps' partials; the grid FPS
kernel needs two such reductions a step, each on the critical path of 4,096 dependent steps.
``block_max_point`` is warp shuffles (every lane of a warp ends with the warp's best), one
partial a warp in shared memory, one barrier, then every lane reads the few partials itself.

A value is ``vec4l``: a key, then three payload words (a point's coordinates as float bits)
that travel with it; ties between equal keys keep the lowest lane's payload (keys of distinct
points never tie: they carry the point's index).

The partials are double-buffered by ``parity``: callers alternate 0 and 1 between consecutive
reductions, so that a warp's write for the next reduction cannot land before every lane has
read this one's partials (it waits at the other parity's barrier first). Every lane of the
block calls together (uniform control flow; blockDim a multiple of 32, at most 1,024).

Where a block is one lane (Warp's CPU backend) the value is already the block's: returned as
is. Where it is not and there is no CUDA (the CPU's cooperative blocks), ``max_point`` takes
Warp's tile reductions instead, which those blocks support.
"""

import warp as wp

wp.set_module_options({"enable_backward": False})

vec4l = wp.types.vector(length=4, dtype=wp.int64)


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
