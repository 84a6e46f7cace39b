"""Instance / semantic segmentation and per-frame bounding boxes on Warp kernels."""

from __future__ import annotations

from typing import Dict, List, NamedTuple, Optional, Sequence, Tuple

import numpy as np
import torch

from . import _torch as tb
from .kernels import segmentation as kseg
from .semantics import semantic_class_name_to_id

_ID_DTYPES = (torch.uint8, torch.int16, torch.int32, torch.int64)


def generate_yuv_palette(num_ids: int) -> np.ndarray:
    """``num_ids`` equidistant colours on a Y x U x V grid (Y in [16, 235], U, V in [16, 240]),
    Y slowest, truncated to ``num_ids`` rows. Returns (num_ids, 3) uint8, as the seed; the
    videos store these values as RGB."""
    if int(num_ids) != num_ids or num_ids < 0:
        raise ValueError(f"num_ids: expected a non-negative integer, got {num_ids}")
    num_ids = int(num_ids)
    if num_ids == 0:
        return np.zeros((0, 3), dtype=np.uint8)
    steps = int(np.ceil(num_ids ** (1 / 3)))
    y = np.linspace(16, 235, steps)
    uv = np.linspace(16, 240, steps)
    grid = np.stack(np.meshgrid(y, uv, uv, indexing="ij"), -1).reshape(-1, 3)
    return grid[:num_ids].astype(np.uint8)


def _ids_tensor(name: str, obs) -> torch.Tensor:
    tb.check_tensor(name, obs, integer=True)
    if obs.dtype not in _ID_DTYPES:
        obs = obs.to(torch.int64)
    return obs


def _unique_ids(unique_ins_ids) -> List[int]:
    if isinstance(unique_ins_ids, torch.Tensor) or isinstance(unique_ins_ids, np.ndarray):
        unique_ins_ids = unique_ins_ids.tolist()
    ids = [int(i) for i in unique_ins_ids]
    if not ids:
        raise ValueError("unique_ins_ids: expected at least one id")
    # any integer an int64 holds: the lookups below never size anything by an id's value
    lo, hi = min(ids), max(ids)
    if lo < -2**63 or hi >= 2**63:
        raise ValueError(f"unique_ins_ids: expected ids in the int64 range, got {lo if lo < -2**63 else hi}")
    return ids


# Id lookups take one of two forms, chosen by this rule: a dense table indexed by the id (one
# load a pixel) while every listed id is non-negative and the largest is below
# max(DENSE_MIN_ENTRIES, pixels // 8), so the table (8 bytes an entry) takes at most 512 KiB or a
# byte a pixel, whichever is more; otherwise (ids near 2**40, negative ids, any int64) the sorted
# ids, binary-searched for each run of pixels, in memory proportional to the number of ids.
# Both give -1 for an id that is not listed; the dense table is the same one as before for
# small ids, so their results do not depend on the form.
DENSE_MIN_ENTRIES = 1 << 16


