"""The four FPS kernels (lane, block, grid, rounds: kernels/fps/plan.py) choose the same points,
index for index and distance for distance, on every device; and the planner picks the split
kernels (grid, rounds) for a few large clouds on a GPU."""

import warnings

import numpy as np
import pytest
import torch
import warp as wp

import warp_obs as wo
from warp_obs import downsample as ds
from warp_obs.demo.obs import PCD_RANGE, r1pro_intrinsics, synthetic_r1pro_obs
from warp_obs.kernels.fps import common as kfps
from warp_obs.kernels.fps import grid as kgrid
from warp_obs.kernels.fps import plan as kplan
from warp_obs.kernels.fps import rounds as krounds
from warp_obs.kernels.fps.plan import FpsPlan

import oracle
from test_downsample import surface_cloud


def _lanes(device):
    return kgrid.BLOCK_DIM if device.type == "cuda" or wp.config.enable_cpu_blocks else 1


def plans(device, points):
    """Every kernel in a few layouts for clouds of ``points`` points; on the CPU the grid and
    rounds kernels run a launch a step (a round)."""
    cpu = device.type == "cpu"
    out = [FpsPlan("lane", bucket=16, group=32), FpsPlan("lane", bucket=64, group=4),
           FpsPlan("block", bucket=32, group=8, chunk=4), FpsPlan("block", bucket=16, group=16, chunk=8),
           FpsPlan("block", bucket=64, group=4, chunk=4)]
    for blocks in (1, 3, 8):
        out.append(FpsPlan("grid", blocks=blocks, step_launches=cpu))
    # the resident grid kernel wherever a slice fits its registers (on the CPU a block is one
    # lane unless cooperative blocks are on: 16 points a slice, 250 blocks for 4,000 points)
    lanes = _lanes(device)
    for blocks in ((250,) if lanes == 1 else (2, 16, 40)):
        if kgrid.fits_registers(points, blocks, lanes):
            out.append(FpsPlan("grid", blocks=blocks, step_launches=cpu, resident=True))
    if not (cpu and lanes > 1):
        # several proven picks a round, made by one warp (a one-lane CPU block is a unit of one
        # lane: its rounds mostly take the one-pick path of more entrants than lanes). The CPU's
        # 256-lane blocks run it in test_cpu_blocks.py alone: a tile reduction a pick is slow there
        out += [FpsPlan("rounds", blocks=blocks, step_launches=cpu) for blocks in (3, 5, 8)]
    if not cpu:
        out += [FpsPlan("grid", blocks=5, step_launches=True),
                FpsPlan("grid", blocks=16, step_launches=True, resident=True),
                FpsPlan("rounds", blocks=5, step_launches=True)]
    return out


def fused_frame(device, frames=1, seed=0):
    """Fused, cropped R1Pro frames (three cameras at 1/4 resolution, 61,200 points): the points
    outside the box are exact zeros, thousands of duplicates."""
    obs = synthetic_r1pro_obs(frames, device, seed=seed)
    pcd = wo.process_fused_point_cloud(obs, r1pro_intrinsics(), PCD_RANGE, pcd_num_points=None)
    return pcd[..., 3:6].contiguous()


def clouds(rng, device):
    a = np.stack([surface_cloud(rng, 4000) for _ in range(3)])
    a[1, :40] = np.nan  # non-finite points come last
    a[2, 100:140, 1] = np.inf
    return torch.tensor(a, device=device)


@pytest.mark.parametrize("source", ["surface", "fused"])
def test_every_plan_picks_the_same_points(device, rng, source):
    xyz = clouds(rng, device) if source == "surface" else fused_frame(device, 2, seed=int(rng.integers(100)))
    B, N, _ = xyz.shape
    m = 400 if source == "surface" else 700
    start = torch.tensor(rng.integers(0, N, B), device=device)
    if source == "surface":
        start[1] = 5  # a non-finite start: no point is relaxed by it
    if source == "fused":
        zero = (xyz == 0).all(-1)
        assert zero.sum() > 1000, "the fused frame has many duplicate zero points"
    ref_idx, ref_dist = ds.run_fps(xyz, m, start, kplan.CPU_PLAN)
    for plan in plans(device, N):
        idx, dist = ds.run_fps(xyz, m, start, plan)
        assert torch.equal(idx, ref_idx), plan
        assert torch.equal(dist, ref_dist), plan
    idx = ref_idx.cpu().numpy()
    assert np.array_equal(idx[:, 0], start.cpu().numpy())
    for b in range(B):
        assert len(np.unique(idx[b])) == m
        if source == "fused" or b == 0:
            oracle.fps_check(xyz[b].cpu().numpy(), idx[b])


