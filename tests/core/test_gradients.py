"""Gradients of depth_to_pcd, process_fused_point_cloud and downsample_pcd against OmniGibson's
torch code, re-implemented here in float64 (its float32 literals follow the inputs' dtype), and
torch.autograd.gradcheck. The kernels compute in float32, so gradcheck's finite differences take
a step of 1e-3 (float32 rounding over that step stays below its tolerance); the equality with
the float64 reference is tight, because the backward works in float64 from the inputs as given."""

import math

import numpy as np
import pytest
import torch

import warp_obs as wo
from helpers import random_K, random_depth, random_poses

F64 = torch.float64
FD = dict(eps=1e-3, atol=2e-3, rtol=2e-3)  # gradcheck around a float32 forward


# ---- OmniGibson's torch code (obs_utils, transform_utils) in the inputs' dtype ---------------

def ref_quat2mat(q):
    q = q / torch.norm(q, dim=-1, keepdim=True)
    outer = q.unsqueeze(-1) * q.unsqueeze(-2)
    xx, yy, zz = outer[..., 0, 0], outer[..., 1, 1], outer[..., 2, 2]
    xy, xz, yz = outer[..., 0, 1], outer[..., 0, 2], outer[..., 1, 2]
    xw, yw, zw = outer[..., 0, 3], outer[..., 1, 3], outer[..., 2, 3]
    m = torch.stack([1 - 2 * (yy + zz), 2 * (xy - zw), 2 * (xz + yw),
                     2 * (xy + zw), 1 - 2 * (xx + zz), 2 * (yz - xw),
                     2 * (xz - yw), 2 * (yz + xw), 1 - 2 * (xx + yy)], dim=-1)
    return m.reshape(*q.shape[:-1], 3, 3)


def ref_euler2mat(e):
    r, p, y = e.unbind(-1)
    cr, sr, cp, sp, cy, sy = torch.cos(r), torch.sin(r), torch.cos(p), torch.sin(p), torch.cos(y), torch.sin(y)
    return torch.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr,
                        sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr,
                        -sp, cp * sr, cp * cr], -1).reshape(*e.shape[:-1], 3, 3)


def ref_depth_to_pcd(depth, rel_pose, K):
    dtype = depth.dtype
    original_shape = depth.shape
    depth = depth.reshape(-1, original_shape[-2], original_shape[-1])
    rel_pose = rel_pose.reshape(-1, 7)
    B, H, W = depth.shape
    device = depth.device
    rel_rot = ref_quat2mat(rel_pose[:, 3:])
    rot_add = ref_euler2mat(torch.tensor([np.pi, 0, 0], dtype=dtype, device=device))
    tf = torch.eye(4, dtype=dtype, device=device).unsqueeze(0).expand(B, 4, 4).clone()
    tf[:, :3, :3] = torch.matmul(rel_rot, rot_add)
    tf[:, :3, 3] = rel_pose[:, :3]
    y, x = torch.meshgrid(torch.arange(H, device=device), torch.arange(W, device=device), indexing="ij")
    u, v = x.unsqueeze(0).expand(B, H, W), y.unsqueeze(0).expand(B, H, W)
    uv = torch.stack([u, v, torch.ones_like(u)], dim=-1).to(dtype)
    Kinv = torch.linalg.inv(K).to(device)
    pc_camera = depth.unsqueeze(-1) * torch.matmul(uv, Kinv.transpose(-2, -1))
    homo = torch.cat([pc_camera, torch.ones_like(pc_camera[..., :1])], dim=-1).view(B, -1, 4)
    pc_base = torch.matmul(homo, tf.transpose(-2, -1))
    return pc_base[..., :3].view(*original_shape, 3)


