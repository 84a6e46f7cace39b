"""Back-projection of depth images, and the fused, cropped [r, g, b, x, y, z] cloud.

Each camera of a frame batch is one launch over (frame, row, column) that writes straight
into its slice of the fused output, so no per-camera (B, H, W, 3) intermediate exists.
"""

from typing import Any

from typing import Optional

import warp as wp

from . import replay

BLOCK_DIM = 256

# fuse_fp off: no FMA contraction, so a point is rounded the same on the CPU and on CUDA and
# the crop and FPS downstream make the same choices on both
wp.set_module_options({"enable_backward": False, "fuse_fp": False, "block_dim": BLOCK_DIM})

vec6 = wp.types.vector(length=6, dtype=wp.float32)


@wp.func
def inside_box(p: wp.vec3, lo: wp.vec3, hi: wp.vec3) -> bool:
    # NaN fails every comparison, so a non-finite point is never inside.
    return (
        p[0] >= lo[0] and p[0] <= hi[0]
        and p[1] >= lo[1] and p[1] <= hi[1]
        and p[2] >= lo[2] and p[2] <= hi[2]
    )


@wp.func
def row_ray(M: wp.mat33, v: int) -> wp.vec3:
    return M @ wp.vec3(wp.float32(0.0), wp.float32(v), wp.float32(1.0))


@wp.func
def column(M: wp.mat33) -> wp.vec3:
    return wp.vec3(M[0, 0], M[1, 0], M[2, 0])


@wp.func
def back_project(d: wp.float32, ray0: wp.vec3, col0: wp.vec3, u: int, t: wp.vec3) -> wp.vec3:
    # p = R diag(1, -1, -1) (d K^-1 [u, v, 1]) + t, with the frame's folded 3x3 matrix M:
    # M [u, v, 1] = M [0, v, 1] + u M[:, 0] (row ray + u column), one multiply-add a pixel
    return d * (ray0 + wp.float32(u) * col0) + t


@wp.kernel
def depth_to_pcd_kernel(
    # inputs
    depth: wp.array3d(dtype=wp.float32),
    rot: wp.array(dtype=wp.mat33),
    pos: wp.array(dtype=wp.vec3),
    step: int,
    # outputs
    points: wp.array3d(dtype=wp.vec3),
):
    f, v, j = wp.tid()
    M = rot[f]
    t = pos[f]
    col0 = column(M)
    ray0 = row_ray(M, v)
    for u in range(j, depth.shape[2], step):
        points[f, v, u] = back_project(depth[f, v, u], ray0, col0, u, t)


@wp.func
def crop_row(p: wp.vec3, r: wp.float32, g: wp.float32, b: wp.float32, lo: wp.vec3, hi: wp.vec3) -> vec6:
    # selects, not branches: on the CPU backend an unpredictable branch per point costs more
    # than the point's arithmetic
    ins = inside_box(p, lo, hi)
    z = wp.float32(0.0)
    return vec6(wp.where(ins, r, z), wp.where(ins, g, z), wp.where(ins, b, z),
                wp.where(ins, p[0], z), wp.where(ins, p[1], z), wp.where(ins, p[2], z))


@wp.func
def unit_color(c: wp.uint8, unit: wp.array(dtype=wp.float32)) -> wp.float32:
    # unit[c] holds float32(c) / 255 exactly: the seed's `uint8 / 255.0` without a division
    return unit[int(c)]


@wp.func
def unit_color(c: wp.float32, unit: wp.array(dtype=wp.float32)) -> wp.float32:  # noqa: F811 (a Warp overload)
    # true division, as the seed's `rgb / 255.0`, so colours match bit for bit
    return c / wp.float32(255.0)


@wp.func
def pixel_row(p: wp.vec3, rgb: wp.array4d(dtype=Any), f: int, v: int, u: int, unit: wp.array(dtype=wp.float32),
              lo: wp.vec3, hi: wp.vec3) -> vec6:
    return crop_row(p, unit_color(rgb[f, v, u, 0], unit), unit_color(rgb[f, v, u, 1], unit),
                    unit_color(rgb[f, v, u, 2], unit), lo, hi)


