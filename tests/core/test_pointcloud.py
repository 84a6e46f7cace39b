import math

import numpy as np
import pytest
import torch
import warp as wp

import warp_obs as wo
from warp_obs.constants import DEFAULT_PCD_RANGE
from helpers import random_K, random_depth, random_poses, strided_copy
import oracle

BOUNDS = DEFAULT_PCD_RANGE


def _assert_points(got, want, atol=2e-4):
    got = got.cpu().numpy().astype(np.float64)
    # a point is finite exactly where the oracle's is (inf may come out as NaN or the reverse)
    finite = np.all(np.isfinite(want), -1)
    assert np.array_equal(np.all(np.isfinite(got), -1), finite)
    np.testing.assert_allclose(got[finite], want[finite], rtol=1e-5, atol=atol)


@pytest.mark.parametrize("time_dim", [False, True])
def test_depth_to_pcd_matches_oracle(device, rng, time_dim):
    lead = (2, 3) if time_dim else (4,)
    H, W = int(rng.integers(5, 40)), int(rng.integers(5, 40))
    depth = random_depth(rng, lead + (H, W))
    poses = random_poses(rng, math.prod(lead)).reshape(*lead, 7)
    K = random_K(rng, H, W)
    got = wo.depth_to_pcd(torch.tensor(depth, dtype=torch.float32, device=device),
                          torch.tensor(poses, dtype=torch.float32, device=device),
                          torch.tensor(K, dtype=torch.float32))
    assert got.shape == lead + (H, W, 3) and got.dtype == torch.float32 and got.device.type == device.type
    want = oracle.depth_to_pcd(depth.astype(np.float32), poses.astype(np.float32), K.astype(np.float32))
    _assert_points(got, want)
    assert np.abs(want[np.isfinite(want)]).max() > 0.5  # the check is not on trivial values


def test_depth_to_pcd_strided_inputs(device, rng):
    B, H, W = 3, 17, 23
    depth = torch.tensor(random_depth(rng, (B, H, W), special=False), dtype=torch.float32, device=device)
    poses = torch.tensor(random_poses(rng, B), dtype=torch.float32, device=device)
    K = torch.tensor(random_K(rng, H, W), dtype=torch.float32)
    ref = wo.depth_to_pcd(depth, poses, K)
    got = wo.depth_to_pcd(strided_copy(depth), strided_copy(poses), K)
    torch.testing.assert_close(got, ref, rtol=0, atol=0)
    # a transposed view: the kernel reads it through its strides
    got_t = wo.depth_to_pcd(depth.transpose(1, 2).contiguous().transpose(1, 2), poses, K)
    torch.testing.assert_close(got_t, ref, rtol=0, atol=0)


def _obs(rng, device, lead, sizes, rgb_dtype=torch.uint8, channels=3, pointcloud_cam=None):
    names = [f"cam{i}" for i in range(len(sizes))]
    F = math.prod(lead)
    poses = random_poses(rng, F * len(sizes)).reshape(F, len(sizes), 7)
    # random orientations, cameras inside the crop box: a good share of points lands inside
    poses[..., :3] = np.array([0.4, 0.0, 0.65]) + rng.uniform(-0.2, 0.2, size=(F, len(sizes), 3))
    obs = {"cam_rel_poses": torch.tensor(poses.reshape(*lead, 7 * len(sizes)), dtype=torch.float32, device=device)}
    intr, cams = {}, []
    for i, (name, (H, W)) in enumerate(zip(names, sizes)):
        K = random_K(rng, H, W)
        intr[name] = torch.tensor(K, dtype=torch.float32)
        if i == pointcloud_cam:
            pcd = np.concatenate([rng.uniform(0, 255, (F, H * W, 3)), rng.uniform(-1.5, 1.5, (F, H * W, 3))], -1)
            pcd[rng.random((F, H * W)) < 0.05, 3] = np.nan
            obs[f"{name}::pointcloud"] = torch.tensor(pcd.reshape(*lead, H * W, 6), dtype=torch.float32, device=device)
            cams.append(("pcd", pcd.astype(np.float32)))
            continue
        depth = random_depth(rng, (F, H, W)) * 0.4
        rgb = rng.integers(0, 256, size=(F, H, W, channels))
        obs[f"{name}::depth_linear"] = torch.tensor(depth.reshape(*lead, H, W), dtype=torch.float32, device=device)
        obs[f"{name}::rgb"] = torch.tensor(rgb.reshape(*lead, H, W, channels), device=device).to(rgb_dtype)
        cams.append((depth.astype(np.float32), rgb, K.astype(np.float32)))
    return obs, intr, cams, poses.reshape(F, -1).astype(np.float32)


