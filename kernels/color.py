"""Decoded video planes -> the seed loaders' pixels, through tables that reproduce FFmpeg's
CPU conversions exactly.

RGB: swscale's yuv420p -> rgb24 (what ``frame.to_ndarray(format="rgb24")`` runs) takes each
pixel's chroma from its 2x2 block and computes R from (Y, V), B from (Y, U) and G from (Y, U, V).
The tables are read off one conversion of a frame holding every (Y, U, V): R[Y, V], B[Y, U]
(65,536 entries each) and, since G over Y takes only a few hundred distinct shapes across (U, V),
a class per (U, V) and G2[class, Y]. All fit in cache; the result equals swscale bit for bit.

Depth: the 10-bit luma code, P016 (NVDEC's output of a 10-bit stream, ``Y << 6``) or
yuv420p10le, maps through the 1,024-entry table dequantize_depth(gray16le(code))
(``warp_obs.behavior.video.tables.gray16_table``).

Kernels read only the pixels the nearest-exact resize keeps (``rows``, ``cols``), straight from
the decoder's surfaces in GPU memory (NVDEC), a launch converting up to ``FRAMES_A_LAUNCH``
frames whose planes lie at addresses of their own. CPU decoding for a GPU picks those pixels' Y, U and
V from the planes in the decoding thread (far less work there than swscale's full-frame
conversion and a pick) and converts them on the GPU with ``yuv_pick_rgb``.
"""

from typing import Optional, Sequence

import warp as wp

from . import replay

BLOCK_DIM = 256

wp.set_module_options({"enable_backward": False, "block_dim": BLOCK_DIM})

@wp.func
def yuv_to_rgb(
    y: int, u: int, v: int,
    lut_r: wp.array(dtype=wp.uint8), lut_b: wp.array(dtype=wp.uint8),
    g_class: wp.array(dtype=wp.int32), lut_g: wp.array(dtype=wp.uint8),
):
    r = lut_r[y * 256 + v]
    b = lut_b[y * 256 + u]
    g = lut_g[g_class[u * 256 + v] * 256 + y]
    return wp.vec3ub(r, g, b)


@wp.kernel
def yuv_pick_rgb_kernel(
    # inputs: the kept pixels' (Y, U, V) (n, 3, H, W); frames whose flag is 1 hold RGB already
    yuv: wp.array4d(dtype=wp.uint8),
    is_rgb: wp.array(dtype=wp.int32),
    lut_r: wp.array(dtype=wp.uint8),
    lut_b: wp.array(dtype=wp.uint8),
    g_class: wp.array(dtype=wp.int32),
    lut_g: wp.array(dtype=wp.uint8),
    # outputs
    rgb: wp.array4d(dtype=wp.uint8),  # (n, 3, H, W)
):
    f, i, j = wp.tid()
    a = yuv[f, 0, i, j]
    b = yuv[f, 1, i, j]
    c = yuv[f, 2, i, j]
    if is_rgb[f] != 0:
        rgb[f, 0, i, j] = a
        rgb[f, 1, i, j] = b
        rgb[f, 2, i, j] = c
        return
    col = yuv_to_rgb(int(a), int(b), int(c), lut_r, lut_b, g_class, lut_g)
    rgb[f, 0, i, j] = col[0]
    rgb[f, 1, i, j] = col[1]
    rgb[f, 2, i, j] = col[2]


# frames a surface-batch launch converts: their planes' addresses travel in the launch's
# parameters (a vector of this length), so a batch needs no host-to-device copy of them
FRAMES_A_LAUNCH = 32
frame_ptrs = wp.types.vector(length=FRAMES_A_LAUNCH, dtype=wp.uint64)


