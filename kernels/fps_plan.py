"""Which farthest point sampling kernel runs a batch, with which launch parameters.

Three kernels compute the same greedy result, index for index:

- ``lane`` (``fps.py``): one block a cloud, a lane refreshing the buckets it owns. On the CPU a
  block is one lane, which makes it the sequential pruned algorithm: the CPU's kernel.
- ``block`` (``fps_coop.py``): one block a cloud, the whole block refreshing the changed
  buckets together. CUDA's kernel for batches that fill the GPU with a block per cloud.
- ``grid`` (``fps_grid.py``): a cloud split over several blocks that meet every step. CUDA's
  kernel for a few large clouds (the online policy step: one observation), which would
  otherwise leave all but B SMs idle.
"""

import math
from dataclasses import dataclass

import warp as wp

from . import fps, fps_grid, fps_rounds, fps_warp

# smallest slice of a cloud worth a block of its own in the grid kernel: 8 points a lane
GRID_MIN_SLICE = 1024
# largest slice the grid kernel relaxes whole every step (64 points a lane); past it the pruned
# one-block kernel touches fewer points
GRID_MAX_SLICE = 8192
# smallest slice for which the resident grid kernel (slices in registers) is taken. Measured on
# an H100 (session 5, bench/fps_tune.py): 8 x 61,200 on 16 blocks a cloud (3,825-point
# slices) 14.1 ms resident against 18.8 ms in memory; 1 x 172,800 on 132 blocks (1,309) 15.1
# against 14.5 ms, and 1 x 61,200 on 60 blocks (1,020) 13.1 against 11.5 ms
GRID_RESIDENT_MIN_SLICE = 2048


# what the grid kernel's blocks exchange (FpsPlan.exchange): fps_grid's, then fps_rounds'
EXCHANGES = (*fps_grid.WORDS, "rounds")
# the planner's, measured on an H100 (session 8, bench/fps_tune.py): where a cloud gets
# ROUNDS_MIN_BLOCKS blocks or more, several proven picks a round, slices in memory (1 x 172,800
# on 132 blocks 11.3 ms, against 11.5 ms for the best key exchange and 14.1 ms for session 5's
# plan; 1 x 61,200 on 66 blocks 9.2 ms against 10.9 ms; 33 blocks 11.1 against 11.9 ms); with
# fewer, the key alone, polled by volatile loads (8 x 61,200 on 16 blocks: 14.1 ms, atomics
# 15.2 ms, rounds 16.3 ms). The point and line exchanges lost everywhere (20-50 ms). Session
# 10 (H100): the rounds polled on their keys first, then the points, 10.8 ms for 1 x 172,800 on
# 132 blocks (volatile 10.9, atomics 12.5; 32 picks a round 11.5, 128-lane blocks 15.7 at best),
# 1 x 61,200 9.0 ms (volatile 9.1, atomics 9.6)
ROUNDS_MIN_BLOCKS = 32
ROUNDS_POLL = "key_first"
# who makes a round's picks (FpsPlan.picker); bench/online.py times the other beside it. The
# warp, measured on an H100 (session 20, bench/fps_tune.py, indices equal): 1 x 172,800 on 132
# blocks 6.92 ms against 10.65 ms for the block; 1 x 61,200 on 132 blocks 5.36 against 9.42
ROUNDS_PICKER = "warp"
# smallest slice the rounds kernel gives a block when the warp makes the picks: a round's picks
# then cost the other blocks little, so more and smaller slices win (the same run: 1 x 61,200 on
# 132 blocks, 464-point slices, 5.36 ms, against 6.37 ms on 66 and 9.01 ms on 33)
ROUNDS_MIN_SLICE = 448
GRID_EXCHANGE = "key"
GRID_POLL = "volatile"


