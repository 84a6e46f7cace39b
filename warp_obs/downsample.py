"""farthest_point_sampling and downsample_pcd on Warp kernels."""

from __future__ import annotations

import contextlib
import math
import warnings
from typing import Callable, Optional, Tuple

import torch
import warp as wp

from . import _autograd
from . import _plans
from . import _torch as tb
from .kernels import pointcloud as kpc
from .kernels.fps import block as kblock
from .kernels.fps import common as kfps
from .kernels.fps import grid as kgrid
from .kernels.fps import lane as klane
from .kernels.fps import plan as kplan
from .kernels.fps import rounds as krounds
from .kernels.fps.plan import FpsPlan
from .kernels import replay
from .kernels import sampling as ksamp


def _seed(seed: Optional[int]) -> int:
    if seed is None:
        # from torch's CPU generator: honours torch.manual_seed, never touches the device
        return int(torch.randint(0, 2**32 - 1, (1,), dtype=torch.int64).item())
    if int(seed) != seed:
        raise TypeError(f"seed: expected an integer or None, got {seed!r}")
    return int(seed) % (2**32)


# The most points a sample may have: Warp's arrays hold 32-bit byte strides (which wrap
# around silently past 2**31 - 1), so the (B, num_points, 6) float32 clouds the kernels write
# are addressable up to this many rows each.
_MAX_NUM_POINTS = (2**31 - 1) // (6 * 4)


def check_num_points(num_points: int, name: str = "num_points") -> int:
    try:
        count = int(num_points)
        valid = not isinstance(num_points, (bool, str)) and count == num_points and count >= 1
    except (TypeError, ValueError, OverflowError):  # None, inf, NaN, an object
        valid = False
    if not valid:
        raise ValueError(f"{name}: expected a positive integer, got {num_points!r}")
    if count > _MAX_NUM_POINTS:
        raise ValueError(f"{name}: expected at most {_MAX_NUM_POINTS} points (the largest (num_points, 6) float32 "
                         f"cloud a Warp kernel can address: 32-bit byte strides), got {count}")
    return count


def _starts(B: int, N: int, random_start: bool, seed: int, device) -> torch.Tensor:
    start = torch.zeros(B, dtype=torch.int64, device=device)
    if random_start and B:
        ksamp.launch_random_start(seed, N, tb.as_warp(start), tb.wp_device(device), tb.wp_stream(device))
    return start


def fps_plan(B: int, N: int, device: torch.device) -> FpsPlan:
    """The FPS kernel and launch parameters for B clouds of N points on ``device``
    (``kernels/fps/plan.py``)."""
    return kplan.plan(tb.wp_device(device), B, N)


def run_fps(xyz: torch.Tensor, num_points: int, start: torch.Tensor,
            plan: Optional[FpsPlan] = None) -> Tuple[torch.Tensor, torch.Tensor]:
    """FPS with no argument checks, for the tuner, benchmarks and tests.

    xyz (B, N, 3) float32, start (B,) int64 -> (idx (B, M) int64, running distance of each pick
    (B, M) float32, INF for the start). ``plan``: ``fps_plan``'s unless given.
    """
    B, N, _ = xyz.shape
    xyz = xyz.contiguous()
    plan = plan or fps_plan(B, N, xyz.device)
    idx = torch.empty((B, num_points), dtype=torch.int64, device=xyz.device)
    picked = torch.empty((B, num_points), dtype=torch.float32, device=xyz.device)
    if plan.split:
        ran = _fps_grid(xyz, num_points, start, plan, idx, picked)
        if ran:
            return idx, picked
        if ran is False:
            warnings.warn(f"FPS: the {plan.blocks} blocks a cloud were not resident together on {xyz.device}; "
                          "ran again with one block a cloud", RuntimeWarning, stacklevel=3)
        plan = kplan.CPU_PLAN if xyz.device.type == "cpu" else kplan.CUDA_PLAN
    _fps_bucketed(xyz, num_points, start, plan, idx, picked)
    return idx, picked


# per CUDA device, the most blocks a grid launch had that ran through (blocks all resident)
_grid_verified: dict = {}


