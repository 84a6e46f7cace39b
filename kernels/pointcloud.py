"""Back-projection of depth images, and the fused, cropped [r, g, b, x, y, z] cloud.

Each camera of a frame batch is one launch over (frame, row, column) that writes straight
into its slice of the fused output, so no per-camera (B, H, W, 3) intermediate exists.
"""

from typing import Any, Optional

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
