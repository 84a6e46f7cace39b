"""The differentiable path of ``depth_to_pcd``, ``process_fused_point_cloud`` and ``downsample_pcd``.

A call takes it only where torch records gradients (``torch.is_grad_enabled()``) and one of its
inputs requires grad; every other call runs the kernels directly, as before (and may replay a
plan). Each function here is a ``torch.autograd.Function`` whose forward runs the very launches
of the call without grad (the same values, bit for bit) and whose backward runs the
vector-Jacobian kernels of kernels/pointcloud.py.

The gradients are OmniGibson's, whose code is torch:

- a point ``p = d M [u, v, 1] + t``, ``M = quat2mat(q) diag(1, -1, -1) inv(K)``, is
  differentiable in the depth d, the pose (t and the quaternion q, through quat2mat's
  normalisation) and K (through its inverse). M and t are built here in float64 by torch from
  the pose and K as given, outside the Function, so torch differentiates that small chain as it
  does OmniGibson's; the Function takes M and t as inputs and returns dL/dM and dL/dt, sums over
  pixels made in float64 by the kernels;
- the fused cloud is ``[rgb / 255, p]`` (a ready cloud's ``[rgb / 255, xyz]``), zeroed outside
  ``pcd_range``: a zeroed point passes no gradient (nor NaN from a non-finite depth); channels
  of rgb past the third get zero;
- a sample gathers rows: gradients flow to the rows it gathered (a row drawn twice gets both);
  the indices, FPS's included, are constants, as ``torch_cluster.fps``'s are.

The backward itself is not differentiable: a backward with ``create_graph=True`` raises (torch's
``once_differentiable`` would let ``autograd.grad`` drop a second derivative's share silently),
and inputs that require grad while a CUDA graph is being captured raise (the differentiable path
is not capturable); inputs that do not require grad are never refused.
"""

from __future__ import annotations

from typing import Callable, Optional, Sequence

import torch
import warp as wp

from . import _fusion as fusion
from . import _plans
from . import _torch as tb
from .kernels import pointcloud_vjp as kvjp
from .transforms import rotation_of


def requires_grad(values: Sequence) -> bool:
    """Whether torch records gradients now and one of ``values`` (tensors or anything else)
    requires grad."""
    if not torch.is_grad_enabled():
        return False
    for v in values:
        if isinstance(v, torch.Tensor) and v.requires_grad:
            return True
    return False


def refuse_capture(function: str, named: Callable[[], dict]) -> None:
    """Raise while a CUDA graph is being captured, naming the inputs of ``named()`` ({name:
    value}, made only then) that require grad. Called before the call's validation, whose host
    copies a capture would fail on first."""
    if torch.cuda.is_initialized() and torch.cuda.is_current_stream_capturing():
        names = [n for n, v in named().items() if isinstance(v, torch.Tensor) and v.requires_grad]
        raise RuntimeError(
            f"{function}: {', '.join(names)} require{'s' if len(names) == 1 else ''} grad, but a CUDA graph is "
            "being captured and the differentiable path cannot be captured; capture under torch.no_grad() "
            "or with detached inputs")


def _refuse_create_graph(ctx) -> None:
    # a backward runs with grad mode on only for create_graph=True: the vector-Jacobian kernels
    # have no derivative of their own, and torch would leave the part of a second derivative that
    # passes through them out without a word (autograd.grad prunes the error node once_differentiable
    # puts there), so the first backward says so
    if torch.is_grad_enabled():
        raise RuntimeError(f"{ctx.function}: second derivatives are not supported (backward with "
                           "create_graph=True); the first derivative is (create_graph=False)")


def camera_matrix(quat: torch.Tensor, K, device: torch.device) -> torch.Tensor:
    """(F, 3, 3) float64 ``quat2mat(quat) diag(1, -1, -1) inv(K)`` on ``device``, differentiable in
    quat (F, 4) and K (3, 3) as given (a host array is a constant)."""
    K = K if isinstance(K, torch.Tensor) else torch.as_tensor(K)
    Kinv = torch.linalg.inv(K.to(torch.float64)).to(device)  # inverted where K lives, as the seed
    flip = torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64, device=device)
    # the poses were checked by the call (naming the camera and frame): quat2mat's own check would
    # read the same values back a second time
    return (rotation_of(quat.to(torch.float64)) * flip) @ Kinv  # R diag(flip): R's columns scaled


def _sums(partial: torch.Tensor):
    """(F, threads, 12) float64 partials -> dL/dM (F, 3, 3), dL/dt (F, 3), summed in a fixed order."""
    total = partial.sum(dim=1)
    return total[:, :9].reshape(-1, 3, 3), total[:, 9:].contiguous()