def _check_fused(got, cams, poses, lead, bounds=BOUNDS):
    want, points = oracle.fused_cloud(cams, poses, bounds)
    got = got.cpu().numpy().astype(np.float64).reshape(want.shape)
    assert not np.isnan(got).any()
    ambiguous = oracle.near_bounds(points, bounds, 1e-4)
    ok = ~ambiguous
    np.testing.assert_allclose(got[ok], want[ok], rtol=1e-5, atol=2e-4)
    kept = np.any(want[ok] != 0, -1)
    assert 0.02 < kept.mean() < 0.98, f"degenerate test input: {kept.mean():.3f} of points kept"


@pytest.mark.parametrize("lead", [(3,), (2, 2)])
@pytest.mark.parametrize("rgb_dtype", [torch.uint8, torch.float32])
def test_fused_matches_oracle(device, rng, lead, rgb_dtype):
    sizes = [(12, 12), (8, 10), (15, 9)]
    obs, intr, cams, poses = _obs(rng, device, lead, sizes, rgb_dtype=rgb_dtype)
    got = wo.process_fused_point_cloud(obs, intr, BOUNDS)
    assert got.shape == lead + (sum(h * w for h, w in sizes), 6)
    assert got.dtype == torch.float32 and got.device.type == device.type
    _check_fused(got, cams, poses, lead)


def test_fused_rgba_movedim_and_pointcloud_input(device, rng):
    lead = (2,)
    sizes = [(10, 10), (6, 6), (9, 7)]
    obs, intr, cams, poses = _obs(rng, device, lead, sizes, channels=4, pointcloud_cam=1)
    # the job passes loader output (B, 3|4, H, W).movedim(-3, -1): a channel-strided view
    name = "cam2::rgb"
    obs[name] = obs[name].movedim(-1, -3).contiguous().movedim(-3, -1)
    assert not obs[name].is_contiguous()
    got = wo.process_fused_point_cloud(obs, intr, BOUNDS)
    _check_fused(got, cams, poses, lead)


def test_fused_seed_example_bit_exact_colors(device, rng):
    # colours must equal torch's uint8 / 255.0 exactly where kept
    obs, intr, cams, poses = _obs(rng, device, (2,), [(20, 20)])
    got = wo.process_fused_point_cloud(obs, intr, (-10, 10, -10, 10, -10, 10))
    rgb = obs["cam0::rgb"][..., :3].reshape(2, -1, 3) / 255.0
    kept = got[..., 3:].abs().sum(-1) > 0
    assert kept.float().mean() > 0.5
    assert torch.equal(got[..., :3][kept], rgb[kept])


def test_pcd_num_points_validation(device, rng):
    obs, intr, _, _ = _obs(rng, device, (1,), [(4, 4)])
    with pytest.raises(ValueError, match="pcd_num_points"):
        wo.process_fused_point_cloud(obs, intr, BOUNDS, pcd_num_points=0)


