"""The rounds kernel: farthest point sampling of a few large clouds (CUDA), each cloud split
over many blocks that meet once a *round*, a round making every greedy pick that proves exact.

The grid kernel (``grid.py``) splits a cloud over ``P`` blocks that meet once a pick: 4,096
exchanges for 4,096 points, each an L2 round trip plus the slowest block. Here the blocks meet
once a round:

1. every block publishes its two best keys, with their points (``WORDS`` = 16 words a block,
   a 128-byte line); every block reads all ``2 P`` candidates and ``bound``, the largest of the
   blocks' second keys. A point that is no block's candidate has a key below its block's second
   key, so below ``bound``; relaxing only lowers keys. So the best candidate is the next pick,
   and after relaxing the candidates against it, the next best candidate is the pick after that
   as long as its key is at least ``bound``;
2. the candidates at or above ``bound`` (a positive key: not yet chosen), the round's
   *entrants*, are counted with a block scan and written, in scan order, to the block's row of
   ``stage``; after a barrier the *unit*'s lanes (a warp on CUDA; on the CPU the whole block)
   take one entrant each and make the picks: the unit's best (warp shuffles, no barrier), kept
   while it is at least ``bound`` (the first always), each entrant relaxed against it, up to
   ``MAX_PICKS``; the picks go to the block's row of ``picks``. A round with more entrants than
   the unit has lanes makes one pick, the best of all candidates (a block reduction): exact, as
   every round's first pick;
3. a barrier; every lane relaxes its slice against the picks read back from ``picks`` (a
   running distance is a min: the same bits in any order) and the block publishes its new two
   best.

Every block computes the same picks from the same words, so the result is ``lane.py``'s, index
for index and distance for distance (``common``'s keys: the distance's bits, then the lowest
index first on ties). ``stage`` and ``picks`` are per-block scratch rows in global memory: a
barrier makes a block's writes visible to its lanes, on CUDA and on the CPU's cooperative blocks
alike.

Blocks meet through ``slots`` (2, B, 16 P) int64 as in ``grid.py`` (each word tagged with the
round, read by volatile loads, the keys waited on before the points are read, the key written
after its point, buffers alternating by round), and keep their progress in ``state`` (B, P, 2)
int32, picks made and rounds done: on the CPU, where a launch's blocks run one after another,
the loop is launched a round at a time (``max_rounds`` = 1) until every pick is made. ``pd`` is
the grid kernel's (``grid.launch_init``).
"""

from typing import Optional

import warp as wp

from .. import replay
from .common import (INDEX_SHIFT, INF, LOST, SPLIT_BLOCK_DIM, TAG_MASK, barrier, block_lanes, block_max, block_scan,
                     finite3, key_dist, key_index, load_volatile, max_point, native_reduce, point_key, point_value,
                     relax_value, store_volatile, value_point, vec4l, xyz_of)

BLOCK_DIM = SPLIT_BLOCK_DIM

# fuse_fp off in every FPS module: the running distance is rounded the same way on the CPU
# and on CUDA, so both choose the same points
wp.set_module_options({"enable_backward": False, "fuse_fp": False, "block_dim": BLOCK_DIM})

WORDS = 16  # a block's two (key, x, y, z) on a 128-byte line of their own
# most picks a round: a warp's entrants on CUDA (the CPU's wider units stop there too)
MAX_PICKS = 32
# the row of ``picks`` that carries the round's pick count
COUNT_ROW = MAX_PICKS
UNIT_CUDA = 32
# blocks a lane reads the candidates of, at most: 1 (CUDA, where a block has more lanes than a
# cloud has blocks), or up to LANE_BLOCKS (a block of one lane: the CPU)
LANE_BLOCKS = 8


# ---- a block's two points in its slot: four tagged words each (key, x, y, z)


@wp.func
def tagged(v: wp.int64, tag: wp.int64) -> bool:
    return (v & TAG_MASK) == tag


@wp.func
def all_tagged(v: vec4l, tag: wp.int64) -> bool:
    return tagged(v[0], tag) and tagged(v[1], tag) and tagged(v[2], tag) and tagged(v[3], tag)


