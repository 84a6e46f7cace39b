"""Farthest point sampling of a few large clouds (CUDA), several exact picks per exchange.

``fps_grid.py`` splits a cloud over ``P`` blocks that meet once per pick: 4,096 exchanges for
4,096 points, each an L2 round trip plus the slowest block, about 3 us on an H100. Here the
blocks meet once per *round*, and a round makes as many greedy picks as can be proven exact:

1. every block publishes its two best keys, with their points (``WORDS`` = 16 words a block);
2. every block reads all ``2 P`` candidates and ``bound``, the largest of the blocks' second
   keys. A point that is no block's candidate has a key below its block's second key, so
   below ``bound``; relaxing only lowers keys. So the best candidate is the next pick, and
   after relaxing the candidates against it, the next best candidate is the pick after that
   as long as its key is at least ``bound``: up to ``PICKS`` picks a round, the first always;
3. every block relaxes its slice against the round's picks in order (the arithmetic of
   ``fps.relax``: a running distance is a min, the same bits whatever the grouping), and
   publishes its new two best.

Every block computes the same picks from the same words, so the result is ``fps.py``'s, index
for index and distance for distance (keys as ``fps_grid``: the distance's bits, then the
lowest index first on ties). A round makes about six picks (``bench/rounds_model.py``: the
online cloud, 1 x 172,800 on 66 blocks, 4,096 picks in 674 rounds; one fused frame, 1 x 61,200
on 60 blocks, 633): fewer exchanges, a little more arithmetic.

Blocks meet through ``slots`` (2, B, 16 P) int64 as in ``fps_grid`` (each word tagged with
the round, the key written after its point, buffers alternating by round) and keep their
progress in ``state`` (B, P, 2) int32, picks made and rounds done: on the CPU, where a launch's
blocks run one after another, the loop is launched a round at a time (``max_rounds`` = 1)
until every pick is made.
"""

import functools
from typing import Optional

import warp as wp

from . import blockreduce as br
from . import replay
from .fps import INF, finite3, xyz_of
from .fps_grid import (BLOCK_DIM, KEY_FIRST, LOST, PER_LANE, POLLS, TAG_MASK, fits_registers, key_dist, key_index,
                       lane_f32, load_slice, make_point_io, point_key, relax_value, store_slice)

# fuse_fp off as in every FPS module: the same rounding on the CPU and on CUDA
wp.set_module_options({"enable_backward": False, "fuse_fp": False, "block_dim": BLOCK_DIM})

WORDS = 16  # a block's two (key, x, y, z) on a 128-byte line of their own
# most picks a round, as each kernel is built: PICKS with the loops over a round's picks
# unrolled (the picks in registers; the kernel reaches sm_90's 255 registers), or LOOP_PICKS,
# past Warp's max_unroll (16), so those loops stay loops (the picks on the stack) and a round
# may make more picks: fewer rounds (bench/rounds_model.py, 1 x 172,800 on 132 blocks: 580
# rounds with 8, 350 with 32)
PICKS = 8
LOOP_PICKS = 32
PICK_FORMS = (PICKS, LOOP_PICKS)


@wp.func
def candidate_after(v: br.vec4l, cur: int, c: wp.vec3, c_ok: bool) -> br.vec4l:
    # a candidate's key once the point at cur (at c) is picked, as its block will relax it
    if v[0] <= wp.int64(0):
        return v
    j = key_index(v[0])
    d = relax_value(br.value_point(v), key_dist(v[0]), j, cur, c, c_ok)
    return br.vec4l(point_key(d, j), v[1], v[2], v[3])


@functools.cache
def make_relax_picks(picks: int):
    """relax_picks for a round of at most ``picks`` picks: a point's running distance after the
    round's picks 0..count-1, in order (as count steps of fps.relax would leave it)."""
    NP = picks
    pick_f32 = wp.types.vector(length=NP, dtype=wp.float32)
    pick_i32 = wp.types.vector(length=NP, dtype=wp.int32)

    @wp.func
    def relax_picks(q: wp.vec3, d: wp.float32, j: int, count: int, pick_j: pick_i32, pick_x: pick_f32,
                    pick_y: pick_f32, pick_z: pick_f32) -> wp.float32:
        for s in range(NP):
            if s < count:
                c = wp.vec3(pick_x[s], pick_y[s], pick_z[s])
                d = relax_value(q, d, j, pick_j[s], c, finite3(c))
        return d

    return relax_picks, pick_f32, pick_i32


@wp.func
def keep_two(one: br.vec4l, two: br.vec4l, key: wp.int64, q: wp.vec3):
    # a lane's two best (key, point) once it has seen key at q
    if key > one[0]:
        return br.point_value(key, q), one
    if key > two[0]:
        return one, br.point_value(key, q)
    return one, two