def test_grid_kernel_orders_ties_by_index(device):
    # 20 distinct positions over 3,000 points split across 7 blocks: once the 20 are chosen
    # every distance is 0 and the picks go in index order across the blocks' slices
    pos = np.random.default_rng(1).uniform(-1, 1, (20, 3))
    xyz = torch.tensor(pos[np.arange(3000) % 20], dtype=torch.float32, device=device)[None]
    cpu = device.type == "cpu"
    # 7 blocks; the resident kernel (one lane a block on the CPU: 16-point slices) too
    for plan in (FpsPlan("grid", blocks=7, step_launches=cpu),
                 FpsPlan("grid", blocks=188 if _lanes(device) == 1 else 7, step_launches=cpu, resident=True),
                 *([FpsPlan("rounds", blocks=7, step_launches=cpu)] if _lanes(device) == 1 or not cpu else [])):
        idx = ds.run_fps(xyz, 600, torch.zeros(1, dtype=torch.int64, device=device), plan)[0][0].cpu().tolist()
        assert set(idx[:20]) == set(range(20)), plan
        assert idx[20:] == [i for i in range(3000) if i not in set(idx[:20])][:580], plan


@pytest.mark.skipif(not wp.is_cpu_available(), reason="needs Warp's CPU backend")
def test_grid_kernel_falls_back_when_blocks_cannot_meet():
    # on the CPU a launch's blocks run one after another: in one launch, block 0 waits for
    # block 1 in vain, gives up, and the call reruns on the one-block kernel with a warning
    xyz = torch.rand(2, 3000, 3)
    start = torch.tensor([5, 9])
    want = ds.run_fps(xyz, 200, start, kplan.CPU_PLAN)
    for kernel in kplan.SPLIT:
        with pytest.warns(RuntimeWarning, match="not resident together"):
            got = ds.run_fps(xyz, 200, start, FpsPlan(kernel, blocks=3))
        assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1])


@pytest.mark.skipif(not wp.is_cpu_available() or wp.config.enable_cpu_blocks, reason="needs one-lane CPU blocks")
def test_rounds_kernel_names_too_many_blocks_a_lane():
    # a one-lane block reads the candidates of at most rounds.LANE_BLOCKS blocks
    xyz = torch.rand(1, 400, 3)
    with pytest.raises(ValueError, match="9 blocks a cloud exceed 8 blocks x 1 lanes"):
        ds.run_fps(xyz, 20, torch.zeros(1, dtype=torch.int64), FpsPlan("rounds", blocks=9, step_launches=True))


def test_planner_choice():
    assert kplan.choose(0, 1, 172800) == kplan.CPU_PLAN
    online = kplan.choose(132, 1, 172800)  # the online step: several proven picks a round, 132 blocks
    assert online.kernel == "rounds" and online.blocks == 132 and online.split
    assert not online.resident and not online.step_launches
    assert online.block_dim == kgrid.BLOCK_DIM == krounds.BLOCK_DIM
    eight = kplan.choose(132, 8, 61200)  # 16 blocks a cloud: the grid kernel
    assert eight.kernel == "grid" and eight.blocks == 16 and eight.resident  # 3,825 points a slice
    one = kplan.choose(132, 1, 61200)  # 464-point slices, a block an SM
    assert one.blocks == 132 and one.kernel == "rounds" and not one.resident
    assert kplan.choose(132, 1, 40000).blocks == 90  # slices of ROUNDS_MIN_SLICE points at least
    assert kplan.choose(132, 4, 61200).blocks == 33  # a block an SM at most
    assert kplan.choose(132, 4, 61200).kernel == "rounds"  # 33 blocks
    two = kplan.choose(132, 2, 172800)
    assert two.blocks == 66 and two.kernel == "rounds" and not two.resident
    assert kplan.choose(132, 5, 172800).blocks == 26 and kplan.choose(132, 5, 172800).kernel == "grid"
    sixteen = kplan.choose(132, 16, 61200)
    assert sixteen.kernel == "grid" and sixteen.blocks == 8 and not sixteen.resident  # 7,650 points: past 16 a lane
    assert kplan.choose(132, 32, 61200) == kplan.CUDA_PLAN  # slices past GRID_MAX_SLICE
    assert kplan.choose(132, 1, 10**6).blocks == 132  # 7,576 points a block
    assert kplan.choose(132, 500, 61200) == kplan.CUDA_PLAN  # a block a cloud fills the GPU
    assert kplan.choose(132, 100, 61200) == kplan.CUDA_PLAN  # one SM a cloud
    assert kplan.choose(132, 1, 3000).blocks == 3  # no slice under GRID_MIN_SLICE
    assert kplan.choose(132, 1, 900) == kplan.CUDA_PLAN
    assert kplan.choose(132, 1, kfps.MAX_POINTS + 1) == kplan.CUDA_PLAN  # past the key's index field
    for sms, b, n in [(132, 3, 10**5), (114, 7, 61200), (16, 2, 6 * 10**4)]:
        p = kplan.choose(sms, b, n)
        assert p.split and p.blocks * b <= sms, "every block of a split launch must be resident"
    assert kplan.CPU_PLAN.block_dim == kplan.CUDA_PLAN.block_dim == kfps.BLOCK_DIM
    with pytest.raises(ValueError, match="kernel"):
        FpsPlan("warp")
    with pytest.raises(ValueError, match="bucket, group"):
        FpsPlan("lane", bucket=16)
    with pytest.raises(ValueError, match="chunk"):
        FpsPlan("block", bucket=32, group=8)
    with pytest.raises(ValueError, match="blocks"):
        FpsPlan("rounds", blocks=0)
    for kernel in ("block", "rounds"):
        with pytest.raises(ValueError, match="resident"):
            FpsPlan(kernel, bucket=32, group=8, chunk=4, resident=True)
    with pytest.raises(ValueError, match="step_launches"):
        FpsPlan("lane", bucket=16, group=32, step_launches=True)
    assert kplan.plan("cpu", 1, 172800) == kplan.CPU_PLAN


