"""depth_to_pcd and process_fused_point_cloud on Warp kernels."""

from __future__ import annotations

import contextlib
import math
import warnings
from dataclasses import dataclass
from typing import Dict, Optional, Tuple

import numpy as np
import torch
import warp as wp

from . import _plans
from . import _torch as tb
from .constants import ROBOT_CAMERA_NAMES
from .kernels import geometry as kgeo
from .kernels import pointcloud as kpc
from .kernels import replay

_RGB_NATIVE = (torch.uint8, torch.float32)
_UNIT_TABLES: dict = {}


def _unit_table(device: torch.device) -> torch.Tensor:
    """float32(c) / 255 for c in 0..255, computed by torch exactly as the seed's `rgb / 255.0`."""
    table = _UNIT_TABLES.get(device)
    if table is None:
        table = torch.arange(256, device=device).to(torch.uint8) / 255.0
        _UNIT_TABLES[device] = table
    return table


def _camera_to_base(poses: torch.Tensor, K: torch.Tensor, device: torch.device):
    """Per-frame folded transforms of every camera in one launch: rot (C, B, 3, 3) =
    R diag(1,-1,-1) inv(K), pos (C, B, 3), camera i's pose at ``poses[:, 7 i : 7 i + 7]`` and its
    intrinsics ``K[i]`` (C, 3, 3)."""
    C, B = K.shape[0], poses.shape[0]
    rot = torch.empty((C, B, 3, 3), dtype=torch.float32, device=device)
    pos = torch.empty((C, B, 3), dtype=torch.float32, device=device)
    if B and C:
        kgeo.launch_camera_to_base(
            tb.as_warp(poses, name="rel_pose"), tb.as_warp(K, name="K"),
            tb.as_warp(rot, dtype=wp.mat33, name="rot"), tb.as_warp(pos, dtype=wp.vec3, name="pos"),
            tb.wp_device(device), tb.wp_stream(device),
        )
    return rot, pos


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


# what the kernels read of a validated input: a fused call and its replays (below) prepare
# their inputs through the same three functions
def _kernel_depth(depth: torch.Tensor) -> torch.Tensor:
    return tb.flatten_batch(depth if depth.dtype == torch.float32 else depth.float(), 2)


def _kernel_rgb(rgb: torch.Tensor) -> torch.Tensor:
    return tb.flatten_batch(rgb if rgb.dtype in _RGB_NATIVE else rgb.float(), 3)


def _kernel_cloud(pcd: torch.Tensor) -> torch.Tensor:
    return tb.flatten_batch(pcd if pcd.dtype in _RGB_NATIVE else pcd.float(), 2)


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
        Camera pose relative to the base: [x, y, z, qx, qy, qz, qw].
    K : torch.Tensor or np.ndarray, shape (3, 3)
        Intrinsics of this resolution.

    Returns
    -------
    torch.Tensor, shape (B, [T], H, W, 3), float32, on depth's device.
    Non-finite depth gives non-finite points, as in the seed.
    """
    key = _depth_plan_key(depth, rel_pose, K) if _plans.ENABLED else None
    plan = _plans.find(key) if key is not None else None
    if plan is not None:
        return _replay_depth(plan, depth, rel_pose)
    depth = _depth_frames("depth", depth)
    tb.check_tensor("rel_pose", rel_pose, min_ndim=1, last_dim=7)
    frames_d = _kernel_depth(depth)
    device = depth.device
    poses = _poses_2d("rel_pose", rel_pose, frames_d.shape[0], device)
    K = tb.check_intrinsics("K", K, device)
    with replay.recording() if key is not None else contextlib.nullcontext() as rec:
        rot, pos = _camera_to_base(poses, K[None], device)
        points = torch.empty((*frames_d.shape, 3), dtype=torch.float32, device=device)
        if points.numel():
            kpc.launch_depth_to_pcd(
                tb.as_warp(frames_d, name="depth"), tb.as_warp(rot[0], dtype=wp.mat33),
                tb.as_warp(pos[0], dtype=wp.vec3), tb.as_warp(points, dtype=wp.vec3, name="points"),
                tb.wp_device(device), tb.wp_stream(device),
            )
    if key is not None:
        meta = (device, tuple(rot.shape), tuple(points.shape), (*depth.shape, 3))
        try:
            _plans.store(key, _plans.CallPlan(rec, [frames_d, poses, rot, pos, points], [K], meta))
        except _plans.Unplannable:
            pass
    return points.reshape(*depth.shape, 3)


def _depth_plan_key(depth, rel_pose, K):
    """depth_to_pcd's structure (see _plan_key), or None."""
    if not isinstance(depth, torch.Tensor) or not isinstance(rel_pose, torch.Tensor):
        return None
    k = _host_value(K)
    if k is None:
        return None
    try:
        return ("depth_to_pcd", _layout(depth), _layout(rel_pose), k, depth.data_ptr() == rel_pose.data_ptr(),
                kpc.CUDA_PIXELS_PER_THREAD, getattr(wp.config, "enable_cpu_blocks", False))
    except Exception:  # no strides (sparse): the full call names the argument
        return None