@functools.cache
def make_candidate_io(poll: str, cpl: int):
    """``cand_i64``, ``read_candidates`` and ``publish`` of a rounds kernel whose slots are read and
    written the ``poll`` way (``fps_grid.POLLS``), a lane reading the candidates of ``cpl`` blocks
    at most: what ``fps_rounds`` and ``fps_warp`` share."""
    _, read_pair, write_point = make_point_io(*POLLS[poll], poll in KEY_FIRST)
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
    def publish(slots: wp.array3d(dtype=wp.int64), b: int, p: int, r: int, lane: int, one: br.vec4l, two: br.vec4l,
                par: int):
        # the block's two best of round r (the winner's lane offers its second), written by lane
        # 0; two block reductions, parities par then 1 - par (the caller's par is where it was)
        best = br.max_point(one, par)
        other = one
        if one[0] == best[0]:
            other = two
        runner = br.max_point(other, 1 - par)
        if lane == 0:
            tag = wp.int64(r) & TAG_MASK
            write_point(slots, r % 2, b, p * WORDS, best, tag)
            write_point(slots, r % 2, b, p * WORDS + 4, runner, tag)

    return cand_i64, read_candidates, publish


def make_rounds_kernel(poll: str, resident: bool, cpl: int, picks: int = PICKS):
    """The rounds kernel, slots read and written the ``poll`` way (``fps_grid.POLLS``), each
    block's slice in registers (``resident``) or in ``pd``, a lane reading the candidates of
    ``cpl`` blocks at most (1 where a block has at least as many lanes as a cloud has blocks),
    at most ``picks`` picks a round (``PICK_FORMS``)."""
    cand_i64, read_candidates, publish = make_candidate_io(poll, cpl)
    relax_picks, pick_f32, pick_i32 = make_relax_picks(picks)
    NP = picks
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
        # outputs
        out_idx: wp.array2d(dtype=wp.int64),
        out_dist: wp.array2d(dtype=wp.float32),
    ):
        b, p, lane = wp.tid()
        n = pd.shape[1]
        width = wp.block_dim()
        j0 = p * per_block
        j1 = wp.min(n, j0 + per_block)
        i = int(state[b, p, 0])  # picks made
        r = int(state[b, p, 1])  # rounds done
        px = lane_f32()
        py = lane_f32()
        pz = lane_f32()
        dist = lane_f32()
        if wp.static(resident):
            px, py, pz, dist = load_slice(pd, b, j0, j1, lane, width)
        par = int(0)  # alternates between consecutive block reductions (blockreduce's partials)
        rounds = int(0)
        while i < num_points and rounds < max_rounds:
            # 1. the round's picks: the start in round 0, else proven picks among the candidates
            pick_j = pick_i32()
            pick_x = pick_f32()
            pick_y = pick_f32()
            pick_z = pick_f32()
            count = int(0)
            if r == 0:
                cur = int(start[b])
                c = xyz_of(pd[b, cur])
                if p == 0 and lane == 0:
                    out_idx[b, i] = wp.int64(cur)
                    out_dist[b, i] = INF
                pick_j[0] = cur
                pick_x[0] = c[0]
                pick_y[0] = c[1]
                pick_z[0] = c[2]
                count = 1
                i += 1
            else:
                ck, cx, cy, cz, lost = read_candidates(slots, b, r, lane, width, spin_limit)
                # the largest second key of all blocks
                mine2 = wp.int64(0)
                for e in range(2 * CPL):
                    if e % 2 == 1:
                        mine2 = wp.max(mine2, ck[e])
                bound = br.max_point(br.vec4l(mine2, wp.int64(0), wp.int64(0), wp.int64(0)), par)[0]
                par = 1 - par
                go = bool(True)
                for s in range(NP):
                    if go and i < num_points:
                        mine = br.vec4l(wp.int64(0), wp.int64(0), wp.int64(0), wp.int64(0))
                        for e in range(2 * CPL):
                            if ck[e] > mine[0]:
                                mine = br.vec4l(ck[e], cx[e], cy[e], cz[e])
                        if lost:
                            mine[0] = LOST
                        top = br.max_point(mine, par)
                        par = 1 - par
                        if top[0] == LOST:
                            if lane == 0:
                                wp.atomic_max(failed, 0, 1)
                            go = False
                            i = num_points + 1  # leaves the round loop: the launch is void
                        elif s > 0 and (top[0] < bound or top[0] == wp.int64(0)):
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
                            if p == 0 and lane == 0:
                                out_idx[b, i] = wp.int64(cur)
                                out_dist[b, i] = chosen
                            pick_j[s] = cur
                            pick_x[s] = c[0]
                            pick_y[s] = c[1]
                            pick_z[s] = c[2]
                            c_ok = finite3(c)
                            for e in range(2 * CPL):
                                ck[e] = candidate_after(br.vec4l(ck[e], cx[e], cy[e], cz[e]), cur, c, c_ok)[0]
                            i += 1
                            count += 1
            if i >= num_points:
                break
            # 2. relax the slice against the round's picks in order; each lane's two best
            one = br.vec4l(wp.int64(0), wp.int64(0), wp.int64(0), wp.int64(0))
            two = one
            if wp.static(resident):
                for k in range(PER_LANE):
                    j = j0 + lane + k * width
                    if j < j1:
                        q = wp.vec3(px[k], py[k], pz[k])
                        d = relax_picks(q, dist[k], j, count, pick_j, pick_x, pick_y, pick_z)
                        dist[k] = d
                        one, two = keep_two(one, two, point_key(d, j), q)
            else:
                for j in range(j0 + lane, j1, width):
                    pt = pd[b, j]
                    q = xyz_of(pt)
                    d = relax_picks(q, pt[3], j, count, pick_j, pick_x, pick_y, pick_z)
                    if d != pt[3]:
                        pd[b, j] = wp.vec4(pt[0], pt[1], pt[2], d)
                    one, two = keep_two(one, two, point_key(d, j), q)
            # 3. the block's two best, published
            publish(slots, b, p, r, lane, one, two, par)
            r += 1
            rounds += 1
        if wp.static(resident):
            store_slice(pd, b, j0, j1, lane, width, px, py, pz, dist)
        if lane == 0:
            state[b, p, 0] = wp.min(i, num_points)
            state[b, p, 1] = r

    return fps_rounds_kernel


