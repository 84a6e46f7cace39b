"""Fused calls replayed (warp_obs/_plans.py): a second call of the same structure relaunches the
first call's recorded commands on its own memory; every replayed call must compute what a full
call computes, for new values at new addresses, and a change of structure must not replay."""

import contextlib
import threading

import numpy as np

import pytest
import torch

import warp_obs as wo
from warp_obs import _plans
from warp_obs import _pointcloud_plans as pcp
from warp_obs import pointcloud as pc
import oracle
from test_pointcloud import BOUNDS, _check_fused, _obs


@pytest.fixture(autouse=True)
def _no_plans():
    _plans.plans().items.clear()
    yield
    _plans.plans().items.clear()


@pytest.fixture
def full_calls(monkeypatch):
    """Counts the calls that run in full (validate and build their launches)."""
    calls = []
    gather = pc._gather_cameras

    def counted(*args):
        calls.append(1)
        return gather(*args)

    monkeypatch.setattr(pc, "_gather_cameras", counted)
    return calls


def _fresh(obs):
    # equal layouts, new memory and new values: what the next step of a policy loop passes
    # (small steps: the cameras stay in the box, a share of the points kept)
    return {k: (v + 0.05 * (torch.rand_like(v.float()) - 0.5).to(v.dtype) if v.is_floating_point() else v.flip(0))
            .contiguous() for k, v in obs.items()}


SIZES = [(12, 14), (9, 8), (10, 11)]


def test_replayed_calls_match_the_oracle_on_new_memory(device, rng, full_calls):
    lead = (3,)
    intr = None
    for _ in range(4):
        # new depth, colour and poses each step; the first step's K (the key holds K's value)
        obs, K_step, cams, poses = _obs(rng, device, lead, SIZES)
        intr = intr or K_step
        cams = [(d, rgb, intr[f"cam{i}"].numpy()) for i, (d, rgb, _) in enumerate(cams)]
        got = wo.process_fused_point_cloud(obs, intr, BOUNDS)
        _check_fused(got, cams, poses, lead)
    assert len(full_calls) == 1 and len(_plans.plans()) == 1


def test_replay_equals_a_full_call_bit_for_bit(device, rng, monkeypatch):
    obs, intr, _, _ = _obs(rng, device, (2, 2), SIZES, channels=4)
    obs["cam1::rgb"] = obs["cam1::rgb"].movedim(-1, -3).contiguous().movedim(-3, -1)  # a strided view
    obs["cam2::depth_linear"] = obs["cam2::depth_linear"].double()  # converted each call
    wo.process_fused_point_cloud(obs, intr, BOUNDS)
    for _ in range(3):
        obs = _fresh(obs)
        obs["cam1::rgb"] = obs["cam1::rgb"].movedim(-1, -3).contiguous().movedim(-3, -1)
        got = wo.process_fused_point_cloud(obs, intr, BOUNDS)
        _plans.plans().items.clear()
        want = wo.process_fused_point_cloud(obs, intr, BOUNDS)
        torch.testing.assert_close(got, want, rtol=0, atol=0)
        assert (got != 0).any(-1).float().mean() > 0.05


def test_structure_changes_run_in_full(device, rng, full_calls):
    obs, intr, cams, poses = _obs(rng, device, (2,), SIZES)
    wo.process_fused_point_cloud(obs, intr, BOUNDS)
    wo.process_fused_point_cloud(obs, intr, BOUNDS)
    assert len(full_calls) == 1
    # another K value, box, batch, dtype or layout is another structure
    intr2 = dict(intr, cam1=intr["cam1"] * torch.tensor([[1.1], [1.0], [1.0]]))
    got = wo.process_fused_point_cloud(obs, intr2, BOUNDS)
    cams2 = [c if i != 1 else (c[0], c[1], intr2["cam1"].numpy()) for i, c in enumerate(cams)]
    _check_fused(got, cams2, poses, (2,))
    box = tuple(0.9 * b for b in BOUNDS)
    _check_fused(wo.process_fused_point_cloud(obs, intr, box), cams, poses, (2,), bounds=box)
    half = {k: v[:1] for k, v in obs.items()}
    _check_fused(wo.process_fused_point_cloud(half, intr, BOUNDS), [(d[:1], r[:1], K) for d, r, K in cams],
                 poses[:1], (1,))
    wo.process_fused_point_cloud(dict(obs, **{"cam0::rgb": obs["cam0::rgb"].float()}), intr, BOUNDS)
    assert len(full_calls) == 5 and len(_plans.plans()) == 5
    # and the first structure is still replayed
    wo.process_fused_point_cloud(obs, intr, BOUNDS)
    assert len(full_calls) == 5