class TestBadInput:
    def setup_method(self):
        self.depth = torch.rand(2, 5, 6)
        self.pose = torch.rand(2, 7)
        self.K = torch.eye(3)

    def test_depth_ndim(self):
        with pytest.raises(ValueError, match="depth"):
            wo.depth_to_pcd(torch.rand(5), self.pose, self.K)

    def test_depth_dtype(self):
        with pytest.raises(TypeError, match="depth"):
            wo.depth_to_pcd(torch.ones(2, 5, 6, dtype=torch.int32), self.pose, self.K)

    def test_depth_not_tensor(self):
        with pytest.raises(TypeError, match="depth"):
            wo.depth_to_pcd([[1.0]], self.pose, self.K)

    def test_pose_length(self):
        with pytest.raises(ValueError, match="rel_pose"):
            wo.depth_to_pcd(self.depth, torch.rand(2, 6), self.K)

    def test_batch_mismatch(self):
        with pytest.raises(ValueError, match="rel_pose"):
            wo.depth_to_pcd(self.depth, torch.rand(3, 7), self.K)

    def test_K_shape(self):
        with pytest.raises(ValueError, match="K"):
            wo.depth_to_pcd(self.depth, self.pose, torch.eye(4))

    def _obs(self):
        return {"c::depth_linear": torch.rand(2, 4, 4), "c::rgb": torch.zeros(2, 4, 4, 3, dtype=torch.uint8),
                "cam_rel_poses": torch.rand(2, 7)}, {"c": torch.eye(3)}

    def test_rgb_size_differs(self):
        obs, intr = self._obs()
        obs["c::rgb"] = torch.zeros(2, 4, 5, 3, dtype=torch.uint8)
        with pytest.raises(ValueError, match="rgb"):
            wo.process_fused_point_cloud(obs, intr, BOUNDS)

    def test_missing_key(self):
        obs, intr = self._obs()
        del obs["c::rgb"]
        with pytest.raises(KeyError, match="c::rgb"):
            wo.process_fused_point_cloud(obs, intr, BOUNDS)

    def test_poses_too_short(self):
        obs, intr = self._obs()
        obs["cam_rel_poses"] = torch.rand(2, 5)
        with pytest.raises(ValueError, match="cam_rel_poses"):
            wo.process_fused_point_cloud(obs, intr, BOUNDS)

    def test_poses_batch_mismatch(self):
        obs, intr = self._obs()
        obs["cam_rel_poses"] = torch.rand(3, 7)
        with pytest.raises(ValueError, match="cam_rel_poses"):
            wo.process_fused_point_cloud(obs, intr, BOUNDS)

    def test_camera_batch_mismatch(self):
        obs, intr = self._obs()
        obs["d::depth_linear"], obs["d::rgb"] = torch.rand(3, 4, 4), torch.zeros(3, 4, 4, 3)
        obs["cam_rel_poses"] = torch.rand(2, 14)
        with pytest.raises(ValueError, match="batch dims"):
            wo.process_fused_point_cloud(obs, {**intr, "d": torch.eye(3)}, BOUNDS)

    def test_range(self):
        obs, intr = self._obs()
        with pytest.raises(ValueError, match="pcd_range"):
            wo.process_fused_point_cloud(obs, intr, (0, 1, 0, 1, 0))
        with pytest.raises(ValueError, match="x_min"):
            wo.process_fused_point_cloud(obs, intr, (1, 0, 0, 1, 0, 1))

    def test_intrinsics_shape(self):
        obs, intr = self._obs()
        with pytest.raises(ValueError, match="camera_intrinsics"):
            wo.process_fused_point_cloud(obs, {"c": torch.eye(2)}, BOUNDS)


@pytest.mark.parametrize("use_fps", [True, False])
@pytest.mark.parametrize("n", [50, 2000])
def test_fused_downsample_equals_downsample_of_full_cloud(device, rng, use_fps, n):
    # sampling first and back-projecting only the chosen pixels gives exactly what the seed's
    # order (fuse everything, then downsample_pcd) gives for the same draws
    lead = (2, 2)
    obs, intr, cams, poses = _obs(rng, device, lead, [(20, 20), (12, 14), (10, 10)], pointcloud_cam=2)
    full = wo.process_fused_point_cloud(obs, intr, BOUNDS)
    got = wo.process_fused_point_cloud(obs, intr, BOUNDS, pcd_num_points=n, use_fps=use_fps, seed=4)
    want = wo.downsample_pcd(full, n, use_fps=use_fps, seed=4)[0]
    assert got.shape == lead + (n, 6)
    torch.testing.assert_close(got, want, rtol=0, atol=0)


def test_single_frame_and_numpy_K(device, rng):
    depth = random_depth(rng, (7, 9), special=False)
    pose = random_poses(rng, 1)[0]
    K = random_K(rng, 7, 9).astype(np.float32)
    got = wo.depth_to_pcd(torch.tensor(depth, dtype=torch.float32, device=device),
                          torch.tensor(pose, dtype=torch.float32, device=device), K)
    assert got.shape == (7, 9, 3) and got.device.type == torch.device(device).type
    want = oracle.depth_to_pcd(depth.astype(np.float32), pose.astype(np.float32), K)
    np.testing.assert_allclose(got.cpu().numpy(), want, rtol=1e-5, atol=2e-4)


