"""The grid kernel: farthest point sampling of a few large clouds (CUDA), each cloud split over
several blocks that meet once a pick.

With one block per cloud (``lane.py``, ``block.py``) a batch of one cloud keeps one SM busy
and every step of the greedy loop waits on that SM's memory round trips. Here ``P`` blocks share
a cloud: block ``p`` owns the points ``[p * per_block, (p + 1) * per_block)`` in their original
order, keeps their running distances, and a step is

1. read the ``P`` blocks' best keys of the previous step and take their max: the new point,
   the same in every block (no pruning: a block's slice is small enough, at most
   ``plan.GRID_MAX_SLICE`` points, to relax whole every step); its coordinates are read from
   ``pd``;
2. relax the slice against the new point, reduce it to the block's best key and publish it.

The blocks of a cloud meet through ``slots`` (2, B, P) int64, one key a block (``common``'s
keys: the running distance's bits, the lowest index first on ties, the step's tag). A reader
polls a slot with volatile loads until its tag is the step's, so no fence or barrier counter is
needed; steps alternate between the two buffers, and a block cannot publish step i + 2 before
every block has read its step i + 1, so an entry is never overwritten before it is read.

Two forms of the kernel, the same result: one keeps the slice's points and running distances in
``pd`` (global memory, read and written every step), the resident one keeps up to ``PER_LANE``
points a lane in registers (a slice of at most 16 x 256 = 4,096 points); the planner takes the
resident form for large slices (``plan.GRID_RESIDENT_MIN_SLICE``).

Polling needs every block of the launch resident at once: the planner launches at most one
block per SM. A poll that waits ``spin_limit`` times gives up and raises ``failed``; the
caller then reruns on the one-block kernels. Warp's CPU backend runs blocks one after another,
so on the CPU the loop is launched one step at a time (``step_begin``/``step_end``), where
the kernel boundary orders the steps and no poll ever waits: that is how the tests check this
kernel's result against ``lane.py``'s, index for index.
"""

from typing import Optional

import warp as wp

from .. import replay
from .common import (INF, LOST, SPLIT_BLOCK_DIM, TAG_MASK, block_lanes, finite3, key_dist, key_index, load_volatile,
                     point_key, relax, relax_value, store_volatile, xyz_of)

BLOCK_DIM = SPLIT_BLOCK_DIM

# fuse_fp off in every FPS module: the running distance is rounded the same way on the CPU
# and on CUDA, so both choose the same points
wp.set_module_options({"enable_backward": False, "fuse_fp": False, "block_dim": BLOCK_DIM})

# resident form: a lane keeps up to PER_LANE points of its block's slice in registers
PER_LANE = 16
lane_f32 = wp.types.vector(length=PER_LANE, dtype=wp.float32)


@wp.func
def step_key(i: int, b: int, slots: wp.array3d(dtype=wp.int64), lane: int, width: int,
             spin_limit: int) -> wp.int64:
    # the winning key of step i - 1 over the cloud's blocks, the same in every lane; 0 for step 0
    # (the start) or when every point is chosen; LOST when a block never published
    if i == 0:
        return wp.int64(0)
    tag = wp.int64(i - 1) & TAG_MASK
    buf = (i - 1) % 2
    # the best of the keys this lane reads (slots q = lane, lane + width, ...) once each carries
    # the step's tag; LOST where one never did within spin_limit polls
    best = wp.int64(0)
    for q in range(lane, slots.shape[2], width):
        v = load_volatile(slots, buf, b, q)
        tries = int(0)
        while (v & TAG_MASK) != tag and tries < spin_limit:
            v = load_volatile(slots, buf, b, q)
            tries += 1
        if (v & TAG_MASK) != tag:
            best = LOST
        else:
            best = wp.max(best, v - tag)
    return wp.tile_extract(wp.tile_max(wp.tile(best)), 0)


@wp.func
def load_slice(pd: wp.array2d(dtype=wp.vec4), b: int, j0: int, j1: int, lane: int, width: int):
    # a lane's PER_LANE points of the slice [j0, j1) and their running distances, for the
    # resident form (loops unrolled: registers); -1 past the slice, below every candidate
    px = lane_f32()
    py = lane_f32()
    pz = lane_f32()
    dist = lane_f32()
    for k in range(PER_LANE):
        j = j0 + lane + k * width
        dist[k] = wp.float32(-1.0)
        if j < j1:
            pt = pd[b, j]
            px[k] = pt[0]
            py[k] = pt[1]
            pz[k] = pt[2]
            dist[k] = pt[3]
    return px, py, pz, dist


@wp.func
def store_slice(pd: wp.array2d(dtype=wp.vec4), b: int, j0: int, j1: int, lane: int, width: int, px: lane_f32,
                py: lane_f32, pz: lane_f32, dist: lane_f32):
    # load_slice's points back, with their distances: the next launch (the CPU's step launches)
    # carries on from pd
    for k in range(PER_LANE):
        j = j0 + lane + k * width
        if j < j1:
            pd[b, j] = wp.vec4(px[k], py[k], pz[k], dist[k])


@wp.kernel
def init_kernel(
    # inputs
    xyz: wp.array2d(dtype=wp.vec3),
    # outputs
    pd: wp.array2d(dtype=wp.vec4),
):
    # as common.gather_sorted_kernel, in the original order: INF to start, 0 for non-finite points
    b, j = wp.tid()
    p = xyz[b, j]
    d = INF
    if not finite3(p):
        d = wp.float32(0.0)
    pd[b, j] = wp.vec4(p[0], p[1], p[2], d)