def _dense(ids: Sequence[int], pixels: int) -> bool:
    return min(ids) >= 0 and max(ids) < max(DENSE_MIN_ENTRIES, pixels // 8)


def _lookup(name: str, obs: torch.Tensor, values: Dict[int, int], ids: Sequence[int]) -> torch.Tensor:
    """out = values[obs] (int64), -1 for ids not in ``values``; ``ids`` (the listed ids, a
    superset of values' keys) choose the form (see DENSE_MIN_ENTRIES)."""
    if _dense(ids, obs.numel()):
        table = np.full(max(ids) + 1, -1, dtype=np.int64)
        for k, v in values.items():
            table[k] = v
        return _apply_table(name, obs, table)
    flat = obs.reshape(-1)
    out = torch.full(flat.shape, -1, dtype=torch.int64, device=obs.device)
    if flat.numel() and values:
        keys = np.array(sorted(values), dtype=np.int64)
        vals = np.array([values[k] for k in keys.tolist()], dtype=np.int64)
        keys_t, vals_t = tb.device_copy(keys, obs.device), tb.device_copy(vals, obs.device)
        kseg.launch_lookup_sorted_ids(tb.as_warp(flat, name=name), tb.as_warp(keys_t), tb.as_warp(vals_t),
                                      tb.as_warp(out), tb.wp_device(obs.device), tb.wp_stream(obs.device))
    return out.reshape(obs.shape)


def _apply_table(name: str, obs: torch.Tensor, table: np.ndarray) -> torch.Tensor:
    """out = table[obs] (int64), -1 for ids outside the table. One kernel over all pixels."""
    flat = obs.reshape(-1)
    out = torch.empty(flat.shape, dtype=torch.int64, device=obs.device)
    if flat.numel():
        table_t = tb.device_copy(table, obs.device)
        kseg.launch_lookup_ids(tb.as_warp(flat, name=name), tb.as_warp(table_t), tb.as_warp(out),
                               tb.wp_device(obs.device), tb.wp_stream(obs.device))
    return out.reshape(obs.shape)


def _object_name(prim_path: str, instance_id) -> str:
    parts = prim_path.split("/")
    if len(parts) < 4:
        raise ValueError(
            f"instance_id_mapping[{instance_id}]: expected a prim path /World/<scene>/<object>/..., got {prim_path!r}"
        )
    return parts[3]


def instance_id_to_instance(
    obs: torch.Tensor, instance_id_mapping: Dict[int, str], unique_ins_ids: Sequence[int]
) -> Tuple[torch.Tensor, Dict[int, str]]:
    """Merge the visual meshes of each object into one instance id.

    Parameters
    ----------
    obs : torch.Tensor, (N, H, W) integer
        instance_id segmentation (one id per visual mesh).
    instance_id_mapping : dict {instance_id: prim path}
        e.g. ``/World/scene_0/apple_abcdef_0/visual_mesh_0``; ``split("/")[3]`` names the object.
    unique_ins_ids : sequence of int
        The ids this camera saw (``{camera}::unique_ins_ids``).

    Returns
    -------
    instance_seg : torch.Tensor, (N, H, W) int64 on obs's device
        0 background, 1 unlabelled, 2.. objects; -1 for ids outside ``unique_ins_ids``
        (where the seed raises IndexError or wraps a negative id around). Ids are any int64
        values, negative ones and ones near 2**63 included: memory follows the number of ids,
        not their size.
    instance_mapping : dict {instance id: object name}
        Objects are numbered in sorted name order, the same in every process (the seed's
        numbering follows a Python set's order).
    """
    obs = _ids_tensor("obs", obs)
    ids = _unique_ids(unique_ins_ids)
    keep = set(ids)
    id_to_name = {int(k): _object_name(v, k) for k, v in instance_id_mapping.items()
                  if int(k) in keep and int(k) not in (0, 1)}
    instance_mapping = {0: "background", 1: "unlabelled"}
    instance_mapping.update({k + 2: name for k, name in enumerate(sorted(set(id_to_name.values())))})
    name_to_instance = {v: k for k, v in instance_mapping.items()}
    id_to_name.update({0: "background", 1: "unlabelled"})
    values = {}
    for i in ids:
        if i not in id_to_name:
            raise KeyError(f"instance_id_mapping: no entry for instance id {i} listed in unique_ins_ids")
        values[i] = name_to_instance[id_to_name[i]]
    return _lookup("obs", obs, values, ids), instance_mapping


def _semantic_name(name: str) -> str:
    # instance names are category_model_id; the robot is the one instance with "robot" in it
    return "agent" if "robot" in name else name.rsplit("_", 2)[0]


def instance_to_semantic(
    obs: torch.Tensor, instance_mapping: Dict[int, str], unique_ins_ids: Sequence[int], is_instance_id: bool = True
) -> torch.Tensor:
    """Semantic segmentation from instance (or instance_id) segmentation.

    Parameters
    ----------
    obs : torch.Tensor, (N, H, W) integer
    instance_mapping : dict {id: name}
        Prim paths when ``is_instance_id`` (the object name is ``split("/")[3]``), else
        instance names ``category_model_id``.
    unique_ins_ids : sequence of int
    is_instance_id : bool

    Returns
    -------
    torch.Tensor, (N, H, W) int64: ``semantic_class_name_to_id()[category]`` per pixel
    ("agent" for names containing "robot"). As in the seed, ids 0 and 1 and ids without a
    mapping entry give -1, as do ids outside ``unique_ins_ids``. Ids are any int64 values, as
    in ``instance_id_to_instance``.
    """
    obs = _ids_tensor("obs", obs)
    ids = _unique_ids(unique_ins_ids)
    keep = set(ids)
    names = {int(k): v for k, v in instance_mapping.items() if int(k) in keep and int(k) not in (0, 1)}
    if is_instance_id:
        names = {k: _object_name(v, k) for k, v in names.items()}
    class_ids = semantic_class_name_to_id()
    values = {k: class_ids[_semantic_name(v)] for k, v in names.items()}
    return _lookup("obs", obs, values, ids)


class BBoxes(NamedTuple):
    """Per-frame boxes of ``ids``: boxes[n, k] = (x_min, y_min, x_max, y_max), inclusive pixel
    indices, valid where valid[n, k] (id k present in frame n)."""

    boxes: torch.Tensor  # (N, K, 4) int32
    valid: torch.Tensor  # (N, K) bool
    ids: torch.Tensor  # (K,) int64


def _valid_bbox_ids(instance_mapping, unique_ins_ids) -> List[int]:
    keep = set(_unique_ids(unique_ins_ids))
    return [int(i) for i in instance_mapping if int(i) in keep]


def instance_to_bbox_tensor(
    obs: torch.Tensor, instance_mapping: Dict[int, str], unique_ins_ids: Sequence[int]
) -> BBoxes:
    """Bounding boxes of every id in ``instance_mapping`` that is in ``unique_ins_ids`` (in
    mapping order), in every frame, as tensors on obs's device with no host synchronisation:
    one pass over all pixels with atomic min/max per (frame, id)."""
    obs = _ids_tensor("obs", obs)
    if obs.dim() == 2:
        obs = obs.unsqueeze(0)
    if obs.dim() != 3:
        raise ValueError(f"obs: expected shape (N, H, W) or (H, W), got {tuple(obs.shape)}")
    valid_ids = _valid_bbox_ids(instance_mapping, unique_ins_ids)
    N, K, device = obs.shape[0], len(valid_ids), obs.device
    boxes = torch.empty((N, K, 4), dtype=torch.int32, device=device)
    boxes[..., :2] = int(kseg.EMPTY_MIN)
    boxes[..., 2:] = int(kseg.EMPTY_MAX)
    ids_t = torch.tensor(valid_ids, dtype=torch.int64).to(device, non_blocking=True)
    if K and obs.numel() and _dense(valid_ids, obs.numel()):  # the lookup's rule, DENSE_MIN_ENTRIES
        slot = np.full(max(valid_ids) + 1, -1, dtype=np.int32)
        slot[valid_ids] = np.arange(K, dtype=np.int32)
        slot_t = torch.from_numpy(slot).to(device, non_blocking=True)
        kseg.launch_bbox(tb.as_warp(obs, name="obs"), tb.as_warp(slot_t), tb.as_warp(boxes),
                         tb.wp_device(device), tb.wp_stream(device))
    elif K and obs.numel():
        order = np.argsort(np.array(valid_ids, dtype=np.int64), kind="stable")
        keys_t = torch.from_numpy(np.array(valid_ids, dtype=np.int64)[order]).to(device, non_blocking=True)
        slot_t = torch.from_numpy(order.astype(np.int32)).to(device, non_blocking=True)
        kseg.launch_bbox_sorted(tb.as_warp(obs, name="obs"), tb.as_warp(keys_t), tb.as_warp(slot_t),
                                tb.as_warp(boxes), tb.wp_device(device), tb.wp_stream(device))
    return BBoxes(boxes, boxes[..., 2] >= 0, ids_t)


def instance_to_bbox(
    obs: torch.Tensor, instance_mapping: Dict[int, str], unique_ins_ids: Sequence[int]
) -> List[List[Tuple[int, int, int, int, int]]]:
    """Per-frame bounding boxes, the seed's format.

    Parameters
    ----------
    obs : torch.Tensor, (N, H, W) or (H, W) integer instance ids
    instance_mapping : dict {id: name}; boxes are made for its ids that are in unique_ins_ids
    unique_ins_ids : sequence of int

    Returns
    -------
    N lists of (x_min, y_min, x_max, y_max, instance_id), ids in ``instance_mapping`` order,
    only ids present in that frame. See ``instance_to_bbox_tensor`` for the sync-free form.
    """
    res = instance_to_bbox_tensor(obs, instance_mapping, unique_ins_ids)
    N, K = res.valid.shape
    rows = torch.cat([res.boxes.to(torch.int64), res.ids.view(1, K, 1).expand(N, K, 1)], -1)
    # one device -> host copy, then plain Python ints (tolist is far cheaper than per-item int())
    rows, valid = rows.cpu().tolist(), res.valid.cpu().tolist()
    return [[tuple(r) for r, ok in zip(frame, ok_row) if ok] for frame, ok_row in zip(rows, valid)]


def palette_to_ids(rgb: torch.Tensor, id_list: Sequence[int], palette: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Decode segmentation colours: each pixel gets ``id_list[i]`` of its nearest palette
    colour (exact integer distance, lowest index on ties), one Warp kernel.

    Parameters
    ----------
    rgb : torch.Tensor, (N, H, W, C>=3) uint8 (a channel-strided view is fine)
    id_list : sequence or tensor of int, (K,)
    palette : (K, 3) uint8, default ``generate_yuv_palette(K)``

    Returns
    -------
    torch.Tensor, (N, H, W) int64 on rgb's device
    """
    tb.check_tensor("rgb", rgb, ndim=4, dtypes=(torch.uint8,))
    if rgb.shape[-1] < 3:
        raise ValueError(f"rgb: expected at least 3 channels, got shape {tuple(rgb.shape)}")
    device = rgb.device
    id_t = torch.as_tensor(id_list).to(device=device, dtype=torch.int64).reshape(-1)
    if id_t.numel() == 0:
        raise ValueError("id_list: expected at least one id")
    if palette is None:
        palette = generate_yuv_palette(id_t.numel())
    pal = torch.as_tensor(np.asarray(palette)).to(device=device, dtype=torch.int32).reshape(-1, 3)
    if pal.shape[0] != id_t.numel():
        raise ValueError(f"palette: expected {id_t.numel()} rows (one per id), got {pal.shape[0]}")
    ids = torch.empty(rgb.shape[:3], dtype=torch.int64, device=device)
    if ids.numel():
        kseg.launch_nearest_palette(tb.as_warp(rgb, name="rgb"), tb.as_warp(pal), tb.as_warp(id_t),
                                    tb.as_warp(ids), tb.wp_device(device), tb.wp_stream(device))
    return ids
