"""The offline job as many workers run it on a cluster: a full disk, leaks over failing
episodes, --out for read-only datasets, claims shared by workers, SIGTERM / SIGINT / SIGKILL,
what counts as done, and the CLI's answers to bad input. Faults are real: the OS refuses writes
(RLIMIT_FSIZE), signals are sent to real worker processes."""

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import warnings

import h5py
import numpy as np
import pytest
import torch

import warp_obs as wo
from warp_obs.behavior import claims
from warp_obs.cli import main
from warp_obs.behavior.offline import EpisodePaths, dataset_name, episode_done

from helpers import episode_out as _out

PY = sys.executable


def _cli(args, **kw):
    """The CLI in a subprocess, as a user or a batch system runs it."""
    code = kw.pop("prelude", "") + f"import sys; from warp_obs.cli import main; sys.exit(main({args!r}))"
    return subprocess.Popen([PY, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def _leftovers(folder):
    names = []
    for _, _, files in os.walk(folder):
        names += [f for f in files if ".tmp-" in f or f.endswith(".claim") or ".stale-" in f]
    return names


# 1. disk full ----------------------------------------------------------------------------

def test_disk_full_fails_one_episode_and_the_run_goes_on(data):
    # the OS refuses writes past 200 kB: the 3-frame episode (113 kB) fits, the 8-frame ones (290 kB) do not
    prelude = ("import resource, signal; signal.signal(signal.SIGXFSZ, signal.SIG_IGN); "
               "resource.setrlimit(resource.RLIMIT_FSIZE, (200_000, 200_000)); ")
    p = _cli(["pcd", "--data", data, "--task", "0", "--device", "cpu", "--quiet"], prelude=prelude)
    out, err = p.communicate(timeout=600)
    assert p.returncode == 1, (p.returncode, err[-2000:])
    assert "Traceback" not in err and "Segmentation" not in err
    assert "episode 00000010: 3 frames" in out
    for ep in (20, 30):
        line = next(ln for ln in err.splitlines() if f"episode {ep:08d}: FAILED" in ln)
        assert "File too large" in line or "Errno 27" in line, line
    assert "1 done" in err and "2 failed" in err  # the summary
    assert os.path.exists(_out(data, 10)) and not os.path.exists(_out(data, 20))
    assert _leftovers(data) == []


# 2. leaks --------------------------------------------------------------------------------

def _fds():
    return len(os.listdir("/proc/self/fd"))


def test_failing_episodes_leak_no_thread_or_file(data):
    # the head camera's depth video (the last loader opened) is corrupt: five loaders open, the
    # sixth fails its checks
    p = EpisodePaths.of(data, 0, 20)
    with open(p.videos[("head", "depth_linear")], "r+b") as f:
        f.truncate(2000)

    def fail():
        with pytest.raises(ValueError):
            wo.rgbd_vid_to_pcd(data, 0, 20, 20, device="cpu", progress=False)

    fail()  # lazy one-time set-up out of the baseline
    time.sleep(0.2)
    threads, fds = threading.active_count(), _fds()
    for _ in range(30):
        fail()
    time.sleep(0.2)
    assert threading.active_count() == threads
    assert _fds() == fds


def test_loaders_close_as_context_managers(task):
    p = EpisodePaths.of(task, 0, 20)
    before = threading.active_count()
    with wo.RGBVideoLoader(data_path="", task_id=0, camera_id="head", demo_id="", path=p.videos[("head", "rgb")],
                           batch_size=2) as loader:
        next(iter(loader))
        assert threading.active_count() == before + 1
    assert threading.active_count() == before


# 3. --out ----------------------------------------------------------------------------------

def test_out_folder_leaves_the_dataset_untouched(data, tmp_path):
    out = tmp_path / "elsewhere"
    assert main(["pcd", "--data", data, "--task", "0", "--episodes", "10", "--out", str(out), "--device", "cpu",
                 "--quiet"]) == 0
    assert os.path.exists(_out(data, 10, str(out)))
    assert not os.path.exists(os.path.join(data, "pcd_vid"))
    res = wo.rgbd_vid_to_pcd(data, 0, 10, 10, device="cpu", progress=False, out_dir=str(tmp_path / "api"))
    assert res["path"] == str(tmp_path / "api" / "task-0000" / "episode_00000010.hdf5")


# 4. claims ---------------------------------------------------------------------------------

def test_temp_names_differ_within_one_pid():
    a, b = claims.temp_path("/x/o.hdf5"), claims.temp_path("/x/o.hdf5")
    assert a != b and socket.gethostname() in a and str(os.getpid()) in a


def _dead_pid():
    p = subprocess.Popen(["true"])
    p.wait()
    return p.pid


def test_claims_live_stale_and_taken_over(tmp_path):
    out = str(tmp_path / "task-0000" / "episode_00000020.hdf5")
    c = claims.try_claim(out)
    assert c is not None and json.load(open(c.path))["pid"] == os.getpid()
    assert claims.try_claim(out) is None  # held by a live worker (this one)
    c.release()
    assert not os.path.exists(c.path)
    # a holder on this host that no longer runs: taken over, with the temp files it left
    dead = _dead_pid()
    with open(f"{out}.claim", "w") as f:
        json.dump({"host": socket.gethostname(), "pid": dead, "started": 0, "token": "x"}, f)
    orphan = f"{out}.tmp-{socket.gethostname()}-{dead}-deadbeef"
    open(orphan, "w").close()
    c = claims.try_claim(out)
    assert c is not None and not os.path.exists(orphan)
    c.release()
    # a holder on another host, refreshed recently: left alone; not refreshed for the timeout: taken over
    with open(f"{out}.claim", "w") as f:
        json.dump({"host": "other-node", "pid": 1, "started": 0, "token": "y"}, f)
    assert claims.try_claim(out, timeout_s=60) is None
    old = time.time() - 120
    os.utime(f"{out}.claim", (old, old))
    c = claims.try_claim(out, timeout_s=60)
    assert c is not None
    c.release()


def test_two_workers_on_one_task_split_it(data):
    ps = [_cli(["pcd", "--data", data, "--task", "0", "--device", "cpu", "--quiet", "--batch-size", "2"])
          for _ in range(2)]
    outs = [p.communicate(timeout=600) for p in ps]
    assert [p.returncode for p in ps] == [0, 0], [o[1][-1500:] for o in outs]
    done = [{ep for ep in (10, 20, 30) if f"episode {ep:08d}: " in o[0] and "frames/s" in
             next((ln for ln in o[0].splitlines() if f"episode {ep:08d}: " in ln), "")} for o in outs]
    assert done[0].isdisjoint(done[1]), done  # no episode converted twice
    assert done[0] | done[1] == {10, 20, 30}
    assert _leftovers(data) == []
    for ep in (10, 20, 30):
        assert episode_done(_out(data, ep), ep, 3 if ep == 10 else 8, 4096)


# 5. signals ----------------------------------------------------------------------------------

def _start_and_wait_for_temp(data, ep, **kw):
    p = _cli(["pcd", "--data", data, "--task", "0", "--episodes", str(ep), "--device", "cpu", "--quiet",
              "--batch-size", "1"], **kw)
    folder = os.path.dirname(_out(data, ep))
    deadline = time.time() + 120
    while time.time() < deadline:
        if os.path.isdir(folder) and any(".tmp-" in f for f in os.listdir(folder)):
            return p
        if p.poll() is not None:
            raise AssertionError(f"worker ended early: {p.communicate()}")
        time.sleep(0.02)
    p.kill()
    raise AssertionError("no temporary file appeared")


@pytest.mark.parametrize("sig,code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_sigterm_and_sigint_clean_up_and_exit(data, sig, code):
    p = _start_and_wait_for_temp(data, 20)
    p.send_signal(sig)
    out, err = p.communicate(timeout=120)
    assert p.returncode == code, (p.returncode, err[-1500:])
    assert "Traceback" not in err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and f"interrupted by {signal.Signals(sig).name} during episode 00000020" in lines[0]
    assert _leftovers(data) == [] and not os.path.exists(_out(data, 20))


def test_sigkill_orphans_are_cleaned_by_the_next_run(data):
    # SIGKILL to the process group, the command and its HDF5 writer process: nobody cleans up
    p = _start_and_wait_for_temp(data, 20, start_new_session=True)
    os.killpg(p.pid, signal.SIGKILL)
    p.wait()
    assert len(_leftovers(data)) == 2  # the temp file and the claim
    assert main(["pcd", "--data", data, "--task", "0", "--episodes", "20", "--device", "cpu", "--quiet"]) == 0
    assert _leftovers(data) == [] and episode_done(_out(data, 20), 20, 8, 4096)


# 6. what counts as done --------------------------------------------------------------------------

def test_only_a_complete_output_counts_as_done(data, capsys):
    out = _out(data, 10)
    os.makedirs(os.path.dirname(out))
    for junk in (b"", b"\x89HDF\r\n\x1a\n" + b"\x00" * 100):  # 0 bytes; a truncated HDF5 header
        with open(out, "wb") as f:
            f.write(junk)
        assert main(["pcd", "--data", data, "--task", "0", "--episodes", "10", "--device", "cpu", "--quiet"]) == 0
        assert "10: 3 frames" in capsys.readouterr().out
    assert episode_done(out, 10, 3, 4096)
    # a file with the wrong frame count (the parquet grew) is redone too
    with h5py.File(out, "w") as f:
        f.create_dataset(dataset_name(10), shape=(2, 4096, 6), dtype="float32")
    assert not episode_done(out, 10, 3, 4096)
    assert main(["pcd", "--data", data, "--task", "0", "--episodes", "10", "--device", "cpu", "--quiet"]) == 0
    assert "3 frames" in capsys.readouterr().out
    assert main(["pcd", "--data", data, "--task", "0", "--episodes", "10", "--device", "cpu", "--quiet"]) == 0
    assert "done already" in capsys.readouterr().out


# 7. the CLI's answers to bad input ------------------------------------------------------------

@pytest.mark.parametrize("args,needle", [
    (["--episodes", "abc"], "--episodes: expected an integer >= 0, got 'abc'"),
    (["--device", "tpu"], "--device: expected cpu or cuda[:N], got 'tpu'"),
    (["--batch-size", "0"], "--batch-size: expected a positive integer, got 0"),
    (["--shard", "5/4"], "--shard: expected 0 <= i < n"),
    (["--shard", "2/3"], "--shard 2/3: no episodes for this shard"),
])
def test_cli_bad_input_is_one_line(data, capsys, args, needle):
    base = ["pcd", "--data", data, "--task", "0", "--quiet"]
    if "--shard" in args and args[1] == "2/3":
        base += ["--episodes", "10", "20"]
    assert main(base + args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0], err


def test_cli_task_and_device_errors(data, capsys):
    assert main(["pcd", "--data", data, "--task", "-1"]) == 2
    assert "--task: expected an integer >= 0, got -1" in capsys.readouterr().err
    assert main(["pcd", "--data", data, "--task", "7", "--quiet"]) == 2
    assert "no folder" in capsys.readouterr().err
    if not torch.cuda.is_available():
        assert main(["pcd", "--data", data, "--task", "0", "--device", "cuda", "--quiet"]) == 2
        assert "no CUDA GPU" in capsys.readouterr().err
        assert main(["demo", "--out", str(data) + "-demo", "--device", "cuda"]) == 2
        assert "no CUDA GPU" in capsys.readouterr().err


def test_stray_parquet_files_are_skipped_with_a_warning(data, capsys):
    folder = os.path.join(data, "2025-challenge-demos", "data", "task-0000")
    for stray in ("episode_1.parquet", "episode_00000010_backup.parquet"):
        shutil.copy(os.path.join(folder, "episode_00000010.parquet"), os.path.join(folder, stray))
    assert main(["pcd", "--data", data, "--task", "0", "--device", "cpu", "--quiet", "--shard", "0/3"]) == 0
    cap = capsys.readouterr()
    assert cap.err.count("warning: skipping") == 2 and "FAILED" not in cap.err
    assert "summary: 1 done" in cap.out


def test_cli_version_demo_errors_and_fps_alias(tmp_path, capsys):
    assert main(["--version"]) == 0 and capsys.readouterr().out.strip() == f"warp-obs {wo.__version__}"
    assert main(["demo", "--frames", "1", "--out", str(tmp_path / "d")]) == 2
    assert "at least 2 frames" in capsys.readouterr().err
    f = tmp_path / "a-file"
    f.write_text("x")
    assert main(["demo", "--frames", "4", "--out", str(f)]) == 2
    assert "not a folder" in capsys.readouterr().err


def test_farthest_point_sampling_flag_and_its_alias(data, capsys):
    for flag in ("--farthest-point-sampling", "--fps"):
        assert main(["pcd", "--data", data, "--task", "0", "--episodes", "10", "--device", "cpu", "--quiet",
                     "--overwrite", flag]) == 0
        assert "10: 3 frames" in capsys.readouterr().out
    with h5py.File(_out(data, 10)) as f:
        cloud = f[dataset_name(10)][0]
    xyz = torch.from_numpy(cloud[:, 3:])
    # FPS spreads the points: its nearest-neighbour gaps are far wider than random sampling's
    nn = torch.cdist(xyz, xyz).fill_diagonal_(float("inf")).min(1).values
    assert nn.median() > 0.004


def test_quiet_silences_warps_driver_warning(data):
    p = _cli(["pcd", "--data", data, "--task", "0", "--episodes", "10", "--device", "cpu", "--quiet"])
    out, err = p.communicate(timeout=300)
    assert p.returncode == 0, err
    assert "CUDA driver" not in err and "Warp" not in err and err.strip() == ""


# 8. progress and summary -------------------------------------------------------------------------

def test_pcd_shows_overall_progress_and_a_summary(data):
    p = _cli(["pcd", "--data", data, "--task", "0", "--episodes", "10", "--device", "cpu"])
    out, err = p.communicate(timeout=300)
    assert p.returncode == 0, err
    assert "task 0000" in err and "episode" in err  # the overall bar (tqdm writes to stderr)
    assert "summary: 1 done, 0 skipped (complete), 0 left to other workers, 0 failed; 3 frames in" in out


# 9. silent wrong results in the API -------------------------------------------------------------------

def test_camera_order_warns_and_bad_K_or_pose_raise():
    from warp_obs.demo.obs import PCD_RANGE, r1pro_intrinsics, synthetic_r1pro_obs

    obs = synthetic_r1pro_obs(2, torch.device("cpu"))
    intr = r1pro_intrinsics()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        wo.process_fused_point_cloud(obs, intr, PCD_RANGE)  # ROBOT_CAMERA_NAMES order: no warning
    # the dict built by walking CAMERA_INTRINSICS["R1Pro"] is in the same order now
    names = wo.ROBOT_CAMERA_NAMES["R1Pro"]
    assert list(wo.CAMERA_INTRINSICS["R1Pro"]) == list(names)
    shuffled = {k: intr[k] for k in [names["head"], names["left_wrist"], names["right_wrist"]]}
    with pytest.warns(UserWarning, match="cam_rel_poses holds"):
        wo.process_fused_point_cloud(obs, shuffled, PCD_RANGE)
    for K in (torch.zeros(3, 3), torch.tensor([[1.0, 2, 3], [2, 4, 6], [0, 0, 1]]),
              torch.tensor([[np.nan, 0, 1], [0, 1, 1], [0, 0, 1]])):
        bad = dict(intr)
        bad[names["right_wrist"]] = K
        with pytest.raises(ValueError, match=r"right_realsense.*invertible"):
            wo.process_fused_point_cloud(obs, bad, PCD_RANGE)
    o = dict(obs)
    o["cam_rel_poses"] = obs["cam_rel_poses"].clone()
    o["cam_rel_poses"][1, 15] = float("nan")  # the head camera's slice (columns 14:21)
    with pytest.raises(ValueError, match=r"zed_link.*columns 14:21.*frame 1"):
        wo.process_fused_point_cloud(o, intr, PCD_RANGE)
    with pytest.raises(ValueError, match="invertible"):
        wo.depth_to_pcd(torch.ones(1, 4, 4), torch.zeros(1, 7), torch.zeros(3, 3))


def test_gitignore_holds_the_demo_folder():
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    assert "warp-obs-demo/" in open(os.path.join(root, ".gitignore")).read().split()


def test_unwritable_kernel_cache_falls_back(data, tmp_path):
    # HOME below a plain file: ~/.cache/warp cannot be created (as with a read-only home)
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("")
    env = {**os.environ, "HOME": str(blocker / "home")}
    env.pop("WARP_CACHE_PATH", None)
    p = _cli(["pcd", "--data", data, "--task", "0", "--episodes", "10", "--device", "cpu"], env=env)
    out, err = p.communicate(timeout=600)
    assert p.returncode == 0, err[-1500:]
    assert "is not writable; Warp's kernel cache is" in err and "summary: 1 done" in out