def launch_init(xyz: wp.array, pd: wp.array, device: wp.DeviceLike, stream: Optional[wp.Stream] = None) -> None:
    """xyz (B, N) vec3 -> pd (B, N) vec4: each point with its starting running distance (the
    grid and rounds kernels' ``pd``)."""
    replay.launch(init_kernel, dim=xyz.shape, inputs=[xyz], outputs=[pd], device=device, stream=stream,
                  block_dim=BLOCK_DIM)


def make_grid_kernel(resident: bool):
    """The grid kernel with each block's slice in registers (``resident``) or in ``pd``."""

    @wp.kernel
    def fps_grid_kernel(
        # inputs
        start: wp.array(dtype=wp.int64),
        step_begin: int,
        step_end: int,
        per_block: int,
        spin_limit: int,
        # state
        pd: wp.array2d(dtype=wp.vec4),
        slots: wp.array3d(dtype=wp.int64),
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
        # resident: PER_LANE points a lane in registers (loops unrolled), so a step's relax reads
        # no memory, where the other form reads and writes pd, an L2 round trip a step on top of
        # the poll's. pd is read once and written back once a launch (the CPU's step launches
        # carry the distances from one launch to the next through it).
        px = lane_f32()
        py = lane_f32()
        pz = lane_f32()
        dist = lane_f32()
        if wp.static(resident):
            px, py, pz, dist = load_slice(pd, b, j0, j1, lane, width)
        for i in range(step_begin, step_end):
            # 1. the point of step i: the start, or the best of the blocks' keys of step i - 1
            top = step_key(i, b, slots, lane, width, spin_limit)
            if top == LOST:
                # a block never came: the launch is void; leave at once, so that each block
                # waits out spin_limit at most once
                if lane == 0:
                    wp.atomic_max(failed, 0, 1)
                break
            cur = int(start[b])
            chosen = INF
            if top > wp.int64(0):
                cur = key_index(top)
                chosen = key_dist(top)
            if p == 0 and lane == 0:
                out_idx[b, i] = wp.int64(cur)
                out_dist[b, i] = chosen
            c = xyz_of(pd[b, cur])  # pd's xyz never change
            c_ok = finite3(c)
            # 2. relax this block's slice (common.relax's arithmetic, so the same bits as the
            # bucketed kernels) and publish its best
            mine = wp.int64(0)
            if wp.static(resident):
                for k in range(PER_LANE):
                    j = j0 + lane + k * width
                    if j < j1:  # a lane's last entries may lie past a short slice: skip their work
                        q = wp.vec3(px[k], py[k], pz[k])
                        d = relax_value(q, dist[k], j, cur, c, c_ok)
                        dist[k] = d
                        key = point_key(d, j)
                        if key > mine:
                            mine = key
            else:
                for j in range(j0 + lane, j1, width):
                    mine = wp.max(mine, point_key(relax(b, j, cur, c, c_ok, pd), j))
            best = wp.tile_extract(wp.tile_max(wp.tile(mine)), 0)
            if lane == 0:
                store_volatile(slots, i % 2, b, p, best + (wp.int64(i) & TAG_MASK))
        if wp.static(resident):
            store_slice(pd, b, j0, j1, lane, width, px, py, pz, dist)

    return fps_grid_kernel


# declared up front, both forms: a launch never builds a kernel the warm-up missed
GRID_KERNELS = {resident: make_grid_kernel(resident) for resident in (False, True)}


def fits_registers(points: int, blocks: int, block_dim: int = BLOCK_DIM) -> bool:
    """Whether a block's slice of a cloud of ``points`` split ``blocks`` ways fits the resident
    form's registers (``block_dim`` lanes a block: 1 on Warp's one-lane CPU blocks)."""
    return (points + blocks - 1) // blocks <= PER_LANE * block_dim


def launch_fps_grid(start: wp.array, pd: wp.array, slots: wp.array, failed: wp.array, out_idx: wp.array,
                    out_dist: wp.array, device: wp.DeviceLike, stream: Optional[wp.Stream] = None,
                    step_begin: int = 0, step_end: Optional[int] = None, spin_limit: int = 1 << 22,
                    resident: bool = False) -> None:
    """Steps ``[step_begin, step_end)`` (default: all M) of the greedy loop on (B, P) blocks,
    block p owning points ``[p * ceil(N / P), (p + 1) * ceil(N / P))``.

    start (B,) int64 first index of each cloud; pd (B, N) vec4 from ``launch_init`` (updated in
    place); slots (2, B, P) int64, buffer k filled with ``common.SLOT_INIT[k]``; failed (1,)
    int32, 0, raised when a poll gave up. Writes out_idx (B, M) int64 and out_dist (B, M) float32
    as ``lane.launch_fps``. N <= ``common.MAX_POINTS``. ``resident``: the form that keeps each
    slice in registers (``fits_registers`` must hold); the same result either way.

    Raises:
        ValueError: ``resident`` with a slice past the registers.
    """
    B, P = slots.shape[1], slots.shape[2]
    N = pd.shape[1]
    per_block = (N + P - 1) // P
    lanes = block_lanes(device, BLOCK_DIM)
    if resident and not fits_registers(N, P, lanes):
        raise ValueError(f"resident: a slice of {per_block} points exceeds {PER_LANE} points x {lanes} lanes")
    step_end = out_idx.shape[1] if step_end is None else step_end
    replay.launch_tiled(
        GRID_KERNELS[bool(resident)], dim=[B, P], inputs=[start, step_begin, step_end, per_block, spin_limit],
        outputs=[pd, slots, failed, out_idx, out_dist], device=device, stream=stream, block_dim=BLOCK_DIM,
    )