@wp.func
def untag(v: vec4l, tag: wp.int64) -> vec4l:
    if not all_tagged(v, tag):
        return vec4l(LOST, wp.int64(0), wp.int64(0), wp.int64(0))
    return vec4l(v[0] - tag, (v[1] - tag) // INDEX_SHIFT, (v[2] - tag) // INDEX_SHIFT, (v[3] - tag) // INDEX_SHIFT)


@wp.func
def load_rest(slots: wp.array3d(dtype=wp.int64), buf: int, b: int, w: int, k: wp.int64) -> vec4l:
    # the point's three words beside its key k (independent loads: one round trip)
    return vec4l(k, load_volatile(slots, buf, b, w + 1), load_volatile(slots, buf, b, w + 2),
                 load_volatile(slots, buf, b, w + 3))


@wp.func
def read_pair(slots: wp.array3d(dtype=wp.int64), buf: int, b: int, w: int, tag: wp.int64, spin_limit: int):
    # a block's first and second point at w and w + 4: both keys polled until they carry tag (one
    # word each while the blocks wait), then all eight words in one round trip, again until all
    # carry it; key LOST where they never did within spin_limit tries
    tries = int(0)
    k0 = load_volatile(slots, buf, b, w)
    k1 = load_volatile(slots, buf, b, w + 4)
    while not (tagged(k0, tag) and tagged(k1, tag)) and tries < spin_limit:
        k0 = load_volatile(slots, buf, b, w)
        k1 = load_volatile(slots, buf, b, w + 4)
        tries += 1
    v0 = load_rest(slots, buf, b, w, k0)
    v1 = load_rest(slots, buf, b, w + 4, k1)
    while not (all_tagged(v0, tag) and all_tagged(v1, tag)) and tries < spin_limit:
        v0 = load_rest(slots, buf, b, w, load_volatile(slots, buf, b, w))
        v1 = load_rest(slots, buf, b, w + 4, load_volatile(slots, buf, b, w + 4))
        tries += 1
    return untag(v0, tag), untag(v1, tag)


@wp.func
def write_point(slots: wp.array3d(dtype=wp.int64), buf: int, b: int, w: int, v: vec4l, tag: wp.int64):
    # the point first, then the key: a reader mostly finds all four tagged at once
    for k in range(1, 4):
        store_volatile(slots, buf, b, w + k, v[k] * INDEX_SHIFT + tag)
    store_volatile(slots, buf, b, w, v[0] + tag)


@wp.func
def candidate_after(v: vec4l, cur: int, c: wp.vec3, c_ok: bool) -> vec4l:
    # a candidate's key once the point at cur (at c) is picked, as its block will relax it
    if v[0] <= wp.int64(0):
        return v
    j = key_index(v[0])
    d = relax_value(value_point(v), key_dist(v[0]), j, cur, c, c_ok)
    return vec4l(point_key(d, j), v[1], v[2], v[3])


@wp.func
def keep_two(one: vec4l, two: vec4l, key: wp.int64, q: wp.vec3):
    # a lane's two best (key, point) once it has seen key at q
    if key > one[0]:
        return point_value(key, q), one
    if key > two[0]:
        return one, point_value(key, q)
    return one, two


def make_candidate_io(cpl: int):
    """``cand_i64``, ``read_candidates`` and ``publish`` of a rounds kernel whose lanes read the
    candidates of ``cpl`` blocks at most."""
    CPL = cpl
    cand_i64 = wp.types.vector(length=2 * cpl, dtype=wp.int64)

    @wp.func
    def read_candidates(slots: wp.array3d(dtype=wp.int64), b: int, r: int, lane: int, width: int, spin_limit: int):
        # round r - 1's first and second of the blocks this lane reads (lane, lane + width, ...:
        # one on CUDA, where a block has more lanes than a cloud has blocks): keys and points
        # (ck, cx, cy, cz), and whether a poll gave up
        tag = wp.int64(r - 1) & TAG_MASK
        buf = (r - 1) % 2
        blocks = slots.shape[2] // WORDS
        ck = cand_i64()
        cx = cand_i64()
        cy = cand_i64()
        cz = cand_i64()
        lost = bool(False)
        for e in range(CPL):
            qb = lane + e * width
            if qb < blocks:
                v0, v1 = read_pair(slots, buf, b, qb * WORDS, tag, spin_limit)
                if v0[0] == LOST or v1[0] == LOST:
                    lost = True
                ck[2 * e] = v0[0]
                cx[2 * e] = v0[1]
                cy[2 * e] = v0[2]
                cz[2 * e] = v0[3]
                ck[2 * e + 1] = v1[0]
                cx[2 * e + 1] = v1[1]
                cy[2 * e + 1] = v1[2]
                cz[2 * e + 1] = v1[3]
        return ck, cx, cy, cz, lost

    @wp.func
    def publish(slots: wp.array3d(dtype=wp.int64), b: int, p: int, r: int, lane: int, one: vec4l, two: vec4l,
                par: int):
        # the block's two best of round r (the winner's lane offers its second), written by lane
        # 0; two block reductions, parities par then 1 - par (the caller's par is where it was)
        best = max_point(one, par)
        other = one
        if one[0] == best[0]:
            other = two
        runner = max_point(other, 1 - par)
        if lane == 0:
            tag = wp.int64(r) & TAG_MASK
            write_point(slots, r % 2, b, p * WORDS, best, tag)
            write_point(slots, r % 2, b, p * WORDS + 4, runner, tag)

    return cand_i64, read_candidates, publish


@wp.func_native("""
#if defined(__CUDA_ARCH__)
    return 32;
#else
    return WP_TILE_BLOCK_DIM;
#endif
""")
def unit_lanes() -> int: ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
    const long long key = v.c[0];
    long long best = key;
    for (int o = 16; o > 0; o >>= 1) {
        const long long u = __shfl_xor_sync(0xffffffffu, best, o);
        best = u > best ? u : best;
    }
    // the lowest lane holding the best hands its payload to every lane
    const int src = __ffs(__ballot_sync(0xffffffffu, key == best)) - 1;
    wp::vec_t<4, wp::int64> r;
    r.c[0] = best;
    r.c[1] = __shfl_sync(0xffffffffu, (long long)v.c[1], src);
    r.c[2] = __shfl_sync(0xffffffffu, (long long)v.c[2], src);
    r.c[3] = __shfl_sync(0xffffffffu, (long long)v.c[3], src);
    return r;
#else
    return v;
#endif
""")
def warp_max_point(v: vec4l) -> vec4l: ...


@wp.func
def unit_max_point(v: vec4l, parity: int) -> vec4l:
    # the unit's largest v[0] with its payload, in every lane of the unit: a warp's shuffles on
    # CUDA (the lanes of warp 0 call together), the block's tile reduction on the CPU's
    # cooperative blocks (where the unit is the block), v itself for a block of one lane
    if native_reduce():
        return warp_max_point(v)
    return max_point(v, parity)


@wp.func
def scan(x: int) -> wp.vec2i:
    # the block's exclusive prefix sum of x and its total (one scan a round: parity 0 is safe,
    # the round's later barriers come between two); on the CPU's cooperative blocks Warp's tile
    # scan, which must be called from this module (through a function of common's it failed
    # there: out-of-bounds writes, Warp 1.20.1)
    if native_reduce():
        return block_scan(x, 0)
    s = wp.tile_scan_inclusive(wp.tile(x))
    return wp.vec2i(wp.untile(s) - x, wp.tile_extract(s, wp.block_dim() - 1))


@wp.func
def pick_word(cur: int, c: wp.vec3) -> vec4l:
    return point_value(wp.int64(cur), c)


@wp.func
def entrant(k: wp.int64, bound: wp.int64) -> bool:
    return k >= bound and k > wp.int64(0)


def make_rounds_kernel(cpl: int):
    """The rounds kernel, a lane reading the candidates of ``cpl`` blocks at most (1 where a block
    has at least as many lanes as a cloud has blocks)."""
    _, read_candidates, publish = make_candidate_io(cpl)
    CPL = cpl

    @wp.kernel
    def fps_rounds_kernel(
        # inputs
        start: wp.array(dtype=wp.int64),
        num_points: int,
        max_rounds: int,
        per_block: int,
        spin_limit: int,
        # state
        pd: wp.array2d(dtype=wp.vec4),
        slots: wp.array3d(dtype=wp.int64),
        state: wp.array3d(dtype=wp.int32),
        failed: wp.array(dtype=wp.int32),
        stage: wp.array3d(dtype=vec4l),
        picks: wp.array3d(dtype=vec4l),
        # outputs
        out_idx: wp.array2d(dtype=wp.int64),
        out_dist: wp.array2d(dtype=wp.float32),
    ):
        b, p, lane = wp.tid()
        n = pd.shape[1]
        width = wp.block_dim()
        unit = wp.min(unit_lanes(), width)
        cap = wp.min(unit, stage.shape[2])
        j0 = p * per_block
        j1 = wp.min(n, j0 + per_block)
        i = int(state[b, p, 0])  # picks made
        r = int(state[b, p, 1])  # rounds done
        par = int(0)  # alternates between consecutive block reductions (their partials, common.py)
        rounds = int(0)
        while i < num_points and rounds < max_rounds:
            # 1. the round's picks, into the block's row of picks (the count in COUNT_ROW)
            if r == 0:
                if lane == 0:
                    cur = int(start[b])
                    if p == 0:
                        out_idx[b, i] = wp.int64(cur)
                        out_dist[b, i] = INF
                    picks[b, p, 0] = pick_word(cur, xyz_of(pd[b, cur]))
                    picks[b, p, COUNT_ROW] = vec4l(wp.int64(1), wp.int64(0), wp.int64(0), wp.int64(0))
            else:
                ck, cx, cy, cz, lost = read_candidates(slots, b, r, lane, width, spin_limit)
                # the largest second key of all blocks (LOST, above every key, where a poll gave up)
                mine2 = wp.int64(0)
                for e in range(2 * CPL):
                    if e % 2 == 1:
                        mine2 = wp.max(mine2, ck[e])
                if lost:
                    mine2 = LOST
                bound = block_max(mine2, par)
                par = 1 - par
                if bound == LOST:
                    if lane == 0:
                        wp.atomic_max(failed, 0, 1)
                    break  # uniform: every lane saw the same bound; the launch is void
                # 2. the entrants, gathered for the unit in scan order
                mine = int(0)
                for e in range(2 * CPL):
                    if entrant(ck[e], bound):
                        mine += 1
                sc = scan(mine)
                entrants = sc[1]
                if entrants <= cap:
                    k = sc[0]
                    for e in range(2 * CPL):
                        if entrant(ck[e], bound):
                            stage[b, p, k] = vec4l(ck[e], cx[e], cy[e], cz[e])
                            k += 1
                    barrier()
                    if lane < unit:
                        v = vec4l(wp.int64(0), wp.int64(0), wp.int64(0), wp.int64(0))
                        if lane < entrants:
                            v = stage[b, p, lane]
                        made = int(0)
                        go = bool(True)
                        while go and made < MAX_PICKS and i + made < num_points:
                            # par stays: neither the warp's shuffles nor the CPU's tiles read it, and
                            # the lanes outside the unit must agree on it for the next block reduction
                            top = unit_max_point(v, par)
                            if made > 0 and (top[0] < bound or top[0] == wp.int64(0)):
                                go = False  # not provably the next pick: the next round finds it
                            else:
                                cur = int(0)
                                chosen = INF
                                c = wp.vec3()
                                if top[0] > wp.int64(0):
                                    cur = key_index(top[0])
                                    chosen = key_dist(top[0])
                                    c = value_point(top)
                                else:
                                    cur = int(start[b])  # every point chosen: the start again, as lane.py
                                    c = xyz_of(pd[b, cur])
                                if lane == 0:
                                    if p == 0:
                                        out_idx[b, i + made] = wp.int64(cur)
                                        out_dist[b, i + made] = chosen
                                    picks[b, p, made] = pick_word(cur, c)
                                v = candidate_after(v, cur, c, finite3(c))
                                made += 1
                        if lane == 0:
                            picks[b, p, COUNT_ROW] = vec4l(wp.int64(made), wp.int64(0), wp.int64(0), wp.int64(0))
                else:
                    # more entrants than the unit has lanes: this round's first pick alone, the
                    # best of all candidates
                    best = vec4l(wp.int64(0), wp.int64(0), wp.int64(0), wp.int64(0))
                    for e in range(2 * CPL):
                        if ck[e] > best[0]:
                            best = vec4l(ck[e], cx[e], cy[e], cz[e])
                    top = max_point(best, par)
                    par = 1 - par
                    if lane == 0:
                        cur = key_index(top[0])
                        if p == 0:
                            out_idx[b, i] = wp.int64(cur)
                            out_dist[b, i] = key_dist(top[0])
                        picks[b, p, 0] = pick_word(cur, value_point(top))
                        picks[b, p, COUNT_ROW] = vec4l(wp.int64(1), wp.int64(0), wp.int64(0), wp.int64(0))
            barrier()
            count = int(picks[b, p, COUNT_ROW][0])
            i += count
            if i >= num_points:
                break
            # 3. the slice relaxed against the round's picks; each lane's two best
            one = vec4l(wp.int64(0), wp.int64(0), wp.int64(0), wp.int64(0))
            two = one
            for j in range(j0 + lane, j1, width):
                pt = pd[b, j]
                q = xyz_of(pt)
                d = pt[3]
                for s in range(count):
                    w = picks[b, p, s]
                    c = value_point(w)
                    d = relax_value(q, d, j, int(w[0]), c, finite3(c))
                if d != pt[3]:
                    pd[b, j] = wp.vec4(pt[0], pt[1], pt[2], d)
                one, two = keep_two(one, two, point_key(d, j), q)
            # the block's two best, published
            publish(slots, b, p, r, lane, one, two, par)
            r += 1
            rounds += 1
        if lane == 0:
            state[b, p, 0] = wp.min(i, num_points)
            state[b, p, 1] = r

    return fps_rounds_kernel


# declared up front: a block's candidates a lane (CUDA) or up to LANE_BLOCKS (a block of one
# lane: the CPU)
ROUNDS_KERNELS = {cpl: make_rounds_kernel(cpl) for cpl in (1, LANE_BLOCKS)}


def unit_width(device: wp.DeviceLike) -> int:
    """Lanes of the unit that makes a round's picks: a warp on CUDA, the block on the CPU (one
    lane, or ``BLOCK_DIM`` with Warp's cooperative CPU blocks)."""
    if wp.get_device(device).is_cuda:
        return min(UNIT_CUDA, BLOCK_DIM)
    return block_lanes(device, BLOCK_DIM)


# the scratch rows' element: a key or a pick's index, then a point's coordinates as float bits
SCRATCH_DTYPE = vec4l


def scratch_shapes(clouds: int, blocks: int, device: wp.DeviceLike):
    """Shapes of ``stage`` and ``picks`` (vec4l, int64 x 4) for ``clouds`` x ``blocks`` blocks."""
    return (clouds, blocks, unit_width(device)), (clouds, blocks, MAX_PICKS + 1)


def launch_fps_rounds(start: wp.array, pd: wp.array, slots: wp.array, state: wp.array, failed: wp.array,
                      stage: wp.array, picks: wp.array, out_idx: wp.array, out_dist: wp.array,
                      device: wp.DeviceLike, stream: Optional[wp.Stream] = None,
                      max_rounds: Optional[int] = None, spin_limit: int = 1 << 22) -> None:
    """Rounds of the greedy loop on (B, P) blocks (all of them, or ``max_rounds``), block p
    owning points ``[p * ceil(N / P), (p + 1) * ceil(N / P))``.

    start (B,) int64; pd (B, N) vec4 from ``grid.launch_init`` (updated in place); slots
    (2, B, P * WORDS) int64, buffer k filled with ``common.SLOT_INIT[k]``; state (B, P, 2) int32,
    zeros before the first launch (picks made, rounds done); failed (1,) int32, 0, raised when a
    poll gave up; stage, picks: scratch (B, P, U) and (B, P, MAX_PICKS + 1) vec4l, U =
    ``unit_width`` (``scratch_shapes``), their contents needing no initial value. Writes out_idx
    (B, M) int64 and out_dist (B, M) float32 as ``lane.launch_fps``. N <= ``common.MAX_POINTS``.

    Raises:
        ValueError: stage or picks of other shapes; more blocks a cloud than a block's lanes
            read the candidates of (LANE_BLOCKS a lane).
    """
    B, P = slots.shape[1], slots.shape[2] // WORDS
    M = out_idx.shape[1]
    want_stage, want_picks = scratch_shapes(B, P, device)
    if tuple(stage.shape) != want_stage or tuple(picks.shape) != want_picks:
        raise ValueError(f"stage, picks: expected shapes {want_stage} and {want_picks}, got {tuple(stage.shape)} and "
                         f"{tuple(picks.shape)}")
    lanes = block_lanes(device, BLOCK_DIM)
    per_lane = (P + lanes - 1) // lanes
    if per_lane > LANE_BLOCKS:
        raise ValueError(f"slots: {P} blocks a cloud exceed {LANE_BLOCKS} blocks x {lanes} lanes")
    replay.launch_tiled(
        ROUNDS_KERNELS[1 if per_lane == 1 else LANE_BLOCKS], dim=[B, P],
        inputs=[start, M, M if max_rounds is None else max_rounds, (pd.shape[1] + P - 1) // P, spin_limit],
        outputs=[pd, slots, state, failed, stage, picks, out_idx, out_dist], device=device, stream=stream,
        block_dim=BLOCK_DIM,
    )
