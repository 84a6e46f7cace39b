"""Which farthest point sampling kernel runs a batch, with which launch parameters.

Four kernels compute the same greedy result, index for index and distance for distance
(docs/design/fps.md):

- ``lane`` (``lane.py``): one block a cloud, each lane refreshing the buckets it owns. On the
  CPU a block is one lane, which makes it the sequential pruned algorithm: the CPU's kernel.
- ``block`` (``block.py``): one block a cloud, the whole block refreshing the changed buckets
  together. CUDA's kernel for batches that fill the GPU with a block a cloud.
- ``grid`` (``grid.py``): a cloud split over several blocks that meet once a pick. CUDA's
  kernel for a few large clouds (a batch of one block a cloud would leave all but B SMs idle)
  where a cloud gets fewer than ``ROUNDS_MIN_BLOCKS`` blocks; its slices in memory or, where
  they are large and fit, in registers.
- ``rounds`` (``rounds.py``): a cloud split over many blocks that meet once a round, a round
  making every pick that proves exact, the picks made by one warp. CUDA's kernel for a few large
  clouds where a cloud gets ``ROUNDS_MIN_BLOCKS`` blocks or more (the online policy step: one
  observation).

The lane and block kernels Morton-sort each cloud and prune its buckets by their boxes
(``common.py``); the grid and rounds kernels relax their slices whole.
"""

import math
from dataclasses import dataclass
from typing import Literal

import warp as wp

from . import common, grid

Kernel = Literal["lane", "block", "grid", "rounds"]
KERNELS = ("lane", "block", "grid", "rounds")
# the kernels that split a cloud over several blocks, which must all be resident at once
SPLIT = ("grid", "rounds")

# smallest slice of a cloud worth a block of its own in the grid kernel: 8 points a lane
GRID_MIN_SLICE = 1024
# largest slice the grid kernel relaxes whole every step (64 points a lane); past it the pruned
# one-block kernel touches fewer points
GRID_MAX_SLICE = 8192
# smallest slice for which the grid kernel's resident form (slices in registers) is taken: with
# fewer points a lane the blocks' meeting dominates a step and more blocks in memory win
# (docs/design/fps.md)
GRID_RESIDENT_MIN_SLICE = 2048
# where a cloud gets this many blocks or more the rounds kernel runs it: the meetings a pick are
# then the grid kernel's cost, and a round's proven picks save most of them; with fewer blocks
# the rounds' longer meetings cost more than they save (docs/design/fps.md)
ROUNDS_MIN_BLOCKS = 32
# smallest slice the rounds kernel gives a block: one warp makes a round's picks while the other
# blocks wait on little, so more and smaller slices win, up to a block an SM (docs/design/fps.md)
ROUNDS_MIN_SLICE = 448


@dataclass(frozen=True)
class FpsPlan:
    """Launch parameters of one FPS run.

    Attributes:
        kernel: "lane", "block", "grid" or "rounds" (``KERNELS``; the module docstring says what
            each is for).
        bucket, group: points a bucket and buckets a super-bucket (lane, block).
        chunk: points a lane refreshes in a row (block).
        blocks: blocks a cloud (grid, rounds).
        resident: grid only: the form that keeps each block's slice in registers
            (``grid.fits_registers``).
        step_launches: grid and rounds only: launch the loop a step (a round) at a time, the
            host reading the progress back. Warp's CPU backend runs a launch's blocks one after
            another, so they could not meet within a launch: this is how the CUDA kernels run on
            the CPU, in the tests.

    Raises:
        ValueError: a kernel not in ``KERNELS``, or a field its kernel does not take or takes
            with other values.
    """

    kernel: Kernel
    bucket: int = 0
    group: int = 0
    chunk: int = 0
    blocks: int = 1
    resident: bool = False
    step_launches: bool = False

    def __post_init__(self):
        if self.kernel not in KERNELS:
            raise ValueError(f"kernel: expected one of {KERNELS}, got {self.kernel!r}")
        split = self.kernel in SPLIT
        if not split and (self.bucket < 1 or self.group < 1):
            raise ValueError(f"bucket, group: expected positive sizes for the {self.kernel} kernel")
        if self.kernel == "block" and self.chunk < 1:
            raise ValueError("chunk: expected a positive size for the block kernel")
        if split and self.blocks < 1:
            raise ValueError(f"blocks: expected at least one block a cloud for the {self.kernel} kernel")
        if self.resident and self.kernel != "grid":
            raise ValueError("resident: only the grid kernel keeps its slices in registers")
        if self.step_launches and not split:
            raise ValueError("step_launches: only the grid and rounds kernels launch a step at a time")

    @property
    def split(self) -> bool:
        """Whether the kernel splits a cloud over several blocks (grid, rounds)."""
        return self.kernel in SPLIT

    @property
    def block_dim(self) -> int:
        """Lanes a block of the plan's kernel."""
        return common.SPLIT_BLOCK_DIM if self.split else common.BLOCK_DIM