def _replay_depth(plan, depth, rel_pose):
    device, rot_shape, points_shape, out_shape = plan.meta
    frames_d = _kernel_depth(depth)
    poses = rel_pose.reshape(points_shape[0], 7).to(device=device, dtype=torch.float32)
    rot = torch.empty(rot_shape, dtype=torch.float32, device=device)
    pos = torch.empty(rot_shape[:2] + (3,), dtype=torch.float32, device=device)
    points = torch.empty(points_shape, dtype=torch.float32, device=device)
    plan.launch([frames_d, poses, rot, pos, points], device)
    return points.reshape(out_shape)


@dataclass
class _Camera:
    """One camera's validated inputs, flattened to frames: either a depth + rgb pair or a
    ready point cloud."""

    name: str
    index: int
    lead: Tuple[int, ...]
    n_points: int
    depth: Optional[torch.Tensor] = None  # (F, H, W) float32
    rgb: Optional[torch.Tensor] = None  # (F, H, W, C) uint8 | float32
    K: Optional[torch.Tensor] = None
    pcd: Optional[torch.Tensor] = None  # (F, M, 6)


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
            c = _Camera(cam, idx, tuple(pcd.shape[:-2]), pcd.shape[-2], pcd=_kernel_cloud(pcd))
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
            c = _Camera(cam, idx, tuple(depth.shape[:-2]), H * W,
                        depth=_kernel_depth(depth), rgb=_kernel_rgb(rgb),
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


def _pose_check(poses: torch.Tensor, cameras):
    """A callable that raises if a depth camera's pose is non-finite, to call once the call's
    kernels are launched. On CUDA the check's reduction runs then, on a high-priority side stream
    that waits only for what was queued before this point (the poses' producers): the call's
    kernels start without waiting for the check's host work (four torch operations), and the
    callable waits for the check alone, not for the kernels, so back-to-back calls keep the GPU
    busy. None when nothing is checked."""
    # a NaN pose would silently zero the camera's whole cloud (NaN fails every crop bound)
    if not poses.numel() or not tb.host_checks_allowed(poses.device):
        return None
    cols = 7 * (cameras[-1].index + 1)
    if poses.device.type != "cuda":
        def check() -> None:
            if not bool(torch.isfinite(poses[:, :cols]).all()):
                _raise_bad_pose(poses, cameras)

        return check
    if not CHECK_ON_SIDE_STREAM:  # session 20's order: the check's work before the launches
        ok = torch.isfinite(poses[:, :cols]).all()
        flag = torch.empty((), dtype=torch.bool, pin_memory=True)
        flag.copy_(ok, non_blocking=True)
        done = torch.cuda.Event()
        done.record(torch.cuda.current_stream(poses.device))

        def check_before() -> None:
            done.synchronize()
            if not bool(flag):
                _raise_bad_pose(poses, cameras)

        return check_before
    ready = torch.cuda.Event()
    ready.record(torch.cuda.current_stream(poses.device))

    def check_cuda() -> None:
        side = _check_stream(poses.device)
        side.wait_event(ready)
        with torch.cuda.stream(side):
            ok = torch.isfinite(poses[:, :cols]).all()
            flag = torch.empty((), dtype=torch.bool, pin_memory=True)
            flag.copy_(ok, non_blocking=True)
        side.synchronize()
        if not bool(flag):
            _raise_bad_pose(poses, cameras)

    return check_cuda


# False: the check's reduction before the launches, on torch's stream (bench/fused.py times both)
CHECK_ON_SIDE_STREAM = True
_CHECK_STREAMS: dict = {}


def _check_stream(device: torch.device) -> "torch.cuda.Stream":
    # high priority: the check's small kernels are dispatched ahead of the call's queued blocks
    index = device.index if device.index is not None else torch.cuda.current_device()
    stream = _CHECK_STREAMS.get(index)
    if stream is None:
        stream = _CHECK_STREAMS[index] = torch.cuda.Stream(device=index, priority=-1)
    return stream


def _raise_bad_pose(poses: torch.Tensor, cameras) -> None:
    # something non-finite: name the first depth camera and frame it is in (the columns of a
    # camera read from a ready cloud may hold anything)
    per_cam = torch.stack([torch.isfinite(poses[:, 7 * c.index:7 * c.index + 7]).all(dim=1) for c in cameras])
    bad = (~per_cam).nonzero()[:1].tolist()
    if bad:
        cam, frame = cameras[bad[0][0]], bad[0][1]
        raise ValueError(f"obs['cam_rel_poses']: non-finite pose for camera '{cam.name}' "
                         f"(columns {7 * cam.index}:{7 * cam.index + 7}) in frame {frame}")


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
    keyed = _plan_key(obs, camera_intrinsics, pcd_range, sample) if _plans.ENABLED else None
    if keyed is not None:
        plan = _plans.find(keyed[0])
        if plan is not None:
            if plan.meta.misordered:
                _warn_camera_order(camera_intrinsics)
            if verbose and sample is not None:
                _say_sampling(pcd_num_points, use_fps)
            return _replay_fused(plan, *keyed[1:], seed)
    misordered = _warn_camera_order(camera_intrinsics)
    cameras, device, lead, frames, poses = _gather_cameras(obs, camera_intrinsics)
    bounds = tb.check_range("pcd_range", pcd_range)
    depth_cams = [c for c in cameras if c.depth is not None]
    pose_check = _pose_check(poses, depth_cams) if depth_cams else None
    lo = wp.vec3(bounds[0], bounds[2], bounds[4])
    hi = wp.vec3(bounds[1], bounds[3], bounds[5])
    total = sum(c.n_points for c in cameras)
    if pcd_num_points is not None:
        from .downsample import check_num_points

        n = check_num_points(pcd_num_points, "pcd_num_points")
        if verbose:
            _say_sampling(n, use_fps)
        scratch = _plans.Scratch(device)
        with replay.recording() if keyed is not None else contextlib.nullcontext() as rec:
            out, rot, pos, Ks = _fused_sample(cameras, poses, lo, hi, frames, total, device, n, use_fps, random_start,
                                              seed, scratch)
        if keyed is not None:
            _plan_fused(keyed[0], rec, cameras, poses, rot, pos, Ks, out, device, lead, misordered, scratch)
        if pose_check is not None:
            pose_check()
        return out.reshape(*lead, n, 6)

    if keyed is None:
        fused, _, _, _ = _fuse(cameras, poses, lo, hi, frames, total, device)
    else:
        with replay.recording() as rec:
            fused, rot, pos, Ks = _fuse(cameras, poses, lo, hi, frames, total, device)
        _plan_fused(keyed[0], rec, cameras, poses, rot, pos, Ks, fused, device, lead, misordered)
    if pose_check is not None:
        pose_check()
    return fused.reshape(*lead, total, 6)


def _say_sampling(n: int, use_fps: bool) -> None:
    print(f"Downsampling point cloud to {n} points using {'FPS' if use_fps else 'random sampling'}")


# ---------------------------------------------------------------------------------------
# a call replayed (see _plans): the structure key, the plan made by a first call, a replay
# ---------------------------------------------------------------------------------------

def _host_value(K):
    """A host K's value as a key, None for a CUDA K (reading it would synchronise)."""
    try:
        if isinstance(K, torch.Tensor):
            return None if K.device.type != "cpu" else (K.dtype, K.shape, K.detach().numpy().tobytes())
        if isinstance(K, np.ndarray):
            return (K.dtype.str, K.shape, K.tobytes())
    except Exception:  # a dtype numpy lacks (bfloat16): the call runs in full
        return None
    return None


def _layout(t: torch.Tensor) -> tuple:
    return (t.shape, t.stride(), t.dtype, t.device)


def _plan_key(obs, camera_intrinsics, pcd_range, sample=None):
    """(key, the call's input tensors in role order, its poses) where everything the call
    checks and launches is fixed by the key: each camera's inputs' layouts and K's value, the
    poses' layout, the box, which inputs share memory, the sample (pcd_num_points, use_fps),
    the launch knobs; None where it can't be keyed cheaply or its sampling is not launches alone
    (a call then runs in full, and raises what it raises)."""
    if type(obs) is not dict or type(camera_intrinsics) is not dict or not camera_intrinsics:
        return None
    try:
        return _plan_key_of(obs, camera_intrinsics, pcd_range, sample)
    except Exception:  # a sparse tensor has no strides, a box no floats: the full call's errors name them
        return None


def _plan_key_of(obs, camera_intrinsics, pcd_range, sample):
    bounds = tuple(float(v) for v in pcd_range)
    parts = [bounds, sample, kpc.CUDA_PIXELS_PER_THREAD, getattr(wp.config, "enable_cpu_blocks", False)]
    tensors = []
    depth_cams = False
    points = 0  # a frame's, for the sample
    for cam, K in camera_intrinsics.items():
        pkey = f"{cam}::pointcloud"
        if pkey in obs:
            t = obs[pkey]
            if not isinstance(t, torch.Tensor):
                return None
            parts.append((cam, _layout(t)))
            tensors.append(t)
            points += t.shape[-2]
            continue
        d, r, k = obs.get(f"{cam}::depth_linear"), obs.get(f"{cam}::rgb"), _host_value(K)
        if not isinstance(d, torch.Tensor) or not isinstance(r, torch.Tensor) or k is None:
            return None
        parts.append((cam, _layout(d), _layout(r), k))
        tensors += (d, r)
        depth_cams = True
        points += d.shape[-2] * d.shape[-1]
    if sample is not None:
        from .downsample import _replayable

        n, use_fps = sample
        if type(n) is not int or n < 1 or not _replayable(tensors[0].device, points, n, use_fps):
            return None
    raw = None
    if depth_cams:
        raw = obs.get("cam_rel_poses")
        if not isinstance(raw, torch.Tensor):
            return None
        parts.append(_layout(raw))
    starts = [t.data_ptr() for t in tensors]
    parts.append(tuple(starts.index(a) for a in starts))
    return tuple(parts), tensors, raw


@dataclass
class _FusedMeta:
    device: torch.device
    lead: Tuple[int, ...]
    frames: int
    total: int
    kinds: Tuple[str, ...]  # per input tensor: "cloud" | "depth" | "rgb"
    depth_cams: list  # _Camera without tensors, for the pose check
    rot_shape: Optional[Tuple[int, ...]]
    misordered: bool
    sample: Optional[tuple] = None  # a sampled call's (Scratch specs, the output's place in them)


_PREPARE = {"cloud": _kernel_cloud, "depth": _kernel_depth, "rgb": _kernel_rgb}


def _plan_fused(key, rec, cameras, poses, rot, pos, Ks, fused, device, lead, misordered, scratch=None) -> None:
    """Store the plan of a call just recorded; ``scratch``: a sampled call's allocations, ``fused``
    (its output) among them."""
    inputs, kinds = [], []
    for c in cameras:
        if c.pcd is not None:
            inputs.append(c.pcd)
            kinds.append("cloud")
        else:
            inputs += (c.depth, c.rgb)
            kinds += ("depth", "rgb")
    roles = inputs + ([poses, rot, pos] if rot is not None else [])
    sample, values = None, ()
    if scratch is None:
        roles.append(fused)
    else:
        roles += scratch.tensors
        sample, values = (scratch.specs, scratch.index(fused)), ("seed",)
    kept = [_unit_table(device)] + ([Ks] if Ks is not None else [])
    depth_cams = [_Camera(c.name, c.index, c.lead, c.n_points) for c in cameras if c.depth is not None]
    meta = _FusedMeta(device, lead, fused.shape[0], fused.shape[1], tuple(kinds), depth_cams,
                      tuple(rot.shape) if rot is not None else None, misordered, sample)
    try:
        _plans.store(key, _plans.CallPlan(rec, roles, kept, meta, values))
    except _plans.Unplannable:
        pass  # this structure runs in full every call


def _replay_fused(plan, tensors, raw, seed=None):
    m = plan.meta
    values = ()
    if m.sample is not None:
        from .downsample import _seed

        values = (_seed(seed),)
    roles = [_PREPARE[kind](t) for kind, t in zip(m.kinds, tensors)]
    check = None
    if m.rot_shape is not None:
        poses = raw.reshape(m.frames, raw.shape[-1]).to(device=m.device, dtype=torch.float32)
        check = _pose_check(poses, m.depth_cams)
        rot = torch.empty(m.rot_shape, dtype=torch.float32, device=m.device)
        pos = torch.empty(m.rot_shape[:2] + (3,), dtype=torch.float32, device=m.device)
        roles += (poses, rot, pos)
    if m.sample is None:
        fused = torch.empty((m.frames, m.total, 6), dtype=torch.float32, device=m.device)
        roles.append(fused)
    else:
        specs, at_out = m.sample
        scratch = _plans.allocate(specs, m.device)
        roles += scratch
        fused = scratch[at_out]
    plan.launch(roles, m.device, values)
    if check is not None:
        check()
    return fused.reshape(*m.lead, *fused.shape[1:])


@dataclass
class _Launch:
    """Warp views of one camera's inputs, ready to launch."""

    wdev: str
    stream: object
    src: object  # rgb (F, H, W, C) or the ready cloud (F, M, 6)
    depth: object = None
    rot: object = None
    pos: object = None
    unit: object = None


def _transforms(cameras, poses, device):
    """rot, pos (``_camera_to_base``) of the depth cameras and the stacked K they were made
    from, or (None, None, None) without a depth camera."""
    depth_cams = [c for c in cameras if c.depth is not None]
    if not depth_cams:
        return None, None, None
    # cameras are in pose-column order; one from a ready cloud has no K and its transform
    # goes unused: any invertible K stands in
    eye = tb.device_copy(np.eye(3, dtype=np.float32), device)
    Ks = [eye] * (depth_cams[-1].index + 1)
    for c in depth_cams:
        Ks[c.index] = c.K
    Ks = torch.stack(Ks)
    rot, pos = _camera_to_base(poses, Ks, device)
    return rot, pos, Ks


def _launch_plan(cameras, rot, pos, device):
    """(camera, column offset in the fused cloud, warp views) in fusion order."""
    wdev, stream = tb.wp_device(device), tb.wp_stream(device)
    unit = tb.as_warp(_unit_table(device))
    offset = 0
    for c in cameras:
        if c.pcd is not None:
            ctx = _Launch(wdev, stream, tb.as_warp(c.pcd, name=f"{c.name}::pointcloud"))
        else:
            ctx = _Launch(wdev, stream, tb.as_warp(c.rgb, name=f"{c.name}::rgb"),
                          tb.as_warp(c.depth, name=f"{c.name}::depth_linear"),
                          tb.as_warp(rot[c.index], dtype=wp.mat33), tb.as_warp(pos[c.index], dtype=wp.vec3), unit)
        yield c, offset, ctx
        offset += c.n_points


def _fuse(cameras, poses, lo, hi, frames, total, device):
    """The whole (frames, total, 6) cloud, a launch a camera; returns it with the transforms
    and K stack the launches read."""
    rot, pos, Ks = _transforms(cameras, poses, device)
    fused = torch.empty((frames, total, 6), dtype=torch.float32, device=device)
    if fused.numel():
        fused_wp = tb.as_warp(fused, dtype=kpc.vec6, name="fused")
        for c, offset, ctx in _launch_plan(cameras, rot, pos, device):
            if c.pcd is not None:
                kpc.launch_fuse_points(ctx.src, lo, hi, offset, fused_wp, ctx.wdev, ctx.stream)
            else:
                kpc.launch_fuse_depth(ctx.depth, ctx.src, ctx.rot, ctx.pos, lo, hi, offset, ctx.unit, fused_wp,
                                      ctx.wdev, ctx.stream)
    return fused, rot, pos, Ks


def _fused_sample(cameras, poses, lo, hi, frames, total, device, n, use_fps, random_start, seed, scratch):
    """Sample indices into the fused cloud first, then back-project only those pixels: the
    (frames, total, 6) cloud is never built. FPS reads only the cropped xyz (frames, total, 3).
    Returns the (frames, n, 6) cloud (allocated in ``scratch``, as the random rule's scratch
    is) with the transforms and K stack the launches read."""
    from .downsample import sample_indices

    rot, pos, Ks = _transforms(cameras, poses, device)
    plan = list(_launch_plan(cameras, rot, pos, device))

    def cropped_xyz():
        xyz = torch.empty((frames, total, 3), dtype=torch.float32, device=device)
        xyz_wp = tb.as_warp(xyz, dtype=wp.vec3)
        for c, offset, ctx in plan:
            if c.pcd is not None:
                kpc.launch_crop_xyz_points(ctx.src, lo, hi, offset, xyz_wp, ctx.wdev, ctx.stream)
            else:
                kpc.launch_crop_xyz_depth(ctx.depth, ctx.rot, ctx.pos, lo, hi, offset, xyz_wp, ctx.wdev, ctx.stream)
        return xyz

    idx = sample_indices(frames, total, n, use_fps, cropped_xyz, random_start, seed, device, scratch)
    out = scratch.empty((frames, n, 6), torch.float32)
    if out.numel():
        idx_wp, out_wp = tb.as_warp(idx), tb.as_warp(out, dtype=kpc.vec6)
        for c, offset, ctx in plan:
            if c.pcd is not None:
                kpc.launch_gather_points(idx_wp, ctx.src, lo, hi, offset, out_wp, ctx.wdev, ctx.stream)
            else:
                kpc.launch_gather_depth(idx_wp, ctx.depth, ctx.src, ctx.rot, ctx.pos, lo, hi, offset, ctx.unit,
                                        out_wp, ctx.wdev, ctx.stream)
    return out, rot, pos, Ks