def test_shared_inputs_are_part_of_the_structure(device, rng):
    # one tensor for two cameras, then two: the replay must not bind both to the first
    obs, intr, _, _ = _obs(rng, device, (2,), [(10, 10), (10, 10)])
    intr["cam1"] = intr["cam0"]
    shared = dict(obs, **{"cam1::depth_linear": obs["cam0::depth_linear"], "cam1::rgb": obs["cam0::rgb"]})
    wo.process_fused_point_cloud(shared, intr, BOUNDS)
    got = wo.process_fused_point_cloud(obs, intr, BOUNDS)
    _plans.plans().items.clear()
    torch.testing.assert_close(got, wo.process_fused_point_cloud(obs, intr, BOUNDS), rtol=0, atol=0)
    assert not torch.equal(got[:, :100], got[:, 100:])


def test_ready_clouds_and_no_depth(device, rng):
    obs, intr, _, _ = _obs(rng, device, (2,), SIZES, pointcloud_cam=1)
    clouds = {"a::pointcloud": obs["cam1::pointcloud"]}
    for inputs, cams in ((obs, intr), (clouds, {"a": torch.eye(3)})):
        wo.process_fused_point_cloud(inputs, cams, BOUNDS)
        fresh = _fresh(inputs)
        got = wo.process_fused_point_cloud(fresh, cams, BOUNDS)
        _plans.plans().items.clear()
        torch.testing.assert_close(got, wo.process_fused_point_cloud(fresh, cams, BOUNDS), rtol=0, atol=0)


def test_replayed_call_still_checks_its_poses(device, rng):
    obs, intr, _, _ = _obs(rng, device, (2,), SIZES)
    wo.process_fused_point_cloud(obs, intr, BOUNDS)
    bad = _fresh(obs)
    bad["cam_rel_poses"][1, 7 * 2 + 3] = float("nan")
    with pytest.raises(ValueError, match=r"non-finite pose for camera 'cam2'.*frame 1"):
        wo.process_fused_point_cloud(bad, intr, BOUNDS)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("side", [False, True])
def test_pose_check_waits_for_the_poses_producer(rng, side):
    # the check runs on its own stream: it must still see a NaN written behind queued work
    dev = torch.device("cuda")
    obs, intr, _, _ = _obs(rng, dev, (2,), SIZES)
    wo.process_fused_point_cloud(obs, intr, BOUNDS)
    stream = torch.cuda.Stream() if side else torch.cuda.current_stream()
    for replayed in (True, False):
        bad = _fresh(obs)
        torch.cuda.synchronize()
        with torch.cuda.stream(stream), (contextlib.nullcontext() if replayed else _plans.disabled()):
            torch.cuda._sleep(20_000_000)  # tens of ms of spinning ahead of the write
            bad["cam_rel_poses"][1, 7 * 2 + 3] = float("nan")
            with pytest.raises(ValueError, match=r"non-finite pose for camera 'cam2'.*frame 1"):
                wo.process_fused_point_cloud(bad, intr, BOUNDS)
    torch.cuda.synchronize()


def test_host_value_keys():
    K = torch.eye(3)
    assert pcp.host_value(K) == pcp.host_value(K.clone())
    assert pcp.host_value(K) != pcp.host_value(K.double())
    assert pcp.host_value(K.numpy()) == pcp.host_value(K.numpy().copy())
    assert pcp.host_value(K.to(torch.bfloat16)) is None  # numpy has no bfloat16: a full call
    assert pcp.host_value([[1, 0, 0], [0, 1, 0], [0, 0, 1]]) is None


def test_disabled_runs_in_full_on_its_thread_only(device, rng, full_calls):
    # inside disabled() a call neither replays a stored plan nor stores one; other threads, and
    # this one after the block (nested blocks included), plan as before
    obs, intr, _, _ = _obs(rng, device, (2,), SIZES)
    half = {k: v[:1] for k, v in obs.items()}
    want = wo.process_fused_point_cloud(obs, intr, BOUNDS)
    assert len(full_calls) == 1 and len(_plans.plans()) == 1
    seen = []
    with _plans.disabled():
        with _plans.disabled():
            assert not _plans.active()
        assert not _plans.active()
        thread = threading.Thread(target=lambda: seen.append(_plans.active()))
        thread.start()
        thread.join()
        for _ in range(2):
            assert torch.equal(wo.process_fused_point_cloud(obs, intr, BOUNDS), want)
        wo.process_fused_point_cloud(half, intr, BOUNDS)
        assert len(full_calls) == 4 and len(_plans.plans()) == 1
    assert _plans.active() and seen == [True]
    assert torch.equal(wo.process_fused_point_cloud(obs, intr, BOUNDS), want)
    wo.process_fused_point_cloud(half, intr, BOUNDS)
    assert len(full_calls) == 5 and len(_plans.plans()) == 2


