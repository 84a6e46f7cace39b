"""Kernel launches through a recorded command whose parameters are rewritten in place.

``wp.launch`` converts and checks every argument on every call (``pack_arg``), much of a
launch's host time. The launchers here call a kernel again and again with arguments of the
same kinds: ``launch`` records Warp's ``Launch`` once for a kernel, launch shape, block size,
device and argument signature (each array's dtype, dimensions and device; each other value's
type) through ``wp.launch``, which checks them, and afterwards copies each argument's packed
bytes over the command's parameter (an array's descriptor, a scalar's value, a vector's or
matrix's bytes) and launches it (see docs/design/torch-boundary.md).
The command's parameters are its own copies (Warp's are the arguments' objects: an array's
cached descriptor, shared by every view of that memory; the caller's vector). CUDA copies a
launch's parameters when it is issued (or captured into a graph) and a CPU launch runs before
it returns, so rewriting them for the next call is safe; the commands are per thread, so two
threads never rewrite one. A value of any other kind (a struct) launches through ``wp.launch``.

``recording()`` keeps, besides, a private copy of each command launched in its block, for a
caller that replays the same launches again with new memory: ``Recording.commands`` lists, for
each, the command and the data address of each of its array parameters, which the caller may
point elsewhere (``cmd.params[j].data``: an array's shape and strides stay the recorded ones).
"""

import contextlib
import ctypes
import threading
from typing import Optional, Sequence

import warp as wp

_LOCAL = threading.local()
_CMDS_MAX = 1024
_NUMBERS = (bool, int, float)
_WARP_SCALARS = frozenset((wp.int8, wp.uint8, wp.int16, wp.uint16, wp.int32, wp.uint32, wp.int64, wp.uint64,
                           wp.float16, wp.float32, wp.float64))


class _Uncached(Exception):
    pass


def _kind(v):
    t = type(v)
    if t is wp.array:
        return (v.dtype, v.ndim, v.device.alias)
    if t in _NUMBERS or t in _WARP_SCALARS or isinstance(v, ctypes.Array):
        return t
    raise _Uncached


def _rewrite(cmd, args) -> None:
    params = cmd.params  # params[0] is the launch bounds: the same for the same shape
    for i, v in enumerate(args):
        p = params[i + 1]
        t = type(v)
        if t is wp.array:
            c = v.__ctype__()
            ctypes.memmove(ctypes.addressof(p), ctypes.addressof(c), ctypes.sizeof(c))
        elif t in _NUMBERS:
            p.value = v
        elif t in _WARP_SCALARS:
            p.value = v.value
        elif t is type(p):  # a vector or matrix of the parameter's own type
            ctypes.memmove(ctypes.addressof(p), ctypes.addressof(v), ctypes.sizeof(p))
        else:  # one Warp converts (a vec3d for a vec3f parameter): its own packing
            cmd.set_param_at_index(i, v)
            _own(cmd, i + 1)


def _own(cmd, j: int) -> None:
    # Warp's packed parameter may be the argument's own object (an array's cached descriptor,
    # shared by every view of the same memory; the caller's vector): the command gets a copy,
    # so that rewriting it never writes into them
    p = cmd.params[j]
    mine = type(p).from_buffer_copy(p)
    cmd.params[j] = mine
    if cmd.params_addr:
        cmd.params_addr[j] = ctypes.c_void_p(ctypes.addressof(mine))


def _record(kernel, dims, inputs, outputs, device, stream, block_dim):
    cmd = wp.launch(kernel, dim=dims, inputs=inputs, outputs=outputs, device=device, stream=stream,
                    block_dim=block_dim, record_cmd=True)
    # the command keeps its argument objects for Warp's CPU graph capture only; a view holds
    # its torch tensor, which a kept command must not keep alive
    cmd.fwd_args = cmd.adj_args = None
    for j in range(1, len(cmd.params)):
        _own(cmd, j)
    return cmd


class Recording:
    """The launches of a ``recording()`` block, in order: ``commands`` holds (command, [(parameter
    index, data address) for each array parameter]); the commands are this recording's own."""

    def __init__(self):
        self.commands: list = []
        self.complete = True  # False when a launch could not be recorded (a struct argument)


@contextlib.contextmanager
def recording():
    """Record this thread's launches (``launch``, ``launch_tiled``) made in the block."""
    rec = Recording()
    saved = getattr(_LOCAL, "recording", None)
    _LOCAL.recording = rec
    try:
        yield rec
    finally:
        _LOCAL.recording = saved


def launch(kernel, dim, inputs: Sequence = (), outputs: Sequence = (), device=None,
           stream: Optional[wp.Stream] = None, block_dim: Optional[int] = None) -> None:
    """``wp.launch`` (same arguments), through this thread's recorded command for the kernel."""
    dims = (dim,) if isinstance(dim, int) else tuple(dim)
    args = (*inputs, *outputs)
    rec = getattr(_LOCAL, "recording", None)
    try:
        key = (kernel, dims, block_dim, str(device), getattr(wp.config, "enable_cpu_blocks", False),
               len(inputs), *[_kind(v) for v in args])
    except _Uncached:
        if rec is not None:
            rec.complete = False
        wp.launch(kernel, dim=dims, inputs=inputs, outputs=outputs, device=device, stream=stream,
                  block_dim=block_dim)
        return
    if rec is not None:
        own = _record(kernel, dims, inputs, outputs, device, stream, block_dim)
        arrays = [(j + 1, int(v.ptr or 0)) for j, v in enumerate(args) if type(v) is wp.array]
        rec.commands.append((own, arrays))
    cmds = getattr(_LOCAL, "cmds", None)
    if cmds is None:
        cmds = _LOCAL.cmds = {}
    cmd = cmds.get(key)
    if cmd is None:
        cmd = _record(kernel, dims, inputs, outputs, device, stream, block_dim)
        if len(cmds) >= _CMDS_MAX:
            cmds.clear()
        cmds[key] = cmd
    else:
        _rewrite(cmd, args)
    cmd.launch(stream)


def launch_tiled(kernel, dim, inputs: Sequence = (), outputs: Sequence = (), device=None,
                 stream: Optional[wp.Stream] = None, *, block_dim: int) -> None:
    """``wp.launch_tiled``: a block for each point of ``dim``, as ``launch``. Its lanes are
    ``block_dim`` on CUDA and one on the CPU unless Warp's cooperative CPU blocks are on."""
    dims = (dim,) if isinstance(dim, int) else tuple(dim)
    lanes = block_dim
    if wp.get_device(stream.device if stream is not None else device).is_cpu and not getattr(
            wp.config, "enable_cpu_blocks", False):
        lanes = 1
    launch(kernel, (*dims, lanes), inputs, outputs, device, stream, lanes)