def ref_fused(obs, camera_intrinsics, pcd_range, idx=None):
    """The seed's process_fused_point_cloud (on the inputs' device, ready clouds by channel as
    warp-obs reads them); ``idx`` (frames, n): the sample's indices, gathered as downsample_pcd."""
    rgb_pcd = []
    for i, (cam, K) in enumerate(camera_intrinsics.items()):
        if f"{cam}::pointcloud" in obs:
            pcd = obs[f"{cam}::pointcloud"]
            rgb_pcd.append(torch.cat([pcd[..., :3] / 255.0, pcd[..., 3:]], dim=-1))
        else:
            pcd = ref_depth_to_pcd(obs[f"{cam}::depth_linear"], obs["cam_rel_poses"][..., 7 * i:7 * i + 7], K)
            rgb_pcd.append(torch.cat([obs[f"{cam}::rgb"][..., :3] / 255.0, pcd], dim=-1).flatten(-3, -2))
    fused = torch.cat(rgb_pcd, dim=-2)
    x_min, x_max, y_min, y_max, z_min, z_max = pcd_range
    mask = ((fused[..., 3] >= x_min) & (fused[..., 3] <= x_max) & (fused[..., 4] >= y_min)
            & (fused[..., 4] <= y_max) & (fused[..., 5] >= z_min) & (fused[..., 5] <= z_max))
    fused[~mask] = 0.0
    if idx is None:
        return fused
    flat = fused.reshape(-1, fused.shape[-2], 6)
    out = flat[torch.arange(flat.shape[0], device=flat.device).unsqueeze(1), idx]
    return out.reshape(*fused.shape[:-2], idx.shape[1], 6)


# ---- inputs ----------------------------------------------------------------------------

def _leaf(x, device, dtype=F64):
    return torch.tensor(np.asarray(x), dtype=dtype, device=device).requires_grad_()


def _small_K(rng, H, W):
    f = rng.uniform(3.0, 6.0)
    return np.array([[f * rng.uniform(0.9, 1.1), rng.uniform(-0.2, 0.2), W / 2 + rng.uniform(-0.5, 0.5)],
                     [0.0, f, H / 2 + rng.uniform(-0.5, 0.5)],
                     [0.0, 0.0, 1.0]])


def _box(points, margin):
    """A crop box that holds every y and z and cuts x in a gap at least ``2 margin`` wide, where
    the camera with the fewest points on one side has the most; None where no cut leaves every
    camera points on both sides. points: (F, N, 3) a camera."""
    flat = [p[..., 0][np.isfinite(p[..., 0])] for p in points]
    x = np.sort(np.concatenate(flat))
    cuts = [0.5 * (a + b) for a, b in zip(x[:-1], x[1:]) if b - a > 2 * margin]

    def balance(cut):
        return min(min((v >= cut).mean(), (v < cut).mean()) for v in flat)

    cut = max(cuts, key=balance, default=None)
    if cut is None or balance(cut) == 0:
        return None
    p = np.concatenate([q.reshape(-1, 3) for q in points])
    p = p[np.all(np.isfinite(p), -1)]
    return (cut, float(x[-1]) + 1.0, float(p[:, 1].min()) - 1.0, float(p[:, 1].max()) + 1.0,
            float(p[:, 2].min()) - 1.0, float(p[:, 2].max()) + 1.0)


def _fused_obs(rng, device, lead=(2,), sizes=((4, 5), (3, 6)), pointcloud_cam=None, dtype=F64, margin=1e-3):
    """obs, intrinsics and a box for len(sizes) cameras, every tensor a float leaf that requires
    grad (camera 0's rgb has 4 channels). Drawn again (from ``rng``) where no box cuts every
    camera's points in two: the rotations' spread makes that rare, and such inputs would not
    check the crop's gradients."""
    for _ in range(100):
        drawn = _draw_fused_obs(rng, device, lead, sizes, pointcloud_cam, dtype, margin)
        if drawn[2] is not None:
            return drawn
    raise AssertionError("no draw of 100 left every camera points on both sides of one cut")


