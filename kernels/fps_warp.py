"""Farthest point sampling of a few large clouds (CUDA): ``fps_rounds``' rounds, their picks
made by one warp.

In ``fps_rounds.py`` every lane of every block takes part in each pick of a round: a block
reduction (a barrier) and the candidates' update, pick after pick, so a round's cost grows with
its picks (H100, the online cloud on 132 blocks: 580 rounds of up to 8 picks 10.8 ms, 350 of
up to 32 picks 11.5 ms; about 2.6 us a pick either way). Yet only a few candidates can be
picked in a round: those whose key is at least ``bound``, the largest second key (every pick
after the first must be; the first, the best of all, is too). On the online cloud that is 12.7
candidates a round on average, at most 39 (``bench/rounds_model.py``). So a round here is

1. the blocks' two best polled, ``bound`` reduced, as in ``fps_rounds``;
2. the candidates at or above ``bound`` (a positive key: not yet chosen), the round's
   *entrants*, counted with a block scan and written, in scan order, to the block's row of
   ``stage``; after a barrier the *unit*'s lanes (a warp on CUDA; on the CPU the whole block)
   take one entrant each and make the picks: the unit's best (warp shuffles, no barrier), kept
   while it is at least ``bound`` (the first always), each entrant relaxed against it, up to
   ``MAX_PICKS``; the picks go to the block's row of ``picks``;
3. a barrier; every lane relaxes its slice against the picks read back from ``picks`` (a
   running distance is a min: the same bits in any order) and the block publishes its two best.

A round with more entrants than the unit has lanes (5 rounds of 347 on the online cloud) makes
one pick, the best of all candidates (a block reduction): exact, as every round's first pick.
Every block computes the same picks from the same words, so the result is ``fps.py``'s, index
for index (keys, tie rule, slots and ``state`` as ``fps_rounds``). ``stage`` and ``picks`` are
per-block scratch rows in global memory: a barrier makes a block's writes visible to its lanes,
on CUDA and on the CPU's cooperative blocks alike.

H100, session 20 (bench/online.py, the same indices): the online cloud's FPS 7.2 ms against
10.8 ms with ``fps_rounds``' block picks; under ncu the kernel's warps spend 3.6 of their 9.2
cycles between issues at a barrier, the block's other warps waiting while one picks.
"""

from typing import Optional

import warp as wp

from . import blockreduce as br
from . import replay
from .fps import INF, finite3, xyz_of
from .fps_grid import BLOCK_DIM, LOST, key_dist, key_index, point_key, relax_value
from .fps_rounds import LANE_BLOCKS, WORDS, candidate_after, keep_two, make_candidate_io

# fuse_fp off as in every FPS module: the same rounding on the CPU and on CUDA
wp.set_module_options({"enable_backward": False, "fuse_fp": False, "block_dim": BLOCK_DIM})

# most picks a round: a warp's entrants on CUDA (the CPU's wider units stop there too)
MAX_PICKS = 32
# the row of ``picks`` that carries the round's pick count
COUNT_ROW = MAX_PICKS
UNIT_CUDA = 32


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
def warp_max_point(v: br.vec4l) -> br.vec4l: ...


@wp.func
def unit_max_point(v: br.vec4l, parity: int) -> br.vec4l:
    # the unit's largest v[0] with its payload, in every lane of the unit: a warp's shuffles on
    # CUDA (the lanes of warp 0 call together), the block's tile reduction on the CPU's
    # cooperative blocks (where the unit is the block), v itself for a block of one lane
    if br.native_reduce():
        return warp_max_point(v)
    return br.max_point(v, parity)


@wp.func
def block_scan(x: int) -> wp.vec2i:
    # the block's exclusive prefix sum of x and its total (one scan a round: parity 0 is safe,
    # the round's later barriers come between two)
    if br.native_reduce():
        return br.block_scan(x, 0)
    s = wp.tile_scan_inclusive(wp.tile(x))
    return wp.vec2i(wp.untile(s) - x, wp.tile_extract(s, wp.block_dim() - 1))