def _fps_grid(xyz, num_points, start, plan, idx, picked) -> Optional[bool]:
    """The grid or rounds kernel (several blocks a cloud). True: done; False: a block gave up
    waiting for the others; None: not run, because a CUDA graph is being captured and this device
    has not yet run a grid this wide outside one (the check reads a flag back, which a capture
    forbids)."""
    B, N, _ = xyz.shape
    device = xyz.device
    capturing = device.type == "cuda" and torch.cuda.is_current_stream_capturing()
    if capturing and _grid_verified.get(str(device), 0) < B * plan.blocks:
        return None
    wdev, stream = tb.wp_device(device), tb.wp_stream(device)
    pd = torch.empty((B, N, 4), dtype=torch.float32, device=device)
    rounds = plan.kernel == "rounds"
    words = krounds.WORDS if rounds else 1
    slots = torch.empty((2, B, plan.blocks * words), dtype=torch.int64, device=device)
    for buf, value in enumerate(kfps.SLOT_INIT):
        slots[buf] = value
    failed = torch.zeros(1, dtype=torch.int32, device=device)
    pd_wp = tb.as_warp(pd, dtype=wp.vec4)
    kgrid.launch_init(tb.as_warp(xyz, dtype=wp.vec3), pd_wp, wdev, stream)
    out = (tb.as_warp(idx), tb.as_warp(picked), wdev, stream)
    if rounds:
        state = torch.zeros((B, plan.blocks, 2), dtype=torch.int32, device=device)
        # per-block scratch rows: the round's entrants and its picks (no initial value)
        stage, picks = (tb.as_warp(torch.empty((*s, 4), dtype=torch.int64, device=device), dtype=krounds.SCRATCH_DTYPE)
                        for s in krounds.scratch_shapes(B, plan.blocks, wdev))
        args = (tb.as_warp(start), pd_wp, tb.as_warp(slots), tb.as_warp(state), tb.as_warp(failed), stage, picks,
                *out)
        if plan.step_launches:
            # a round a launch until every pick is made (at least one a round); the host reads
            # the progress back each time, which only the tests' step launches do
            for _ in range(num_points):
                krounds.launch_fps_rounds(*args, max_rounds=1)
                if int(state[..., 0].min()) >= num_points or failed.item():
                    break
        else:
            krounds.launch_fps_rounds(*args)
    else:
        args = (tb.as_warp(start), pd_wp, tb.as_warp(slots), tb.as_warp(failed), *out)
        if plan.step_launches:
            for i in range(num_points):
                kgrid.launch_fps_grid(*args, step_begin=i, step_end=i + 1, resident=plan.resident)
        else:
            kgrid.launch_fps_grid(*args, resident=plan.resident)
    if capturing:
        return True
    # one small read back: a grid whose blocks could not all be resident must not pass silently
    ok = not bool(failed.item())
    if ok and not plan.step_launches:
        _grid_verified[str(device)] = max(_grid_verified.get(str(device), 0), B * plan.blocks)
    return ok


def _fps_bucketed(xyz, num_points, start, plan, idx, picked) -> None:
    """The lane or block kernel: clouds Morton-sorted and cut into buckets, one block a cloud."""
    B, N, _ = xyz.shape
    device = xyz.device
    wdev, stream = tb.wp_device(device), tb.wp_stream(device)
    nb = math.ceil(N / plan.bucket)
    ns = math.ceil(nb / plan.group)
    i32 = dict(dtype=torch.int32, device=device)
    f32 = dict(dtype=torch.float32, device=device)
    i64 = dict(dtype=torch.int64, device=device)

    def vec3(*shape):
        return tb.as_warp(torch.empty((*shape, 3), **f32), dtype=wp.vec3)

    def new(*shape, fill=None, **kind):
        t = torch.empty(shape, **kind) if fill is None else torch.full(shape, fill, **kind)
        return tb.as_warp(t)

    block = plan.kernel == "block"
    state = kfps.FpsState(
        codes=new(2 * B * N, **i32), local=new(2 * B * N, **i32),
        segments=tb.as_warp(torch.arange(0, (B + 1) * N, N, **i32)), lo=vec3(B), hi=vec3(B),
        pd=tb.as_warp(torch.empty((B, N, 4), **f32), dtype=wp.vec4), orig=new(B, N, **i32), inv=new(B, N, **i32),
        start=new(B, **i32), box_lo=vec3(B, nb), box_hi=vec3(B, nb), sbox_lo=vec3(B, ns), sbox_hi=vec3(B, ns),
        bkey=new(B, nb, **i64), skey=new(B, ns, **i64),
        bmax=None if block else new(B, nb, **f32), smax=None if block else new(B, ns, **f32),
        stamp=new(B, ns, fill=-1, **i32) if block else None, todo=new(B, nb, **i32) if block else None,
    )
    xyz_wp = tb.as_warp(xyz, dtype=wp.vec3)
    kfps.launch_sort(xyz_wp, tb.as_warp(start), state, wdev, stream)
    kfps.launch_bucket_bounds(state, plan.bucket, plan.group, wdev, stream)
    out = (tb.as_warp(idx), tb.as_warp(picked), wdev, stream)
    if block:
        kblock.launch_fps_block(state, xyz_wp, num_points, plan.bucket, plan.group, plan.chunk, *out)
    else:
        klane.launch_fps(state, num_points, plan.bucket, plan.group, *out)