def _draw_fused_obs(rng, device, lead, sizes, pointcloud_cam, dtype, margin):
    F = math.prod(lead)
    n = len(sizes)
    poses = random_poses(rng, F * n).reshape(F, n, 7)
    poses[..., :3] = rng.uniform(-0.3, 0.3, size=(F, n, 3))
    # unnormalised quaternions of rotations within about 0.6 rad of one another: every camera
    # looks down -z, so one cut in x leaves each some points on both sides
    q = np.concatenate([rng.normal(0, 0.3, (F, n, 3)), np.ones((F, n, 1))], -1)
    poses[..., 3:] = q * rng.uniform(0.5, 2.0, (F, n, 1))
    obs = {"cam_rel_poses": _leaf(poses.reshape(*lead, 7 * n), device, dtype)}
    intr, points = {}, []
    for i, (H, W) in enumerate(sizes):
        name = f"cam{i}"
        intr[name] = _leaf(_small_K(rng, H, W), "cpu", dtype)
        if i == pointcloud_cam:
            pcd = np.concatenate([rng.uniform(0, 255, (F, H * W, 3)), rng.uniform(-1.5, 1.5, (F, H * W, 3))], -1)
            obs[f"{name}::pointcloud"] = _leaf(pcd.reshape(*lead, H * W, 6), device, dtype)
            points.append(pcd[..., 3:])
            continue
        obs[f"{name}::depth_linear"] = _leaf(rng.uniform(0.5, 2.0, size=(*lead, H, W)), device, dtype)
        obs[f"{name}::rgb"] = _leaf(rng.uniform(0, 255, size=(*lead, H, W, 4 if i == 0 else 3)), device, dtype)
        with torch.no_grad():
            pose = obs["cam_rel_poses"][..., 7 * i:7 * i + 7]
            p = ref_depth_to_pcd(obs[f"{name}::depth_linear"].double(), pose.double(), intr[name].double())
        points.append(p.reshape(F, H * W, 3).cpu().numpy())
    return obs, intr, _box(points, margin)


def _named(obs, intr):
    """{name: leaf} of the inputs that require grad, obs's then the intrinsics'."""
    return {k: v for k, v in (*obs.items(), *intr.items()) if v.requires_grad}


def _grads(out, inputs, grad):
    return torch.autograd.grad(out, list(inputs), grad, allow_unused=True)


def _assert_grads(got, want, rtol=1e-9, equal_nan=False):
    for g, w in zip(got, want):
        if w is None:  # an input the seed does not read (a ready cloud's K): none either
            assert g is None
            continue
        assert g is not None and g.dtype == w.dtype and g.shape == w.shape
        scale = float(w[torch.isfinite(w)].abs().max()) if torch.isfinite(w).any() else 1.0
        torch.testing.assert_close(g, w, rtol=rtol, atol=rtol * scale, equal_nan=equal_nan)


# ---- depth_to_pcd ----------------------------------------------------------------------

@pytest.mark.parametrize("lead", [(3,), (2, 2)])
def test_depth_to_pcd_gradients_equal_float64_reference(device, rng, lead):
    H, W = int(rng.integers(3, 12)), int(rng.integers(3, 12))
    F = math.prod(lead)
    depth = random_depth(rng, (*lead, H, W), special=False)
    depth.reshape(F, -1)[0, int(rng.integers(H * W))] = np.nan  # frame 0's pose and K grads are NaN, as torch's
    inputs = (_leaf(depth, device), _leaf(random_poses(rng, F).reshape(*lead, 7), device),
              _leaf(random_K(rng, H, W), "cpu"))
    out = wo.depth_to_pcd(*inputs)
    assert out.grad_fn is not None and out.dtype == torch.float32
    grad = torch.randn(out.shape, device=device)
    want = _grads(ref_depth_to_pcd(*inputs), inputs, grad.double())
    got = _grads(out, inputs, grad)
    _assert_grads(got, want, equal_nan=True)
    assert torch.isfinite(got[0]).all() and torch.isfinite(got[1].reshape(F, 7)[1:]).all()