@wp.kernel
def fuse_depth_kernel(
    # inputs
    depth: wp.array3d(dtype=wp.float32),
    rgb: wp.array4d(dtype=Any),
    rot: wp.array(dtype=wp.mat33),
    pos: wp.array(dtype=wp.vec3),
    lo: wp.vec3,
    hi: wp.vec3,
    offset: int,
    step: int,
    unit: wp.array(dtype=wp.float32),
    # outputs
    fused: wp.array2d(dtype=vec6),
):
    # `step` threads share a row, each taking the pixels j, j + step, ...: a whole row for one
    # thread on the CPU (amortises the per-thread cost); on CUDA a warp's lanes take adjacent
    # pixels on every pass (coalesced), and a few pixels a thread amortise its frame's transform
    # and the launch index's divisions
    f, v, j = wp.tid()
    W = depth.shape[2]
    M = rot[f]
    t = pos[f]
    col0 = column(M)
    ray0 = row_ray(M, v)
    for u in range(j, W, step):
        p = back_project(depth[f, v, u], ray0, col0, u, t)
        fused[f, offset + v * W + u] = pixel_row(p, rgb, f, v, u, unit, lo, hi)


@wp.kernel
def crop_xyz_depth_kernel(
    # inputs
    depth: wp.array3d(dtype=wp.float32),
    rot: wp.array(dtype=wp.mat33),
    pos: wp.array(dtype=wp.vec3),
    lo: wp.vec3,
    hi: wp.vec3,
    offset: int,
    step: int,
    # outputs
    xyz: wp.array2d(dtype=wp.vec3),
):
    # the fused cloud's xyz channels alone (what FPS reads), zero outside the box
    f, v, j = wp.tid()
    W = depth.shape[2]
    M = rot[f]
    t = pos[f]
    col0 = column(M)
    ray0 = row_ray(M, v)
    for u in range(j, W, step):
        p = back_project(depth[f, v, u], ray0, col0, u, t)
        xyz[f, offset + v * W + u] = wp.where(inside_box(p, lo, hi), p, wp.vec3(0.0))


@wp.kernel
def gather_depth_kernel(
    # inputs
    idx: wp.array2d(dtype=wp.int64),
    depth: wp.array3d(dtype=wp.float32),
    rgb: wp.array4d(dtype=Any),
    rot: wp.array(dtype=wp.mat33),
    pos: wp.array(dtype=wp.vec3),
    lo: wp.vec3,
    hi: wp.vec3,
    offset: int,
    unit: wp.array(dtype=wp.float32),
    # outputs
    out: wp.array2d(dtype=vec6),
):
    # back-project only the sampled pixels that belong to this camera
    f, i = wp.tid()
    W = depth.shape[2]
    g = int(idx[f, i]) - offset
    if g >= 0 and g < depth.shape[1] * W:
        v = g // W
        u = g - v * W
        M = rot[f]
        p = back_project(depth[f, v, u], row_ray(M, v), column(M), u, pos[f])
        out[f, i] = pixel_row(p, rgb, f, v, u, unit, lo, hi)


@wp.func
def cloud_xyz(pcd: wp.array3d(dtype=Any), b: int, i: int) -> wp.vec3:
    return wp.vec3(wp.float32(pcd[b, i, 3]), wp.float32(pcd[b, i, 4]), wp.float32(pcd[b, i, 5]))


@wp.func
def cloud_row(pcd: wp.array3d(dtype=Any), b: int, i: int, lo: wp.vec3, hi: wp.vec3) -> vec6:
    # a ready [r, g, b (0-255), x, y, z] row, colours scaled as the seed's `pcd[..., :3] / 255.0`
    s = wp.float32(255.0)
    return crop_row(cloud_xyz(pcd, b, i), wp.float32(pcd[b, i, 0]) / s, wp.float32(pcd[b, i, 1]) / s,
                    wp.float32(pcd[b, i, 2]) / s, lo, hi)


@wp.kernel
def fuse_points_kernel(
    # inputs
    pcd: wp.array3d(dtype=Any),
    lo: wp.vec3,
    hi: wp.vec3,
    offset: int,
    # outputs
    fused: wp.array2d(dtype=vec6),
):
    b, i = wp.tid()
    fused[b, offset + i] = cloud_row(pcd, b, i, lo, hi)


