"""Farthest point sampling of a few large clouds (CUDA): each cloud split over many blocks.

With one block per cloud (``fps.py``, ``fps_coop.py``) a batch of one cloud keeps one SM busy
and every step of the greedy loop waits on that SM's memory round trips. Here ``P`` blocks share
a cloud: block ``p`` owns the points ``[p * per_block, (p + 1) * per_block)`` in their original
order, keeps their running distances, and a step is

1. read the ``P`` blocks' best keys of the previous step and take their max: the new point,
   the same in every block (no pruning: a block's slice is small enough, ~1,300 points for
   one 172,800-point cloud on 132 SMs, to relax whole every step);
2. relax the slice against the new point, reduce it to the block's best key and publish it.

The blocks of a cloud meet through ``slots`` (2, B, P * WORDS[exchange]) int64: a key holds the running
distance's float bits (non-negative floats order as their bits) plus one, then
``MAX_INDEX - index`` (ties go to the lowest index, as in ``fps.py``), then the step's low
``TAG_BITS`` bits. A reader polls a slot with an atomic (L2, never a stale L1 line) until its
tag is the step's, so no fence or barrier counter is needed; steps alternate between the two
buffers, and a block cannot publish step i + 2 before every block has read its step i + 1,
so an entry is never overwritten before it is read.

Two forms of ``make_grid_kernel``, the same result: one keeps the slice's points and running
distances in ``pd`` (global memory, read and written every step), the resident one
keeps up to ``PER_LANE`` points a lane in registers (a slice of at most 16 x 256 = 4,096
points). On an H100 the resident form won for 3,825-point slices and lost for 1,000-1,300
(``fps_plan.GRID_RESIDENT_MIN_SLICE``): either way a step costs about 3 us, most of it the
exchange between the blocks.

How a block reads and writes the slots is a kernel parameter (``POLLS``): atomics (an
atomic add of 0 to read, an exchange to write) or plain volatile 8-byte loads and stores; both
reach L2 and never a stale L1 line, and a word carries its tag, so both give the same result.

What a block publishes is another (``WORDS``): its key alone ("key"; the winner's point is then
read from ``pd``, a dependent L2 round trip a step, and the reductions are Warp's tile max), or
its key with its point ("point": four words, each tagged, so the poll brings the point and the
reductions are ``blockreduce``'s, one barrier each), packed or a 128-byte line a block ("line").

Polling needs every block of the launch resident at once: the planner launches at most one
block per SM. A poll that waits ``spin_limit`` times gives up and raises ``failed``; the
caller then reruns on the one-block kernels. Warp's CPU backend runs blocks one after another,
so on the CPU the loop is launched one step at a time (``step_begin``/``step_end``), where
the kernel boundary orders the steps and no poll ever waits: that is how the tests here check
this kernel's result against ``fps.py``'s, index for index.
"""

from typing import Optional

import warp as wp

from . import blockreduce as br
from .fps import INF, finite3, relax, relaxed, xyz_of
from . import replay

# 256 lanes: measured on an H100 (bench/fps_tune.py, 1 x 172,800 -> 4,096 on 132 blocks),
# 14.7 ms against 16.9 ms with 128
BLOCK_DIM = 256

# fuse_fp off in every FPS module: the running distance is rounded the same way on the CPU
# and on CUDA, so both choose the same points
wp.set_module_options({"enable_backward": False, "fuse_fp": False, "block_dim": BLOCK_DIM})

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
# resident variant: a lane keeps up to PER_LANE points of its block's slice in registers
PER_LANE = 16
lane_f32 = wp.types.vector(length=PER_LANE, dtype=wp.float32)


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


@wp.func
def load_atomic(slots: wp.array3d(dtype=wp.int64), buf: int, b: int, q: int) -> wp.int64:
    return wp.atomic_add(slots, buf, b, q, wp.int64(0))


@wp.func
def store_atomic(slots: wp.array3d(dtype=wp.int64), buf: int, b: int, q: int, v: wp.int64):
    wp.atomic_exch(slots, buf, b, q, v)


