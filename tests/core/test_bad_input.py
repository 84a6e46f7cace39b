"""Bad input never becomes a plausible wrong result: corrupt rotations (a NaN or zero quaternion)
raise, naming the argument and the frame, in quat2mat, depth_to_pcd and process_fused_point_cloud
(a full call and a replayed one alike); a sample size past what the kernels can address raises
naming num_points."""

import contextlib

import pytest
import torch

import warp_obs as wo
from warp_obs import _fusion as fusion
from warp_obs import _plans

K = torch.tensor([[4.0, 0.0, 2.0], [0.0, 4.0, 2.0], [0.0, 0.0, 1.0]])
BOX = (-9, 9, -9, 9, -9, 9)


def _unit_poses(*lead: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(1)
    poses = torch.rand(*lead, 7, generator=g)
    poses[..., 3:7] = torch.nn.functional.normalize(torch.randn(*lead, 4, generator=g), dim=-1)
    return poses


# ---------------------------------------------------------------------------------------
# quat2mat
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_quat2mat_names_the_first_bad_quaternion(device, dtype):
    q = _unit_poses(2, 3)[..., 3:7].to(device, dtype)
    assert torch.isfinite(wo.quat2mat(q)).all()
    bad = q.clone()
    bad[1, 2, 0] = float("nan")
    with pytest.raises(ValueError, match=r"quaternion: non-finite quaternion at index \(1, 2\)"):
        wo.quat2mat(bad)
    bad = q.clone()
    bad[0, 1] = 0.0
    bad[1, 0] = 0.0
    with pytest.raises(ValueError, match=r"quaternion: the quaternion at index \(0, 1\) has no norm.*zero"):
        wo.quat2mat(bad)
    with pytest.raises(ValueError, match=r"quaternion: non-finite quaternion at index 3"):
        wo.quat2mat(torch.tensor([[0.0, 0, 0, 1]] * 3 + [[0.0, float("inf"), 0, 1]], dtype=dtype, device=device))
    with pytest.raises(ValueError, match=r"quaternion: the quaternion has no norm"):
        wo.quat2mat(torch.zeros(4, dtype=dtype, device=device))


def test_quat2mat_norm_out_of_range_raises():
    # float32 squares of 1e20 overflow: the "normalised" quaternion would be 0 and the matrix
    # the identity
    with pytest.raises(ValueError, match=r"index 0 has no norm to normalise by in float32"):
        wo.quat2mat(torch.tensor([[1e20, 0.0, 0.0, 1e20]]))
    R = wo.quat2mat(torch.tensor([[1e20, 0.0, 0.0, 1e20]], dtype=torch.float64))
    torch.testing.assert_close(R[0], torch.tensor([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]], dtype=torch.float64))


# ---------------------------------------------------------------------------------------
# depth_to_pcd
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("planned", [True, False])
def test_depth_to_pcd_names_rel_pose_and_frame(device, planned):
    depth = (1 + torch.rand(2, 3, 4, 5)).to(device)
    poses = _unit_poses(2, 3).to(device)
    with contextlib.nullcontext() if planned else _plans.disabled():
        good = wo.depth_to_pcd(depth, poses, K)  # a planned structure: the next calls replay
        assert torch.isfinite(good).all()
        for frame, col, value, what in (((1, 2), 4, float("nan"), "non-finite pose"),
                                        ((0, 1), 0, float("inf"), "non-finite pose"),
                                        ((1, 0), slice(3, 7), 0.0, r"zero quaternion \(no rotation\)")):
            bad = poses.clone()
            bad[frame + (col,)] = value
            with pytest.raises(ValueError, match=rf"rel_pose: {what} in frame \({frame[0]}, {frame[1]}\)"):
                wo.depth_to_pcd(depth, bad, K)
        flat = poses[0].clone()
        flat[2, 3:7] = 0.0
        with pytest.raises(ValueError, match=r"rel_pose: zero quaternion \(no rotation\) in frame 2:"):
            wo.depth_to_pcd(depth[0], flat, K)


def test_depth_to_pcd_checks_a_pose_that_requires_grad_and_keeps_argument_errors_first():
    depth = 1 + torch.rand(2, 4, 5)
    poses = _unit_poses(2)
    poses[1, 3:7] = 0.0
    with pytest.raises(ValueError, match=r"rel_pose: zero quaternion \(no rotation\) in frame 1"):
        wo.depth_to_pcd(depth, poses.clone().requires_grad_(), K)
    with pytest.raises(ValueError, match="invertible"):  # a bad K is named before a bad pose
        wo.depth_to_pcd(depth, poses, torch.zeros(3, 3))


def test_camera_transform_kernel_gives_nan_for_a_zero_quaternion(device):
    # where no host check can run (a CUDA graph being captured) the kernel must not turn a
    # zero quaternion into the identity: 0 / 0 is NaN, as the seed's q / |q|
    poses = torch.tensor([[0.1, 0.2, 0.3, 0.0, 0.0, 0.0, 0.0], [0.1, 0.2, 0.3, 0.0, 0.0, 0.0, 2.0]], device=device)
    rot, pos = fusion.camera_to_base(poses, K[None].to(device), device)
    assert torch.isnan(rot[0, 0]).all()
    assert torch.isfinite(rot[0, 1]).all()
    torch.testing.assert_close(rot[0, 1].cpu(), torch.diag(torch.tensor([1.0, -1.0, -1.0])) @ torch.linalg.inv(K))