def farthest_point_sampling(
    xyz: torch.Tensor, num_points: int, *, random_start: bool = True, seed: Optional[int] = None
) -> torch.Tensor:
    """Exact greedy farthest point sampling of every cloud in one launch.

    After the start, each step takes the point with the largest squared distance to the chosen
    set; ties go to the lowest index, so CPU and CUDA return the same indices. The kernel is
    chosen from B, N and the device (``fps_plan``): on CUDA a batch that fills the GPU runs a
    block a cloud, and a few large clouds (one observation of a policy) are each split over
    several blocks.

    Parameters
    ----------
    xyz : torch.Tensor, (B, N, 3) floating (computed in float32)
    num_points : int, 1 <= num_points <= N
    random_start : bool
        False starts every cloud at index 0 (as torch_cluster); True draws the start per cloud.
    seed : int, optional
        Makes the random starts reproducible (default: drawn from torch's CPU generator).

    Returns
    -------
    torch.Tensor, (B, num_points) int64, indices local to each cloud, distinct.
    """
    tb.check_tensor("xyz", xyz, ndim=3, floating=True, last_dim=3)
    num_points = check_num_points(num_points)
    B, N, _ = xyz.shape
    if num_points > N:
        raise ValueError(f"num_points: expected at most N = {N} points (downsample_pcd pads), got {num_points}")
    xyz = xyz.float()
    start = _starts(B, N, random_start, _seed(seed), xyz.device)
    return run_fps(xyz, num_points, start)[0]


def downsample_pcd(
    color_pcd: torch.Tensor, num_points: int, use_fps: bool = True, *,
    random_start: bool = True, seed: Optional[int] = None,
) -> Tuple[torch.Tensor, torch.Tensor]:
    """Downsample clouds by farthest point sampling or uniform sampling without replacement.

    Parameters
    ----------
    color_pcd : torch.Tensor, ([B], [T], N, C>=6), [r, g, b, x, y, z, ...]; xyz are channels 3:6
    num_points : int
    use_fps : bool
    random_start, seed : keyword-only, see ``farthest_point_sampling``; ``seed`` also fixes the
        random sample and the padding draws.

    Returns
    -------
    points : torch.Tensor, (B, [T], num_points, C), same dtype and device
    idx : torch.Tensor, (B*T, num_points) int64
        With N <= num_points: all N points in order, then uniform draws with replacement (as
        the seed).

    Where color_pcd requires grad, points are differentiable in it (the gradient of a row goes
    to the row it was gathered from); idx is a constant.
    """
    grad = torch.is_grad_enabled() and isinstance(color_pcd, torch.Tensor) and color_pcd.requires_grad
    if grad:
        _autograd.refuse_capture("downsample_pcd", lambda: {"color_pcd": color_pcd})
    key = _downsample_key(color_pcd, num_points, use_fps) if _plans.active() and not grad else None
    if key is not None:
        plan = _plans.find(key)
        if plan is not None:
            return _replay_downsample(plan, color_pcd, seed)
    tb.check_tensor("color_pcd", color_pcd, min_ndim=2, floating=True)
    if color_pcd.shape[-1] < 6:
        raise ValueError(f"color_pcd: expected at least 6 channels [r, g, b, x, y, z], got {tuple(color_pcd.shape)}")
    num_points = check_num_points(num_points)
    lead, (N, C) = color_pcd.shape[:-2], color_pcd.shape[-2:]
    flat = tb.flatten_batch(color_pcd, 2)
    B, device = flat.shape[0], flat.device
    if N == 0 and B:
        raise ValueError("color_pcd: cannot sample from clouds of 0 points")
    scratch = _plans.Scratch(device)
    if grad:
        rows = flat.detach()
        idx = sample_indices(B, N, num_points, use_fps, lambda: rows[..., 3:6].float(), random_start, seed, device,
                             scratch)
        points = _autograd.gather_rows(flat, idx, lambda: _gather(rows, idx, scratch))
        return points.reshape(*lead, num_points, C), idx
    with replay.recording() if key is not None else contextlib.nullcontext() as rec:
        if (not use_fps and num_points < N and num_points <= ksamp.MAX_SAMPLE and _one_launch_sample(device)
                and _plain_rows(flat)):
            # the one-launch sample gathers its rows in the same launch
            idx, points = _sample_sorted(B, N, num_points, _seed(seed), device, scratch, rows=flat)
        else:
            idx = sample_indices(B, N, num_points, use_fps, lambda: flat[..., 3:6].float(), random_start, seed,
                                 device, scratch)
            points = _gather(flat, idx, scratch)
    if key is not None:
        meta = (device, lead, B, N, C, num_points, scratch.specs, scratch.index(idx), scratch.index(points))
        try:
            _plans.store(key, _plans.CallPlan(rec, [flat, *scratch.tensors], meta=meta, values=("seed",)))
        except _plans.Unplannable:
            pass  # this structure runs in full every call
    return points.reshape(*lead, num_points, C), idx


