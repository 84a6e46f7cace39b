"""The offline job on a local Ray instance (CPU only here): equal to the plain job's output, a
worker killed mid-episode is retried with nothing lost or left behind, episode errors are
reported once, and Ray stays optional."""

import json
import os
import signal
import subprocess
import sys
import threading
import time

import h5py
import numpy as np
import pytest

import warp_obs as wo
from warp_obs.behavior.offline import EpisodePaths, convert_episode, dataset_name

ray = pytest.importorskip("ray")

EPISODES = (10, 20, 30)
FRAMES = {10: 3, 20: 8, 30: 8}


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


def _plain(task, out, batch_size):
    for ep in EPISODES:
        assert convert_episode(task, 0, ep, out_dir=out, seed=0, batch_size=batch_size, device="cpu").status == "done"
    return out


@pytest.fixture(scope="module")
def plain(task, tmp_path_factory):
    return _plain(task, str(tmp_path_factory.mktemp("plain")), 4)


@pytest.fixture(scope="module")
def plain_batch1(task, tmp_path_factory):
    # the random sample's seed advances per batch: compare runs of equal batch size
    return _plain(task, str(tmp_path_factory.mktemp("plain1")), 1)


def _cloud(out, ep):
    with h5py.File(EpisodePaths.of("", 0, ep, out_dir=out).out, "r") as f:
        return f[dataset_name(ep)][:]


def _leftovers(folder):
    return [f for _, _, fs in os.walk(folder) for f in fs if ".tmp-" in f or ".claim" in f]


def test_ray_job_equals_the_plain_job(task, plain, tmp_path, local_ray):
    out = str(tmp_path / "ray")
    seen = []
    s = wo.rgbd_vid_to_pcd_ray(task, 0, EPISODES, out_dir=out, seed=0, batch_size=4, progress=False,
                               on_result=seen.append)
    assert (s.done, s.skipped, s.claimed, s.failed) == (3, 0, 0, 0) and s.frames == 19
    assert sorted(r.episode for r in seen) == list(EPISODES)
    for ep in EPISODES:
        a, b = _cloud(plain, ep), _cloud(out, ep)
        assert a.shape == (FRAMES[ep], 4096, 6) and np.array_equal(a, b)
    # a rerun (Ray or plain) finds every output complete
    s = wo.rgbd_vid_to_pcd_ray(task, 0, EPISODES, out_dir=out, seed=0, progress=False)
    assert s.skipped == 3 and s.done == 0
    assert "summary: 0 done, 3 skipped" in s.line()


def test_a_killed_worker_is_retried_and_nothing_is_lost(task, plain_batch1, tmp_path, local_ray):
    out = str(tmp_path / "ray")
    result = {}
    job = threading.Thread(target=lambda: result.update(s=wo.rgbd_vid_to_pcd_ray(
        task, 0, EPISODES, out_dir=out, seed=0, batch_size=1, progress=False, max_retries=2)))
    job.start()
    claim = EpisodePaths.of("", 0, 20, out_dir=out).out + ".claim"
    tmp_dir = os.path.dirname(claim)
    killed = None
    deadline = time.time() + 240
    while time.time() < deadline and killed is None:
        # mid-episode: the worker holds the claim and has its temporary file open
        if os.path.exists(claim) and os.path.isdir(tmp_dir) and any(".tmp-" in f for f in os.listdir(tmp_dir)):
            try:
                pid = json.load(open(claim))["pid"]
            except (OSError, ValueError, KeyError):
                continue
            os.kill(pid, signal.SIGKILL)
            killed = pid
        time.sleep(0.01)
    job.join(timeout=300)
    assert killed is not None, "never caught episode 20 mid-conversion"
    s = result["s"]
    assert (s.done, s.failed) == (3, 0), [r for r in s.results if r.status != "done"]
    for ep in EPISODES:
        assert np.array_equal(_cloud(plain_batch1, ep), _cloud(out, ep))
    assert _leftovers(out) == []


def test_a_failing_episode_is_reported_once(task, tmp_path, local_ray):
    import shutil

    data = str(tmp_path / "data")
    shutil.copytree(task, data)
    p = EpisodePaths.of(data, 0, 30)
    os.remove(p.videos[("head", "rgb")])
    t0 = time.perf_counter()
    s = wo.rgbd_vid_to_pcd_ray(data, 0, EPISODES, out_dir=str(tmp_path / "o"), seed=0, progress=False)
    assert (s.done, s.failed) == (2, 1)
    (bad,) = [r for r in s.results if r.status == "failed"]
    assert bad.episode == 30 and "observation.images.rgb.head" in bad.error
    assert time.perf_counter() - t0 < 120


