"""depth_to_pcd and process_fused_point_cloud on Warp kernels.

This module validates a call's inputs and runs it: in full (warp_obs/_fusion.py launches the
kernels), or, for a structure seen before, as a replay of the first call's recorded launches
(warp_obs/_pointcloud_plans.py). Either way a fused call checks its depth cameras' poses
(warp_obs/_pose_check.py).
"""

from __future__ import annotations

import contextlib
import math
import warnings
from typing import Dict, Optional, Tuple

import torch
import warp as wp

from . import _autograd
from . import _fusion as fusion
from . import _plans
from . import _pointcloud_plans
from . import _torch as tb
from ._pose_check import check_rel_pose, pose_check
from .constants import ROBOT_CAMERA_NAMES
from .kernels import replay


def _poses_2d(name: str, poses: torch.Tensor, frames: int, device: torch.device) -> torch.Tensor:
    tb.check_tensor(name, poses, min_ndim=1, floating=True)
    if poses.numel() != frames * poses.shape[-1]:
        raise ValueError(
            f"{name}: expected {frames} pose rows (one per frame), got shape {tuple(poses.shape)}"
        )
    # poses are tiny: moving them to the images' device costs one small copy at most
    return poses.reshape(frames, poses.shape[-1]).to(device=device, dtype=torch.float32)


def _depth_frames(name: str, depth) -> torch.Tensor:
    tb.check_tensor(name, depth, min_ndim=2, floating=True)
    if depth.dtype != torch.float32:
        depth = depth.float()
    return depth