@wp.kernel
def crop_xyz_points_kernel(
    # inputs
    pcd: wp.array3d(dtype=Any),
    lo: wp.vec3,
    hi: wp.vec3,
    offset: int,
    # outputs
    xyz: wp.array2d(dtype=wp.vec3),
):
    b, i = wp.tid()
    p = cloud_xyz(pcd, b, i)
    xyz[b, offset + i] = wp.where(inside_box(p, lo, hi), p, wp.vec3(0.0))


@wp.kernel
def gather_points_kernel(
    # inputs
    idx: wp.array2d(dtype=wp.int64),
    pcd: wp.array3d(dtype=Any),
    lo: wp.vec3,
    hi: wp.vec3,
    offset: int,
    # outputs
    out: wp.array2d(dtype=vec6),
):
    f, i = wp.tid()
    g = int(idx[f, i]) - offset
    if g >= 0 and g < pcd.shape[1]:
        out[f, i] = cloud_row(pcd, f, g, lo, hi)


@wp.kernel
def gather_rows_kernel(
    # inputs
    idx: wp.array2d(dtype=wp.int64),  # (B, M) row indices, each below N
    src: wp.array2d(dtype=vec6),  # (B, N)
    # outputs
    out: wp.array2d(dtype=vec6),  # (B, M)
):
    b, i = wp.tid()
    out[b, i] = src[b, int(idx[b, i])]


# the overloads, declared up front and launched as such: a generic kernel's launch infers and
# looks up its argument types every time (twice the host time of a launch)
RGB_DTYPES = (wp.uint8, wp.float32)
FUSE_DEPTH = {t: wp.overload(fuse_depth_kernel, {"rgb": wp.array4d(dtype=t)}) for t in RGB_DTYPES}
GATHER_DEPTH = {t: wp.overload(gather_depth_kernel, {"rgb": wp.array4d(dtype=t)}) for t in RGB_DTYPES}
FUSE_POINTS = {t: wp.overload(fuse_points_kernel, {"pcd": wp.array3d(dtype=t)}) for t in RGB_DTYPES}
CROP_XYZ_POINTS = {t: wp.overload(crop_xyz_points_kernel, {"pcd": wp.array3d(dtype=t)}) for t in RGB_DTYPES}
GATHER_POINTS = {t: wp.overload(gather_points_kernel, {"pcd": wp.array3d(dtype=t)}) for t in RGB_DTYPES}


# pixels a CUDA thread takes from its row: enough to amortise the thread's launch-index
# divisions and its frame's transform, few enough to keep every SM busy; the value changes no
# bit of the output (see docs/design/torch-boundary.md). Read at each launch.
CUDA_PIXELS_PER_THREAD = 2