def _grad_as(grad: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    return grad.reshape(like.shape).to(like.dtype)


def _wp(device: torch.device):
    return tb.wp_device(device), tb.wp_stream(device)


# ---------------------------------------------------------------------------------------
# depth_to_pcd
# ---------------------------------------------------------------------------------------

class _DepthToPcd(torch.autograd.Function):
    @staticmethod
    def forward(ctx, run: Callable[[], torch.Tensor], M: torch.Tensor, t: torch.Tensor, depth: torch.Tensor):
        points = run()
        ctx.function = "depth_to_pcd"
        ctx.save_for_backward(depth, M)
        return points

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        _refuse_create_graph(ctx)
        depth, M = ctx.saved_tensors
        F, (H, W), device = M.shape[0], depth.shape[-2:], M.device
        value = depth.reshape(F, H, W).to(torch.float64)
        g = grad.reshape(F, H, W, 3).to(torch.float32).contiguous()
        grad_depth = torch.empty((F, H, W), dtype=torch.float64, device=device)
        wdev, stream = _wp(device)
        partial = torch.zeros((F, kvjp.vjp_threads(wdev, H * W), kvjp.VJP_CHANNELS), dtype=torch.float64,
                              device=device)
        if grad_depth.numel():
            kvjp.launch_depth_to_pcd_vjp(tb.as_warp(g), tb.as_warp(value), tb.as_warp(M.contiguous(), dtype=wp.mat33d),
                                        tb.as_warp(grad_depth), tb.as_warp(partial), wdev, stream)
        gM, gt = _sums(partial)
        return None, gM, gt, _grad_as(grad_depth, depth)


def depth_to_pcd(depth: torch.Tensor, rel_pose: torch.Tensor, K, frames: torch.Tensor, poses: torch.Tensor,
                 K32: torch.Tensor) -> torch.Tensor:
    """``depth_to_pcd`` on validated inputs (``frames``, ``poses``, ``K32``: what the kernels
    read), differentiable in depth, rel_pose and K."""
    device = depth.device
    pose = rel_pose.reshape(frames.shape[0], 7).to(device)
    M = camera_matrix(pose[:, 3:], K, device)

    def run() -> torch.Tensor:
        points = fusion.depth_points(frames, poses, K32, device)[2]
        return points.reshape(*depth.shape, 3)

    return _DepthToPcd.apply(run, M, pose[:, :3].to(torch.float64), depth)


# ---------------------------------------------------------------------------------------
# process_fused_point_cloud
# ---------------------------------------------------------------------------------------

class _FusedCall:
    """What a fused call's forward launches from and its backward reads: the validated cameras
    (fusion.Camera, in fusion order), the box, and, once the forward ran, its float32 transforms
    and a sample's indices."""

    def __init__(self, cameras, poses, lo, hi, frames, total, device, sample):
        self.cameras, self.poses, self.lo, self.hi = cameras, poses, lo, hi
        self.frames, self.total, self.device, self.sample = frames, total, device, sample
        self.rot = self.pos = self.idx = None

    def run(self) -> torch.Tensor:
        if self.sample is None:
            out, self.rot, self.pos, _ = fusion.fuse(self.cameras, self.poses, self.lo, self.hi, self.frames,
                                                     self.total, self.device)
            return out
        n, use_fps, random_start, seed = self.sample
        out, self.rot, self.pos, _, self.idx = fusion.fused_sample(
            self.cameras, self.poses, self.lo, self.hi, self.frames, self.total, self.device, n, use_fps,
            random_start, seed, _plans.Scratch(self.device))
        return out


class _Fused(torch.autograd.Function):
    @staticmethod
    def forward(ctx, call: _FusedCall, M: Optional[torch.Tensor], t: Optional[torch.Tensor], *inputs):
        out = call.run()
        ctx.function, ctx.call = "process_fused_point_cloud", call
        ctx.save_for_backward(M, *inputs)
        return out

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        _refuse_create_graph(ctx)
        call = ctx.call
        M, *inputs = ctx.saved_tensors
        needs = ctx.needs_input_grad[3:]  # inputs' own, in the order ``fused`` passed them
        pose_needed = ctx.needs_input_grad[1] or ctx.needs_input_grad[2]
        F, device = call.frames, call.device
        wdev, stream = _wp(device)
        sampled = call.idx is not None
        grad = grad.reshape(F, call.idx.shape[1] if sampled else call.total, 6).to(torch.float32).contiguous()
        g = tb.as_warp(grad) if grad.numel() else None
        idx = tb.as_warp(call.idx) if sampled else None
        # a sample's products are scattered (atomics into zeros); the whole cloud's write every pixel
        new = torch.zeros if sampled else torch.empty
        f64 = dict(dtype=torch.float64, device=device)
        grads, gMs, gts = [], [], []
        offset, k, d = 0, 0, 0
        for c in call.cameras:
            if c.pcd is not None:
                if needs[k]:
                    gp = new(c.pcd.shape, **f64)
                    if gp.numel():
                        if sampled:
                            kvjp.launch_gather_points_vjp(g, idx, offset, tb.as_warp(c.pcd), call.lo, call.hi,
                                                         tb.as_warp(gp), wdev, stream)
                        else:
                            kvjp.launch_fuse_points_vjp(g, offset, tb.as_warp(c.pcd), call.lo, call.hi,
                                                       tb.as_warp(gp), wdev, stream)
                    grads.append(_grad_as(gp, inputs[k]))
                else:
                    grads.append(None)
                offset, k = offset + c.n_points, k + 1
                continue
            depth, rgb = inputs[k], inputs[k + 1]
            if pose_needed or needs[k] or needs[k + 1]:
                _, H, W = c.depth.shape
                value = depth.reshape(F, H, W).to(torch.float64)
                gd, grgb = new((F, H, W), **f64), new((F, H, W, 3), **f64)
                threads = call.idx.shape[1] if sampled else kvjp.vjp_threads(wdev, H * W)
                partial = torch.zeros((F, threads, kvjp.VJP_CHANNELS), **f64)
                if gd.numel():
                    args = (offset, tb.as_warp(c.depth), tb.as_warp(call.rot[c.index], dtype=wp.mat33),
                            tb.as_warp(call.pos[c.index], dtype=wp.vec3), call.lo, call.hi, tb.as_warp(value),
                            tb.as_warp(M[d].contiguous(), dtype=wp.mat33d))
                    outs = (tb.as_warp(gd), tb.as_warp(grgb), tb.as_warp(partial), wdev, stream)
                    if sampled:
                        kvjp.launch_gather_depth_vjp(g, idx, *args, *outs)
                    else:
                        kvjp.launch_fuse_depth_vjp(g, *args, *outs)
                gM, gt = _sums(partial)
                gMs.append(gM)
                gts.append(gt)
                grads.append(_grad_as(gd, depth) if needs[k] else None)
                if needs[k + 1]:
                    full = torch.zeros_like(rgb)  # channels past the third get none
                    full[..., :3] = grgb.reshape(*rgb.shape[:-1], 3).to(rgb.dtype)
                    grads.append(full)
                else:
                    grads.append(None)
            else:
                grads += [None, None]
            offset, k, d = offset + c.n_points, k + 2, d + 1
        gM = torch.stack(gMs) if pose_needed else None
        gt = torch.stack(gts) if pose_needed else None
        return (None, gM, gt, *grads)


def fused(obs: dict, camera_intrinsics: dict, cameras, poses, lo, hi, frames: int, total: int,
          device: torch.device, sample: Optional[tuple], check: Optional[Callable[[], None]]) -> torch.Tensor:
    """``process_fused_point_cloud`` on validated inputs (``cameras``, ``poses``: what the kernels
    read), as a (frames, total or n, 6) cloud differentiable in every camera's depth, float rgb,
    ready float cloud, intrinsics and ``obs['cam_rel_poses']``. ``sample``: (n, use_fps,
    random_start, seed) or None; ``check``: the pose check, called after the launches."""
    inputs = []
    for c in cameras:
        keys = (f"{c.name}::pointcloud",) if c.pcd is not None else (f"{c.name}::depth_linear", f"{c.name}::rgb")
        inputs += [obs[key] for key in keys]
    raw = obs.get("cam_rel_poses")
    depth_cams = [c for c in cameras if c.depth is not None]
    M = t = None
    if depth_cams:
        pose = raw.reshape(frames, raw.shape[-1]).to(device)
        M = torch.stack([camera_matrix(pose[:, 7 * c.index + 3:7 * c.index + 7], camera_intrinsics[c.name], device)
                         for c in depth_cams])
        t = torch.stack([pose[:, 7 * c.index:7 * c.index + 3] for c in depth_cams]).to(torch.float64)
    out = _Fused.apply(_FusedCall(cameras, poses, lo, hi, frames, total, device, sample), M, t, *inputs)
    if check is not None:
        check()
    return out


# ---------------------------------------------------------------------------------------
# downsample_pcd
# ---------------------------------------------------------------------------------------

class _GatherRows(torch.autograd.Function):
    @staticmethod
    def forward(ctx, run: Callable[[], torch.Tensor], flat: torch.Tensor, idx: torch.Tensor):
        ctx.function, ctx.shape, ctx.dtype = "downsample_pcd", flat.shape, flat.dtype
        ctx.save_for_backward(idx)
        return run()

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        _refuse_create_graph(ctx)
        (idx,) = ctx.saved_tensors
        out = torch.zeros(ctx.shape, dtype=torch.float64, device=grad.device)
        if idx.numel() and ctx.shape[-1]:
            wdev, stream = _wp(grad.device)
            kvjp.launch_scatter_rows(tb.as_warp(idx), tb.as_warp(grad.to(torch.float64).contiguous()), tb.as_warp(out),
                                    wdev, stream)
        return None, out.to(ctx.dtype), None


def gather_rows(flat: torch.Tensor, idx: torch.Tensor, run: Callable[[], torch.Tensor]) -> torch.Tensor:
    """``run()`` (the rows ``flat[b, idx[b]]``, gathered as the call without grad gathers them),
    differentiable in flat; idx (B, M) int64 is a constant."""
    return _GatherRows.apply(run, flat, idx)