def depth_to_pcd(depth: torch.Tensor, rel_pose: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Back-project depth images to points in the robot base frame.

    ``p = R_rel @ diag(1, -1, -1) @ (depth * inv(K) @ [u, v, 1]) + t_rel`` for column u and
    row v, one Warp kernel over all pixels.

    Parameters
    ----------
    depth : torch.Tensor, shape (B, [T], H, W), floating
        Linear depth in metres (converted to float32 if another float type). Strided views
        are read in place.
    rel_pose : torch.Tensor, shape (B, [T], 7)
        Camera pose relative to the base: [x, y, z, qx, qy, qz, qw]; a non-finite pose or a
        zero quaternion raises ValueError naming the frame (the seed gives NaN points).
    K : torch.Tensor or np.ndarray, shape (3, 3)
        Intrinsics of this resolution.

    Returns
    -------
    torch.Tensor, shape (B, [T], H, W, 3), float32, on depth's device.
    Non-finite depth gives non-finite points, as in the seed. Differentiable in depth,
    rel_pose and K (a tensor) where one of them requires grad, as the seed's torch code.
    """
    grad = _autograd.requires_grad((depth, rel_pose, K))
    if grad:
        _autograd.refuse_capture("depth_to_pcd", lambda: {"depth": depth, "rel_pose": rel_pose, "K": K})
    key = None if grad else _pointcloud_plans.depth_key(depth, rel_pose, K)
    plan = _plans.find(key) if key is not None else None
    if plan is not None:
        check_rel_pose(rel_pose)  # a non-finite pose or zero quaternion raises, naming the frame
        return _pointcloud_plans.replay_depth(plan, depth, rel_pose)
    given = depth  # the gradient is the given dtype's, not the float32 copy's
    depth = _depth_frames("depth", depth)
    tb.check_tensor("rel_pose", rel_pose, min_ndim=1, last_dim=7)
    frames = fusion.kernel_depth(depth)
    device = depth.device
    poses = _poses_2d("rel_pose", rel_pose, frames.shape[0], device)
    Kt = tb.check_intrinsics("K", K, device)
    check_rel_pose(rel_pose)  # after the arguments' own checks: their errors come first
    if grad:
        return _autograd.depth_to_pcd(given, rel_pose, K, frames, poses, Kt)
    with replay.recording() if key is not None else contextlib.nullcontext() as rec:
        rot, pos, points = fusion.depth_points(frames, poses, Kt, device)
    if key is not None:
        _pointcloud_plans.plan_depth(key, rec, frames, poses, rot, pos, points, Kt, (*depth.shape, 3))
    return points.reshape(*depth.shape, 3)


def _gather_cameras(obs: dict, camera_intrinsics: Dict[str, torch.Tensor]):
    if not isinstance(obs, dict):
        raise TypeError(f"obs: expected a dict of observations, got {type(obs).__name__}")
    if not isinstance(camera_intrinsics, dict) or not camera_intrinsics:
        raise ValueError("camera_intrinsics: expected a non-empty dict {camera name: (3, 3) K}")
    cameras = []
    device = None
    lead = None
    for idx, (cam, K) in enumerate(camera_intrinsics.items()):
        pkey = f"{cam}::pointcloud"
        if pkey in obs:
            pcd = tb.check_tensor(f"obs['{pkey}']", obs[pkey], min_ndim=2, last_dim=6)
            c = fusion.Camera(cam, idx, tuple(pcd.shape[:-2]), pcd.shape[-2], pcd=fusion.kernel_cloud(pcd))
            ref_name, ref = pkey, pcd
        else:
            dkey, rkey = f"{cam}::depth_linear", f"{cam}::rgb"
            for key in (dkey, rkey):
                if key not in obs:
                    raise KeyError(f"obs: missing '{key}' (or '{pkey}') for camera '{cam}'")
            depth = _depth_frames(f"obs['{dkey}']", obs[dkey])
            if depth.dim() < 3:
                raise ValueError(f"obs['{dkey}']: expected shape (B, [T], H, W), got {tuple(depth.shape)}")
            rgb = tb.check_tensor(f"obs['{rkey}']", obs[rkey], min_ndim=4)
            if rgb.shape[:-1] != depth.shape or rgb.shape[-1] < 3:
                raise ValueError(
                    f"obs['{rkey}']: expected shape {tuple(depth.shape) + ('C>=3',)} to match "
                    f"obs['{dkey}'], got {tuple(rgb.shape)}"
                )
            tb.check_same_device(f"obs['{dkey}']", depth, **{f"obs['{rkey}']": rgb})
            H, W = depth.shape[-2:]
            c = fusion.Camera(cam, idx, tuple(depth.shape[:-2]), H * W,
                        depth=fusion.kernel_depth(depth), rgb=fusion.kernel_rgb(rgb),
                        K=tb.check_intrinsics(f"camera_intrinsics['{cam}']", K, depth.device))
            ref_name, ref = dkey, depth
        if device is None:
            device, lead, first = ref.device, c.lead, ref_name
        elif ref.device != device:
            raise ValueError(f"obs['{ref_name}']: expected device {device} (as obs['{first}']), got {ref.device}")
        elif c.lead != lead:
            raise ValueError(
                f"obs['{ref_name}']: batch dims {c.lead} differ from obs['{first}'] {lead}"
            )
        cameras.append(c)
    frames = math.prod(lead)
    poses = None
    if any(c.depth is not None for c in cameras):
        if "cam_rel_poses" not in obs:
            raise KeyError("obs: missing 'cam_rel_poses' (B, [T], 7 * n_cameras) for the depth cameras")
        raw = tb.check_tensor("obs['cam_rel_poses']", obs["cam_rel_poses"], min_ndim=1, floating=True)
        need = 7 * max(c.index + 1 for c in cameras if c.depth is not None)
        if raw.shape[-1] < need:
            raise ValueError(f"obs['cam_rel_poses']: expected last dimension >= {need}, got {tuple(raw.shape)}")
        if tuple(raw.shape[:-1]) != lead:
            raise ValueError(f"obs['cam_rel_poses']: expected batch dims {lead}, got {tuple(raw.shape[:-1])}")
        poses = _poses_2d("obs['cam_rel_poses']", raw, frames, device)
    return cameras, device, lead, frames, poses


def _warn_camera_order(camera_intrinsics: dict) -> bool:
    """Warn (and return True) where a robot's cameras come out of their pose-column order."""
    names = list(camera_intrinsics)
    for robot, cams in ROBOT_CAMERA_NAMES.items():
        expected = list(cams.values())
        if names != expected and sorted(names) == sorted(expected):
            warnings.warn(
                f"camera_intrinsics: the {robot} cameras come in the order {names}, but cam_rel_poses holds "
                f"their poses in ROBOT_CAMERA_NAMES['{robot}'] order {expected}; camera i is paired with pose "
                f"columns 7*i:7*i+7, so these clouds are misplaced. Build the dict in ROBOT_CAMERA_NAMES "
                f"order (see the README).", UserWarning, stacklevel=3)
            return True
    return False


def process_fused_point_cloud(
    obs: dict,
    camera_intrinsics: Dict[str, torch.Tensor],
    pcd_range: Tuple[float, float, float, float, float, float],
    pcd_num_points: Optional[int] = None,
    use_fps: bool = True,
    verbose: bool = False,
    *,
    random_start: bool = True,
    seed: Optional[int] = None,
) -> torch.Tensor:
    """Fuse every camera into one [r, g, b, x, y, z] cloud in the robot base frame.

    Cameras are fused in ``camera_intrinsics`` order; camera i's pose is
    ``obs["cam_rel_poses"][..., 7*i : 7*i + 7]``. A camera is either
    ``{cam}::depth_linear`` (B, [T], H, W) + ``{cam}::rgb`` (B, [T], H, W, C>=3, 0-255),
    back-projected here, or a ready ``{cam}::pointcloud`` (B, [T], M, 6) [rgb 0-255, xyz]
    in the base frame. rgb is divided by 255. Points outside ``pcd_range`` get all six
    channels set to 0 (kept, not removed). Each camera is one kernel launch writing straight
    into its slice of the output.

    Depth that is NaN, +-inf or makes a non-finite point yields a zeroed point (as the
    seed's crop does: NaN fails every bound); negative depth is back-projected like any other
    and then cropped. The output never holds NaN from depth.

    Differentiable where an input requires grad, as the seed's torch code: in each camera's
    depth, float rgb, ready float cloud and (tensor) intrinsics, and in ``cam_rel_poses``; a
    point zeroed by the crop passes no gradient, and a sample passes its gradient to the rows it
    took (the sampled indices are constants).

    Parameters
    ----------
    obs : dict of torch.Tensor
    camera_intrinsics : dict {camera name: (3, 3) K}
    pcd_range : (x_min, x_max, y_min, y_max, z_min, z_max)
    pcd_num_points : int, optional
        Downsample each frame to this many points (see ``downsample_pcd``).
    use_fps : bool
        Farthest point sampling (True) or uniform sampling without replacement.
    verbose : bool
    random_start, seed : keyword-only, forwarded to the sampler.

    Returns
    -------
    torch.Tensor, shape (B, [T], N or pcd_num_points, 6), float32, on the inputs' device
    (the seed always moves to "cuda").
    """
    if verbose:
        print("Processing fused point cloud from observations...")
    sample = None if pcd_num_points is None else (pcd_num_points, bool(use_fps))
    keyed = _pointcloud_plans.fused_key(obs, camera_intrinsics, pcd_range, sample)
    grad = torch.is_grad_enabled() and _autograd.requires_grad(_fused_values(obs, camera_intrinsics, keyed))
    if grad:
        _autograd.refuse_capture("process_fused_point_cloud", lambda: _fused_named(obs, camera_intrinsics))
        keyed = None  # the differentiable path is neither replayed nor recorded
    if keyed is not None:
        plan = _plans.find(keyed[0])
        if plan is not None:
            if plan.meta.misordered:
                _warn_camera_order(camera_intrinsics)
            if verbose and sample is not None:
                _say_sampling(pcd_num_points, use_fps)
            return _pointcloud_plans.replay_fused(plan, *keyed[1:], seed)
    misordered = _warn_camera_order(camera_intrinsics)
    cameras, device, lead, frames, poses = _gather_cameras(obs, camera_intrinsics)
    bounds = tb.check_range("pcd_range", pcd_range)
    depth_cams = [c for c in cameras if c.depth is not None]
    check = pose_check(poses, depth_cams) if depth_cams else None
    lo = wp.vec3(bounds[0], bounds[2], bounds[4])
    hi = wp.vec3(bounds[1], bounds[3], bounds[5])
    total = sum(c.n_points for c in cameras)
    if pcd_num_points is not None:
        from .downsample import check_num_points

        n = check_num_points(pcd_num_points, "pcd_num_points")
        if verbose:
            _say_sampling(n, use_fps)
        if grad:
            out = _autograd.fused(obs, camera_intrinsics, cameras, poses, lo, hi, frames, total, device,
                                  (n, use_fps, random_start, seed), check)
            return out.reshape(*lead, n, 6)
        scratch = _plans.Scratch(device)
        with replay.recording() if keyed is not None else contextlib.nullcontext() as rec:
            out, rot, pos, Ks, _ = fusion.fused_sample(cameras, poses, lo, hi, frames, total, device, n, use_fps,
                                                       random_start, seed, scratch)
        if keyed is not None:
            _pointcloud_plans.plan_fused(keyed[0], rec, cameras, poses, rot, pos, Ks, out, device, lead, misordered,
                                         scratch)
        if check is not None:
            check()
        return out.reshape(*lead, n, 6)

    if grad:
        fused = _autograd.fused(obs, camera_intrinsics, cameras, poses, lo, hi, frames, total, device, None, check)
        return fused.reshape(*lead, total, 6)
    if keyed is None:
        fused, _, _, _ = fusion.fuse(cameras, poses, lo, hi, frames, total, device)
    else:
        with replay.recording() as rec:
            fused, rot, pos, Ks = fusion.fuse(cameras, poses, lo, hi, frames, total, device)
        _pointcloud_plans.plan_fused(keyed[0], rec, cameras, poses, rot, pos, Ks, fused, device, lead, misordered)
    if check is not None:
        check()
    return fused.reshape(*lead, total, 6)


def _fused_values(obs, camera_intrinsics, keyed):
    """The values a fused call reads, for its requires-grad test: ``keyed``'s tensors where the
    call was keyed, else those of ``_fused_named``."""
    if keyed is not None:
        return (*keyed[1], keyed[2], *camera_intrinsics.values())
    return _fused_named(obs, camera_intrinsics).values()


def _fused_named(obs, camera_intrinsics) -> dict:
    """{name: value} of what a fused call reads, looked up as ``_gather_cameras`` does (which
    reports what is missing)."""
    if not isinstance(obs, dict) or not isinstance(camera_intrinsics, dict):
        return {}
    named = {"obs['cam_rel_poses']": obs.get("cam_rel_poses")}
    for cam, K in camera_intrinsics.items():
        pkey = f"{cam}::pointcloud"
        for key in (pkey,) if pkey in obs else (f"{cam}::depth_linear", f"{cam}::rgb"):
            named[f"obs['{key}']"] = obs.get(key)
        named[f"camera_intrinsics['{cam}']"] = K
    return named


def _say_sampling(n: int, use_fps: bool) -> None:
    print(f"Downsampling point cloud to {n} points using {'FPS' if use_fps else 'random sampling'}")
