"""Vector-Jacobian products of kernels/pointcloud.py's back-projection and fused cloud: the
backward half of the differentiable path (warp_obs/_autograd.py).
"""

import warp as wp

from . import replay
from .pointcloud import BLOCK_DIM, back_project, cloud_xyz, column, inside_box, row_ray

# the forward module's options: fuse_fp off, so that a point recomputed here has the forward's bits
wp.set_module_options({"enable_backward": False, "fuse_fp": False, "block_dim": BLOCK_DIM})

# A point is p = d M [u, v, 1] + t (M = R diag(1, -1, -1) inv(K), the frame's folded matrix), so
# dL/dd = g . (M [u, v, 1]), dL/dM = sum over pixels of d g [u, v, 1]^T and dL/dt = sum of g.
# The products are taken in float64, from the depth as given and M built in float64 from the
# pose and K as given. Where the forward crops, the kernels recompute the forward's float32 point
# with the same functions (fuse_fp off: the same bits) and its inside_box test, so a point zeroed
# by the crop passes no gradient, exactly where the forward zeroed it. The sums over pixels are
# per-thread partials (F, threads, 12): [dL/dM row-major, dL/dt], summed by the caller in a fixed
# order (deterministic on CUDA, unlike atomics).

VJP_CHANNELS = 12


@wp.func
def pixel64(u: int, v: int) -> wp.vec3d:
    return wp.vec3d(wp.float64(u), wp.float64(v), wp.float64(1.0))


@wp.func
def grad_xyz(grad: wp.array3d(dtype=wp.float32), f: int, n: int) -> wp.vec3d:
    # channels 3:6 of a fused row's gradient
    return wp.vec3d(wp.float64(grad[f, n, 3]), wp.float64(grad[f, n, 4]), wp.float64(grad[f, n, 5]))


@wp.func
def write_partial(partial: wp.array3d(dtype=wp.float64), f: int, j: int, A: wp.mat33d, gt: wp.vec3d):
    for r in range(3):
        for c in range(3):
            partial[f, j, 3 * r + c] = A[r, c]
        partial[f, j, 9 + r] = gt[r]


@wp.kernel
def depth_to_pcd_vjp_kernel(
    # inputs
    grad: wp.array4d(dtype=wp.float32),  # (F, H, W, 3) dL/dpoints
    depth: wp.array3d(dtype=wp.float64),  # (F, H, W) as given
    M: wp.array(dtype=wp.mat33d),  # (F,)
    step: int,
    # outputs
    grad_depth: wp.array3d(dtype=wp.float64),
    partial: wp.array3d(dtype=wp.float64),  # (F, step, 12)
):
    # thread j of frame f takes pixels j, j + step, ... (row-major), as depth_to_pcd_kernel's
    f, j = wp.tid()
    W = depth.shape[2]
    Mf = M[f]
    A = wp.mat33d()
    gt = wp.vec3d()
    for k in range(j, depth.shape[1] * W, step):
        v = k // W
        u = k - v * W
        x = pixel64(u, v)
        g = wp.vec3d(wp.float64(grad[f, v, u, 0]), wp.float64(grad[f, v, u, 1]), wp.float64(grad[f, v, u, 2]))
        grad_depth[f, v, u] = wp.dot(g, Mf @ x)
        A += depth[f, v, u] * wp.outer(g, x)
        gt += g
    write_partial(partial, f, j, A, gt)


@wp.kernel
def fuse_depth_vjp_kernel(
    # inputs
    grad: wp.array3d(dtype=wp.float32),  # (F, N, 6) dL/dfused
    offset: int,
    depth: wp.array3d(dtype=wp.float32),  # what the forward read
    rot: wp.array(dtype=wp.mat33),
    pos: wp.array(dtype=wp.vec3),
    lo: wp.vec3,
    hi: wp.vec3,
    value: wp.array3d(dtype=wp.float64),  # the depth as given
    M: wp.array(dtype=wp.mat33d),
    step: int,
    # outputs
    grad_depth: wp.array3d(dtype=wp.float64),
    grad_rgb: wp.array4d(dtype=wp.float64),  # (F, H, W, 3)
    partial: wp.array3d(dtype=wp.float64),  # (F, step, 12)
):
    f, j = wp.tid()
    W = depth.shape[2]
    R = rot[f]
    t = pos[f]
    Mf = M[f]
    A = wp.mat33d()
    gt = wp.vec3d()
    zero = wp.float64(0.0)
    for k in range(j, depth.shape[1] * W, step):
        v = k // W
        u = k - v * W
        p = back_project(depth[f, v, u], row_ray(R, v), column(R), u, t)
        if inside_box(p, lo, hi):
            n = offset + k
            x = pixel64(u, v)
            g = grad_xyz(grad, f, n)
            grad_depth[f, v, u] = wp.dot(g, Mf @ x)
            A += value[f, v, u] * wp.outer(g, x)
            gt += g
            for c in range(3):
                grad_rgb[f, v, u, c] = wp.float64(grad[f, n, c]) / wp.float64(255.0)
        else:
            grad_depth[f, v, u] = zero
            for c in range(3):
                grad_rgb[f, v, u, c] = zero
    write_partial(partial, f, j, A, gt)