@wp.func
def pick_word(cur: int, c: wp.vec3) -> br.vec4l:
    return br.point_value(wp.int64(cur), c)


@wp.func
def entrant(k: wp.int64, bound: wp.int64) -> bool:
    return k >= bound and k > wp.int64(0)


def make_warp_rounds_kernel(poll: str, cpl: int):
    """The rounds kernel whose picks one unit makes, slots read and written the ``poll`` way
    (``fps_grid.POLLS``), slices in ``pd``, a lane reading the candidates of ``cpl`` blocks at
    most (1 where a block has at least as many lanes as a cloud has blocks)."""
    _, read_candidates, publish = make_candidate_io(poll, cpl)
    CPL = cpl

    @wp.kernel
    def fps_warp_kernel(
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
        stage: wp.array3d(dtype=br.vec4l),
        picks: wp.array3d(dtype=br.vec4l),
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
        par = int(0)  # alternates between consecutive block reductions (blockreduce's partials)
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
                    picks[b, p, COUNT_ROW] = br.vec4l(wp.int64(1), wp.int64(0), wp.int64(0), wp.int64(0))
            else:
                ck, cx, cy, cz, lost = read_candidates(slots, b, r, lane, width, spin_limit)
                # the largest second key of all blocks (LOST, above every key, where a poll gave up)
                mine2 = wp.int64(0)
                for e in range(2 * CPL):
                    if e % 2 == 1:
                        mine2 = wp.max(mine2, ck[e])
                if lost:
                    mine2 = LOST
                bound = br.block_max(mine2, par)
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
                sc = block_scan(mine)
                entrants = sc[1]
                if entrants <= cap:
                    k = sc[0]
                    for e in range(2 * CPL):
                        if entrant(ck[e], bound):
                            stage[b, p, k] = br.vec4l(ck[e], cx[e], cy[e], cz[e])
                            k += 1
                    br.barrier()
                    if lane < unit:
                        v = br.vec4l(wp.int64(0), wp.int64(0), wp.int64(0), wp.int64(0))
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
                                    c = br.value_point(top)
                                else:
                                    cur = int(start[b])  # every point chosen: the start again, as fps.py
                                    c = xyz_of(pd[b, cur])
                                if lane == 0:
                                    if p == 0:
                                        out_idx[b, i + made] = wp.int64(cur)
                                        out_dist[b, i + made] = chosen
                                    picks[b, p, made] = pick_word(cur, c)
                                v = candidate_after(v, cur, c, finite3(c))
                                made += 1
                        if lane == 0:
                            picks[b, p, COUNT_ROW] = br.vec4l(wp.int64(made), wp.int64(0), wp.int64(0), wp.int64(0))
                else:
                    # more entrants than the unit has lanes: this round's first pick alone, the
                    # best of all candidates
                    best = br.vec4l(wp.int64(0), wp.int64(0), wp.int64(0), wp.int64(0))
                    for e in range(2 * CPL):
                        if ck[e] > best[0]:
                            best = br.vec4l(ck[e], cx[e], cy[e], cz[e])
                    top = br.max_point(best, par)
                    par = 1 - par
                    if lane == 0:
                        cur = key_index(top[0])
                        if p == 0:
                            out_idx[b, i] = wp.int64(cur)
                            out_dist[b, i] = key_dist(top[0])
                        picks[b, p, 0] = pick_word(cur, br.value_point(top))
                        picks[b, p, COUNT_ROW] = br.vec4l(wp.int64(1), wp.int64(0), wp.int64(0), wp.int64(0))
            br.barrier()
            count = int(picks[b, p, COUNT_ROW][0])
            i += count
            if i >= num_points:
                break
            # 3. the slice relaxed against the round's picks; each lane's two best
            one = br.vec4l(wp.int64(0), wp.int64(0), wp.int64(0), wp.int64(0))
            two = one
            for j in range(j0 + lane, j1, width):
                pt = pd[b, j]
                q = xyz_of(pt)
                d = pt[3]
                for s in range(count):
                    w = picks[b, p, s]
                    c = br.value_point(w)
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

    return fps_warp_kernel


# declared up front: the polls the planner weighs, a block's candidates a lane (CUDA) or up to
# LANE_BLOCKS (a block of one lane: the CPU)
WARP_POLLS = ("key_first", "volatile")
WARP_KERNELS = {(poll, cpl): make_warp_rounds_kernel(poll, cpl) for poll in WARP_POLLS for cpl in (1, LANE_BLOCKS)}


def unit_width(device: wp.DeviceLike, block_dim: int = BLOCK_DIM) -> int:
    """Lanes of the unit that makes a round's picks: a warp on CUDA, the block on the CPU (one
    lane, or ``block_dim`` with Warp's cooperative CPU blocks)."""
    if wp.get_device(device).is_cuda:
        return min(UNIT_CUDA, block_dim)
    return block_dim if wp.config.enable_cpu_blocks else 1


# the scratch rows' element: a key or a pick's index, then a point's coordinates as float bits
SCRATCH_DTYPE = br.vec4l


def scratch_shapes(clouds: int, blocks: int, device: wp.DeviceLike, block_dim: int = BLOCK_DIM):
    """Shapes of ``stage`` and ``picks`` (vec4l, int64 x 4) for ``clouds`` x ``blocks`` blocks."""
    return (clouds, blocks, unit_width(device, block_dim)), (clouds, blocks, MAX_PICKS + 1)


def launch_fps_warp_rounds(start: wp.array, pd: wp.array, slots: wp.array, state: wp.array, failed: wp.array,
                           stage: wp.array, picks: wp.array, out_idx: wp.array, out_dist: wp.array,
                           device: wp.DeviceLike, stream: Optional[wp.Stream] = None,
                           max_rounds: Optional[int] = None, spin_limit: int = 1 << 22, block_dim: int = BLOCK_DIM,
                           poll: str = "key_first") -> None:
    """Rounds of the greedy loop on (B, P) blocks as ``fps_rounds.launch_fps_rounds`` (same
    start, pd, slots, state, failed, out_idx, out_dist), their picks made by one unit.

    stage, picks: scratch (B, P, U) and (B, P, MAX_PICKS + 1) vec4l, U = ``unit_width``
    (``scratch_shapes``); their contents need no initial value.
    """
    if poll not in WARP_POLLS:
        raise ValueError(f"poll: expected one of {WARP_POLLS}, got {poll!r}")
    B, P = slots.shape[1], slots.shape[2] // WORDS
    M = out_idx.shape[1]
    want_stage, want_picks = scratch_shapes(B, P, device, block_dim)
    if tuple(stage.shape) != want_stage or tuple(picks.shape) != want_picks:
        raise ValueError(f"stage, picks: expected shapes {want_stage} and {want_picks}, got {tuple(stage.shape)} and "
                         f"{tuple(picks.shape)}")
    lanes = block_dim if wp.get_device(device).is_cuda or wp.config.enable_cpu_blocks else 1
    per_lane = (P + lanes - 1) // lanes
    if per_lane > LANE_BLOCKS:
        raise ValueError(f"slots: {P} blocks a cloud exceed {LANE_BLOCKS} blocks x {lanes} lanes")
    replay.launch_tiled(
        WARP_KERNELS[poll, 1 if per_lane == 1 else LANE_BLOCKS], dim=[B, P],
        inputs=[start, M, M if max_rounds is None else max_rounds, (pd.shape[1] + P - 1) // P, spin_limit],
        outputs=[pd, slots, state, failed, stage, picks, out_idx, out_dist], device=device, stream=stream,
        block_dim=block_dim,
    )