# ---------------------------------------------------------------------------------------
# process_fused_point_cloud
# ---------------------------------------------------------------------------------------


def _fused_obs(device, ready_first: bool):
    g = torch.Generator().manual_seed(3)
    obs = {"b::depth_linear": (1 + torch.rand(2, 4, 5, generator=g)).to(device),
           "b::rgb": torch.randint(0, 256, (2, 4, 5, 3), generator=g, dtype=torch.uint8).to(device)}
    intr = {"b": K}
    poses = _unit_poses(2, 2).reshape(2, 14)
    if ready_first:  # camera a: a ready cloud, whose pose columns (0:7) are never read
        obs = {"a::pointcloud": torch.rand(2, 10, 6, generator=g).to(device), **obs}
        intr = {"a": torch.eye(3), **intr}
        poses[:, 0:7] = 0.0
    else:
        obs = {**obs, "c::depth_linear": obs["b::depth_linear"].clone(), "c::rgb": obs["b::rgb"].clone()}
        intr = {**intr, "c": K}
    obs["cam_rel_poses"] = poses.to(device)
    return obs, intr


@pytest.mark.parametrize("num_points", [None, 8])
@pytest.mark.parametrize("ready_first", [True, False])
def test_fused_zero_quaternion_raises_naming_camera_and_frame(device, num_points, ready_first):
    obs, intr = _fused_obs(device, ready_first)
    kw = dict(pcd_num_points=num_points, seed=0)
    out = wo.process_fused_point_cloud(obs, intr, BOX, **kw)  # zeros in a ready cloud's columns: no error
    assert torch.isfinite(out).all() and out.abs().sum() > 0
    cam, cols = ("b", "7:14") if ready_first else ("c", "7:14")
    for replayed in (True, False):
        bad = dict(obs, cam_rel_poses=obs["cam_rel_poses"].clone())
        bad["cam_rel_poses"][1, 10:14] = 0.0
        with contextlib.nullcontext() if replayed else _plans.disabled():
            with pytest.raises(ValueError, match=rf"zero quaternion \(no rotation\) for camera '{cam}' "
                                                 rf"\(columns {cols}\) in frame 1"):
                wo.process_fused_point_cloud(bad, intr, BOX, **kw)
        bad["cam_rel_poses"][1, 10:14] = 1.0
        bad["cam_rel_poses"][0, 11] = float("nan")
        with contextlib.nullcontext() if replayed else _plans.disabled():
            with pytest.raises(ValueError, match=rf"non-finite pose for camera '{cam}' \(columns {cols}\) in frame 0"):
                wo.process_fused_point_cloud(bad, intr, BOX, **kw)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_fused_zero_quaternion_check_waits_for_the_poses_producer():
    # the check is a reduction on its own stream: it must see a zero written behind queued work
    dev = torch.device("cuda")
    obs, intr = _fused_obs(dev, ready_first=False)
    wo.process_fused_point_cloud(obs, intr, BOX)
    for replayed in (True, False):
        bad = dict(obs, cam_rel_poses=obs["cam_rel_poses"].clone())
        torch.cuda.synchronize()
        with contextlib.nullcontext() if replayed else _plans.disabled():
            torch.cuda._sleep(20_000_000)  # tens of ms of spinning ahead of the write
            bad["cam_rel_poses"][1, 10:14] = 0.0
            with pytest.raises(ValueError, match=r"zero quaternion \(no rotation\) for camera 'c'.*frame 1"):
                wo.process_fused_point_cloud(bad, intr, BOX)
    torch.cuda.synchronize()


# ---------------------------------------------------------------------------------------
# num_points
# ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("num_points", [2**31, 10**12, 89_478_486])
def test_num_points_past_the_kernels_reach_raises(num_points):
    pcd = torch.rand(2, 16, 6)
    with pytest.raises(ValueError, match=r"num_points: expected at most 89478485"):
        wo.downsample_pcd(pcd, num_points, use_fps=False)
    with pytest.raises(ValueError, match=r"num_points: expected at most 89478485"):
        wo.farthest_point_sampling(pcd[..., 3:6], num_points)
    obs, intr = _fused_obs(torch.device("cpu"), ready_first=True)
    with pytest.raises(ValueError, match=r"pcd_num_points: expected at most 89478485"):
        wo.process_fused_point_cloud(obs, intr, BOX, pcd_num_points=num_points)


@pytest.mark.parametrize("num_points", [float("inf"), float("nan"), "12", 2.5, 0, -3, True])
def test_num_points_not_a_count_raises(num_points):
    with pytest.raises(ValueError, match=r"num_points: expected a positive integer"):
        wo.downsample_pcd(torch.rand(1, 16, 6), num_points)


def test_take_stream_names_the_uses_it_takes():
    from warp_obs import _torch as tb

    with pytest.raises(ValueError, match=r"use: expected one of 'episode', 'decoder', got 'kernels'"):
        tb.take_stream(torch.device("cuda"), "kernels")
