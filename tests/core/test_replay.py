"""Launches through recorded commands (kernels/replay.py): every call computes with its own
arguments, and rewriting a command's parameters never writes into the arguments' objects."""

import gc
import weakref

import numpy as np
import torch
import warp as wp

from warp_obs import _torch as tb
from warp_obs.kernels import replay

wp.set_module_options({"enable_backward": False})


@wp.kernel
def affine_kernel(
    # inputs
    a: wp.array(dtype=wp.float32),
    s: float,
    n: int,
    u: wp.uint32,
    v: wp.vec3,
    # outputs
    out: wp.array(dtype=wp.float32),
):
    i = wp.tid()
    out[i] = a[i] * s + v[0] * float(n) + float(u) - v[2]


@wp.kernel
def row_sum_kernel(
    # inputs
    x: wp.array2d(dtype=wp.float32),
    # outputs
    out: wp.array(dtype=wp.float32),
):
    b, lane = wp.tid()
    width = wp.block_dim()
    mine = float(0.0)
    for j in range(lane, x.shape[1], width):
        mine += x[b, j]
    total = wp.tile_extract(wp.tile_sum(wp.tile(mine)), 0)
    if lane == 0:
        out[b] = total


def _wdev(device):
    return tb.wp_device(device)


def test_each_call_computes_with_its_own_arguments(device, rng):
    want_all, got_all, vectors = [], [], []
    for call in range(6):
        m = 5 + call % 2  # two launch shapes, each its own command
        a = torch.from_numpy(rng.standard_normal(m).astype(np.float32)).to(device)
        out = torch.empty(m, dtype=torch.float32, device=device)
        s, n, u = float(rng.uniform(-2, 2)), int(rng.integers(-9, 9)), int(rng.integers(0, 1000))
        v = wp.vec3(*rng.uniform(-3, 3, 3).astype(np.float32))
        before = bytes(v)
        replay.launch(affine_kernel, dim=m, inputs=[tb.as_warp(a), s, n, wp.uint32(u), v],
                      outputs=[tb.as_warp(out)], device=_wdev(device), stream=tb.wp_stream(device))
        vectors.append((v, before))
        v64 = np.frombuffer(before, dtype=np.float32).astype(np.float64)
        want_all.append(a.cpu().numpy().astype(np.float64) * np.float32(s) + v64[0] * n + u - v64[2])
        got_all.append(out.cpu().numpy())
    for want, got in zip(want_all, got_all):
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-4)
    assert len({g.tobytes() for g in got_all}) == len(got_all)  # every call's own result
    for v, before in vectors:
        assert bytes(v) == before  # a caller's vector is not the command's parameter


def test_a_rewritten_command_leaves_the_views_descriptors_alone(device, rng):
    a = torch.from_numpy(rng.standard_normal(8).astype(np.float32)).to(device)
    b = torch.from_numpy(rng.standard_normal(8).astype(np.float32)).to(device)
    out = torch.empty(8, dtype=torch.float32, device=device)
    for src in (a, b, a, b):
        replay.launch(affine_kernel, dim=8, inputs=[tb.as_warp(src), 1.0, 0, wp.uint32(0), wp.vec3(0.0, 0.0, 0.0)],
                      outputs=[tb.as_warp(out)], device=_wdev(device), stream=tb.wp_stream(device))
        np.testing.assert_array_equal(out.cpu().numpy(), src.cpu().numpy())
    # the kept views still describe their own tensors (Warp's packed argument was the view's
    # cached descriptor, shared with every later view of that memory)
    for t in (a, b, out):
        assert tb.as_warp(t).__ctype__().data == t.data_ptr()


def test_a_kept_command_keeps_no_tensor_alive(device):
    t = torch.arange(16, dtype=torch.float32, device=device)
    out = torch.empty(16, dtype=torch.float32, device=device)
    alive = weakref.ref(t)
    replay.launch(affine_kernel, dim=16, inputs=[tb.as_warp(t), 2.0, 1, wp.uint32(3), wp.vec3(1.0, 0.0, 0.5)],
                  outputs=[tb.as_warp(out)], device=_wdev(device), stream=tb.wp_stream(device))
    np.testing.assert_allclose(out.cpu().numpy(), np.arange(16) * 2.0 + 1.0 + 3.0 - 0.5)
    del t
    gc.collect()
    assert alive() is None


def test_tiled_launches_take_the_devices_lanes(device, rng):
    for rows, cols in ((3, 1000), (2, 37), (3, 1000)):
        x = torch.from_numpy(rng.standard_normal((rows, cols)).astype(np.float32)).to(device)
        out = torch.empty(rows, dtype=torch.float32, device=device)
        replay.launch_tiled(row_sum_kernel, dim=[rows], inputs=[tb.as_warp(x)], outputs=[tb.as_warp(out)],
                            device=_wdev(device), stream=tb.wp_stream(device), block_dim=128)
        np.testing.assert_allclose(out.cpu().numpy(), x.cpu().numpy().astype(np.float64).sum(1), rtol=1e-4, atol=1e-3)