@wp.kernel
def nv12_frames_pick_rgb_kernel(
    # inputs: up to FRAMES_A_LAUNCH decoded NV12 frames, each its luma and chroma planes'
    # addresses; the row pitch in bytes and the height are the batch's
    y_ptrs: frame_ptrs,
    uv_ptrs: frame_ptrs,
    pitch: int,
    height: int,
    rows: wp.array(dtype=wp.int32),
    cols: wp.array(dtype=wp.int32),
    lut_r: wp.array(dtype=wp.uint8),
    lut_b: wp.array(dtype=wp.uint8),
    g_class: wp.array(dtype=wp.int32),
    lut_g: wp.array(dtype=wp.uint8),
    first: int,
    # outputs
    rgb: wp.array4d(dtype=wp.uint8),  # (n, 3, H, W): frames first.. written
):
    f, i, j = wp.tid()
    y_plane = wp.array(ptr=y_ptrs[f], shape=(height, pitch), dtype=wp.uint8)
    uv_plane = wp.array(ptr=uv_ptrs[f], shape=((height + 1) // 2, pitch), dtype=wp.uint8)
    r = rows[i]
    c = cols[j]
    half = (c // 2) * 2
    col = yuv_to_rgb(int(y_plane[r, c]), int(uv_plane[r // 2, half]), int(uv_plane[r // 2, half + 1]),
                     lut_r, lut_b, g_class, lut_g)
    rgb[first + f, 0, i, j] = col[0]
    rgb[first + f, 1, i, j] = col[1]
    rgb[first + f, 2, i, j] = col[2]


@wp.kernel
def p016_frames_pick_depth_kernel(
    # inputs: up to FRAMES_A_LAUNCH frames' 16-bit luma planes (P016 of a 10-bit stream holds
    # the code << 6), their addresses; the row pitch in samples and the height are the batch's
    y_ptrs: frame_ptrs,
    pitch: int,
    height: int,
    rows: wp.array(dtype=wp.int32),
    cols: wp.array(dtype=wp.int32),
    shift: int,
    table: wp.array(dtype=wp.float32),
    first: int,
    # outputs
    depth: wp.array3d(dtype=wp.float32),  # (n, H, W): frames first.. written
):
    f, i, j = wp.tid()
    y_plane = wp.array(ptr=y_ptrs[f], shape=(height, pitch), dtype=wp.uint16)
    code = int(y_plane[rows[i], cols[j]]) >> shift
    depth[first + f, i, j] = table[wp.min(code, table.shape[0] - 1)]


def _ptr_vector(ptrs: Sequence[int]):
    if not 0 < len(ptrs) <= FRAMES_A_LAUNCH:
        raise ValueError(f"a launch converts 1 to {FRAMES_A_LAUNCH} frames, got {len(ptrs)}")
    return frame_ptrs(*(list(ptrs) + [0] * (FRAMES_A_LAUNCH - len(ptrs))))


def launch_nv12_frames_pick_rgb(y_ptrs: Sequence[int], uv_ptrs: Sequence[int], pitch: int, height: int,
                                rows: wp.array, cols: wp.array, luts: Sequence[wp.array], first: int, rgb: wp.array,
                                device: wp.DeviceLike, stream: Optional[wp.Stream] = None) -> None:
    """Up to FRAMES_A_LAUNCH NV12 frames (their planes' addresses, ``pitch`` bytes a row,
    ``height`` rows of luma) -> rgb[first:first + n] (n, 3, len(rows), len(cols)) uint8."""
    replay.launch(nv12_frames_pick_rgb_kernel, dim=(len(y_ptrs), rows.shape[0], cols.shape[0]),
                  inputs=[_ptr_vector(y_ptrs), _ptr_vector(uv_ptrs), int(pitch), int(height), rows, cols, *luts,
                          int(first)],
                  outputs=[rgb], device=device, stream=stream, block_dim=BLOCK_DIM)


def launch_p016_frames_pick_depth(y_ptrs: Sequence[int], pitch: int, height: int, rows: wp.array, cols: wp.array,
                                  shift: int, table: wp.array, first: int, depth: wp.array, device: wp.DeviceLike,
                                  stream: Optional[wp.Stream] = None) -> None:
    """Up to FRAMES_A_LAUNCH frames' 16-bit luma planes (addresses, ``pitch`` samples a row,
    ``height`` rows) -> depth[first:first + n] (n, len(rows), len(cols)) float32 through
    ``table`` after ``>> shift``."""
    replay.launch(p016_frames_pick_depth_kernel, dim=(len(y_ptrs), rows.shape[0], cols.shape[0]),
                  inputs=[_ptr_vector(y_ptrs), int(pitch), int(height), rows, cols, int(shift), table, int(first)],
                  outputs=[depth], device=device, stream=stream, block_dim=BLOCK_DIM)


def launch_yuv_pick_rgb(yuv: wp.array, is_rgb: wp.array, luts: Sequence[wp.array], rgb: wp.array,
                        device: wp.DeviceLike, stream: Optional[wp.Stream] = None) -> None:
    """Picked (Y, U, V) frames (n, 3, H, W) uint8 -> rgb (n, 3, H, W) uint8; frames flagged in
    ``is_rgb`` (n,) int32 are copied as they are."""
    n, _, h, w = yuv.shape
    replay.launch(yuv_pick_rgb_kernel, dim=(n, h, w), inputs=[yuv, is_rgb, *luts], outputs=[rgb], device=device,
                  stream=stream, block_dim=BLOCK_DIM)