# the CPU's: one lane walks every super-bucket, so small buckets in wide groups. CUDA's: 64-point
# buckets in groups of 4, refreshed 4 points a lane in a row (docs/design/fps.md)
CPU_PLAN = FpsPlan("lane", bucket=16, group=32)
CUDA_PLAN = FpsPlan("block", bucket=64, group=4, chunk=4)


def grid_blocks(sms: int, clouds: int, points: int) -> int:
    """Blocks a cloud gets in the grid kernel on a GPU of ``sms`` SMs: one SM each at most
    (every block of the launch must be resident at once), no slice under GRID_MIN_SLICE points."""
    return max(1, min(sms // max(clouds, 1), math.ceil(points / GRID_MIN_SLICE)))


def choose(sms: int, clouds: int, points: int) -> FpsPlan:
    """The plan for B = ``clouds`` clouds of N = ``points`` points on a GPU of ``sms`` SMs (0: the
    CPU): CPU_PLAN on the CPU; on CUDA the rounds kernel where a cloud gets ROUNDS_MIN_BLOCKS
    blocks or more (as many more as keep slices of ROUNDS_MIN_SLICE points and a block an SM),
    else the grid kernel while it gives a cloud two blocks or more of at most GRID_MAX_SLICE
    points (its resident form for slices of GRID_RESIDENT_MIN_SLICE points or more that fit its
    registers; where slices that small come of a block an SM, half as many blocks in that form
    if their slices reach GRID_RESIDENT_MIN_SLICE), else CUDA_PLAN."""
    if sms <= 0:
        return CPU_PLAN
    blocks = grid_blocks(sms, clouds, points)
    if blocks >= 2 and points <= common.MAX_POINTS and math.ceil(points / blocks) <= GRID_MAX_SLICE:
        if blocks >= ROUNDS_MIN_BLOCKS:
            blocks = max(blocks, min(sms // max(clouds, 1), math.ceil(points / ROUNDS_MIN_SLICE)))
            return FpsPlan("rounds", blocks=blocks)
        half = blocks // 2
        if (math.ceil(points / blocks) < GRID_RESIDENT_MIN_SLICE and half >= 2
                and math.ceil(points / half) >= GRID_RESIDENT_MIN_SLICE and grid.fits_registers(points, half)):
            # half the blocks, slices in registers: fewer blocks meet each step
            return FpsPlan("grid", blocks=half, resident=True)
        slice_ = math.ceil(points / blocks)
        return FpsPlan("grid", blocks=blocks,
                       resident=slice_ >= GRID_RESIDENT_MIN_SLICE and grid.fits_registers(points, blocks))
    return CUDA_PLAN


def plan(device: wp.DeviceLike, clouds: int, points: int) -> FpsPlan:
    """``choose`` for a Warp device."""
    dev = wp.get_device(device)
    return choose(0 if dev.is_cpu else dev.sm_count, clouds, points)