def test_pointcloud_only_inputs_need_no_poses(device, rng, capsys):
    pcd = np.concatenate([rng.uniform(0, 255, (2, 50, 3)), rng.uniform(-0.5, 0.9, (2, 50, 3))], -1)
    obs = {"a::pointcloud": torch.tensor(pcd, dtype=torch.float32, device=device)}
    got = wo.process_fused_point_cloud(obs, {"a": torch.eye(3)}, BOUNDS, verbose=True)
    assert "Processing fused point cloud" in capsys.readouterr().out
    want, _ = oracle.fused_cloud([("pcd", pcd.astype(np.float32))], None, BOUNDS)
    np.testing.assert_allclose(got.cpu().numpy(), want, rtol=1e-6, atol=1e-6)


def test_host_intrinsics_are_checked_once_and_cached_by_value(device):
    from warp_obs import _torch as tb

    K = torch.tensor([[300.0, 0, 60], [0, 300.0, 60], [0, 0, 1]])
    a = tb.check_intrinsics("K", K, device)
    assert tb.check_intrinsics("K", K.clone(), device) is a, "equal values: one device copy"
    K[0, 0] = 250.0  # the caller changes its tensor in place: the cached copy does not follow
    assert a[0, 0].item() == 300.0
    b = tb.check_intrinsics("K", K, device)
    assert b is not a and b[0, 0].item() == 250.0 and b.device.type == torch.device(device).type
    with pytest.raises(ValueError, match="invertible"):
        tb.check_intrinsics("K", torch.zeros(3, 3), device)
    with pytest.raises(ValueError, match="invertible"):  # a bad K is never cached as good
        tb.check_intrinsics("K", torch.zeros(3, 3), device)


@pytest.mark.parametrize("num_points", [None, 8])
@pytest.mark.parametrize("use_fps", [False, True])
def test_non_finite_pose_raises_after_launch(device, num_points, use_fps):
    # camera 0 comes as a ready cloud (its pose columns are never read: NaN there is no error),
    # camera 1 as depth + rgb; the check runs once the kernels are queued, and raises before
    # anything is returned
    g = torch.Generator().manual_seed(3)
    obs = {"a::pointcloud": torch.rand(2, 10, 6, generator=g).to(device),
           "b::depth_linear": (1 + torch.rand(2, 4, 5, generator=g)).to(device),
           "b::rgb": torch.randint(0, 256, (2, 4, 5, 3), generator=g, dtype=torch.uint8).to(device)}
    poses = torch.rand(2, 14, generator=g)
    poses[:, 3:7] = float("nan")
    obs["cam_rel_poses"] = poses.to(device)
    intr = {"a": torch.eye(3), "b": torch.tensor([[4.0, 0, 2], [0, 4, 2], [0, 0, 1]])}
    kw = dict(pcd_num_points=num_points, use_fps=use_fps, seed=0)
    out = wo.process_fused_point_cloud(obs, intr, (-9, 9, -9, 9, -9, 9), **kw)
    assert torch.isfinite(out).all() and out.abs().sum() > 0
    bad = poses.clone()
    bad[1, 7 + 4] = float("inf")
    obs["cam_rel_poses"] = bad.to(device)
    with pytest.raises(ValueError, match=r"'b' \(columns 7:14\) in frame 1"):
        wo.process_fused_point_cloud(obs, intr, (-9, 9, -9, 9, -9, 9), **kw)