# A volatile access is one plain 8-byte load or store that the compiler neither caches nor
# elides: on CUDA it goes to L2 (coherent across SMs) like the atomics above, without their
# read-modify-write in L2's atomic units, which every block of a cloud hammers on the same few
# lines each step. A key and its tag share the word, so a reader never sees half an update.
@wp.func_native("return *((volatile wp::int64*)wp::address(slots, buf, b, q));")
def load_volatile(slots: wp.array3d(dtype=wp.int64), buf: int, b: int, q: int) -> wp.int64: ...


@wp.func_native("*((volatile wp::int64*)wp::address(slots, buf, b, q)) = v;")
def store_volatile(slots: wp.array3d(dtype=wp.int64), buf: int, b: int, q: int, v: wp.int64): ...


POLLS = {"atomic": (load_atomic, store_atomic), "volatile": (load_volatile, store_volatile),
         "key_first": (load_volatile, store_volatile)}
# polls that wait on the key words alone and read the points once the keys carry the step's
# tag: while blocks wait, every block's lanes poll one word a block instead of four (eight in
# the rounds kernel), the traffic that made the point exchange slower than the key one on an
# H100 (session 8). For the key exchange the same as "volatile"
KEY_FIRST = ("key_first",)


def make_step_key(load):
    """``step_key`` reading the slots with ``load``."""

    @wp.func
    def poll_slots(slots: wp.array3d(dtype=wp.int64), buf: int, b: int, tag: wp.int64, lane: int, width: int,
                   stride: int, spin_limit: int) -> wp.int64:
        # the best of the keys this lane reads (slots q = lane, lane + width, ...) once each
        # carries the step's tag; LOST where one never did within spin_limit polls
        best = wp.int64(0)
        for q in range(lane, slots.shape[2] // stride, width):
            v = load(slots, buf, b, q * stride)
            tries = int(0)
            while (v & TAG_MASK) != tag and tries < spin_limit:
                v = load(slots, buf, b, q * stride)
                tries += 1
            if (v & TAG_MASK) != tag:
                best = LOST
            else:
                best = wp.max(best, v - tag)
        return best

    @wp.func
    def step_key(i: int, b: int, slots: wp.array3d(dtype=wp.int64), lane: int, width: int,
                 stride: int, spin_limit: int) -> wp.int64:
        # the winning key of step i - 1 over the cloud's blocks, the same in every lane; 0 for
        # step 0 (the start) or when every point is chosen; LOST when a block never published
        if i == 0:
            return wp.int64(0)
        tag = wp.int64(i - 1) & TAG_MASK
        best = poll_slots(slots, (i - 1) % 2, b, tag, lane, width, stride, spin_limit)
        return wp.tile_extract(wp.tile_max(wp.tile(best)), 0)

    return step_key


# The "point" exchange: a block publishes its best key with the point's coordinates, four
# words (key, x, y, z), each carrying the step's tag (a coordinate's 32 float bits above it), so
# the next step's point arrives with the poll instead of a dependent read of pd, and the two
# reductions a step are blockreduce's (one barrier each, not Warp's four).
# words a block's slot takes (its stride in ``slots``): "line" is "point" with each block's
# words on a 128-byte line of their own, so that the blocks' polls spread over L2's slices
# instead of all landing on the few lines that hold every block's words
WORDS = {"key": 1, "point": 4, "line": 16}
KERNEL_OF = {"key": "key", "point": "point", "line": "point"}


def make_point_io(load, store, key_first: bool = False):
    """``read_point``, ``read_pair`` and ``write_point``: a block's (key, x, y, z) in four
    tagged words at w, read with ``load`` (``key_first``: waiting on the key word alone before
    the point's words are read) and written with ``store``."""

    @wp.func
    def tagged(v: wp.int64, tag: wp.int64) -> bool:
        return (v & TAG_MASK) == tag

    @wp.func
    def all_tagged(v: br.vec4l, tag: wp.int64) -> bool:
        return tagged(v[0], tag) and tagged(v[1], tag) and tagged(v[2], tag) and tagged(v[3], tag)

    @wp.func
    def untag(v: br.vec4l, tag: wp.int64) -> br.vec4l:
        if not all_tagged(v, tag):
            return br.vec4l(LOST, wp.int64(0), wp.int64(0), wp.int64(0))
        return br.vec4l(v[0] - tag, (v[1] - tag) // INDEX_SHIFT, (v[2] - tag) // INDEX_SHIFT,
                        (v[3] - tag) // INDEX_SHIFT)

    @wp.func
    def load_rest(slots: wp.array3d(dtype=wp.int64), buf: int, b: int, w: int, k: wp.int64) -> br.vec4l:
        # the point's three words beside its key k (independent loads: one round trip)
        return br.vec4l(k, load(slots, buf, b, w + 1), load(slots, buf, b, w + 2), load(slots, buf, b, w + 3))

    @wp.func
    def read_point(slots: wp.array3d(dtype=wp.int64), buf: int, b: int, w: int, tag: wp.int64,
                   spin_limit: int) -> br.vec4l:
        # the four words in one round trip, again until all carry tag (key_first: the key
        # alone until it does); key LOST where they never did within spin_limit tries
        tries = int(0)
        k = load(slots, buf, b, w)
        if wp.static(key_first):
            while not tagged(k, tag) and tries < spin_limit:
                k = load(slots, buf, b, w)
                tries += 1
        v = load_rest(slots, buf, b, w, k)
        while not all_tagged(v, tag) and tries < spin_limit:
            v = load_rest(slots, buf, b, w, load(slots, buf, b, w))
            tries += 1
        return untag(v, tag)

    @wp.func
    def read_pair(slots: wp.array3d(dtype=wp.int64), buf: int, b: int, w: int, tag: wp.int64,
                  spin_limit: int):
        # two points at w and w + 4 (a block's first and second, fps_rounds), all eight words
        # in one round trip; key_first: both keys first
        tries = int(0)
        k0 = load(slots, buf, b, w)
        k1 = load(slots, buf, b, w + 4)
        if wp.static(key_first):
            while not (tagged(k0, tag) and tagged(k1, tag)) and tries < spin_limit:
                k0 = load(slots, buf, b, w)
                k1 = load(slots, buf, b, w + 4)
                tries += 1
        v0 = load_rest(slots, buf, b, w, k0)
        v1 = load_rest(slots, buf, b, w + 4, k1)
        while not (all_tagged(v0, tag) and all_tagged(v1, tag)) and tries < spin_limit:
            v0 = load_rest(slots, buf, b, w, load(slots, buf, b, w))
            v1 = load_rest(slots, buf, b, w + 4, load(slots, buf, b, w + 4))
            tries += 1
        return untag(v0, tag), untag(v1, tag)

    @wp.func
    def write_point(slots: wp.array3d(dtype=wp.int64), buf: int, b: int, w: int, v: br.vec4l, tag: wp.int64):
        # the point first, then the key: a reader mostly finds all four tagged at once
        for k in range(1, 4):
            store(slots, buf, b, w + k, v[k] * INDEX_SHIFT + tag)
        store(slots, buf, b, w, v[0] + tag)

    return read_point, read_pair, write_point


def make_step_point(read_point):
    """``step_point`` reading the blocks' words with ``read_point``."""

    @wp.func
    def step_point(i: int, b: int, slots: wp.array3d(dtype=wp.int64), lane: int, width: int,
                   stride: int, spin_limit: int) -> br.vec4l:
        # the winning (key, x, y, z bits) of step i - 1 over the cloud's blocks, the same in
        # every lane; key 0 for step 0 or when every point is chosen; LOST when a block never
        # published
        best = br.vec4l(wp.int64(0), wp.int64(0), wp.int64(0), wp.int64(0))
        if i > 0:
            tag = wp.int64(i - 1) & TAG_MASK
            for q in range(lane, slots.shape[2] // stride, width):
                v = read_point(slots, (i - 1) % 2, b, stride * q, tag, spin_limit)
                if v[0] == LOST:
                    best[0] = LOST
                elif v[0] > best[0]:
                    best = v
            best = br.max_point(best, 0)
        return best

    return step_point


@wp.func
def relax_value(q: wp.vec3, d: wp.float32, j: int, cur: int, c: wp.vec3, c_ok: bool) -> wp.float32:
    # fps.relax on a point held in registers: the same arithmetic, so the same bits
    return relaxed(wp.vec4(q[0], q[1], q[2], d), j, cur, c, c_ok)


@wp.func
def load_slice(pd: wp.array2d(dtype=wp.vec4), b: int, j0: int, j1: int, lane: int, width: int):
    # a lane's PER_LANE points of the slice [j0, j1) and their running distances, for the
    # resident forms (loops unrolled: registers); -1 past the slice, below every candidate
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
    # as fps.gather_sorted_kernel, in the original order: INF to start, 0 for non-finite points
    b, j = wp.tid()
    p = xyz[b, j]
    d = INF
    if not finite3(p):
        d = wp.float32(0.0)
    pd[b, j] = wp.vec4(p[0], p[1], p[2], d)


def launch_init(xyz: wp.array, pd: wp.array, device: wp.DeviceLike, stream: Optional[wp.Stream] = None) -> None:
    """xyz (B, N) vec3 -> pd (B, N) vec4: each point with its starting running distance."""
    replay.launch(init_kernel, dim=xyz.shape, inputs=[xyz], outputs=[pd], device=device, stream=stream,
                  block_dim=BLOCK_DIM)


def make_grid_kernel(poll: str, resident: bool, exchange: str = "key"):
    """The grid kernel with its slots read and written the ``poll`` way (``POLLS``), each
    block's slice in registers (``resident``) or in ``pd``, the blocks exchanging their best
    key alone (``exchange`` "key": the point is then read from pd) or with its point ("point")."""
    load, store = POLLS[poll]
    read_point, _, write_point = make_point_io(load, store, poll in KEY_FIRST)
    step_key = make_step_key(load)
    step_point = make_step_point(read_point)
    point = exchange == "point"

    @wp.kernel
    def fps_grid_kernel(
        # inputs
        start: wp.array(dtype=wp.int64),
        step_begin: int,
        step_end: int,
        per_block: int,
        stride: int,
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
            won = br.vec4l(wp.int64(0), wp.int64(0), wp.int64(0), wp.int64(0))
            if wp.static(point):
                won = step_point(i, b, slots, lane, width, stride, spin_limit)
            else:
                won[0] = step_key(i, b, slots, lane, width, stride, spin_limit)
            top = won[0]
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
            c = wp.vec3()
            if wp.static(point) and top > wp.int64(0):
                c = br.value_point(won)  # the winner's coordinates came with its key
            else:
                c = xyz_of(pd[b, cur])  # pd's xyz never change
            c_ok = finite3(c)
            # 2. relax this block's slice (fps.relax's arithmetic, so the same bits as the
            # bucketed kernels) and publish its best
            mine = br.vec4l(wp.int64(0), wp.int64(0), wp.int64(0), wp.int64(0))
            if wp.static(resident):
                for k in range(PER_LANE):
                    j = j0 + lane + k * width
                    if j < j1:  # a lane's last entries may lie past a short slice: skip their work
                        q = wp.vec3(px[k], py[k], pz[k])
                        d = relax_value(q, dist[k], j, cur, c, c_ok)
                        dist[k] = d
                        key = point_key(d, j)
                        if key > mine[0]:
                            if wp.static(point):
                                mine = br.point_value(key, q)
                            else:
                                mine[0] = key
            elif wp.static(point):
                for j in range(j0 + lane, j1, width):
                    pt = pd[b, j]
                    q = xyz_of(pt)
                    d = relax_value(q, pt[3], j, cur, c, c_ok)
                    if d != pt[3]:
                        pd[b, j] = wp.vec4(pt[0], pt[1], pt[2], d)
                    key = point_key(d, j)
                    if key > mine[0]:
                        mine = br.point_value(key, q)
            else:
                for j in range(j0 + lane, j1, width):
                    mine[0] = wp.max(mine[0], point_key(relax(b, j, cur, c, c_ok, pd), j))
            tag = wp.int64(i) & TAG_MASK
            if wp.static(point):
                best = br.max_point(mine, 1)
                if lane == 0:
                    write_point(slots, i % 2, b, stride * p, best, tag)
            else:
                top = wp.tile_extract(wp.tile_max(wp.tile(mine[0])), 0)
                if lane == 0:
                    store(slots, i % 2, b, stride * p, top + tag)
        if wp.static(resident):
            store_slice(pd, b, j0, j1, lane, width, px, py, pz, dist)

    return fps_grid_kernel


# declared up front, every (poll, form, exchange): a launch never builds a kernel the warm-up missed
GRID_KERNELS = {(poll, resident, exchange): make_grid_kernel(poll, resident, exchange)
                for poll in POLLS for resident in (False, True) for exchange in ("key", "point")
                if not (exchange == "key" and poll in KEY_FIRST)}


def grid_kernel(poll: str, resident: bool, exchange: str):
    """The declared kernel for a (poll, form, exchange)."""
    form = KERNEL_OF[exchange]
    return GRID_KERNELS["volatile" if form == "key" and poll in KEY_FIRST else poll, resident, form]


def fits_registers(points: int, blocks: int, block_dim: int = BLOCK_DIM) -> bool:
    """Whether a block's slice of a cloud of ``points`` split ``blocks`` ways fits the resident
    kernel's registers."""
    return (points + blocks - 1) // blocks <= PER_LANE * block_dim


def launch_fps_grid(start: wp.array, pd: wp.array, slots: wp.array, failed: wp.array, out_idx: wp.array,
                    out_dist: wp.array, device: wp.DeviceLike, stream: Optional[wp.Stream] = None,
                    step_begin: int = 0, step_end: Optional[int] = None, spin_limit: int = 1 << 22,
                    block_dim: int = BLOCK_DIM, resident: bool = False, poll: str = "atomic",
                    exchange: str = "key") -> None:
    """Steps ``[step_begin, step_end)`` (default: all M) of the greedy loop on (B, P) blocks,
    block p owning points ``[p * ceil(N / P), (p + 1) * ceil(N / P))``.

    start (B,) int64 first index of each cloud; pd (B, N) vec4 from ``launch_init`` (updated in
    place); slots (2, B, P * WORDS[exchange]) int64 filled with ``SLOT_INIT`` per buffer
    (``new_slots``); failed (1,) int32, 0,
    raised when a poll gave up. Writes out_idx (B, M) int64 and out_dist (B, M) float32 as
    ``fps.launch_fps``. N <= MAX_POINTS. ``resident``: the kernel that keeps each slice in
    registers (``fits_registers`` must hold); ``poll``: how the slots are read and written
    (``POLLS``); ``exchange``: what a block publishes each step (``WORDS``); the same result
    every way.
    """
    if poll not in POLLS:
        raise ValueError(f"poll: expected one of {sorted(POLLS)}, got {poll!r}")
    if exchange not in WORDS:
        raise ValueError(f"exchange: expected one of {sorted(WORDS)}, got {exchange!r}")
    stride = WORDS[exchange]
    B, P = slots.shape[1], slots.shape[2] // stride
    N = pd.shape[1]
    per_block = (N + P - 1) // P
    # Warp's CPU backend runs a block as one lane unless its cooperative blocks are on
    lanes = block_dim if wp.get_device(device).is_cuda or wp.config.enable_cpu_blocks else 1
    if resident and not fits_registers(N, P, lanes):
        raise ValueError(f"resident: a slice of {per_block} points exceeds {PER_LANE} points x {lanes} lanes")
    step_end = out_idx.shape[1] if step_end is None else step_end
    replay.launch_tiled(
        grid_kernel(poll, resident, exchange), dim=[B, P],
        inputs=[start, step_begin, step_end, per_block, stride, spin_limit],
        outputs=[pd, slots, failed, out_idx, out_dist], device=device, stream=stream, block_dim=block_dim,
    )
