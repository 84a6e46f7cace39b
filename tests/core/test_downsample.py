import numpy as np
import pytest
import torch

import warp_obs as wo
import oracle


def surface_cloud(rng, n):
    """Points on a few planes and a sphere (like a table-top scene), with exact duplicates."""
    k = n // 4
    table = np.c_[rng.uniform(0, 1, k), rng.uniform(-0.5, 0.5, k), np.full(k, 0.7)]
    wall = np.c_[np.full(k, 1.2), rng.uniform(-1, 1, k), rng.uniform(0, 1.5, k)]
    v = rng.normal(size=(k, 3))
    ball = 0.1 * v / np.linalg.norm(v, axis=1, keepdims=True) + [0.5, 0.1, 0.8]
    rest = rng.uniform(-1, 1, (n - 3 * k, 3))
    pts = np.concatenate([table, wall, ball, rest])
    pts[rng.choice(n, n // 10, replace=False)] = 0.0  # cropped-away points sit at the origin
    return pts[rng.permutation(n)].astype(np.float32)


@pytest.mark.parametrize("n,m", [(3000, 300), (1000, 1000), (5000, 64)])
def test_fps_is_exact_greedy(device, rng, n, m):
    xyz = surface_cloud(rng, n)
    idx = wo.farthest_point_sampling(torch.tensor(xyz, device=device)[None], m, random_start=False)
    assert idx.shape == (1, m) and idx.dtype == torch.int64 and idx.device.type == device.type
    idx = idx[0].cpu().numpy()
    assert idx[0] == 0 and len(np.unique(idx)) == m
    exact, seq = oracle.fps_check(xyz, idx)
    assert exact >= 0.95 * m  # float32 near-ties may pick a different but equally far point
    assert np.all(np.diff(seq[1:]) <= 1e-6 * seq[1]), "selected min-distance sequence increased"


def test_fps_random_start_reproducible(device, rng):
    xyz = torch.tensor(rng.uniform(-1, 1, (4, 2000, 3)), dtype=torch.float32, device=device)
    a = wo.farthest_point_sampling(xyz, 100, seed=5)
    b = wo.farthest_point_sampling(xyz, 100, seed=5)
    c = wo.farthest_point_sampling(xyz, 100, seed=6)
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert len(set(a[:, 0].tolist())) > 1, "starts are drawn per cloud"
    for bb in range(4):
        oracle.fps_check(xyz[bb].cpu().numpy(), a[bb].cpu().numpy())


def test_fps_same_indices_on_cpu_and_cuda(rng):
    if not torch.cuda.is_available():
        pytest.skip("needs CUDA")
    xyz = torch.tensor(np.stack([surface_cloud(rng, 20000) for _ in range(3)]))
    a = wo.farthest_point_sampling(xyz, 1024, seed=3)
    b = wo.farthest_point_sampling(xyz.cuda(), 1024, seed=3).cpu()
    assert torch.equal(a, b)


def test_fps_heavy_duplicates(device):
    # 20 distinct positions, 2000 points: after the 20, picks must stay distinct (lowest index)
    pos = np.random.default_rng(1).uniform(-1, 1, (20, 3))
    xyz = pos[np.arange(2000) % 20].astype(np.float32)
    idx = wo.farthest_point_sampling(torch.tensor(xyz, device=device)[None], 500, random_start=False)[0].cpu()
    assert len(idx.unique()) == 500
    assert set(idx[:20].tolist()) == set(range(20))
    rest = idx[20:].tolist()
    assert rest == sorted(rest), "zero-distance picks go in index order"


def test_fps_non_finite_points_come_last(device):
    xyz = torch.rand(1, 300, 3)
    xyz[0, 10] = float("nan")
    xyz[0, 20, 1] = float("inf")
    idx = wo.farthest_point_sampling(xyz.to(device), 300, random_start=False)[0].cpu().tolist()
    assert len(set(idx)) == 300 and set(idx[-2:]) == {10, 20}


def test_downsample_fps_and_padding_semantics(device, rng):
    pcd = torch.tensor(np.concatenate([rng.uniform(0, 1, (2, 3, 500, 3)), rng.uniform(-1, 1, (2, 3, 500, 3))], -1),
                       dtype=torch.float32, device=device)
    pts, idx = wo.downsample_pcd(pcd, 64, use_fps=True, seed=1)
    assert pts.shape == (2, 3, 64, 6) and idx.shape == (6, 64)
    flat = pcd.reshape(6, 500, 6)
    assert torch.equal(pts.reshape(6, 64, 6), flat[torch.arange(6, device=device)[:, None], idx])
    for b in range(6):
        oracle.fps_check(flat[b, :, 3:].cpu().numpy(), idx[b].cpu().numpy())
    # N <= num_points: every point in order, then repeats drawn with replacement
    for use_fps in (True, False):
        pts, idx = wo.downsample_pcd(pcd[:, :, :40], 100, use_fps=use_fps, seed=2)
        assert pts.shape == (2, 3, 100, 6)
        assert torch.equal(idx[:, :40].cpu(), torch.arange(40).expand(6, 40))
        assert idx[:, 40:].min() >= 0 and idx[:, 40:].max() < 40 and len(idx[:, 40:].unique()) > 20
    pts, idx = wo.downsample_pcd(pcd[0, 0], 500, use_fps=True)
    assert torch.equal(idx[0].cpu(), torch.arange(500)) and torch.equal(pts, pcd[0, 0])


@pytest.mark.parametrize("channels,dtype", [(6, torch.float32), (7, torch.float32), (6, torch.float64)])
def test_downsampled_points_are_the_indexed_rows(device, rng, channels, dtype):
    # six float32 channels take the Warp gather, the others torch's; both copy rows as they are
    pcd = torch.tensor(rng.standard_normal((2, 3, 700, channels)), dtype=dtype, device=device)
    pcd[0, 1, rng.choice(700, 40, replace=False)] = float("nan")
    pcd[1, 2, :5, 4] = float("inf")
    for use_fps in (False, True):
        pts, idx = wo.downsample_pcd(pcd, 300, use_fps=use_fps, seed=5)
        assert pts.shape == (2, 3, 300, channels) and pts.dtype == dtype
        want = pcd.reshape(6, 700, channels).cpu().numpy()[np.arange(6)[:, None], idx.cpu().numpy()]
        np.testing.assert_array_equal(pts.reshape(6, 300, channels).cpu().numpy(), want)


@pytest.mark.parametrize("one_launch", [False, True], ids=["device_rule", "one_launch"])
@pytest.mark.parametrize("channels", [6, 7])
def test_downsample_pcd_gives_the_oracle_sample(device, rng, monkeypatch, one_launch, channels):
    # the device's path, and CUDA's one-launch path forced on every device: the oracle's sample,
    # its rows (the one-launch path gathers six float32 channels in its own launch, NaN kept),
    # in full and replayed, on output left stale by the call before
    from warp_obs import downsample

    if one_launch:
        monkeypatch.setattr(downsample, "_one_launch_sample", lambda device: True)
    B, N, k, seed = 3, 20000, 1500, 41
    pcd = torch.tensor(rng.standard_normal((B, N, channels)), dtype=torch.float32, device=device)
    pcd[1, rng.choice(N, 300, replace=False), 2] = float("nan")
    want_idx = oracle.sample_without_replacement(B, N, k, seed)
    want = pcd.cpu().numpy()[np.arange(B)[:, None], want_idx]
    for _ in range(3):
        pts, idx = wo.downsample_pcd(pcd, k, use_fps=False, seed=seed)
        assert np.array_equal(idx.cpu().numpy(), want_idx)
        np.testing.assert_array_equal(pts.cpu().numpy(), want)
        pts.fill_(-5.0)  # the replay's scratch may come back: it must be written again
    other = wo.downsample_pcd(pcd, k, use_fps=False, seed=seed + 1)[1]
    assert np.array_equal(other.cpu().numpy(), oracle.sample_without_replacement(B, N, k, seed + 1))


def test_one_launch_sample_gathers_both_or_neither(device):
    from warp_obs import _torch as tb
    from warp_obs.kernels import pointcloud as kpc
    from warp_obs.kernels import samplesort

    dev = torch.device(device)
    src = tb.as_warp(torch.ones((1, 100, 6), device=dev), dtype=kpc.vec6)
    args = [tb.as_warp(torch.empty(s, dtype=torch.int64, device=dev)) for s in ((1, 8192), (1, 4096), (1, 8192))]
    with pytest.raises(ValueError, match="src, points"):
        samplesort.launch_sample_sorted(0, 100, args[0], args[1], args[2], args[0], args[0], tb.wp_device(dev),
                                        src=src)


@pytest.mark.parametrize("n,m", [(61200, 4096), (1000, 999), (50, 7), (9000, 8000)])
def test_random_sampling_without_replacement(device, n, m):
    B = 3
    idx = wo.downsample_pcd(torch.zeros(B, n, 6, device=device), m, use_fps=False, seed=11)[1].cpu()
    assert idx.shape == (B, m)
    for b in range(B):
        assert len(idx[b].unique()) == m and idx[b].min() >= 0 and idx[b].max() < n
    again = wo.downsample_pcd(torch.zeros(B, n, 6, device=device), m, use_fps=False, seed=11)[1].cpu()
    other = wo.downsample_pcd(torch.zeros(B, n, 6, device=device), m, use_fps=False, seed=12)[1].cpu()
    assert torch.equal(idx, again) and not torch.equal(idx, other)
    assert not torch.equal(idx[0], idx[1]), "each cloud draws its own sample"
    # random order, not sorted
    assert not torch.equal(idx[0], idx[0].sort().values)


def test_random_sampling_is_uniform(device):
    # 20,000 clouds of 12 points, sample 4: each index ~ 1/12 in every output position
    idx = wo.downsample_pcd(torch.zeros(20000, 12, 6, device=device), 4, use_fps=False, seed=3)[1].cpu()
    for pos in range(4):
        freq = torch.bincount(idx[:, pos], minlength=12).double() / 20000
        assert (freq - 1 / 12).abs().max() < 0.012  # > 5 sigma of the binomial noise
    pairs = (idx[:, 0] * 12 + idx[:, 1])
    counts = torch.bincount(pairs, minlength=144).reshape(12, 12)
    assert counts.diagonal().sum() == 0
    off = counts[~torch.eye(12, dtype=torch.bool)].double()
    chi2 = ((off - off.mean()) ** 2 / off.mean()).sum().item()
    assert chi2 < 200  # 131 degrees of freedom


def test_cpu_and_cuda_draw_the_same_random_sample():
    if not torch.cuda.is_available():
        pytest.skip("needs CUDA")
    # the CPU's path (candidates, then torch's sort) and CUDA's one launch: the oracle's indices
    a = wo.downsample_pcd(torch.zeros(4, 61200, 6), 4096, use_fps=False, seed=9)[1]
    b = wo.downsample_pcd(torch.zeros(4, 61200, 6, device="cuda"), 4096, use_fps=False, seed=9)[1].cpu()
    assert torch.equal(a, b)
    assert np.array_equal(a.numpy(), oracle.sample_without_replacement(4, 61200, 4096, 9))


def test_downsample_bad_inputs():
    with pytest.raises(ValueError, match="num_points"):
        wo.downsample_pcd(torch.zeros(2, 10, 6), 0)
    with pytest.raises(ValueError, match="color_pcd"):
        wo.downsample_pcd(torch.zeros(2, 10, 4), 3)
    with pytest.raises(TypeError, match="color_pcd"):
        wo.downsample_pcd(torch.zeros(2, 10, 6, dtype=torch.int32), 3)
    with pytest.raises(ValueError, match="xyz"):
        wo.farthest_point_sampling(torch.zeros(10, 3), 3)
    with pytest.raises(ValueError, match="num_points"):
        wo.farthest_point_sampling(torch.zeros(1, 10, 3), 11)


@pytest.mark.parametrize("one_launch", [False, True], ids=["device_rule", "one_launch"])
@pytest.mark.parametrize("B,N,k", [(3, 20000, 1500), (2, 61200, 4096), (2, 5000, 4990), (1, 40000, 7168),
                                   (2, 9000, 8000)])
def test_sample_without_replacement_gives_the_oracle_sample(device, monkeypatch, one_launch, B, N, k):
    # the device's path (the CPU: candidates, then torch's sort) and the one-launch path forced on
    # every device; k > MAX_SAMPLE sorts every point's key on both
    from warp_obs import downsample

    if one_launch:
        monkeypatch.setattr(downsample, "_one_launch_sample", lambda device: True)
    seed = 77 + k
    got = downsample.sample_without_replacement(B, N, k, seed, device).cpu().numpy()
    assert np.array_equal(got, oracle.sample_without_replacement(B, N, k, seed))


@pytest.mark.parametrize("gather", [True, False], ids=["rows", "indices"])
@pytest.mark.parametrize("B,N,k", [(2, 40000, 7168), (3, 20000, 1500), (2, 7000, 6000)])
def test_one_launch_sample_on_stale_scratch(device, B, N, k, gather):
    # the one-launch kernel called directly on scratch left by something else (not zeros): the
    # oracle's sample (and its rows, where asked), and each cloud's threshold lets at least k and
    # at most CAP keys through
    from warp_obs import _torch as tb
    from warp_obs.kernels import samplesort
    from warp_obs.kernels import pointcloud as kpc
    from warp_obs.kernels.sampling import CAP

    dev = torch.device(device)
    keys = torch.full((B, int(CAP)), -7, dtype=torch.int64, device=dev)
    cursor = torch.full((B, int(samplesort.NB)), 99, dtype=torch.int32, device=dev)
    ordered = torch.full((B, int(CAP)), -3, dtype=torch.int64, device=dev)
    limits = torch.zeros(B, dtype=torch.int64, device=dev)
    idx = torch.full((B, k), -1, dtype=torch.int64, device=dev)
    seed = 5 + k
    src = torch.randn((B, N, 6), device=dev)
    points = torch.full((B, k, 6), -9.0, device=dev)
    rows = dict(src=tb.as_warp(src, dtype=kpc.vec6), points=tb.as_warp(points, dtype=kpc.vec6)) if gather else {}
    samplesort.launch_sample_sorted(seed, N, *(tb.as_warp(a) for a in (keys, cursor, ordered, limits, idx)),
                                    tb.wp_device(dev), tb.wp_stream(dev), **rows)
    want = oracle.sample_without_replacement(B, N, k, seed)
    assert np.array_equal(idx.cpu().numpy(), want)
    if gather:
        np.testing.assert_array_equal(points.cpu().numpy(), src.cpu().numpy()[np.arange(B)[:, None], want])
    else:
        assert (points == -9.0).all()
    through = (oracle.sample_keys(B, N, seed) < limits.cpu().numpy().astype(np.uint64)[:, None]).sum(axis=1)
    assert ((through >= k) & (through <= int(CAP))).all(), through