def test_threads_replay_their_own_plans(device, rng):
    # plans (and the commands they rewrite) are per thread
    obs, intr, _, _ = _obs(rng, device, (2,), SIZES)
    inputs = [_fresh(obs) for _ in range(4)]
    want = []
    for x in inputs:
        _plans.plans().items.clear()
        want.append(wo.process_fused_point_cloud(x, intr, BOUNDS))
    errors = []

    def worker(i):
        try:
            for _ in range(6):
                got = wo.process_fused_point_cloud(inputs[i], intr, BOUNDS)
                if not torch.equal(got, want[i]):
                    errors.append(i)
        except Exception as exc:  # reported below
            errors.append(exc)

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA graphs need CUDA")
def test_replay_in_a_cuda_graph(rng):
    device = torch.device("cuda")
    obs, intr, _, _ = _obs(rng, device, (2,), SIZES)
    wo.process_fused_point_cloud(obs, intr, BOUNDS)
    static = _fresh(obs)
    wo.process_fused_point_cloud(static, intr, BOUNDS)
    torch.cuda.synchronize()
    g = torch.cuda.CUDAGraph()
    with torch.cuda.graph(g):
        out = wo.process_fused_point_cloud(static, intr, BOUNDS)
    nxt = _fresh(obs)
    for k, v in static.items():
        v.copy_(nxt[k])
    g.replay()
    torch.cuda.synchronize()
    _plans.plans().items.clear()
    torch.testing.assert_close(out, wo.process_fused_point_cloud(static, intr, BOUNDS), rtol=0, atol=0)


def test_unbound_memory_is_not_planned():
    # a launch reading memory no role or kept tensor holds must not be replayed
    from warp_obs.kernels import replay

    rec = replay.Recording()
    a, b = torch.zeros(4), torch.zeros(4)
    rec.commands.append((object(), [(1, a.data_ptr()), (2, b.data_ptr() + 4)]))
    plan = _plans.CallPlan(rec, [a], kept=[b])
    assert plan.commands[0][1] == [(1, 0, 0)]
    with pytest.raises(_plans.Unplannable):
        _plans.CallPlan(rec, [a])
    rec.complete = False
    with pytest.raises(_plans.Unplannable):
        _plans.CallPlan(rec, [a, b])


def test_replayed_call_warns_of_a_misordered_robot(device, rng):
    from warp_obs.constants import ROBOT_CAMERA_NAMES

    names = list(ROBOT_CAMERA_NAMES["R1Pro"].values())[::-1]
    obs, intr, _, _ = _obs(rng, device, (1,), SIZES)
    obs = {(names[int(k[3])] + k[4:] if k.startswith("cam") and k[3].isdigit() else k): v for k, v in obs.items()}
    intr = {names[i]: intr[f"cam{i}"] for i in range(3)}
    for _ in range(2):
        with pytest.warns(UserWarning, match="misplaced"):
            wo.process_fused_point_cloud(obs, intr, BOUNDS)
    assert len(_plans.plans()) == 1


def test_unkeyable_inputs_get_the_full_calls_errors(device, rng):
    obs, intr, _, _ = _obs(rng, device, (1,), SIZES)
    wo.process_fused_point_cloud(obs, intr, BOUNDS)
    with pytest.raises(ValueError, match="pcd_range"):
        wo.process_fused_point_cloud(obs, intr, BOUNDS[:4])
    with pytest.raises(TypeError, match="pcd_range"):
        wo.process_fused_point_cloud(obs, intr, "box")
    sparse = dict(obs, **{"cam0::depth_linear": obs["cam0::depth_linear"].cpu().to_sparse()})
    with pytest.raises((TypeError, ValueError), match="cam0::depth_linear"):
        wo.process_fused_point_cloud(sparse, intr, BOUNDS)


