"""The CUDA code paths (256-lane blocks: block reductions, the one-launch random sample, lane-strided
loops, CUDA's FPS bucket layout) run here on the CPU through Warp's cooperative CPU blocks
(``wp.config.enable_cpu_blocks``), in a subprocess because the flag is process-wide. Their
results must equal the one-lane CPU results index for index."""

import os
import subprocess
import sys
import textwrap

import numpy as np
import torch

import warp_obs as wo
from warp_obs import downsample as ds
from warp_obs.downsample import sample_without_replacement

import oracle

# every launch of the subprocess a 128- or 256-lane cooperative block, FPS in CUDA's kernel and
# layout (the grid and rounds kernels, a launch a step, are asked for by name below)
PREAMBLE = textwrap.dedent(
    """
    import warp as wp

    wp.config.enable_cpu_blocks = True
    import warp_obs.downsample as ds
    from warp_obs.kernels.fps import plan as kplan

    ds.fps_plan = lambda B, N, device: kplan.CUDA_PLAN
    """
)


def _run_with_cpu_blocks(script: str, *args, cwd, capture=False):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path))
    return subprocess.run([sys.executable, "-c", PREAMBLE + textwrap.dedent(script), *map(str, args)],
                          check=not capture, env=env, cwd=cwd, capture_output=capture, text=True, timeout=1800)


SCRIPT = """
    import sys
    import numpy as np
    import torch

    import warp_obs as wo
    from warp_obs.demo.obs import PCD_RANGE, r1pro_intrinsics, synthetic_r1pro_obs
    from warp_obs.downsample import sample_without_replacement

    d = dict(np.load(sys.argv[1]))
    obs = synthetic_r1pro_obs(2, torch.device("cpu"), seed=3)
    xyz = torch.from_numpy(d["xyz"])
    out = {
        "fps": wo.farthest_point_sampling(xyz, int(d["m"]), seed=4).numpy(),
        "fps0": wo.farthest_point_sampling(xyz, int(d["m"]), random_start=False).numpy(),
        "grid": ds.run_fps(xyz, int(d["m"]), torch.tensor([0, 1, 2]),
                        kplan.FpsPlan("grid", blocks=6, step_launches=True))[0].numpy(),
        "resident": ds.run_fps(xyz, int(d["m"]), torch.tensor([0, 1, 2]),
                               kplan.FpsPlan("grid", blocks=6, step_launches=True, resident=True))[0].numpy(),
        "rounds": ds.run_fps(xyz, int(d["m"]), torch.tensor([0, 1, 2]),
                             kplan.FpsPlan("rounds", blocks=6, step_launches=True))[0].numpy(),
        "candidates": sample_without_replacement(3, 20000, 1500, 77, torch.device("cpu")).numpy(),
        "fused": ds._sample_sorted(3, 20000, 1500, 77, torch.device("cpu"),
                                   ds._plans.Scratch(torch.device("cpu"))).numpy(),
        "rand": wo.downsample_pcd(torch.cat([xyz, xyz], -1), int(d["m"]), use_fps=False, seed=8)[1].numpy(),
        "fused_fps": wo.process_fused_point_cloud(obs, r1pro_intrinsics(), PCD_RANGE, pcd_num_points=512,
                                                  use_fps=True, seed=2).numpy(),
        "fused_rand": wo.process_fused_point_cloud(obs, r1pro_intrinsics(), PCD_RANGE, pcd_num_points=512,
                                                   use_fps=False, seed=2).numpy(),
    }
    np.savez(sys.argv[2], **out)
    """


def test_multi_lane_blocks_equal_one_lane(tmp_path, rng):
    n, m = 6000, 700
    xyz = rng.uniform(-1, 1, (3, n, 3)).astype(np.float32)
    xyz[:, rng.choice(n, n // 5, replace=False)] = 0.0  # cropped points: many exact ties
    xyz[1, :50] = np.nan
    np.savez(tmp_path / "in.npz", xyz=xyz, m=m)
    _run_with_cpu_blocks(SCRIPT, tmp_path / "in.npz", tmp_path / "out.npz", cwd=tmp_path)
    got = np.load(tmp_path / "out.npz")
    t = torch.from_numpy(xyz)
    assert np.array_equal(got["fps"], wo.farthest_point_sampling(t, m, seed=4).numpy())
    assert np.array_equal(got["fps0"], wo.farthest_point_sampling(t, m, random_start=False).numpy())
    assert np.array_equal(got["grid"], ds.run_fps(t, m, torch.tensor([0, 1, 2]))[0].numpy())
    assert np.array_equal(got["resident"], got["grid"])  # 256-lane blocks, slices in registers
    # several picks a round, made by a unit of 256 lanes through tile reductions (a warp's
    # shuffles on CUDA), the block scan and barriers through tile operations
    assert np.array_equal(got["rounds"], got["grid"])
    for b in (0, 2):
        oracle.fps_check(xyz[b], got["fps0"][b])
    want = sample_without_replacement(3, 20000, 1500, 77, torch.device("cpu")).numpy()
    assert np.array_equal(want, oracle.sample_without_replacement(3, 20000, 1500, 77))
    assert np.array_equal(got["candidates"], want)  # 256-lane candidate blocks, then torch's sort
    assert np.array_equal(got["fused"], want)  # candidates and counting sort in one 512-lane block
    assert np.array_equal(got["rand"], wo.downsample_pcd(torch.cat([t, t], -1), m, use_fps=False, seed=8)[1].numpy())
    from warp_obs.demo.obs import PCD_RANGE, r1pro_intrinsics, synthetic_r1pro_obs

    obs = synthetic_r1pro_obs(2, torch.device("cpu"), seed=3)
    for use_fps in (True, False):
        want = wo.process_fused_point_cloud(obs, r1pro_intrinsics(), PCD_RANGE, pcd_num_points=512,
                                            use_fps=use_fps, seed=2).numpy()
        assert np.array_equal(got["fused_fps" if use_fps else "fused_rand"], want)


def test_kernel_suites_pass_with_multi_lane_blocks():
    # the oracle-checked kernel suites once more, under the same preamble
    tests = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    boot = """
        import sys
        import pytest

        sys.exit(pytest.main(["-q", "-p", "no:cacheprovider", *sys.argv[1:]]))
        """
    files = [os.path.join(tests, f) for f in ("core/test_downsample.py", "kernels/test_fps_plans.py",
                                              "core/test_pointcloud.py", "core/test_segmentation.py",
                                              "core/test_transforms_depth.py")]
    res = _run_with_cpu_blocks(boot, *files, cwd=os.path.dirname(tests), capture=True)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    assert " passed" in res.stdout and "failed" not in res.stdout