def test_depth_to_pcd_float32_inputs_and_constant_K(device, rng):
    H, W, F = 6, 7, 2
    depth = torch.tensor(random_depth(rng, (F, H, W), special=False), dtype=torch.float32, device=device)
    pose = torch.tensor(random_poses(rng, F), dtype=torch.float32, device=device)
    K = random_K(rng, H, W).astype(np.float32)  # host numpy: a constant
    pose.requires_grad_()
    out = wo.depth_to_pcd(depth, pose, K)
    grad = torch.randn(out.shape, device=device)
    (got,) = _grads(out, (pose,), grad)
    assert got.dtype == torch.float32
    p64 = pose.detach().double().requires_grad_()
    (want,) = _grads(ref_depth_to_pcd(depth.double(), p64, torch.tensor(K, dtype=F64)), (p64,), grad.double())
    torch.testing.assert_close(got.double(), want, rtol=1e-5, atol=1e-5 * float(want.abs().max()))
    assert depth.grad is None


def test_depth_to_pcd_gradcheck(device):
    rng = np.random.default_rng(7)
    inputs = (_leaf(rng.uniform(0.5, 2.0, (2, 3, 4)), device), _leaf(random_poses(rng, 2), device),
              _leaf(_small_K(rng, 3, 4), "cpu"))
    assert torch.autograd.gradcheck(wo.depth_to_pcd, inputs, **FD)


# ---- process_fused_point_cloud ---------------------------------------------------------

def _sample_args(sample, total):
    if sample is None:
        return {}
    n = total + 7 if sample == "pad" else total // 3
    return dict(pcd_num_points=n, use_fps=sample == "fps", seed=11)


def _sampled_idx(obs, intr, box, kw):
    """The indices the sampled call takes: downsample_pcd's of the whole cloud, for the same seed."""
    if not kw:
        return None
    with torch.no_grad():
        full = wo.process_fused_point_cloud(obs, intr, box)
        sampled = wo.process_fused_point_cloud(obs, intr, box, **kw)
    rows, idx = wo.downsample_pcd(full, kw["pcd_num_points"], use_fps=kw["use_fps"], seed=kw["seed"])
    torch.testing.assert_close(sampled, rows.reshape(sampled.shape), rtol=0, atol=0)
    return idx


@pytest.mark.parametrize("sample", [None, "random", "fps", "pad"])
def test_fused_gradients_equal_float64_reference(device, rng, sample):
    obs, intr, box = _fused_obs(rng, device, sizes=((4, 5), (5, 3), (3, 6)), pointcloud_cam=1)
    kw = _sample_args(sample, 4 * 5 + 5 * 3 + 3 * 6)
    out = wo.process_fused_point_cloud(obs, intr, box, **kw)
    assert out.grad_fn is not None and out.dtype == torch.float32
    zeroed = (out.detach() == 0).all(-1).float().mean()
    assert 0 < zeroed < 1 or sample == "fps"  # the crop zeroes some points (FPS takes one of them at most)
    named = _named(obs, intr)
    grad = torch.randn(out.shape, device=device)
    got = _grads(out, named.values(), grad)
    want = _grads(ref_fused(obs, intr, box, _sampled_idx(obs, intr, box, kw)), named.values(), grad.double())
    _assert_grads(got, want)
    got = dict(zip(named, got))
    assert float(got["cam_rel_poses"].abs().max()) > 0
    if sample is None:
        assert float(got["cam0"].abs().max()) > 0 and float(got["cam2"].abs().max()) > 0
    assert torch.equal(got["cam0::rgb"][..., 3], torch.zeros_like(got["cam0::rgb"][..., 3]))  # alpha: none