@dataclass(frozen=True)
class FpsPlan:
    """Launch parameters of one FPS run.

    kernel : "lane", "block" or "grid"
    bucket, group : points per bucket and buckets per super-bucket (lane, block)
    chunk : points a lane refreshes in a row (block)
    blocks : blocks per cloud (grid)
    step_launches : grid only: launch the loop one step at a time (the CPU backend, where a
        launch's blocks run one after another and could not meet within a launch)
    block_dim : lanes a block
    resident : grid only: the kernel that keeps each block's slice in registers
        (``fps_grid.fits_registers``)
    poll : grid only: how the blocks read and write their slots, "atomic", "volatile" or
        "key_first" (volatile, the blocks' keys waited on alone before their points are read;
        ``fps_grid.POLLS``)
    exchange : grid only: what a block publishes each step, its best "key" alone (the point is
        then read from memory), the key with its "point", or the same on a 128-byte "line" of
        its own (``fps_grid.WORDS``), or "rounds": the blocks publish their two best and
        make every pick that proves exact between two meetings (``fps_rounds.py``)
    native_sync : block only: block scans, barriers and max as ``blockreduce``'s (one barrier
        each on CUDA) instead of Warp's tile operations
    picks : rounds only: most picks a round, ``fps_rounds.PICKS`` (its loops unrolled) or
        ``fps_rounds.LOOP_PICKS`` (loops, slices in memory; ``fps_rounds.PICK_FORMS``)
    picker : rounds only: who makes a round's picks, "block" (every lane, a block reduction a
        pick: ``fps_rounds.py``) or "warp" (the round's entrants gathered into one warp, which
        picks with shuffles alone, up to ``fps_warp.MAX_PICKS``; slices in memory, polled by
        volatile loads: ``fps_warp.py``)
    """

    kernel: str
    bucket: int = 0
    group: int = 0
    chunk: int = 0
    blocks: int = 1
    step_launches: bool = False
    block_dim: int = fps.BLOCK_DIM
    resident: bool = False
    poll: str = "atomic"
    exchange: str = "key"
    native_sync: bool = False
    picks: int = fps_rounds.PICKS
    picker: str = "block"

    def __post_init__(self):
        if self.kernel not in ("lane", "block", "grid"):
            raise ValueError(f"kernel: expected 'lane', 'block' or 'grid', got {self.kernel!r}")
        if self.kernel != "grid" and (self.bucket < 1 or self.group < 1):
            raise ValueError(f"bucket, group: expected positive sizes for the {self.kernel} kernel")
        if self.kernel == "block" and self.chunk < 1:
            raise ValueError("chunk: expected a positive size for the block kernel")
        if self.kernel == "grid" and self.blocks < 1:
            raise ValueError("blocks: expected at least one block a cloud for the grid kernel")
        if self.resident and self.kernel != "grid":
            raise ValueError("resident: only the grid kernel keeps its slice in registers")
        if self.poll not in fps_grid.POLLS:
            raise ValueError(f"poll: expected one of {sorted(fps_grid.POLLS)}, got {self.poll!r}")
        if self.poll != "atomic" and self.kernel != "grid":
            raise ValueError("poll: only the grid kernel's blocks meet through slots")
        if self.exchange not in EXCHANGES:
            raise ValueError(f"exchange: expected one of {sorted(EXCHANGES)}, got {self.exchange!r}")
        if self.exchange != "key" and self.kernel != "grid":
            raise ValueError("exchange: only the grid kernel's blocks exchange their points")
        if self.native_sync and self.kernel != "block":
            raise ValueError("native_sync: only the block kernel has that choice")
        if self.picks not in fps_rounds.PICK_FORMS:
            raise ValueError(f"picks: expected one of {fps_rounds.PICK_FORMS}, got {self.picks!r}")
        if self.picks != fps_rounds.PICKS and (self.exchange != "rounds"
                                                or not fps_rounds.built(self.poll, self.resident, self.picks)):
            raise ValueError(f"picks: {self.picks} picks a round only for the rounds exchange, slices in memory, "
                             "polled by atomics or volatile loads")
        if self.picker not in ("block", "warp"):
            raise ValueError(f"picker: expected 'block' or 'warp', got {self.picker!r}")
        if self.picker == "warp" and (self.exchange != "rounds" or self.resident or self.picks != fps_rounds.PICKS
                                      or self.poll not in fps_warp.WARP_POLLS):
            raise ValueError(f"picker: the warp picker is built for the rounds exchange alone, slices in memory, "
                             f"polled by one of {fps_warp.WARP_POLLS} (its own most picks: fps_warp.MAX_PICKS)")