@wp.kernel
def gather_depth_vjp_kernel(
    # inputs
    grad: wp.array3d(dtype=wp.float32),  # (F, n, 6) dL/dsampled
    idx: wp.array2d(dtype=wp.int64),  # (F, n) the sampled fused indices
    offset: int,
    depth: wp.array3d(dtype=wp.float32),
    rot: wp.array(dtype=wp.mat33),
    pos: wp.array(dtype=wp.vec3),
    lo: wp.vec3,
    hi: wp.vec3,
    value: wp.array3d(dtype=wp.float64),
    M: wp.array(dtype=wp.mat33d),
    # outputs, zero-filled by the caller
    grad_depth: wp.array3d(dtype=wp.float64),
    grad_rgb: wp.array4d(dtype=wp.float64),
    partial: wp.array3d(dtype=wp.float64),  # (F, n, 12)
):
    # a sample a thread; a pixel drawn twice (the padding rule) adds both rows' gradients
    f, i = wp.tid()
    W = depth.shape[2]
    s = int(idx[f, i]) - offset
    if s >= 0 and s < depth.shape[1] * W:
        v = s // W
        u = s - v * W
        R = rot[f]
        p = back_project(depth[f, v, u], row_ray(R, v), column(R), u, pos[f])
        if inside_box(p, lo, hi):
            x = pixel64(u, v)
            g = grad_xyz(grad, f, i)
            wp.atomic_add(grad_depth, f, v, u, wp.dot(g, M[f] @ x))
            for c in range(3):
                wp.atomic_add(grad_rgb, f, v, u, c, wp.float64(grad[f, i, c]) / wp.float64(255.0))
            write_partial(partial, f, i, value[f, v, u] * wp.outer(g, x), g)


@wp.func
def cloud_row_vjp(grad: wp.array3d(dtype=wp.float32), f: int, n: int, c: int) -> wp.float64:
    # d fused[c] / d pcd[c] inside the box: 1 / 255 for a colour (the forward's c / 255), 1 for xyz
    g = wp.float64(grad[f, n, c])
    if c < 3:
        return g / wp.float64(255.0)
    return g


@wp.kernel
def fuse_points_vjp_kernel(
    # inputs
    grad: wp.array3d(dtype=wp.float32),  # (F, N, 6)
    offset: int,
    pcd: wp.array3d(dtype=wp.float32),  # (F, M, 6) what the forward read
    lo: wp.vec3,
    hi: wp.vec3,
    # outputs
    grad_pcd: wp.array3d(dtype=wp.float64),  # (F, M, 6)
):
    f, i = wp.tid()
    ins = inside_box(cloud_xyz(pcd, f, i), lo, hi)
    for c in range(6):
        grad_pcd[f, i, c] = wp.where(ins, cloud_row_vjp(grad, f, offset + i, c), wp.float64(0.0))


@wp.kernel
def gather_points_vjp_kernel(
    # inputs
    grad: wp.array3d(dtype=wp.float32),  # (F, n, 6)
    idx: wp.array2d(dtype=wp.int64),
    offset: int,
    pcd: wp.array3d(dtype=wp.float32),
    lo: wp.vec3,
    hi: wp.vec3,
    # outputs, zero-filled by the caller
    grad_pcd: wp.array3d(dtype=wp.float64),
):
    f, i = wp.tid()
    s = int(idx[f, i]) - offset
    if s >= 0 and s < pcd.shape[1]:
        if inside_box(cloud_xyz(pcd, f, s), lo, hi):
            for c in range(6):
                wp.atomic_add(grad_pcd, f, s, c, cloud_row_vjp(grad, f, i, c))


