"""Segmentation kernels: id -> id table lookups, per-(frame, id) bounding boxes, and decoding
palette colours back to ids. The lookups come in two forms: a dense table indexed by the id (one
load a pixel, for small non-negative ids) and a sorted list of the ids, binary-searched (any
int64 ids, memory proportional to the number of ids)."""

from typing import Any, Optional, Sequence

import warp as wp

from . import replay

BLOCK_DIM = 256

wp.set_module_options({"enable_backward": False, "block_dim": BLOCK_DIM})

# boxes start "empty": x_min/y_min above any pixel index, x_max/y_max below
EMPTY_MIN = wp.constant(2147483647)
EMPTY_MAX = wp.constant(-1)


@wp.kernel
def lookup_ids_kernel(
    # inputs
    ids: wp.array(dtype=Any),
    table: wp.array(dtype=wp.int64),
    # outputs
    out: wp.array(dtype=wp.int64),
):
    i = wp.tid()
    x = wp.int64(ids[i])
    r = wp.int64(-1)
    # ids outside the table (negative ones too) have no entry: -1, like ids the table lacks
    if x >= wp.int64(0) and x < wp.int64(table.shape[0]):
        r = table[int(x)]
    out[i] = r


@wp.func
def run_end(ids: wp.array3d(dtype=Any), f: int, y: int, u: int, u1: int) -> int:
    """The end (exclusive, at most ``u1``) of the run of equal ids that starts at ``ids[f, y, u]``."""
    x = ids[f, y, u]
    e = u + 1
    while e < u1:
        if ids[f, y, e] != x:
            break
        e += 1
    return e


@wp.func
def grow_box(boxes: wp.array3d(dtype=wp.int32), f: int, k: int, start: int, end: int, y: int):
    """Widen box ``k`` of frame ``f`` to hold the pixels ``start .. end - 1`` of row ``y``."""
    wp.atomic_min(boxes, f, k, 0, start)
    wp.atomic_min(boxes, f, k, 1, y)
    wp.atomic_max(boxes, f, k, 2, end - 1)
    wp.atomic_max(boxes, f, k, 3, y)


@wp.kernel
def bbox_kernel(
    # inputs
    ids: wp.array3d(dtype=Any),
    slot: wp.array(dtype=wp.int32),
    run: int,
    # outputs
    boxes: wp.array3d(dtype=wp.int32),
):
    # one thread scans `run` pixels of a row and issues one atomic set per run of equal ids,
    # so uniform regions cost a few atomics per row instead of four per pixel
    f, y, j = wp.tid()
    W = ids.shape[2]
    n = slot.shape[0]
    u0 = j * run
    u1 = wp.min(W, u0 + run)
    u = u0
    while u < u1:
        x = wp.int64(ids[f, y, u])
        start = u
        u = run_end(ids, f, y, u, u1)
        if x >= wp.int64(0) and x < wp.int64(n):
            k = slot[int(x)]
            if k >= 0:
                grow_box(boxes, f, k, start, u, y)


@wp.func
def sorted_index(keys: wp.array(dtype=wp.int64), x: wp.int64) -> int:
    """The index of ``x`` in ``keys`` (sorted, ascending, unique), or -1."""
    lo = int(0)
    hi = keys.shape[0]
    while lo < hi:
        mid = (lo + hi) // 2
        if keys[mid] < x:
            lo = mid + 1
        else:
            hi = mid
    r = int(-1)
    if lo < keys.shape[0]:  # nested: Warp's `and` evaluates both sides, keys[n] would be read
        if keys[lo] == x:
            r = lo
    return r


@wp.kernel
def lookup_sorted_ids_kernel(
    # inputs
    ids: wp.array(dtype=Any),
    keys: wp.array(dtype=wp.int64),
    values: wp.array(dtype=wp.int64),
    # outputs
    out: wp.array(dtype=wp.int64),
):
    i = wp.tid()
    k = sorted_index(keys, wp.int64(ids[i]))
    r = wp.int64(-1)
    if k >= 0:
        r = values[k]
    out[i] = r


@wp.kernel
def bbox_sorted_kernel(
    # inputs
    ids: wp.array3d(dtype=Any),
    keys: wp.array(dtype=wp.int64),
    slot: wp.array(dtype=wp.int32),
    run: int,
    # outputs
    boxes: wp.array3d(dtype=wp.int32),
):
    # bbox_kernel with the id's column found in sorted ``keys`` (slot[j]: column of keys[j]),
    # one search per run of equal ids
    f, y, j = wp.tid()
    W = ids.shape[2]
    u0 = j * run
    u1 = wp.min(W, u0 + run)
    u = u0
    while u < u1:
        x = wp.int64(ids[f, y, u])
        start = u
        u = run_end(ids, f, y, u, u1)
        i = sorted_index(keys, x)
        if i >= 0:
            grow_box(boxes, f, slot[i], start, u, y)