@pytest.mark.parametrize("lead", [(3,), (2, 2)])
def test_depth_to_pcd_replays_on_new_memory(device, rng, monkeypatch, lead):
    import math

    import oracle
    from helpers import random_K, random_depth, random_poses

    full = []
    check = pc._poses_2d
    monkeypatch.setattr(pc, "_poses_2d", lambda *a: full.append(1) or check(*a))
    H, W = 11, 13
    K = random_K(rng, H, W).astype(np.float32)
    for dtype in (torch.float32, torch.float32, torch.float64, torch.float64):
        depth = random_depth(rng, lead + (H, W))
        poses = random_poses(rng, math.prod(lead)).reshape(*lead, 7)
        d = torch.tensor(depth, device=device).to(dtype)
        if dtype == torch.float64:
            d = d.transpose(-1, -2).contiguous().transpose(-1, -2)  # strided, and converted each call
        got = wo.depth_to_pcd(d, torch.tensor(poses, dtype=torch.float32, device=device), torch.from_numpy(K))
        want = oracle.depth_to_pcd(d.float().cpu().numpy(), poses.astype(np.float32), K)
        got = got.cpu().numpy()
        finite = np.all(np.isfinite(want), -1)
        assert np.array_equal(np.all(np.isfinite(got), -1), finite)
        np.testing.assert_allclose(got[finite], want[finite], rtol=1e-5, atol=2e-4)
    assert len(full) == 2  # a full call for each dtype, the second call of each replayed
    wo.depth_to_pcd(d, torch.tensor(poses, dtype=torch.float32, device=device), torch.from_numpy(K * 1.5))
    assert len(full) == 3  # another K: another structure


# ---- downsample_pcd replayed: the random sample (the one-launch path) and the padding


@pytest.fixture
def counting_sort(monkeypatch):
    # the CPU's candidates are put in order by torch's sort, which a replay cannot relaunch;
    # CUDA's one-launch sample (candidates and counting sort), put on the CPU, makes the CPU
    # call replayable, as CUDA's is
    from warp_obs import downsample

    monkeypatch.setattr(downsample, "_one_launch_sample", lambda device: True)


def _expected_sample(B, N, k, seed):
    return oracle.sample_without_replacement(B, N, k, seed) if N > k else oracle.pad_indices(B, N, k, seed)


@pytest.mark.parametrize("lead,N,k", [((2, 3), 3000, 700), ((4,), 50, 64), ((), 900, 100)])
def test_replayed_samples_match_the_oracle_for_every_seed(device, rng, counting_sort, lead, N, k):
    from warp_obs import downsample

    B = int(np.prod(lead)) if lead else 1
    planned = 0
    for seed in (5, 2**32 - 3, 5, 123456789):
        pcd = torch.from_numpy(rng.uniform(-2, 2, (*lead, N, 6)).astype(np.float32)).to(device)
        points, idx = wo.downsample_pcd(pcd, k, use_fps=False, seed=seed)
        want = _expected_sample(B, N, k, seed)
        assert np.array_equal(idx.cpu().numpy(), want)
        flat = pcd.reshape(B, N, 6).cpu().numpy()
        assert np.array_equal(points.reshape(B, k, 6).cpu().numpy(), np.take_along_axis(flat, want[..., None], 1))
        assert points.shape == (*lead, k, 6) and points.device == pcd.device
        planned = len(_plans.plans())
        assert _plans.find(downsample._downsample_key(pcd, k, False)) is not None
    assert planned == 1


def test_replayed_sample_draws_the_seed_as_a_full_call(device, rng, counting_sort):
    # seed=None draws from torch's CPU generator, once a call, replayed or not
    pcd = torch.from_numpy(rng.uniform(-2, 2, (3, 2000, 6)).astype(np.float32)).to(device)
    wo.downsample_pcd(pcd, 300, use_fps=False)
    torch.manual_seed(11)
    replayed = [wo.downsample_pcd(pcd, 300, use_fps=False)[1] for _ in range(3)]
    torch.manual_seed(11)
    with _plans.disabled():
        full = [wo.downsample_pcd(pcd, 300, use_fps=False)[1] for _ in range(3)]
    for a, b in zip(replayed, full):
        assert torch.equal(a, b)
    assert not torch.equal(replayed[0], replayed[1])