@pytest.mark.parametrize("sample", [None, "fps"])
def test_fused_gradcheck(device, sample):
    rng = np.random.default_rng(3)
    obs, intr, box = _fused_obs(rng, device, lead=(1,), sizes=((3, 4), (2, 3)), margin=0.03)
    named = _named(obs, intr)
    kw = _sample_args(sample, 3 * 4 + 2 * 3)

    def fn(*values):
        v = dict(zip(named, values))
        return wo.process_fused_point_cloud({k: v[k] for k in obs}, {k: v[k] for k in intr}, box, **kw)

    assert torch.autograd.gradcheck(fn, list(named.values()), **FD)


def test_fused_cropped_nan_depth_passes_no_gradient(device, rng):
    # OmniGibson's torch code would give NaN pose and K gradients here (0 * NaN through the crop);
    # a point the crop zeroed passes none, as if its depth had put it outside the box
    obs, intr, box = _fused_obs(rng, device)
    depth = obs["cam0::depth_linear"]
    with torch.no_grad():
        depth[0, 1, 2] = float("nan")
    out = wo.process_fused_point_cloud(obs, intr, box)
    named = _named(obs, intr)
    grad = torch.randn(out.shape, device=device)
    got = _grads(out, named.values(), grad)
    assert all(torch.isfinite(g).all() for g in got)
    far = torch.nan_to_num(depth.detach(), nan=1e4).requires_grad_()  # far outside the box
    ref_named = {**named, "cam0::depth_linear": far}
    want = _grads(ref_fused({k: ref_named.get(k, v) for k, v in obs.items()}, intr, box), ref_named.values(),
                  grad.double())
    _assert_grads(got, want)
    assert got[list(named).index("cam0::depth_linear")][0, 1, 2] == 0


# ---- downsample_pcd --------------------------------------------------------------------

@pytest.mark.parametrize("use_fps", [True, False])
@pytest.mark.parametrize("N,n", [(12, 5), (5, 9)])
def test_downsample_gradcheck(device, use_fps, N, n):
    rng = np.random.default_rng(N)
    cloud = _leaf(rng.uniform(-1, 1, (2, N, 7)), device)
    _, idx = wo.downsample_pcd(cloud, n, use_fps=use_fps, seed=5)
    if N <= n:
        assert (idx[:, N:] < N).all() and len(set(idx[0].tolist())) < n  # padded: rows drawn twice
    assert torch.autograd.gradcheck(lambda c: wo.downsample_pcd(c, n, use_fps=use_fps, seed=5)[0], (cloud,))


@pytest.mark.parametrize("use_fps", [True, False])
@pytest.mark.parametrize("N,n", [(300, 40), (30, 45)])
def test_downsample_float32_rows(device, rng, use_fps, N, n):
    # [r, g, b, x, y, z] float32 rows: the Warp gather; their gradient is the seed's indexing's
    cloud = torch.tensor(rng.uniform(-1, 1, (2, 3, N, 6)), dtype=torch.float32, device=device).requires_grad_()
    points, idx = wo.downsample_pcd(cloud, n, use_fps=use_fps, seed=9)
    assert points.grad_fn is not None and idx.grad_fn is None and not idx.requires_grad
    grad = torch.randn(points.shape, device=device)
    (got,) = torch.autograd.grad(points, cloud, grad)
    flat = cloud.detach().reshape(6, N, 6).double().requires_grad_()
    ref = flat[torch.arange(6, device=device).unsqueeze(1), idx]
    (want,) = torch.autograd.grad(ref, flat, grad.reshape(6, n, 6).double())
    assert got.dtype == torch.float32
    torch.testing.assert_close(got, want.float().reshape(got.shape), rtol=0, atol=0)


# ---- the path taken ----------------------------------------------------------------------