def test_cli_ray_flag_runs_the_job(task, tmp_path, local_ray, capsys):
    from warp_obs.cli import main

    out = tmp_path / "cli"
    assert main(["pcd", "--data", task, "--task", "0", "--out", str(out), "--ray", "--quiet", "--seed", "0",
                 "--episodes", "10", "20"]) == 0
    cap = capsys.readouterr().out
    assert "episode 00000010: 3 frames" in cap and "summary: 2 done" in cap


def test_task_resources_share_a_gpu_and_its_cpus_among_episodes():
    from warp_obs.behavior.ray_job import task_resources

    node = {"GPU": 1.0, "CPU": 16.0}
    assert task_resources(node) == dict(num_gpus=1.0, num_cpus=8.0)
    assert task_resources(node, 2) == dict(num_gpus=0.5, num_cpus=8.0)
    assert task_resources(node, 4) == dict(num_gpus=0.25, num_cpus=4.0)
    assert task_resources(node, 32) == dict(num_gpus=1 / 32, num_cpus=1.0)
    assert task_resources({"GPU": 8.0, "CPU": 128.0}, 3) == dict(num_gpus=1 / 3, num_cpus=5.0)
    assert task_resources(node, 2, cpus_per_task=3.5) == dict(num_gpus=0.5, num_cpus=3.5)
    assert task_resources({"CPU": 2.0}, 4) == dict(num_gpus=0, num_cpus=2.0)
    # auto: an episode every 2 CPUs a GPU, 1 to 8
    assert task_resources(node, "auto") == dict(num_gpus=0.125, num_cpus=2.0)
    assert task_resources({"GPU": 8.0, "CPU": 128.0}, "auto") == dict(num_gpus=0.125, num_cpus=2.0)
    assert task_resources({"GPU": 1.0, "CPU": 6.0}, "auto") == dict(num_gpus=1 / 3, num_cpus=2.0)
    assert task_resources({"GPU": 2.0, "CPU": 2.0}, "auto") == dict(num_gpus=1.0, num_cpus=1.0)
    assert task_resources({"GPU": 1.0, "CPU": 96.0}, "auto") == dict(num_gpus=0.125, num_cpus=8.0)
    assert task_resources({"CPU": 64.0}, "auto") == dict(num_gpus=0, num_cpus=2.0)
    for bad in (0, -1, 1.5, True, "2", "Auto", None):
        with pytest.raises(ValueError, match="episodes_per_gpu: expected an int >= 1"):
            task_resources(node, bad)
    with pytest.raises(ValueError, match="cpus_per_task: expected a number > 0"):
        task_resources(node, 1, cpus_per_task=0)


def test_episodes_per_gpu_runs_on_a_cpu_cluster_and_is_checked_first(task, plain, tmp_path, local_ray):
    out = str(tmp_path / "k2")
    s = wo.rgbd_vid_to_pcd_ray(task, 0, EPISODES, out_dir=out, seed=0, batch_size=4, progress=False,
                               episodes_per_gpu=2)
    assert s.done == 3 and all(np.array_equal(_cloud(plain, ep), _cloud(out, ep)) for ep in EPISODES)
    s = wo.rgbd_vid_to_pcd_ray(task, 0, EPISODES, out_dir=out, progress=False, episodes_per_gpu="auto")
    assert s.skipped == 3
    with pytest.raises(ValueError, match="episodes_per_gpu"):
        wo.rgbd_vid_to_pcd_ray(task, 0, EPISODES, out_dir=out, episodes_per_gpu=0)


BLOCK_RAY = "import sys; sys.modules['ray'] = None; "


def test_without_ray_the_package_and_plain_job_work_and_ray_says_how_to_install(task, tmp_path):
    code = (BLOCK_RAY + "import warp_obs as wo; from warp_obs.cli import main; "
            f"assert main(['pcd', '--data', {task!r}, '--task', '0', '--episodes', '10', '--out', "
            f"{str(tmp_path / 'o')!r}, '--device', 'cpu', '--quiet']) == 0; "
            f"sys.exit(main(['pcd', '--data', {task!r}, '--task', '0', '--ray', '--quiet']))")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert p.returncode == 2, p.stderr[-1500:]
    assert "pip install 'warp-obs[ray]'" in p.stderr and "Traceback" not in p.stderr
    assert "summary: 1 done" in p.stdout
    code = BLOCK_RAY + "import warp_obs as wo; wo.rgbd_vid_to_pcd_ray('x', 0, [1])"
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode != 0 and "pip install 'warp-obs[ray]'" in p.stderr