# measured with bench/fps_tune.py: on the CPU one lane walks every super-bucket, so small
# buckets in wide groups; on CUDA the block refreshes 4 points a lane in a row (H100, 500 x
# 61,200 -> 4,096: 54.0 ms with 64-point buckets in groups of 4, 57.4 ms with 32 x 8), its
# scans and max blockreduce's (session 27, 500 fused frames: 37.4 ms against 40.0 with Warp's
# tile operations; 128 lanes against 256: 37.4 against 54.6)
CPU_PLAN = FpsPlan("lane", bucket=16, group=32)
CUDA_PLAN = FpsPlan("block", bucket=64, group=4, chunk=4, native_sync=True)


def grid_blocks(sms: int, clouds: int, points: int) -> int:
    """Blocks a cloud gets in the grid kernel on a GPU of ``sms`` SMs: one SM each at most
    (every block of the launch must be resident at once), no slice under GRID_MIN_SLICE points."""
    return max(1, min(sms // max(clouds, 1), math.ceil(points / GRID_MIN_SLICE)))


def choose(sms: int, clouds: int, points: int) -> FpsPlan:
    """The plan for B = ``clouds`` clouds of N = ``points`` points on a GPU of ``sms`` SMs (0: the
    CPU): CPU_PLAN on the CPU; on CUDA the rounds kernel where a cloud gets ROUNDS_MIN_BLOCKS
    blocks or more (with the warp picker, as many more as keep slices of ROUNDS_MIN_SLICE
    points and a block an SM), else the grid kernel while it gives a cloud two blocks or
    more of at most GRID_MAX_SLICE points (its resident form for slices of
    GRID_RESIDENT_MIN_SLICE points or more that fit its registers; where slices that small
    come of a block an SM, half as many blocks in that form if their slices reach
    GRID_RESIDENT_MIN_SLICE), else CUDA_PLAN."""
    if sms <= 0:
        return CPU_PLAN
    blocks = grid_blocks(sms, clouds, points)
    if blocks >= 2 and points <= fps_grid.MAX_POINTS and math.ceil(points / blocks) <= GRID_MAX_SLICE:
        if blocks >= ROUNDS_MIN_BLOCKS:
            if ROUNDS_PICKER == "warp":
                blocks = max(blocks, min(sms // clouds, math.ceil(points / ROUNDS_MIN_SLICE)))
            return FpsPlan("grid", blocks=blocks, block_dim=fps_grid.BLOCK_DIM, exchange="rounds", poll=ROUNDS_POLL,
                           picker=ROUNDS_PICKER)
        half = blocks // 2
        if (math.ceil(points / blocks) < GRID_RESIDENT_MIN_SLICE and half >= 2
                and math.ceil(points / half) >= GRID_RESIDENT_MIN_SLICE and fps_grid.fits_registers(points, half)):
            # half the blocks, slices in registers: fewer blocks meet each step. H100, session 5
            # (bench/fps_tune.py, 1 x 172,800): 66 blocks resident 13.6 ms against 14.5 ms on
            # 132 in memory; 1 x 61,200 keeps its 60 blocks (halved: 2,040-point slices)
            return FpsPlan("grid", blocks=half, block_dim=fps_grid.BLOCK_DIM, resident=True, exchange=GRID_EXCHANGE,
                           poll=GRID_POLL)
        slice_ = math.ceil(points / blocks)
        return FpsPlan("grid", blocks=blocks, block_dim=fps_grid.BLOCK_DIM, exchange=GRID_EXCHANGE, poll=GRID_POLL,
                       resident=slice_ >= GRID_RESIDENT_MIN_SLICE and fps_grid.fits_registers(points, blocks))
    return CUDA_PLAN


def plan(device: wp.DeviceLike, clouds: int, points: int) -> FpsPlan:
    """``choose`` for a Warp device."""
    dev = wp.get_device(device)
    return choose(0 if dev.is_cpu else dev.sm_count, clouds, points)