def _calls(rng, device):
    """(name, f(inputs...), the inputs) for each differentiable function."""
    H, W = 5, 6
    depth_args = [torch.tensor(random_depth(rng, (2, H, W)), dtype=torch.float32, device=device),
                  torch.tensor(random_poses(rng, 2), dtype=torch.float32, device=device),
                  torch.tensor(random_K(rng, H, W), dtype=torch.float32)]
    obs, intr, box = _fused_obs(rng, device, dtype=torch.float32, pointcloud_cam=1)
    intr["cam1"] = np.eye(3)  # a ready cloud's K is never read
    names = [k for k in obs] + [k for k in intr]

    def fused(*values, **kw):
        o = dict(zip(names[:len(obs)], values[:len(obs)]))
        return wo.process_fused_point_cloud(o, dict(zip(names[len(obs):], values[len(obs):])), box, **kw)

    cloud = [torch.tensor(rng.uniform(-1, 1, (3, 50, 6)), dtype=torch.float32, device=device)]
    fused_args = [*obs.values(), *intr.values()]
    return [
        ("depth_to_pcd", wo.depth_to_pcd, depth_args),
        ("fused", fused, fused_args),
        ("fused_random", lambda *v: fused(*v, pcd_num_points=20, use_fps=False, seed=1), fused_args),
        ("fused_fps", lambda *v: fused(*v, pcd_num_points=20, seed=1), fused_args),
        ("downsample_random", lambda c: wo.downsample_pcd(c, 20, use_fps=False, seed=2)[0], cloud),
        ("downsample_fps", lambda c: wo.downsample_pcd(c, 20, seed=2)[0], cloud),
        ("downsample_pad", lambda c: wo.downsample_pcd(c, 70, seed=2)[0], cloud),
    ]


def _detached(a, requires_grad=False):
    return a.detach().requires_grad_(requires_grad) if isinstance(a, torch.Tensor) else a


@pytest.mark.parametrize("one_launch", [False, True], ids=["device_rule", "one_launch"])
def test_grad_fn_only_where_an_input_requires_grad_and_same_values(device, rng, monkeypatch, one_launch):
    # one_launch: CUDA's random sample (which gathers its rows in its own launch) on every device
    from warp_obs import downsample

    if one_launch:
        monkeypatch.setattr(downsample, "_one_launch_sample", lambda device: True)
    for name, f, args in _calls(rng, device):
        plain = [_detached(a) for a in args]
        first = f(*plain)
        again = f(*plain)  # a structure seen before: replayed where it can be
        assert first.grad_fn is None and again.grad_fn is None, name
        for i in range(len(args)):
            if not isinstance(args[i], torch.Tensor):
                continue
            leaves = [_detached(a, j == i) for j, a in enumerate(args)]
            out = f(*leaves)
            assert out.grad_fn is not None, f"{name}: input {i}"
            torch.testing.assert_close(out.detach(), first, rtol=0, atol=0, equal_nan=True)
            with torch.no_grad():
                quiet = f(*leaves)
            assert quiet.grad_fn is None, name
            torch.testing.assert_close(quiet, first, rtol=0, atol=0, equal_nan=True)
        torch.testing.assert_close(again, first, rtol=0, atol=0, equal_nan=True)


@pytest.mark.parametrize("threads", [3, 7])
def test_pixels_split_over_threads_give_the_same_gradients(device, rng, monkeypatch, threads):
    # on CUDA a frame's pixels are split over threads, each summing its own partial; the same
    # split is forced here on any device (the CPU takes a frame in one thread)
    from warp_obs.kernels import pointcloud_vjp as kvjp

    obs, intr, box = _fused_obs(rng, device, sizes=((5, 7), (4, 6)))
    named = _named(obs, intr)
    depth_in = (obs["cam0::depth_linear"], obs["cam_rel_poses"][..., :7], intr["cam0"])

    def grads():
        out = [wo.process_fused_point_cloud(obs, intr, box), wo.depth_to_pcd(*depth_in)]
        torch.manual_seed(0)
        return [_grads(o, named.values(), torch.randn(o.shape, device=device)) for o in out]

    base = grads()
    split = []
    monkeypatch.setattr(kvjp, "vjp_threads", lambda dev, pixels: split.append(min(threads, pixels)) or split[-1])
    got = grads()
    assert split and set(split) == {threads}
    for g, w in zip(got, base):
        _assert_grads(g, w, rtol=1e-12)


