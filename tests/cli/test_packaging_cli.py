import subprocess
import sys
import zipfile

import pytest

import warp_obs


def test_no_top_level_kernels_package(tmp_path):
    # outside the checkout (whose root may be on sys.path here), as a user's process sees it
    code = ("import importlib.util, warp_obs.kernels.pointcloud as k; "
            "assert importlib.util.find_spec('kernels') is None, 'top-level kernels importable'; "
            "print(k.__name__)")
    r = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip() == "warp_obs.kernels.pointcloud"


def test_wheel_layout(tmp_path):
    pytest.importorskip("setuptools")
    root = __import__("pathlib").Path(__file__).resolve().parents[2]
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                        "-w", str(tmp_path), str(root)], capture_output=True, text=True)
    if r.returncode != 0 and "No module named" in r.stderr:
        pytest.skip(f"no build backend here: {r.stderr[-200:]}")
    assert r.returncode == 0, r.stderr[-2000:]
    (wheel,) = tmp_path.glob("warp_obs-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names}
    assert "kernels" not in tops and "bench" not in tops and "tests" not in tops
    assert "warp_obs/kernels/pointcloud.py" in names and "warp_obs/bench/reference.py" in names


def test_public_api_names():
    for name in ["ROBOT_CAMERA_NAMES", "HEAD_RESOLUTION", "WRIST_RESOLUTION", "CAMERA_INTRINSICS", "MIN_DEPTH",
                 "MAX_DEPTH", "DEPTH_SHIFT", "DEPTH_BITS", "quat2mat", "euler2mat", "quantize_depth",
                 "dequantize_depth", "depth_to_pcd", "process_fused_point_cloud"]:
        assert hasattr(warp_obs, name), name
    assert list(warp_obs.ROBOT_CAMERA_NAMES["R1Pro"]) == ["left_wrist", "right_wrist", "head"]
    assert warp_obs.CAMERA_INTRINSICS["R1Pro"]["head"][0, 0] == pytest.approx(306.0)
    assert warp_obs.DEPTH_BITS == 14 and warp_obs.DEPTH_SHIFT == 3.5 and warp_obs.MAX_DEPTH == 10.0


def test_cli_bench_runs(capsys):
    from warp_obs.cli import main

    assert main(["bench", "--device", "cpu", "--frames", "2", "--only", "fused"]) == 0
    out = capsys.readouterr().out
    assert "fuse+crop: reference" in out and "speed-up" in out
    # the benchmark checks both paths agree before timing them
    err = float(out.split("max |ref - ours| ")[1].split(" ")[0])
    flips = int(out.split("points both keep, ")[1].split(" ")[0])
    assert err < 1e-5 and flips == 0
