"""CUDA-only: torch's current stream is honoured and the fused path can be graph-captured."""

import pytest
import torch

import warp_obs as wo
from warp_obs.constants import DEFAULT_PCD_RANGE

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")

BOUNDS = DEFAULT_PCD_RANGE


def _obs(frames=8):
    from warp_obs.demo.obs import r1pro_intrinsics, synthetic_r1pro_obs

    obs = synthetic_r1pro_obs(frames, torch.device("cuda"))
    intr = {k: v.cuda() for k, v in r1pro_intrinsics().items()}
    return obs, intr


def test_side_stream_matches_default_stream():
    obs, intr = _obs()
    want = wo.process_fused_point_cloud(obs, intr, BOUNDS)
    s = torch.cuda.Stream()
    s.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(s):
        # a long queue ahead on the side stream: a kernel on the wrong stream would read early
        for _ in range(3):
            obs2 = {k: v * 1 for k, v in obs.items()}
        got = wo.process_fused_point_cloud(obs2, intr, BOUNDS)
    torch.cuda.current_stream().wait_stream(s)
    torch.testing.assert_close(got, want, rtol=0, atol=0)


def test_cuda_graph_capture_replays():
    obs, intr = _obs()
    static = {k: v.clone() for k, v in obs.items()}
    wo.process_fused_point_cloud(static, intr, BOUNDS)  # warm caches before capture
    torch.cuda.synchronize()
    g = torch.cuda.CUDAGraph()
    with torch.cuda.graph(g):
        out = wo.process_fused_point_cloud(static, intr, BOUNDS)
    obs_b, _ = _obs()
    for k in static:
        static[k].copy_(obs_b[k] * 1 if static[k].dtype != torch.uint8 else obs_b[k].flip(0))
    g.replay()
    torch.cuda.synchronize()
    want = wo.process_fused_point_cloud(static, intr, BOUNDS)
    torch.testing.assert_close(out, want, rtol=0, atol=0)


def test_fps_and_sampling_on_a_side_stream():
    g = torch.Generator(device="cuda").manual_seed(0)
    xyz = torch.rand((16, 20000, 3), device="cuda", generator=g)
    want = wo.farthest_point_sampling(xyz, 512, seed=5)
    want_r = wo.downsample_pcd(torch.cat([xyz, xyz], -1), 512, use_fps=False, seed=5)[1]
    s = torch.cuda.Stream()
    s.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(s):
        # queue work ahead of the inputs on the side stream: a launch (or the radix sort) on the
        # wrong stream would read them before they are written
        big = torch.rand((4096, 4096), device="cuda")
        for _ in range(4):
            big = torch.tanh(big @ big)
        xyz2 = xyz * 1 + big[0, 0] * 0
        got = wo.farthest_point_sampling(xyz2, 512, seed=5)
        got_r = wo.downsample_pcd(torch.cat([xyz2, xyz2], -1), 512, use_fps=False, seed=5)[1]
    torch.cuda.current_stream().wait_stream(s)
    assert torch.equal(got, want) and torch.equal(got_r, want_r)


def test_online_step_with_fps_graph_captures():
    # the online policy step (B = 1 -> the grid FPS kernel) captured once, replayed on new inputs
    from warp_obs.demo.obs import synthetic_r1pro_obs

    obs, intr = _obs(frames=1)
    static = {k: v.clone() for k, v in obs.items()}
    kw = dict(pcd_num_points=4096, use_fps=True, seed=3)
    wo.process_fused_point_cloud(static, intr, BOUNDS, **kw)  # eager first: checks the grid runs here
    torch.cuda.synchronize()
    g = torch.cuda.CUDAGraph()
    with torch.cuda.graph(g):
        out = wo.process_fused_point_cloud(static, intr, BOUNDS, **kw)
    for seed in (1, 2):
        new = synthetic_r1pro_obs(1, torch.device("cuda"), seed=seed)
        for k in static:
            static[k].copy_(new[k])
        g.replay()
        torch.cuda.synchronize()
        want = wo.process_fused_point_cloud(static, intr, BOUNDS, **kw)
        assert torch.equal(out, want)


def test_one_warp_view_per_torch_stream():
    # a view per call would unregister the stream when collected (Warp frees its event and its
    # radix-sort scratch), under any other view of it: one view per stream, kept
    from warp_obs import _torch as tb

    dev = torch.device("cuda")
    a = tb.wp_stream(dev)
    assert tb.wp_stream(dev) is a and tb.warp_stream(torch.cuda.current_stream(dev)) is a
    side = torch.cuda.Stream(dev)
    with torch.cuda.stream(side):
        b = tb.wp_stream(dev)
    assert b is not a and b.cuda_stream == side.cuda_stream
    assert a.cuda_stream == torch.cuda.current_stream(dev).cuda_stream
    # FPS (Warp's radix sort inside) on both streams, twice: the same result each time
    xyz = torch.rand(2, 5000, 3, device=dev)
    want = wo.farthest_point_sampling(xyz, 300, random_start=False)
    side.wait_stream(torch.cuda.current_stream(dev))
    for s in (side, torch.cuda.current_stream(dev), side):
        with torch.cuda.stream(s):
            got = wo.farthest_point_sampling(xyz, 300, random_start=False)
        s.synchronize()
        assert torch.equal(got, want)


def test_streams_of_their_own_are_unshared_non_blocking_and_reused():
    import ctypes

    from warp_obs import _torch as tb

    dev = torch.device("cuda")
    a, b = tb.take_stream(dev), tb.take_stream(dev)
    assert a.cuda_stream != b.cuda_stream
    pool = {torch.cuda.Stream(dev).cuda_stream for _ in range(40)}  # torch's round-robin pool
    assert a.cuda_stream not in pool and b.cuda_stream not in pool
    flags = ctypes.c_uint()
    assert ctypes.CDLL("libcuda.so.1").cuStreamGetFlags(ctypes.c_void_p(a.cuda_stream), ctypes.byref(flags)) == 0
    assert flags.value == 1  # CU_STREAM_NON_BLOCKING: no implicit wait on the legacy default stream
    view = tb.warp_stream(a)
    with torch.cuda.stream(a):
        assert tb.wp_stream(dev) is view  # one Warp view of it, whoever asks
        obs, intr = _obs()
        got = wo.process_fused_point_cloud(obs, intr, BOUNDS)
    a.synchronize()
    torch.testing.assert_close(got, wo.process_fused_point_cloud(obs, intr, BOUNDS), rtol=0, atol=0)
    tb.give_stream(b)
    tb.give_stream(a)
    assert tb.take_stream(dev) is a  # handed back, then handed out again
    with tb.stream_of_its_own(dev) as s:
        assert s is b and torch.cuda.current_stream(dev).cuda_stream == b.cuda_stream
    assert tb.take_stream(dev) is b
    d = tb.take_stream(dev, "decoder")  # decoders' streams apart from episodes' (their cached blocks)
    assert d.cuda_stream not in (a.cuda_stream, b.cuda_stream)
    tb.give_stream(d)
    tb.give_stream(a)
    tb.give_stream(b)
    assert tb.take_stream(dev, "decoder") is d
    tb.give_stream(d)
