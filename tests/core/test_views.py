"""The torch boundary's Warp views: kept by what they describe, each one holding its tensor."""

import gc
import weakref

import numpy as np
import torch
import warp as wp

from warp_obs import _torch as tb


def _describes(view, t, dtype):
    assert view.ptr == t.data_ptr() and view.dtype == dtype
    inner = len(getattr(dtype, "_shape_", ()))
    assert view.shape == tuple(t.shape[: t.dim() - inner])
    assert view.strides == tuple(s * t.element_size() for s in t.stride()[: t.dim() - inner])


def test_a_kept_view_is_the_tensors_view(device, rng):
    t = torch.from_numpy(rng.random((5, 7, 3), dtype=np.float32)).to(device)
    first = tb.as_warp(t, dtype=wp.vec3)
    again = tb.as_warp(t, dtype=wp.vec3)
    assert again is not first  # a copy each call: each holds the tensor it was made for
    for v in (first, again):
        _describes(v, t, wp.vec3)
    # a strided slice of the same memory and another dtype are other views
    sl = t[:, ::2]
    _describes(tb.as_warp(sl), sl, wp.float32)
    _describes(tb.as_warp(t[1]), t[1], wp.float32)
    np.testing.assert_array_equal(tb.as_warp(t, dtype=wp.vec3).numpy(), t.cpu().numpy())


def test_a_view_keeps_its_tensor_alive_and_the_cache_keeps_none(device):
    t = torch.arange(1000, dtype=torch.float32, device=device)
    alive = weakref.ref(t)
    view = tb.as_warp(t)
    del t
    gc.collect()
    assert alive() is not None  # a temporary passed straight in stays valid while its view lives
    np.testing.assert_array_equal(view.numpy(), np.arange(1000, dtype=np.float32))
    del view
    gc.collect()
    assert alive() is None  # and the kept template does not hold it


def test_views_of_memory_reused_at_the_same_address(device):
    # torch's allocator hands the same address to the next tensor of that size: its view must
    # describe the new tensor (dtype, shape), never the freed one's
    a = torch.zeros(4096, dtype=torch.int32, device=device)
    ptr = a.data_ptr()
    tb.as_warp(a)
    del a
    b = torch.ones((64, 16), dtype=torch.float32, device=device)
    v = tb.as_warp(b)
    if b.data_ptr() == ptr:
        assert v.dtype == wp.float32 and v.shape == (64, 16)
    np.testing.assert_array_equal(v.numpy(), np.ones((64, 16), np.float32))


def test_a_tensor_that_requires_grad_gets_no_grad_allocated(device):
    t = torch.rand(10, 3, device=device, requires_grad=True)
    view = tb.as_warp(t, dtype=wp.vec3)
    assert t.grad is None and view.grad is None


def test_uint16_is_viewed_as_warp_uint16(device):
    t = torch.tensor([0, 1, 40000, 65535], dtype=torch.int32).to(torch.uint16).to(device)
    v = tb.as_warp(t)
    assert v.dtype == wp.uint16
    np.testing.assert_array_equal(v.numpy(), np.array([0, 1, 40000, 65535], np.uint16))