@wp.kernel
def nearest_palette_kernel(
    # inputs
    rgb: wp.array4d(dtype=wp.uint8),
    palette: wp.array2d(dtype=wp.int32),
    id_list: wp.array(dtype=wp.int64),
    # outputs
    ids: wp.array3d(dtype=wp.int64),
):
    # exact integer squared distance; ties go to the lowest palette index (torch argmin's rule)
    f, y, x = wp.tid()
    r = wp.int32(rgb[f, y, x, 0])
    g = wp.int32(rgb[f, y, x, 1])
    b = wp.int32(rgb[f, y, x, 2])
    best = int(2147483647)
    arg = int(0)
    for k in range(palette.shape[0]):
        dr = r - palette[k, 0]
        dg = g - palette[k, 1]
        db = b - palette[k, 2]
        d = dr * dr + dg * dg + db * db
        if d < best:
            best = d
            arg = k
    ids[f, y, x] = id_list[arg]


# the overloads, declared up front and launched as such (a generic launch infers its types)
ID_DTYPES = (wp.uint8, wp.int16, wp.int32, wp.int64)
LOOKUP_IDS = {t: wp.overload(lookup_ids_kernel, {"ids": wp.array(dtype=t)}) for t in ID_DTYPES}
BBOX = {t: wp.overload(bbox_kernel, {"ids": wp.array3d(dtype=t)}) for t in ID_DTYPES}
LOOKUP_SORTED_IDS = {t: wp.overload(lookup_sorted_ids_kernel, {"ids": wp.array(dtype=t)}) for t in ID_DTYPES}
BBOX_SORTED = {t: wp.overload(bbox_sorted_kernel, {"ids": wp.array3d(dtype=t)}) for t in ID_DTYPES}


def launch_lookup_ids(ids: wp.array, table: wp.array, out: wp.array, device: wp.DeviceLike,
                      stream: Optional[wp.Stream] = None) -> None:
    """out[i] = table[ids[i]], or -1 where ids[i] is outside the table. ids (N,) integer."""
    replay.launch(LOOKUP_IDS[ids.dtype], dim=ids.shape[0], inputs=[ids, table], outputs=[out],
                  device=device, stream=stream, block_dim=BLOCK_DIM)


def launch_bbox(ids: wp.array, slot: wp.array, boxes: Sequence[wp.array], device: wp.DeviceLike,
                stream: Optional[wp.Stream] = None) -> None:
    """ids (N, H, W) integer; slot (M,) int32 maps an id to its box column or -1;
    boxes (N, K, 4) int32, pre-filled with (EMPTY_MIN, EMPTY_MIN, EMPTY_MAX, EMPTY_MAX)."""
    N, H, W = ids.shape
    run = W if wp.get_device(device).is_cpu else 32
    replay.launch(BBOX[ids.dtype], dim=(N, H, (W + run - 1) // run), inputs=[ids, slot, run], outputs=[boxes],
                  device=device, stream=stream, block_dim=BLOCK_DIM)


def launch_lookup_sorted_ids(ids: wp.array, keys: wp.array, values: wp.array, out: wp.array, device: wp.DeviceLike,
                             stream: Optional[wp.Stream] = None) -> None:
    """out[i] = values[j] where keys[j] == ids[i], or -1 where ids[i] is not in keys. ids (N,)
    integer; keys (K,) int64 sorted ascending, unique; values (K,) int64."""
    replay.launch(LOOKUP_SORTED_IDS[ids.dtype], dim=ids.shape[0], inputs=[ids, keys, values], outputs=[out],
                  device=device, stream=stream, block_dim=BLOCK_DIM)


def launch_bbox_sorted(ids: wp.array, keys: wp.array, slot: wp.array, boxes: wp.array, device: wp.DeviceLike,
                       stream: Optional[wp.Stream] = None) -> None:
    """``launch_bbox`` for ids of any int64 value: keys (K,) int64 sorted ascending, unique;
    slot (K,) int32 the box column of keys[j]."""
    N, H, W = ids.shape
    run = W if wp.get_device(device).is_cpu else 32
    replay.launch(BBOX_SORTED[ids.dtype], dim=(N, H, (W + run - 1) // run), inputs=[ids, keys, slot, run],
                  outputs=[boxes], device=device, stream=stream, block_dim=BLOCK_DIM)


def launch_nearest_palette(rgb: wp.array, palette: wp.array, id_list: wp.array, ids: wp.array, device: wp.DeviceLike,
                           stream: Optional[wp.Stream] = None) -> None:
    """rgb (N, H, W, C>=3) uint8 -> ids (N, H, W) int64 = id_list[nearest palette row]."""
    replay.launch(nearest_palette_kernel, dim=ids.shape, inputs=[rgb, palette, id_list], outputs=[ids],
                  device=device, stream=stream, block_dim=BLOCK_DIM)