@wp.kernel
def scatter_rows_kernel(
    # inputs
    idx: wp.array2d(dtype=wp.int64),  # (B, M) row indices, each below N
    grad: wp.array3d(dtype=wp.float64),  # (B, M, C)
    # outputs, zero-filled by the caller
    out: wp.array3d(dtype=wp.float64),  # (B, N, C)
):
    # the gather's vector-Jacobian product: a row drawn twice (the padding rule) adds both
    b, i, c = wp.tid()
    wp.atomic_add(out, b, int(idx[b, i]), c, grad[b, i, c])


# pixels a CUDA thread of a whole-image product takes: enough that the partials stay small
# (12 float64 a thread), few enough to keep every SM busy
CUDA_VJP_PIXELS_PER_THREAD = 64


def vjp_threads(device, pixels: int) -> int:
    """Threads a frame of ``pixels`` pixels is split over in a whole-image product: one on the
    CPU (a row-major walk), ``ceil(pixels / CUDA_VJP_PIXELS_PER_THREAD)`` on CUDA."""
    if wp.get_device(device).is_cpu:
        return 1
    return max(1, -(-pixels // CUDA_VJP_PIXELS_PER_THREAD))


def launch_depth_to_pcd_vjp(grad, depth, M, grad_depth, partial, device, stream=None) -> None:
    """grad (F, H, W, 3) float32, depth (F, H, W) float64, M (F,) mat33d -> grad_depth (F, H, W)
    float64 and partial (F, step, 12) float64, ``step = partial.shape[1]``."""
    F, step = partial.shape[0], partial.shape[1]
    replay.launch(depth_to_pcd_vjp_kernel, dim=(F, step), inputs=[grad, depth, M, step],
              outputs=[grad_depth, partial], device=device, stream=stream, block_dim=BLOCK_DIM)


def launch_fuse_depth_vjp(grad, offset, depth, rot, pos, lo, hi, value, M, grad_depth, grad_rgb, partial, device,
                          stream=None) -> None:
    """One camera's share of the whole fused cloud's gradient grad (F, N, 6) float32, columns
    [offset, offset + H*W); partial (F, step, 12)."""
    F, step = partial.shape[0], partial.shape[1]
    replay.launch(fuse_depth_vjp_kernel, dim=(F, step), inputs=[grad, offset, depth, rot, pos, lo, hi, value, M, step],
              outputs=[grad_depth, grad_rgb, partial], device=device, stream=stream, block_dim=BLOCK_DIM)


def launch_gather_depth_vjp(grad, idx, offset, depth, rot, pos, lo, hi, value, M, grad_depth, grad_rgb, partial,
                            device, stream=None) -> None:
    """One camera's share of a sampled cloud's gradient grad (F, n, 6) float32; partial (F, n, 12)."""
    replay.launch(gather_depth_vjp_kernel, dim=idx.shape, inputs=[grad, idx, offset, depth, rot, pos, lo, hi, value, M],
              outputs=[grad_depth, grad_rgb, partial], device=device, stream=stream, block_dim=BLOCK_DIM)


def launch_fuse_points_vjp(grad, offset, pcd, lo, hi, grad_pcd, device, stream=None) -> None:
    replay.launch(fuse_points_vjp_kernel, dim=pcd.shape[:2], inputs=[grad, offset, pcd, lo, hi], outputs=[grad_pcd],
              device=device, stream=stream, block_dim=BLOCK_DIM)


def launch_gather_points_vjp(grad, idx, offset, pcd, lo, hi, grad_pcd, device, stream=None) -> None:
    replay.launch(gather_points_vjp_kernel, dim=idx.shape, inputs=[grad, idx, offset, pcd, lo, hi], outputs=[grad_pcd],
              device=device, stream=stream, block_dim=BLOCK_DIM)


def launch_scatter_rows(idx, grad, out, device, stream=None) -> None:
    """out[b, idx[b, i], c] += grad[b, i, c]: idx (B, M) int64, grad (B, M, C) and out (B, N, C)
    float64."""
    B, M = idx.shape
    replay.launch(scatter_rows_kernel, dim=(B, M, grad.shape[2]), inputs=[idx, grad], outputs=[out], device=device,
              stream=stream, block_dim=BLOCK_DIM)