def test_rounds_kernel_checks_its_scratch_rows():
    assert krounds.scratch_shapes(2, 5, "cpu") == ((2, 5, 1 if not wp.config.enable_cpu_blocks else 256),
                                                   (2, 5, krounds.MAX_PICKS + 1))
    z = dict(device="cpu")
    arr = {k: wp.zeros(s, dtype=krounds.SCRATCH_DTYPE, **z)
           for k, s in zip(("stage", "picks"), krounds.scratch_shapes(1, 2, "cpu"))}
    args = dict(start=wp.zeros(1, dtype=wp.int64, **z), pd=wp.zeros((1, 10), dtype=wp.vec4, **z),
                slots=wp.zeros((2, 1, 2 * 16), dtype=wp.int64, **z), state=wp.zeros((1, 2, 2), dtype=wp.int32, **z),
                failed=wp.zeros(1, dtype=wp.int32, **z), out_idx=wp.zeros((1, 4), dtype=wp.int64, **z),
                out_dist=wp.zeros((1, 4), dtype=wp.float32, **z), device="cpu")
    with pytest.raises(ValueError, match="stage, picks: expected shapes"):
        krounds.launch_fps_rounds(stage=arr["picks"], picks=arr["picks"], **args)


def test_online_step_on_cpu_and_cuda():
    # the online policy step: one observation, three cameras at 240 x 240 -> 4,096 points
    if not torch.cuda.is_available():
        pytest.skip("needs CUDA")
    ratios = {"head": 3, "left_wrist": 2, "right_wrist": 2}
    obs = synthetic_r1pro_obs(1, torch.device("cpu"), downsample_ratio=ratios, seed=4)
    K = r1pro_intrinsics(ratios)
    want = wo.process_fused_point_cloud(obs, K, PCD_RANGE, pcd_num_points=4096, use_fps=True, seed=1)
    cuda = {k: v.cuda() for k, v in obs.items()}
    # stage by stage, so that a failure says where CPU and CUDA part: the fused cloud, FPS on
    # the same cloud, then the whole step. Points are equal bit for bit; colours are each
    # device's torch `rgb / 255.0`, as the seed's on that device (torch's CUDA division by a
    # scalar multiplies by its reciprocal: 1 ulp off the CPU's for 126 of the 256 codes)
    unit_cuda = (torch.arange(256, dtype=torch.float32, device="cuda") / 255.0).cpu()

    def same(cuda_out, cpu_out, what):
        assert torch.equal(cuda_out[..., 3:].cpu(), cpu_out[..., 3:]), f"{what}: points differ"
        codes = (cpu_out[..., :3] * 255).round().long()
        assert torch.equal(cuda_out[..., :3].cpu(), unit_cuda[codes]), f"{what}: colours differ"

    cloud = wo.process_fused_point_cloud(obs, K, PCD_RANGE)
    cloud_cuda = wo.process_fused_point_cloud(cuda, K, PCD_RANGE)
    same(cloud_cuda, cloud, "fused cloud")
    assert ds.fps_plan(1, 172800, torch.device("cuda")).split
    start = torch.tensor([777])
    xyz = cloud[..., 3:].contiguous()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no fallback
        idx, dist = ds.run_fps(xyz.cuda(), 4096, start.cuda())
        got = wo.process_fused_point_cloud(cuda, K, PCD_RANGE, pcd_num_points=4096, use_fps=True, seed=1)
    want_idx, want_dist = ds.run_fps(xyz, 4096, start)
    assert torch.equal(idx.cpu(), want_idx) and torch.equal(dist.cpu(), want_dist), "FPS differs"
    same(got, want, "online step")


def test_resident_grid_refuses_a_slice_past_its_registers(device):
    xyz = torch.rand(1, 20000, 3, device=device)  # 10,000 points a block: past 16 x 256
    start = torch.zeros(1, dtype=torch.int64, device=device)
    plan = FpsPlan("grid", blocks=2, step_launches=device.type == "cpu", resident=True)
    with pytest.raises(ValueError, match="resident: a slice of 10000 points"):
        ds.run_fps(xyz, 10, start, plan)
