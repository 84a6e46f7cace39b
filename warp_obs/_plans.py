"""Calls replayed: the launches of a call, recorded once, relaunched with the next call's memory.

A policy loop, or a batch job's chunks, call ``process_fused_point_cloud`` (or
``depth_to_pcd``) again and again on inputs of one structure (the same cameras, shapes,
strides, dtypes, devices, intrinsics and box). Everything a call checks and every launch it
builds depends on that structure alone, so the first call of a structure runs in full and is
recorded (``kernels/replay.recording``); a later call of the same structure prepares its inputs
as the first did, allocates its outputs and relaunches the recorded commands with their array
parameters pointed at this call's memory: a few pointer writes a launch instead of validation,
views and argument packing.

A call is planned only where all its device work goes through ``replay.launch`` (the recording
sees nothing else: a torch operation between two launches would be skipped by a replay), and
where what its host code decides depends on the key alone.

A plan holds no caller memory: each array parameter is bound to a *role* (one of the call's
tensors, in an order the caller fixes) by its address, and moved each call to that role's new
address plus the same offset; what a launch reads of the plan's own (a colour table, a stack
of intrinsics) the plan keeps alive. A scalar argument that changes from call to call (a
sampling seed) is bound by its kernel argument's name and rewritten each call; the scratch a
call allocates is allocated again by a replay from the ``Scratch`` specs the first call left.
Plans are per thread, as the recorded commands are rewritten in place.

This module is the machinery; a planned function's key and replay live beside it (the fused
cloud's in warp_obs/_pointcloud_plans.py). See docs/design/torch-boundary.md.
"""

from __future__ import annotations

import contextlib
import threading
from typing import Optional, Sequence

import torch

from . import _torch as tb
from .kernels import replay

_LOCAL = threading.local()
PLANS_MAX = 16


def active() -> bool:
    """Whether this thread's calls may replay and record plans: True but inside ``disabled()``.
    A planned function computes no key (so neither finds nor stores a plan) where it is False."""
    return not getattr(_LOCAL, "disabled", False)


@contextlib.contextmanager
def disabled():
    """Every call this thread makes in the block runs in full, as a call of a structure that
    cannot be keyed does: a benchmark times both ways in one process, a test compares them."""
    saved = getattr(_LOCAL, "disabled", False)
    _LOCAL.disabled = True
    try:
        yield
    finally:
        _LOCAL.disabled = saved


class Unplannable(Exception):
    """A recorded launch reads memory that is neither a role nor kept by the plan."""


def _extent(t: torch.Tensor) -> tuple[int, int]:
    return t.data_ptr(), t.data_ptr() + t.numel() * t.element_size()


class Scratch:
    """The tensors a call allocates for its launches, with how (shape, dtype, zeroed or not), so
    that a replay allocates the same again: ``tensors`` in allocation order, ``specs`` for
    ``allocate``."""

    def __init__(self, device: torch.device):
        self.device = device
        self.tensors: list = []
        self.specs: list = []

    def empty(self, shape, dtype) -> torch.Tensor:
        return self._new(tuple(shape), dtype, False)

    def zeros(self, shape, dtype) -> torch.Tensor:
        return self._new(tuple(shape), dtype, True)

    def index(self, t: torch.Tensor) -> Optional[int]:
        """Where ``t`` stands in ``tensors`` (its place in a replay's ``allocate``), or None
        where it is not one of them."""
        return next((i for i, s in enumerate(self.tensors) if s is t), None)

    def _new(self, shape, dtype, zeroed) -> torch.Tensor:
        t = (torch.zeros if zeroed else torch.empty)(shape, dtype=dtype, device=self.device)
        self.tensors.append(t)
        self.specs.append((shape, dtype, zeroed))
        return t


def allocate(specs, device: torch.device) -> list:
    """New tensors from ``Scratch.specs``, in the same order (a zeroed one is filled on torch's
    current stream, before the replay's launches)."""
    return [(torch.zeros if zeroed else torch.empty)(shape, dtype=dtype, device=device)
            for shape, dtype, zeroed in specs]


class CallPlan:
    """The recorded launches of one call, bound to its roles.

    Parameters
    ----------
    recording : replay.Recording
        The call's launches.
    roles : sequence of torch.Tensor
        The call's tensors whose memory changes from call to call, in the order ``launch``
        receives them. A launch's array is bound to the first role at its address, else to
        the contiguous role whose bytes hold it (a slice of an output), at that offset.
    kept : sequence of torch.Tensor
        Tensors of the library's own that the launches read and that stay the same: the plan
        holds them.
    meta : any
        What the caller needs to prepare the next call (shapes, cameras), kept as ``meta``.
    values : sequence of str
        Names of scalar kernel arguments that change from call to call (``"seed"``): each
        launch of a kernel with such an argument gets ``launch``'s value for it, in this order.
    """

    def __init__(self, recording: "replay.Recording", roles: Sequence[torch.Tensor],
                 kept: Sequence[torch.Tensor] = (), meta=None, values: Sequence[str] = ()):
        if not recording.complete:
            raise Unplannable("a launch went through wp.launch unrecorded")
        starts = [t.data_ptr() for t in roles]
        spans = [_extent(t) if t.is_contiguous() else None for t in roles]
        constants = [_extent(t) for t in kept]
        self.commands = []
        for cmd, arrays in recording.commands:
            moves = []
            for j, address in arrays:
                moves.append((j, *self._bind(address, starts, spans, constants)))
            # params[0] is the launch bounds: argument i is params[i + 1]
            names = [a.label for a in cmd.kernel.adj.args] if values else []
            sets = [(names.index(v) + 1, n) for n, v in enumerate(values) if v in names]
            self.commands.append((cmd, [m for m in moves if m[1] is not None], sets))
        self.values = tuple(values)
        self.kept = tuple(kept)
        self.meta = meta

    @staticmethod
    def _bind(address: int, starts, spans, constants):
        if address in starts:
            return starts.index(address), 0
        for r, span in enumerate(spans):
            if span is not None and span[0] <= address < span[1]:
                return r, address - span[0]
        if address == 0 or any(lo <= address < hi for lo, hi in constants):
            return None, 0  # empty, or the plan's own: never moved
        raise Unplannable(f"a launch reads memory at {address:#x} that no role or kept tensor holds")

    def launch(self, roles: Sequence[torch.Tensor], device: torch.device, values: Sequence[int] = ()) -> None:
        """Relaunch every command, on torch's current stream of ``device``, on ``roles``
        (tensors of the recorded call's shapes, strides and dtypes, in its order) and with
        ``values`` for the arguments named by the plan's ``values``."""
        if len(values) != len(self.values):
            raise ValueError(f"values: expected {len(self.values)} ({', '.join(self.values)}), got {len(values)}")
        starts = [t.data_ptr() for t in roles]
        stream = tb.wp_stream(device)
        for cmd, moves, sets in self.commands:
            params = cmd.params
            for j, r, offset in moves:
                params[j].data = starts[r] + offset
            for j, n in sets:
                params[j].value = values[n]
            cmd.launch(stream)


def plans() -> "tb.Kept":
    """This thread's plans, by structure key."""
    kept = getattr(_LOCAL, "plans", None)
    if kept is None:
        kept = _LOCAL.plans = tb.Kept(PLANS_MAX)
    return kept


def find(key) -> Optional[CallPlan]:
    kept = plans()
    plan = kept.items.get(key)
    if plan is not None:
        kept.items.move_to_end(key)
    return plan


def store(key, plan: CallPlan) -> None:
    plans().get(key, lambda: plan)