def _plain_rows(flat: torch.Tensor) -> bool:
    """The common cloud, [r, g, b, x, y, z] float32 rows in one block of memory, which the
    kernels gather as vec6."""
    return flat.shape[-1] == 6 and flat.dtype == torch.float32 and flat.is_contiguous() and flat.shape[0] > 0


def _gather(flat: torch.Tensor, idx: torch.Tensor, scratch: "_plans.Scratch") -> torch.Tensor:
    B, N, C = flat.shape
    num_points = idx.shape[1]
    if _plain_rows(flat):
        # the common cloud, [r, g, b, x, y, z] float32: a point a lane, where torch's gather goes
        # through an expanded index (docs/design/sampling.md)
        points = scratch.empty((B, num_points, 6), torch.float32)
        kpc.launch_gather_rows(tb.as_warp(idx), tb.as_warp(flat, dtype=kpc.vec6), tb.as_warp(points, dtype=kpc.vec6),
                               tb.wp_device(flat.device), tb.wp_stream(flat.device))
        return points
    return flat.gather(1, idx.unsqueeze(-1).expand(B, num_points, C))


# ---- calls replayed (see _plans): the random sample and the padding, where every step of a
# call is a recorded launch and every host decision follows from the key


def _one_launch_sample(device: torch.device) -> bool:
    """The device's rule for the random sample (num_points <= ``MAX_SAMPLE``): on CUDA the
    one-launch kernel (``kernels/samplesort.py``, with ``downsample_pcd``'s gather); on the CPU,
    where a block is one lane, the candidate pass, then torch's sort of the candidate rows (see
    docs/design/sampling.md). Both give the same indices; tests put CUDA's path on the CPU here."""
    return device.type != "cpu"


def _replayable(device: torch.device, N: int, num_points: int, use_fps: bool) -> bool:
    """Whether sampling num_points of N is launches alone: the padding rule, or the one-launch
    random sample (torch's sort, or FPS's host decisions, are not)."""
    if N <= num_points:
        return True
    return not use_fps and num_points <= ksamp.MAX_SAMPLE and _one_launch_sample(device)


def _downsample_key(color_pcd, num_points, use_fps):
    """downsample_pcd's structure (the cloud's layout, the sample's size and kind, the launch
    knobs), or None where the call is not replayable or not keyed cheaply (it then runs in full,
    which raises what it raises: a plan is only stored after a full call of its key went through)."""
    try:
        if type(color_pcd) is not torch.Tensor or color_pcd.layout != torch.strided or type(num_points) is not int:
            return None
        if color_pcd.dim() < 2 or not color_pcd.numel() or not _replayable(
                color_pcd.device, color_pcd.shape[-2], num_points, use_fps):
            return None
        return ("downsample_pcd", color_pcd.shape, color_pcd.stride(), color_pcd.dtype, color_pcd.device,
                num_points, bool(use_fps), getattr(wp.config, "enable_cpu_blocks", False))
    except Exception:
        return None


def _replay_downsample(plan: "_plans.CallPlan", color_pcd: torch.Tensor, seed: Optional[int]):
    device, lead, B, N, C, num_points, specs, at_idx, at_points = plan.meta
    s = _seed(seed)
    flat = tb.flatten_batch(color_pcd, 2)
    scratch = _plans.allocate(specs, device)
    plan.launch([flat, *scratch], device, (s,))
    idx = scratch[at_idx]
    points = scratch[at_points] if at_points is not None else flat.gather(1, idx.unsqueeze(-1).expand(B, num_points, C))
    return points.reshape(*lead, num_points, C), idx