# blocks a lane reads at most: 1 (CUDA), or up to LANE_BLOCKS (a block of one lane: the CPU)
LANE_BLOCKS = 8
# declared up front, every (poll, form, blocks a lane) with PICKS; LOOP_PICKS for slices in
# memory, polled by atomics or volatile loads
ROUNDS_KERNELS = {(poll, resident, cpl, PICKS): make_rounds_kernel(poll, resident, cpl)
                  for poll in POLLS for resident in (False, True) for cpl in (1, LANE_BLOCKS)}
ROUNDS_KERNELS.update({(poll, False, cpl, LOOP_PICKS): make_rounds_kernel(poll, False, cpl, LOOP_PICKS)
                       for poll in ("atomic", "volatile") for cpl in (1, LANE_BLOCKS)})



def built(poll: str, resident: bool, picks: int) -> bool:
    """Whether a rounds kernel of that poll, form and most picks a round is declared."""
    return (poll, resident, 1, picks) in ROUNDS_KERNELS


def launch_fps_rounds(start: wp.array, pd: wp.array, slots: wp.array, state: wp.array, failed: wp.array,
                      out_idx: wp.array, out_dist: wp.array, device: wp.DeviceLike,
                      stream: Optional[wp.Stream] = None, max_rounds: Optional[int] = None,
                      spin_limit: int = 1 << 22, block_dim: int = BLOCK_DIM, resident: bool = False,
                      poll: str = "atomic", picks: int = PICKS) -> None:
    """Rounds of the greedy loop on (B, P) blocks (all of them, or ``max_rounds``), block p
    owning points ``[p * ceil(N / P), (p + 1) * ceil(N / P))``.

    start (B,) int64; pd (B, N) vec4 from ``fps_grid.launch_init`` (updated in place); slots
    (2, B, P * WORDS) int64 filled with ``fps_grid.SLOT_INIT`` per buffer; state (B, P, 2) int32,
    zeros before the first launch (picks made, rounds done); failed (1,) int32, 0, raised when a
    poll gave up. Writes out_idx (B, M) int64 and out_dist (B, M) float32 as ``fps.launch_fps``.
    ``resident``: slices in registers (``fps_grid.fits_registers``); ``poll``: as ``fps_grid``;
    ``picks``: most picks a round, PICKS or LOOP_PICKS (slices in memory, atomic or volatile).
    """
    if poll not in POLLS:
        raise ValueError(f"poll: expected one of {sorted(POLLS)}, got {poll!r}")
    if not built(poll, resident, picks):
        raise ValueError(f"picks: {picks} picks a round with resident={resident}, poll={poll!r} is not built "
                         f"(forms: {PICK_FORMS}; {LOOP_PICKS} only in memory with atomic or volatile polls)")
    B, P = slots.shape[1], slots.shape[2] // WORDS
    M = out_idx.shape[1]
    # Warp's CPU backend runs a block as one lane unless its cooperative blocks are on
    lanes = block_dim if wp.get_device(device).is_cuda or wp.config.enable_cpu_blocks else 1
    per_lane = (P + lanes - 1) // lanes
    if per_lane > LANE_BLOCKS:
        raise ValueError(f"slots: {P} blocks a cloud exceed {LANE_BLOCKS} blocks x {lanes} lanes")
    if resident and not fits_registers(pd.shape[1], P, lanes):
        raise ValueError(f"resident: a slice of {(pd.shape[1] + P - 1) // P} points exceeds {PER_LANE} points x "
                         f"{lanes} lanes")
    replay.launch_tiled(
        ROUNDS_KERNELS[poll, resident, 1 if per_lane == 1 else LANE_BLOCKS, picks], dim=[B, P],
        inputs=[start, M, M if max_rounds is None else max_rounds, (pd.shape[1] + P - 1) // P, spin_limit],
        outputs=[pd, slots, state, failed, out_idx, out_dist], device=device, stream=stream, block_dim=block_dim,
    )