def test_replayed_sample_of_strided_and_wide_clouds(device, rng, counting_sort):
    # a view with strides (flattened by a copy each call) and a 7-channel cloud (torch's gather)
    base = torch.from_numpy(rng.uniform(-2, 2, (2, 3, 1500, 7)).astype(np.float32)).to(device)
    for pcd in (base[:, :, :, 1:], base.transpose(0, 1), base.double()):
        for seed in (1, 2):
            points, idx = wo.downsample_pcd(pcd, 256, use_fps=False, seed=seed)
            with _plans.disabled():
                points_full, idx_full = wo.downsample_pcd(pcd, 256, use_fps=False, seed=seed)
            assert torch.equal(idx, idx_full) and torch.equal(points, points_full)
            assert np.array_equal(idx.cpu().numpy(), oracle.sample_without_replacement(6, 1500, 256, seed))
    assert len(_plans.plans()) == 3


def test_unreplayable_samples_run_in_full(device, rng):
    # FPS (host decisions between launches) and, on the CPU, torch's candidate sort
    pcd = torch.from_numpy(rng.uniform(-2, 2, (2, 800, 6)).astype(np.float32)).to(device)
    wo.downsample_pcd(pcd, 100, use_fps=True, seed=3)
    assert len(_plans.plans()) == 0
    wo.downsample_pcd(pcd, 100, use_fps=False, seed=3)
    assert len(_plans.plans()) == (0 if device.type == "cpu" else 1)
    with pytest.raises(ValueError, match="num_points"):
        wo.downsample_pcd(pcd, 0, use_fps=False)


# ---- process_fused_point_cloud(pcd_num_points=...) replayed: the random sample and the padding


def _check_sampled(got, cams, poses, n, seed):
    # the sampled rows of the oracle's fused cloud, at the oracle's sample
    want, points = oracle.fused_cloud(cams, poses, BOUNDS)
    F, total = want.shape[:2]
    sel = _expected_sample(F, total, n, seed)[..., None]
    want, points = np.take_along_axis(want, sel, 1), np.take_along_axis(points, sel, 1)
    got = got.cpu().numpy().astype(np.float64).reshape(want.shape)
    ok = ~oracle.near_bounds(points, BOUNDS, 1e-4)
    np.testing.assert_allclose(got[ok], want[ok], rtol=1e-5, atol=2e-4)
    assert np.any(want[ok] != 0, -1).mean() > 0.02


@pytest.mark.parametrize("n", [150, 900])  # fewer points than a frame's 350 (a sample), more (padding)
def test_replayed_sampled_calls_match_the_oracle(device, rng, counting_sort, full_calls, n):
    lead = (2,)
    intr = None
    for seed in (3, 2**31 + 7, 3, 99):
        obs, K_step, cams, poses = _obs(rng, device, lead, SIZES)
        intr = intr or K_step
        cams = [(d, rgb, intr[f"cam{i}"].numpy()) for i, (d, rgb, _) in enumerate(cams)]
        got = wo.process_fused_point_cloud(obs, intr, BOUNDS, pcd_num_points=n, use_fps=False, seed=seed)
        assert got.shape == (*lead, n, 6) and got.device.type == device.type
        _check_sampled(got, cams, poses, n, seed)
        with _plans.disabled():
            full = wo.process_fused_point_cloud(obs, intr, BOUNDS, pcd_num_points=n, use_fps=False, seed=seed)
        assert torch.equal(got, full)
    assert len(full_calls) == 1 + 4 and len(_plans.plans()) == 1


def test_sampled_replays_apart_from_unsampled_and_fps(device, rng, full_calls):
    obs, intr, _, _ = _obs(rng, device, (2,), SIZES)
    for _ in range(2):
        cloud = wo.process_fused_point_cloud(obs, intr, BOUNDS)
        padded = wo.process_fused_point_cloud(obs, intr, BOUNDS, pcd_num_points=500, use_fps=True, seed=1)
        wo.process_fused_point_cloud(obs, intr, BOUNDS, pcd_num_points=100, use_fps=True, seed=1)
    # two plans (the cloud and the padding, which every device replays); FPS runs in full
    assert len(_plans.plans()) == 2 and len(full_calls) == 2 + 2
    total = cloud.shape[1]  # 350 points a frame
    assert torch.equal(padded[:, :total], cloud)
    assert np.array_equal(wo.process_fused_point_cloud(obs, intr, BOUNDS, pcd_num_points=500, seed=8).cpu().numpy(),
                          np.take_along_axis(cloud.cpu().numpy(), oracle.pad_indices(2, total, 500, 8)[..., None], 1))