def sample_indices(B: int, N: int, num_points: int, use_fps: bool, xyz: Callable[[], torch.Tensor],
                   random_start: bool, seed: Optional[int], device: torch.device,
                   scratch: Optional["_plans.Scratch"] = None) -> torch.Tensor:
    """The (B, num_points) int64 indices ``downsample_pcd`` picks from B clouds of N points:
    exact FPS over ``xyz()`` ((B, N, 3) float32, asked for only then) when ``use_fps`` and
    N > num_points, else the seed's random rule. ``process_fused_point_cloud(pcd_num_points=)``
    asks the same, so both pick the same points for the same seed. ``scratch``: where the
    random rule allocates (a call that is to be replayed)."""
    s = _seed(seed)
    if N > num_points and use_fps:
        return run_fps(xyz(), num_points, _starts(B, N, random_start, s, device))[0]
    return _sample_indices(B, N, num_points, s, device, scratch or _plans.Scratch(device))


def _sample_indices(B: int, N: int, num_points: int, seed: int, device, scratch: "_plans.Scratch") -> torch.Tensor:
    """The seed's non-FPS rule: N > num_points draws without replacement; otherwise all N
    points in order, then uniform draws with replacement."""
    if N > num_points:
        return sample_without_replacement(B, N, num_points, seed, device, scratch=scratch)
    idx = scratch.empty((B, num_points), torch.int64)
    if B and N:
        ksamp.launch_pad_indices(seed, N, tb.as_warp(idx), tb.wp_device(device), tb.wp_stream(device))
    return idx


def _sample_sorted(B: int, N: int, num_points: int, seed: int, device, scratch: "_plans.Scratch",
                   rows: Optional[torch.Tensor] = None):
    """The one-launch sample (kernels/samplesort.py): the candidates and their counting sort in
    a block a cloud. With ``rows`` ((B, N, 6) float32, contiguous, B > 0), also their sampled rows
    from the same launch: (idx, points (B, num_points, 6)); else idx."""
    from .kernels import samplesort

    idx = scratch.empty((B, num_points), torch.int64)
    points = scratch.empty((B, num_points, 6), torch.float32) if rows is not None else None
    if B:
        # the launch's scratch in one allocation (a call's host work before its launch is part of
        # its latency): keys and ordered (B, CAP) int64, limits (B,) int64, cursor (B, NB) int32
        cap, nb = int(ksamp.CAP), int(samplesort.NB)
        work = scratch.empty((B * (2 * cap + 1) + (B * nb + 1) // 2,), torch.int64)
        keys, ordered = work[:B * cap].view(B, cap), work[B * cap:2 * B * cap].view(B, cap)
        limits = work[2 * B * cap:2 * B * cap + B]
        cursor = work[2 * B * cap + B:].view(torch.int32)[:B * nb].view(B, nb)
        gather = {}
        if rows is not None:
            gather = dict(src=tb.as_warp(rows, dtype=kpc.vec6), points=tb.as_warp(points, dtype=kpc.vec6))
        samplesort.launch_sample_sorted(seed, N, *(tb.as_warp(t) for t in (keys, cursor, ordered, limits, idx)),
                                        tb.wp_device(device), tb.wp_stream(device), **gather)
    return idx if rows is None else (idx, points)


def sample_without_replacement(B: int, N: int, num_points: int, seed: int, device: torch.device,
                               scratch: Optional["_plans.Scratch"] = None) -> torch.Tensor:
    """(B, num_points) int64: per cloud of N > num_points points, the point indices of the
    num_points smallest random keys, in key order.

    Up to ``MAX_SAMPLE`` points, the device's rule (``_one_launch_sample``): on CUDA the
    one-launch kernel; on the CPU the candidate pass, then torch's sort of the (B, CAP) candidate
    rows. Larger samples sort every point's key. The same indices on every device.
    ``scratch``: where the kernels' buffers are allocated (a call that is to be replayed)."""
    scratch = scratch or _plans.Scratch(device)
    if num_points <= ksamp.MAX_SAMPLE:
        if _one_launch_sample(device):
            return _sample_sorted(B, N, num_points, seed, device, scratch)
        cap = int(ksamp.CAP)
        keys = scratch.empty((B * cap,), torch.int64)
        if B:
            limits = scratch.empty((B,), torch.int64)
            ksamp.launch_sample_candidates(seed, N, num_points, tb.as_warp(keys), tb.as_warp(limits),
                                           tb.wp_device(device), tb.wp_stream(device))
            keys = torch.sort(keys.view(B, cap), dim=1).values
        return keys.view(B, cap)[:, :num_points] & 0xFFFFFFFF
    # very large samples: the same keys for every point, sorted whole
    keys = torch.empty((B, N), dtype=torch.int64, device=device)
    if B:
        ksamp.launch_point_keys(seed, tb.as_warp(keys), tb.wp_device(device), tb.wp_stream(device))
    return torch.sort(keys, dim=1).values[:, :num_points] & 0xFFFFFFFF