def test_second_derivative_raises(device, rng):
    # the seed's torch code has second derivatives; the backward kernels have none, and say so
    # (rather than leave their share of a second derivative out)
    for name, f, args in _calls(rng, device):
        leaves = [_detached(a, True) for a in args]
        tensors = [a for a in leaves if isinstance(a, torch.Tensor)]
        out = f(*leaves)
        function = {"depth": "depth_to_pcd", "fused": "process_fused_point_cloud"}.get(name.split("_")[0],
                                                                                     "downsample_pcd")
        with pytest.raises(RuntimeError, match=f"{function}: second derivatives are not supported"):
            torch.autograd.grad((out ** 2).sum(), tensors, create_graph=True, allow_unused=True)
        assert all(g is not None for g in torch.autograd.grad((out ** 2).sum(), tensors[:1]))


def test_capture_refusal_names_the_inputs_that_require_grad(device, rng, monkeypatch):
    # what a CUDA graph capture sees, on any device: the calls that would record a gradient raise,
    # naming their inputs that require grad; the others run as before
    for name, f, args in _calls(rng, device):
        plain = [_detached(a) for a in args]
        want = f(*plain)
        with monkeypatch.context() as m:
            m.setattr(torch.cuda, "is_initialized", lambda: True)
            m.setattr(torch.cuda, "is_current_stream_capturing", lambda: True)
            torch.testing.assert_close(f(*plain), want, rtol=0, atol=0, equal_nan=True)
            # the last input of a downsample, the second of the others (rel_pose, a depth image)
            k = min(1, len(args) - 1)
            leaves = [_detached(a, j == k) for j, a in enumerate(args)]
            expect = {"depth": r"depth_to_pcd: rel_pose", "downsample": r"downsample_pcd: color_pcd",
                      "fused": r"process_fused_point_cloud: obs\['cam0::depth_linear'\]"}[name.split("_")[0]]
            with pytest.raises(RuntimeError, match=expect + " requires grad, but a CUDA graph is being captured"):
                f(*leaves)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_graph_capture_with_inputs_that_require_grad_raises(rng):
    device = torch.device("cuda")
    H, W = 4, 5
    depth = torch.rand(2, H, W, device=device) + 0.5
    pose = torch.tensor(random_poses(rng, 2), dtype=torch.float32, device=device)
    K = torch.tensor(random_K(rng, H, W), dtype=torch.float32)
    cloud = torch.rand(1, 30, 6, device=device, requires_grad=True)
    obs, intr, box = _fused_obs(rng, device, dtype=torch.float32)
    wo.depth_to_pcd(depth, pose, K)  # K's device copy made before the capture
    stream = torch.cuda.Stream()
    stream.wait_stream(torch.cuda.current_stream())
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.stream(stream):
        with torch.cuda.graph(graph, stream=stream):
            with pytest.raises(RuntimeError, match=r"depth_to_pcd: rel_pose requires grad.*CUDA graph"):
                wo.depth_to_pcd(depth, pose.requires_grad_(), K)
            with pytest.raises(RuntimeError, match=r"downsample_pcd: color_pcd requires grad"):
                wo.downsample_pcd(cloud, 8)
            with pytest.raises(RuntimeError, match=r"process_fused_point_cloud: obs\['cam_rel_poses'\], "
                                                   r"obs\['cam0::depth_linear'\], .* require grad"):
                wo.process_fused_point_cloud(obs, intr, box)
            with torch.no_grad():
                out = wo.depth_to_pcd(depth, pose, K)  # no grad recorded: captured as before
    graph.replay()
    torch.cuda.synchronize()
    torch.testing.assert_close(out, wo.depth_to_pcd(depth, pose.detach(), K), rtol=0, atol=0)