def row_threads(device, width: int) -> int:
    """Threads a row of ``width`` pixels is split over (the kernels' ``step``): one on the
    CPU, ``ceil(width / CUDA_PIXELS_PER_THREAD)`` on CUDA."""
    if wp.get_device(device).is_cpu:
        return 1
    per = max(1, int(CUDA_PIXELS_PER_THREAD))
    return max(1, (width + per - 1) // per)


def launch_depth_to_pcd(depth: wp.array, rot: wp.array, pos: wp.array, points: wp.array, device: wp.DeviceLike,
                        stream: Optional[wp.Stream] = None) -> None:
    """depth (B, H, W) float32, rot (B,) mat33, pos (B,) vec3 -> points (B, H, W) vec3."""
    B, H, W = depth.shape
    step = row_threads(device, W)
    replay.launch(
        depth_to_pcd_kernel, dim=(B, H, step), inputs=[depth, rot, pos, step], outputs=[points],
        device=device, stream=stream, block_dim=BLOCK_DIM,
    )


def launch_fuse_depth(depth: wp.array, rgb: wp.array, rot: wp.array, pos: wp.array, lo: wp.vec3, hi: wp.vec3,
                      offset: int, unit: wp.array, fused: wp.array, device: wp.DeviceLike,
                      stream: Optional[wp.Stream] = None) -> None:
    """One camera into columns [offset, offset + H*W) of fused (B, N) vec6.

    depth (B, H, W) float32; rgb (B, H, W, C>=3) uint8 or float32 on the 0-255 scale;
    unit (256,) float32 holds c / 255 (read for uint8 colours)."""
    B, H, W = depth.shape
    step = row_threads(device, W)
    replay.launch(FUSE_DEPTH[rgb.dtype], dim=(B, H, step),
                  inputs=[depth, rgb, rot, pos, lo, hi, offset, step, unit], outputs=[fused],
                  device=device, stream=stream, block_dim=BLOCK_DIM)


def launch_crop_xyz_depth(depth: wp.array, rot: wp.array, pos: wp.array, lo: wp.vec3, hi: wp.vec3, offset: int,
                          xyz: wp.array, device: wp.DeviceLike, stream: Optional[wp.Stream] = None) -> None:
    """One camera's cropped xyz into columns [offset, offset + H*W) of xyz (B, N) vec3."""
    B, H, W = depth.shape
    step = row_threads(device, W)
    replay.launch(crop_xyz_depth_kernel, dim=(B, H, step),
                  inputs=[depth, rot, pos, lo, hi, offset, step], outputs=[xyz],
                  device=device, stream=stream, block_dim=BLOCK_DIM)


def launch_gather_depth(idx: wp.array, depth: wp.array, rgb: wp.array, rot: wp.array, pos: wp.array, lo: wp.vec3,
                        hi: wp.vec3, offset: int, unit: wp.array, out: wp.array, device: wp.DeviceLike,
                        stream: Optional[wp.Stream] = None) -> None:
    """out[f, i] = the fused point idx[f, i] where it lies in this camera's columns
    [offset, offset + H*W); idx (B, M) int64, out (B, M) vec6."""
    replay.launch(GATHER_DEPTH[rgb.dtype], dim=idx.shape, inputs=[idx, depth, rgb, rot, pos, lo, hi, offset, unit],
                  outputs=[out], device=device, stream=stream, block_dim=BLOCK_DIM)


def launch_crop_xyz_points(pcd: wp.array, lo: wp.vec3, hi: wp.vec3, offset: int, xyz: wp.array, device: wp.DeviceLike,
                           stream: Optional[wp.Stream] = None) -> None:
    replay.launch(CROP_XYZ_POINTS[pcd.dtype], dim=pcd.shape[:2], inputs=[pcd, lo, hi, offset], outputs=[xyz],
                  device=device, stream=stream, block_dim=BLOCK_DIM)


def launch_gather_rows(idx: wp.array, src: wp.array, out: wp.array, device: wp.DeviceLike,
                       stream: Optional[wp.Stream] = None) -> None:
    """out[b, i] = src[b, idx[b, i]]: idx (B, M) int64 (each below N), src (B, N) and out (B, M)
    vec6, the six float32 channels of a point copied as they are (NaN included)."""
    replay.launch(gather_rows_kernel, dim=idx.shape, inputs=[idx, src], outputs=[out], device=device, stream=stream,
                  block_dim=BLOCK_DIM)


def launch_gather_points(idx: wp.array, pcd: wp.array, lo: wp.vec3, hi: wp.vec3, offset: int, out: wp.array,
                         device: wp.DeviceLike, stream: Optional[wp.Stream] = None) -> None:
    replay.launch(GATHER_POINTS[pcd.dtype], dim=idx.shape, inputs=[idx, pcd, lo, hi, offset], outputs=[out],
                  device=device, stream=stream, block_dim=BLOCK_DIM)


def launch_fuse_points(pcd: wp.array, lo: wp.vec3, hi: wp.vec3, offset: int, fused: wp.array, device: wp.DeviceLike,
                       stream: Optional[wp.Stream] = None) -> None:
    """A ready base-frame cloud pcd (B, M, 6) [r, g, b (0-255), x, y, z] into fused columns
    [offset, offset + M)."""
    replay.launch(
        FUSE_POINTS[pcd.dtype], dim=pcd.shape[:2], inputs=[pcd, lo, hi, offset], outputs=[fused],
        device=device, stream=stream, block_dim=BLOCK_DIM,
    )


# ---- vector-Jacobian products (the differentiable path, warp_obs/_autograd.py) ---------------
#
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