@pytest.mark.parametrize("per_thread", [2, 3, 8])
def test_row_split_over_threads_changes_no_bit(device, rng, monkeypatch, per_thread):
    # CUDA threads may take several pixels of a row (j, j + step, ...); on the CPU, where one
    # thread takes the whole row, the same split is forced so that the strided loop is run here
    from warp_obs.kernels import pointcloud as kpc

    lead = (3,)
    obs, intr, cams, poses = _obs(rng, device, lead, [(13, 17), (9, 8), (6, 11)])
    depth = obs["cam0::depth_linear"]
    pose = obs["cam_rel_poses"][:, :7]
    base_fused = wo.process_fused_point_cloud(obs, intr, BOUNDS)
    base_points = wo.depth_to_pcd(depth, pose, intr["cam0"])
    base_fps = wo.process_fused_point_cloud(obs, intr, BOUNDS, pcd_num_points=64, seed=1)
    steps = []
    monkeypatch.setattr(kpc, "CUDA_PIXELS_PER_THREAD", per_thread)
    split = kpc.row_threads
    if device.type == "cpu":
        def split(dev, width):
            return -(-width // per_thread)
    monkeypatch.setattr(kpc, "row_threads", lambda dev, width: steps.append(split(dev, width)) or steps[-1])
    fused = wo.process_fused_point_cloud(obs, intr, BOUNDS)
    points = wo.depth_to_pcd(depth, pose, intr["cam0"])
    fps = wo.process_fused_point_cloud(obs, intr, BOUNDS, pcd_num_points=64, seed=1)
    assert steps[:3] == [-(-w // per_thread) for w in (17, 8, 11)]
    _check_fused(fused, cams, poses, lead)
    torch.testing.assert_close(fused, base_fused, rtol=0, atol=0)
    torch.testing.assert_close(points, base_points, rtol=0, atol=0, equal_nan=True)
    torch.testing.assert_close(fps, base_fps, rtol=0, atol=0)


def test_warmup_takes_one_device_or_several(monkeypatch):
    # a device string is one device, not a sequence of one-letter devices ("Invalid device
    # identifier: c"); every listed module is loaded once a device, for its BLOCK_DIM
    import importlib

    warmup_module = importlib.import_module("warp_obs.warmup")
    modules = [importlib.import_module(f"warp_obs.kernels.{name}") for name in warmup_module.KERNEL_MODULES]
    loaded = []
    monkeypatch.setattr(wp, "load_module", lambda module, device, block_dim: loaded.append(
        (module.__name__, str(device), block_dim)))
    for devices, names in (("cpu", ["cpu"]), (["cpu"], ["cpu"]), (("cpu", "cpu"), ["cpu", "cpu"])):
        loaded.clear()
        assert wo.warmup(devices) >= 0
        assert loaded == [(m.__name__, d, m.BLOCK_DIM) for m in modules for d in names]
    loaded.clear()
    with pytest.raises(ValueError, match="Invalid device identifier"):
        wo.warmup(("cpu", "no-such-device"))
    for bad in (7, ["cpu", None]):
        with pytest.raises(TypeError, match="devices"):
            wo.warmup(bad)
    assert loaded == []  # nothing loaded before the devices are known


@pytest.mark.skipif(not wp.is_cpu_available(), reason="needs Warp's CPU backend")
def test_warmup_loads_a_module_on_the_cpu(monkeypatch):
    import importlib

    monkeypatch.setattr(importlib.import_module("warp_obs.warmup"), "KERNEL_MODULES", ("geometry",))
    assert wo.warmup("cpu") >= 0


def test_warmup_loads_only_modules_the_library_imports():
    # warmup compiles what the library launches: each listed module is imported by the library
    # (warp_obs outside its demo, and the kernel modules those import), at module level or lazily
    import ast
    import importlib
    import pathlib

    import warp_obs

    root = pathlib.Path(warp_obs.__file__).parent
    kernels = pathlib.Path(importlib.import_module("warp_obs.kernels").__file__).parent

    def module_name(path):
        base, parts = (root, ["warp_obs"]) if path.is_relative_to(root) else (kernels, ["warp_obs", "kernels"])
        rel = path.relative_to(base).with_suffix("").parts
        return ".".join(parts + [p for p in rel if p != "__init__"])

    def imported(path):
        package = module_name(path) if path.name == "__init__.py" else module_name(path).rpartition(".")[0]
        names = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                names |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom):
                base = package.split(".")[:len(package.split(".")) - node.level + 1] if node.level else []
                mod = ".".join(base + ([node.module] if node.module else []))
                names |= {mod} | {f"{mod}.{a.name}" for a in node.names}
        return names

    files = {module_name(p): p for p in [*root.rglob("*.py"), *kernels.rglob("*.py")]}
    todo = [m for m in files if m.startswith("warp_obs.") and not m.startswith(("warp_obs.demo", "warp_obs.kernels"))]
    seen = set(todo)
    while todo:
        for name in imported(files[todo.pop()]) & set(files):
            if name not in seen:
                seen.add(name)
                todo.append(name)
    warmed = {f"warp_obs.kernels.{name}" for name in importlib.import_module("warp_obs.warmup").KERNEL_MODULES}
    assert warmed <= seen, sorted(warmed - seen)
