"""Several episodes at once on one node without Ray (``--episodes-per-gpu K``): the same clouds
as the plain job, one summary, SIGTERM stopping every worker with nothing left behind, a killed
worker's episode converted again once, and the ``auto`` rule. Workers are real spawned processes."""

import functools
import json
import os
import re
import shutil
import signal
import struct
import subprocess
import sys
import threading
import time

import h5py
import numpy as np
import pytest

from warp_obs.behavior.offline import convert_episode, dataset_name, episode_done
from warp_obs.behavior.workers import (EpisodeWorkers, auto_episodes_per_gpu, episodes_at_once, process_plan,
                                       visible_gpus)
from warp_obs.cli import main

from helpers import episode_out as _out

EPISODES = (10, 20, 30)
FRAMES = {10: 3, 20: 8, 30: 8}


LONG = tuple(range(100, 108))  # long enough that both workers are converting at some point
LONG_FRAMES = 64


@pytest.fixture(scope="module")
def long_task(tmp_path_factory):
    """Eight copies of one 64-frame episode (its files under each id), written once."""
    from warp_obs.demo.synthetic import copy_episode, write_episode

    root = str(tmp_path_factory.mktemp("long"))
    write_episode(root, frames=LONG_FRAMES, episode_id=LONG[0])
    assert copy_episode(root, LONG[0], LONG[1:]) == list(LONG[1:])
    return root


@pytest.fixture
def long_data(long_task, tmp_path):
    dst = tmp_path / "long"
    shutil.copytree(long_task, dst)
    return str(dst)


def _cloud(path, ep):
    with h5py.File(path, "r") as f:
        return f[dataset_name(ep)][:]


def _leftovers(folder):
    return [f for _, _, fs in os.walk(folder) for f in fs if ".tmp-" in f or f.endswith(".claim")]


def _cli(args, **kw):
    code = f"import sys; from warp_obs.cli import main; sys.exit(main({args!r}))"
    return subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            **kw)


def _claim_pid(path):
    """The pid holding the claim at ``path`` (None: no claim yet, or one being written)."""
    try:
        with open(path) as fh:
            return json.load(fh)["pid"]
    except (OSError, ValueError, KeyError):
        return None


def _wait_for_temps(p, folder, n, timeout_s=240):
    """The claims of ``n`` episodes being converted at once (their holders' pids)."""
    deadline = time.time() + timeout_s
    while time.time() < deadline:
        names = os.listdir(folder) if os.path.isdir(folder) else []
        temps = [f for f in names if ".tmp-" in f]
        if len(temps) >= n:
            claims = {f: _claim_pid(os.path.join(folder, f)) for f in names if f.endswith(".claim")}
            claims = {f: pid for f, pid in claims.items() if pid is not None}
            if len(claims) >= n:
                return claims
        if p.poll() is not None:
            raise AssertionError(f"the job ended early: {p.communicate()}")
        time.sleep(0.02)
    p.kill()
    raise AssertionError(f"{n} episodes never converted at once")


def test_workers_equal_the_plain_job_and_report_every_episode(data, tmp_path, capsys, monkeypatch):
    import multiprocessing.resource_tracker as tracker

    named, register = [], tracker.register

    def counted(name, rtype):  # a named semaphore (a multiprocessing queue's, lock's) registers
        named.append((name, rtype))
        register(name, rtype)

    monkeypatch.setattr(tracker, "register", counted)
    plain = str(tmp_path / "plain")
    for ep in EPISODES:
        assert convert_episode(data, 0, ep, out_dir=plain, seed=0, batch_size=4, device="cpu").status == "done"
    out = str(tmp_path / "k2")
    assert main(["pcd", "--data", data, "--task", "0", "--out", out, "--device", "cpu", "--seed", "0",
                 "--batch-size", "4", "--episodes-per-gpu", "2", "--quiet"]) == 0
    cap = capsys.readouterr().out
    for ep in EPISODES:
        assert f"episode {ep:08d}: {FRAMES[ep]} frames" in cap
        a, b = _cloud(_out(data, ep, plain), ep), _cloud(_out(data, ep, out), ep)
        assert a.shape == (FRAMES[ep], 4096, 6) and np.abs(a).sum() > 0 and np.array_equal(a, b)
    assert "summary: 3 done, 0 skipped (complete), 0 left to other workers, 0 failed; 19 frames" in cap
    assert _leftovers(out) == []
    # the job talks to its workers through pipes: no named semaphore, which a daemon thread's
    # cleanup at the interpreter's exit could unlink and leave registered (a leak warning)
    assert named == []
    # a rerun finds them done; the pool's summary counts them as the plain job does
    s = EpisodeWorkers(data, 0, 2, out_dir=out, device="cpu").run(EPISODES)
    assert (s.done, s.skipped, s.failed) == (0, 3, 0) and sorted(r.episode for r in s.results) == list(EPISODES)
    # one episode left: converted in this process, the others counted as complete
    os.remove(_out(data, 10, out))
    s = EpisodeWorkers(data, 0, 2, out_dir=out, device="cpu", seed=0, batch_size=4).run(EPISODES)
    assert (s.done, s.skipped, s.failed) == (1, 2, 0) and s.frames == FRAMES[10]
    assert np.array_equal(_cloud(_out(data, 10, plain), 10), _cloud(_out(data, 10, out), 10))


@pytest.mark.parametrize("how", ["sigterm", "ctrl-c"])
def test_sigterm_stops_every_worker_and_leaves_nothing(long_data, how):
    data = long_data
    # ctrl-c: SIGINT to the whole process group, as a terminal sends it
    p = _cli(["pcd", "--data", data, "--task", "0", "--device", "cpu", "--quiet", "--batch-size", "1",
              "--episodes-per-gpu", "2"], start_new_session=True)
    pids = _wait_for_temps(p, os.path.dirname(_out(data, LONG[0])), 2)
    sig, code = (signal.SIGTERM, 143) if how == "sigterm" else (signal.SIGINT, 130)
    if how == "sigterm":
        p.send_signal(sig)
    else:
        os.killpg(p.pid, sig)
    out, err = p.communicate(timeout=120)
    assert p.returncode == code, (p.returncode, err[-1500:])
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert "Traceback" not in err and len(lines) == 1, err[-1500:]
    m = re.search(rf"interrupted by {sig.name} during episodes (\d{{8}}), (\d{{8}}) \(their temporary files and claims "
                  r"were removed\); rerun the same command to resume", lines[0])
    assert m, lines[0]
    held = {int(m.group(1)), int(m.group(2))}
    assert held <= set(LONG) and not any(os.path.exists(_out(data, ep)) for ep in held)
    assert _leftovers(data) == []
    done = {ep for ep in LONG if f"episode {ep:08d}: {LONG_FRAMES} frames" in out}
    assert all(episode_done(_out(data, ep), ep, LONG_FRAMES, 4096) for ep in done) and not done & held
    for pid in set(pids.values()):  # the workers are gone, not orphaned
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)


@pytest.mark.parametrize("deaths", [1, 2])
def test_a_killed_workers_episode_is_converted_again_once(long_data, deaths):
    # a worker killed mid-episode: a worker of its own converts its episode again, another takes
    # the dead one's place, and the job goes on; killed again there, the episode fails (once is
    # the rule: a crash it causes must not loop)
    data = long_data
    folder = os.path.dirname(_out(data, LONG[0]))
    p = _cli(["pcd", "--data", data, "--task", "0", "--device", "cpu", "--quiet", "--batch-size", "1",
              "--episodes-per-gpu", "2"])
    claims = _wait_for_temps(p, folder, 2)
    name, pid = sorted(claims.items())[0]
    victim = int(name.split("_")[1].split(".")[0])
    os.kill(pid, signal.SIGKILL)
    if deaths == 2:
        deadline = time.time() + 240
        again = None
        while again in (None, pid) and time.time() < deadline and p.poll() is None:
            time.sleep(0.02)
            again = _claim_pid(_out(data, victim) + ".claim")
        assert again not in (None, pid), f"the episode was not taken again: {p.poll()}"
        os.kill(again, signal.SIGKILL)
    out, err = p.communicate(timeout=600)
    assert (f"warp-obs: a worker process died (exit code -9); episode {victim:08d} converted again with CPU "
            f"decoding, in a worker of its own; a new worker in its place") in err, err[-1500:]
    others = [ep for ep in LONG if ep != victim]
    assert all(f"episode {ep:08d}: {LONG_FRAMES} frames" in out for ep in others), out
    assert all(episode_done(_out(data, ep), ep, LONG_FRAMES, 4096) for ep in others)
    if deaths == 1:
        assert p.returncode == 0, (p.returncode, err[-1500:])
        assert f"episode {victim:08d}: {LONG_FRAMES} frames" in out
        assert f"summary: {len(LONG)} done, 0 skipped (complete), 0 left to other workers, 0 failed" in out
        assert episode_done(_out(data, victim), victim, LONG_FRAMES, 4096) and _leftovers(data) == []
        return
    assert p.returncode == 1, (p.returncode, err[-1500:])
    assert (f"episode {victim:08d}: FAILED: its worker process died (exit code -9), and so did the new worker "
            f"that took it over (exit code -9); rerun to convert it") in err
    assert f"summary: {len(others)} done" in err and "1 failed" in err
    # the dead worker's writer process removed its temp file (its input ended); the claim stays
    # until the next run takes the stale claim over
    assert len(_leftovers(data)) == 1 and _leftovers(data)[0].endswith(".claim")
    assert main(["pcd", "--data", data, "--task", "0", "--device", "cpu", "--quiet", "--episodes-per-gpu", "2"]) == 0
    assert _leftovers(data) == [] and episode_done(_out(data, victim), victim, LONG_FRAMES, 4096)


def test_a_worker_stopped_alone_leaves_its_episode_to_the_others(long_data):
    # SIGTERM to one worker process, not to the job: it removes its episode's temp file and claim
    # and ends; the episode goes back to the queue, and the other worker converts every episode
    data = long_data
    p = _cli(["pcd", "--data", data, "--task", "0", "--device", "cpu", "--quiet", "--batch-size", "1",
              "--episodes-per-gpu", "2"])
    claims = _wait_for_temps(p, os.path.dirname(_out(data, LONG[0])), 2)
    os.kill(sorted(claims.items())[0][1], signal.SIGTERM)
    out, err = p.communicate(timeout=600)
    assert p.returncode == 0, (p.returncode, err[-1500:])
    assert f"summary: {len(LONG)} done, 0 skipped (complete), 0 left to other workers, 0 failed" in out, out
    assert all(episode_done(_out(data, ep), ep, LONG_FRAMES, 4096) for ep in LONG)
    assert _leftovers(data) == []


def _as_worker_1(fake):
    """A worker target: worker 1 is ``fake(conn, data_folder, task_id, kwargs)``, any other a real
    worker (module-level, so that a spawned worker finds it by name)."""

    @functools.wraps(fake)
    def target(index, data_folder, task_id, conn, kwargs, *args):
        from warp_obs.behavior import workers

        if index != 1:
            return workers._worker(index, data_folder, task_id, conn, kwargs, *args)
        fake(conn, data_folder, task_id, kwargs)

    return target


def _beside(target, data, tmp_path, monkeypatch):
    """The three episodes on two CPU workers, worker 1 ``target``: (summary, notices, output folder)."""
    import warp_obs.behavior.workers as workers

    monkeypatch.setattr(workers, "_worker", target)
    notices, out = [], str(tmp_path / "out")
    s = EpisodeWorkers(data, 0, 2, out_dir=out, device="cpu", batch_size=4).run(EPISODES, on_notice=notices.append)
    return s, notices, out


@_as_worker_1
def _dead_mid_message(conn, *_):
    """As a decoder library's abort can leave a worker: dead mid-message (a length header and part
    of its message written), its order unread."""
    os.write(conn.fileno(), struct.pack("!i", 1000) + b"\x80\x04" * 5)
    os._exit(3)


def test_a_worker_dead_mid_message_ends_only_its_own_pipe(data, tmp_path, monkeypatch):
    # its message cut short reads as its pipe's end; the episode it was sent and never began goes
    # back to the queue, a new worker takes its place, and every episode is converted
    s, notices, out = _beside(_dead_mid_message, data, tmp_path, monkeypatch)
    assert (s.done, s.failed) == (len(EPISODES), 0), [r.error for r in s.results]
    # the other worker's free thread may take it before a new worker is placed
    assert len(notices) == 1 and re.fullmatch(r"warp-obs: a worker process died \(exit code 3\); episode \d{8} it "
                                              r"had not begun back in the queue(; a new worker in its place)?",
                                              notices[0]), notices
    assert all(episode_done(_out(data, ep, out), ep, FRAMES[ep], 4096) for ep in EPISODES)
    assert _leftovers(out) == []


@_as_worker_1
def _garbling(conn, *_):
    """As memory corruption could leave a worker: it begins its episode, then sends whole bytes
    that are no message, and lives on."""
    conn.send(("start", 1, (0, conn.recv(), None)))
    os.write(conn.fileno(), struct.pack("!i", 10) + b"\x80\x04" * 5)  # unpickles as "ran out of input"
    time.sleep(600)


def test_a_worker_that_sends_no_message_is_ended_and_its_episode_converted_again(data, tmp_path, monkeypatch):
    s, notices, out = _beside(_garbling, data, tmp_path, monkeypatch)
    assert (s.done, s.failed) == (len(EPISODES), 0), [r.error for r in s.results]
    assert len(notices) == 1 and re.match(r"warp-obs: a worker process died \(exit code -9\); episode \d{8} "
                                          r"converted again with CPU decoding, in a worker of its own", notices[0])
    assert all(episode_done(_out(data, ep, out), ep, FRAMES[ep], 4096) for ep in EPISODES)


@_as_worker_1
def _dead_begun(conn, *_):
    """Dead (exit code 3) as soon as it has begun its episode."""
    conn.send(("start", 1, (0, conn.recv(), None)))
    os._exit(3)


def test_no_pipe_for_a_dead_workers_retry_fails_its_episode_alone(data, tmp_path, monkeypatch):
    # out of file descriptors as a dead worker's retry is made: its episode fails, named, and the
    # job converts the others
    import warp_obs.behavior.workers as workers

    spawn, pipes = workers.mp.get_context("spawn"), []

    class NoThirdPipe:
        Process = spawn.Process

        def Pipe(self):
            pipes.append(1)
            if len(pipes) > 2:
                raise OSError(24, "Too many open files")
            return spawn.Pipe()

    monkeypatch.setattr(workers.mp, "get_context", lambda method: NoThirdPipe())
    s, _, _ = _beside(_dead_begun, data, tmp_path, monkeypatch)
    failed = [r for r in s.results if r.status == "failed"]
    assert (s.done, len(failed)) == (len(EPISODES) - 1, 1), [r.error for r in s.results]
    assert failed[0].error == ("its worker process died (exit code 3) and no new one could start ([Errno 24] Too "
                               "many open files); rerun to convert it")


@_as_worker_1
def _stopped_with_the_last(conn, data_folder, task_id, kwargs):
    """As a worker stopped alone leaves the job: it begins its episode, holds it until every other
    episode is converted, then sends its exit (SIGTERM's code) and ends."""
    from warp_obs.behavior.offline import EpisodePaths

    episode = conn.recv()
    conn.send(("start", 1, (0, episode, None)))
    others = [EpisodePaths.of(data_folder, task_id, ep, out_dir=kwargs["out_dir"]).out for ep in EPISODES
              if ep != episode]
    deadline = time.time() + 240
    while not all(os.path.exists(p) for p in others) and time.time() < deadline:
        time.sleep(0.05)
    time.sleep(0.5)  # the other worker asks for more meanwhile: none is left in the queue
    conn.send(("exit", 1, 143))
    os._exit(143)


def test_an_episode_stopped_last_goes_to_a_worker_that_waited_for_it(data, tmp_path, monkeypatch):
    # a free thread finds the queue empty while another worker still holds an episode: it waits
    # rather than end, so the episode, back in the queue when that worker is stopped, is converted
    s, notices, out = _beside(_stopped_with_the_last, data, tmp_path, monkeypatch)
    assert (s.done, s.failed) == (len(EPISODES), 0), [r.error for r in s.results]
    assert len(notices) == 1 and re.fullmatch(r"warp-obs: a worker process was stopped \(exit code 143\); "
                                              r"episode \d{8} back in the queue", notices[0]), notices
    assert all(episode_done(_out(data, ep, out), ep, FRAMES[ep], 4096) for ep in EPISODES)


def test_auto_takes_an_episode_every_two_cpus_a_gpu():
    assert [auto_episodes_per_gpu(c) for c in (1, 2, 3, 5, 6, 16, 24, 100)] == [1, 1, 1, 2, 3, 8, 8, 8]
    big = 2 ** 40
    assert episodes_at_once("auto", "cpu", cpus=2, ram_bytes=big) == 1
    assert episodes_at_once("auto", "cpu", cpus=12, ram_bytes=big) == 6
    assert episodes_at_once(3, "cpu", cpus=2) == 3
    # on CUDA also what the GPU's memory holds: 80% of it at worker_gpu_bytes a worker
    gib = 2 ** 30
    assert episodes_at_once("auto", "cuda", cpus=16, gpus=1, gpu_bytes=80 * gib, ram_bytes=big) == 8
    assert episodes_at_once("auto", "cuda", cpus=16, gpus=1, gpu_bytes=8 * gib, ram_bytes=big) == 5  # 6.4 / 1.25
    assert episodes_at_once("auto", "cuda", cpus=16, gpus=1, gpu_bytes=8 * gib, batch_size=1000, ram_bytes=big) == 3
    assert episodes_at_once("auto", "cuda", cpus=128, gpus=8, gpu_bytes=gib, ram_bytes=big) == 1
    assert episodes_at_once("auto", "cuda", cpus=12, gpus=2, gpu_bytes=80 * gib, ram_bytes=big) == 3
    assert episodes_at_once(8, "cuda", cpus=2, gpus=1, gpu_bytes=gib) == 8  # an explicit K is the user's
    # and what the RAM holds: 80% of the available at 1.5 GiB a worker, shared by the GPUs
    assert episodes_at_once("auto", "cpu", cpus=16, ram_bytes=8 * gib) == 4
    assert episodes_at_once("auto", "cpu", cpus=16, ram_bytes=64 * gib) == 8
    assert episodes_at_once("auto", "cuda", cpus=64, gpus=4, gpu_bytes=80 * gib, ram_bytes=30 * gib) == 4
    assert episodes_at_once("auto", "cpu", cpus=16, ram_bytes=gib) == 1
    # GPU decoding: NVDEC_AT_ONCE in the GPU's NVDEC process, and for mixed CPU workers for the
    # CPUs it leaves, within the same memory caps; a CPU device decodes on the CPU whatever is
    # asked, so its rule is the CPU's
    from warp_obs.behavior.workers import NVDEC_AT_ONCE, NVDEC_CPUS, mixed_cpu_workers

    assert [mixed_cpu_workers(c) for c in (2, NVDEC_CPUS, NVDEC_CPUS + 4, 64)] == [0, 0, 2, 8]
    cuda = dict(cpus=NVDEC_CPUS + 8, gpus=1, gpu_bytes=80 * gib, ram_bytes=big)
    assert episodes_at_once("auto", "cuda", decoder="nvdec", **cuda) == NVDEC_AT_ONCE
    assert episodes_at_once("auto", "cuda", decoder="mixed", **cuda) == NVDEC_AT_ONCE + 4
    assert episodes_at_once("auto", "cuda", cpus=16, gpus=1, gpu_bytes=8 * gib, ram_bytes=big, decoder="mixed") == 5
    assert episodes_at_once("auto", "cpu", cpus=16, ram_bytes=big, decoder="mixed") == 8
    assert episodes_at_once(3, "cuda", cpus=16, gpus=1, gpu_bytes=80 * gib, decoder="mixed") == 3
    for bad in (0, -2, 1.5, True, "2", None):
        with pytest.raises(ValueError, match="episodes_per_gpu: expected an int >= 1 or 'auto'"):
            episodes_at_once(bad, "cpu")
    with pytest.raises(ValueError, match="workers: expected an int >= 1"):
        EpisodeWorkers("x", 0, 0)


@pytest.mark.parametrize("value", ["0", "two", "-1"])
def test_cli_rejects_a_bad_episodes_per_gpu_in_one_line(data, tmp_path, capsys, value):
    out = tmp_path / "o"
    assert main(["pcd", "--data", data, "--task", "0", "--out", str(out), "--episodes-per-gpu", value]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--episodes-per-gpu" in err[0] and "expected a positive integer or auto" in err[0]
    assert not out.exists()
    if value != "two":
        assert main(["pcd", "--data", data, "--task", "0", "--out", str(out), "--nvdec-processes", value]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "--nvdec-processes" in err[0] and not out.exists()


def test_cli_gives_the_workers_its_nvdec_processes(data, tmp_path, monkeypatch):
    import warp_obs.behavior.workers as workers

    seen = []

    class Stop(Exception):
        pass

    class Pool:
        def __init__(self, *a, **k):
            seen.append(k["nvdec_processes"])
            raise Stop

    monkeypatch.setattr(workers, "EpisodeWorkers", Pool)
    for extra, want in (([], "auto"), (["--nvdec-processes", "3"], 3)):
        with pytest.raises(Stop):
            main(["pcd", "--data", data, "--task", "0", "--out", str(tmp_path / "o"), *extra])
        assert seen[-1] == want


def test_workers_spread_over_gpus_each_seeing_only_its_own(long_data, monkeypatch):
    # a worker pinned to a GPU gets CUDA_VISIBLE_DEVICES naming only it (there are no GPUs here,
    # so each converts on the CPU: the pinning is what is checked, by what the workers saw)
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "GPU-aaaa,GPU-bbbb")
    assert visible_gpus() == ["GPU-aaaa", "GPU-bbbb"]
    assert [slot for _, _, slot in process_plan("cpu", 5, gpus=2)] == [0, 1, 0, 1, 0]
    pool = EpisodeWorkers(long_data, 0, 3, gpus=["GPU-aaaa", "GPU-bbbb"], batch_size=16)
    s = pool.run(LONG)
    assert (s.done, s.failed) == (len(LONG), 0)
    assert all(episode_done(_out(long_data, ep), ep, LONG_FRAMES, 4096) for ep in LONG)
    assert set(pool.placed) == set(LONG) and set(pool.placed.values()) == {"GPU-aaaa", "GPU-bbbb"}
    assert os.environ["CUDA_VISIBLE_DEVICES"] == "GPU-aaaa,GPU-bbbb"  # the parent's own is back
    with pytest.raises(ValueError, match="gpus, device: give one"):
        EpisodeWorkers(long_data, 0, 2, gpus=["0"], device="cuda:0")


def test_process_plan_puts_a_gpus_nvdec_episodes_in_one_process():
    from warp_obs.behavior.workers import NVDEC_CPUS, process_plan

    assert process_plan("cpu", 3, gpus=2) == [("cpu", 1, 0), ("cpu", 1, 1), ("cpu", 1, 0)]  # round robin
    assert process_plan("nvdec", 8, gpus=1) == [("nvdec", 8, 0)]
    assert process_plan("nvdec", 5, gpus=2) == [("nvdec", 3, 0), ("nvdec", 2, 1)]
    # mixed: CPU workers for what the NVDEC process leaves of a GPU's CPUs, one episode kept on NVDEC
    assert process_plan("mixed", 10, gpus=1, cpus=NVDEC_CPUS + 4) == [("nvdec", 8, 0), ("cpu", 1, 0), ("cpu", 1, 0)]
    assert process_plan("mixed", 2, gpus=1, cpus=64) == [("nvdec", 1, 0), ("cpu", 1, 0)]
    assert process_plan("mixed", 4, gpus=2, cpus=2 * (NVDEC_CPUS + 2)) == [("nvdec", 1, 0), ("cpu", 1, 0),
                                                                           ("nvdec", 1, 1), ("cpu", 1, 1)]
    assert process_plan("mixed", 1, gpus=1) == [("cpu", 1, 0)]  # a lone episode: CPU decoding
    # nvdec_processes: a GPU's NVDEC share over that many processes, never one without an episode
    assert process_plan("nvdec", 8, gpus=1, nvdec_processes=2) == [("nvdec", 4, 0), ("nvdec", 4, 0)]
    assert process_plan("nvdec", 5, gpus=2, nvdec_processes=2) == [("nvdec", 2, 0), ("nvdec", 1, 0),
                                                                   ("nvdec", 1, 1), ("nvdec", 1, 1)]
    assert process_plan("nvdec", 3, gpus=1, nvdec_processes=4) == [("nvdec", 1, 0)] * 3
    assert process_plan("mixed", 10, gpus=1, cpus=NVDEC_CPUS + 4, nvdec_processes=3) == [
        ("nvdec", 3, 0), ("nvdec", 3, 0), ("nvdec", 2, 0), ("cpu", 1, 0), ("cpu", 1, 0)]
    assert process_plan("cpu", 2, gpus=1, nvdec_processes=2) == [("cpu", 1, 0)] * 2
    for bad in (0, 1.5, True, "2", "auto"):
        with pytest.raises(ValueError, match="nvdec_processes: expected an int >= 1"):
            process_plan("nvdec", 8, nvdec_processes=bad)


def test_auto_takes_two_nvdec_processes_for_a_one_gpu_nodes_nvdec_job_of_eight_at_once():
    from warp_obs.behavior.workers import NVDEC_AT_ONCE, NVDEC_PROCESSES, nvdec_processes_for

    assert NVDEC_PROCESSES == 2
    assert nvdec_processes_for("auto", "nvdec", NVDEC_AT_ONCE) == 2
    assert nvdec_processes_for("auto", "nvdec", 12, gpus=1) == 2
    # fewer at once, several GPUs, mixed: one process a GPU, as measured there
    assert nvdec_processes_for("auto", "nvdec", NVDEC_AT_ONCE - 1) == 1
    assert nvdec_processes_for("auto", "nvdec", 16, gpus=2) == 1
    assert nvdec_processes_for("auto", "mixed", 12) == 1
    assert nvdec_processes_for(3, "nvdec", 2, gpus=4) == 3  # a number is kept
    with pytest.raises(ValueError, match="nvdec_processes: expected an int >= 1 or 'auto', got 'two'"):
        nvdec_processes_for("two", "nvdec", 8)


def _orders(*episodes):
    """A worker's pipe as the job holds it, these episodes ordered: (the job's end, the worker's link)."""
    import multiprocessing

    from warp_obs.behavior.workers import _Link

    mine, theirs = multiprocessing.Pipe()
    for ep in episodes:
        mine.send(ep)
    return mine, _Link(theirs)


def _messages(conn):
    out = []
    while conn.poll(0.05):
        out.append(conn.recv())
    return out


def test_an_nvdec_workers_episode_threads_convert_and_stop_cleanly(long_data):
    # an NVDEC worker's episodes are threads of one process (here in this process, on the CPU
    # device: the threading and its stop are what is checked); set, the stop event ends each
    # thread's episode at its next batch, cleaned up as an interrupted one (no temp file, no claim)
    import threading

    from warp_obs.behavior.workers import _convert_episodes

    job, link = _orders(*LONG[:4])
    stop = threading.Event()
    kwargs = dict(device="cpu", decoder="nvdec", batch_size=1)
    threads = [threading.Thread(target=_convert_episodes, daemon=True,
                                args=(0, k, long_data, 0, link, kwargs, stop)) for k in range(2)]
    for t in threads:
        t.start()
    folder = os.path.dirname(_out(long_data, LONG[0]))
    deadline = time.time() + 240
    while time.time() < deadline and len([f for f in os.listdir(folder) if ".tmp-" in f] if os.path.isdir(folder)
                                          else []) < 2:
        time.sleep(0.05)
    stop.set()
    for t in threads:
        t.join(timeout=120)
        assert not t.is_alive(), "an episode thread did not stop"
    starts = [m for m in _messages(job) if m[0] == "start"]
    assert len(starts) >= 2 and {m[2][0] for m in starts} == {0, 1}  # both threads took episodes
    assert _leftovers(long_data) == []
    # and without a stop, two threads convert every episode they are sent, a result each, and end
    # at the job's no-more (None) for each
    job, link = _orders(*LONG[:4], None, None)
    stop.clear()
    threads = [threading.Thread(target=_convert_episodes,
                                args=(0, k, long_data, 0, link, dict(kwargs, batch_size=16), stop)) for k in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=240)
    assert all(episode_done(_out(long_data, ep), ep, LONG_FRAMES, 4096) for ep in LONG[:4])
    results = [m[2][1] for m in _messages(job) if m[0] == "result"]
    assert sorted(r["episode"] for r in results) == list(LONG[:4]) and {r["status"] for r in results} == {"done"}
    assert _leftovers(long_data) == []


def test_an_episode_gives_its_decoding_slot_up_before_its_writer_finishes(long_data, monkeypatch):
    # a worker's threads decode as many episodes at once as its slots: an episode holds one from
    # the opening of its videos to its last batch, and its writer's close runs without it, so
    # another thread decodes meanwhile; a thread waiting for a slot stops when told to
    import threading

    import warp_obs.behavior.offline as offline
    from warp_obs.behavior.workers import _convert_episodes

    decoding, seen, batches, opened = threading.Semaphore(1), [], [], []

    class Writer(offline.EpisodeWriter):
        def __exit__(self, *exc):
            seen.append(decoding._value)  # the slot is free again while the writer finishes
            return super().__exit__(*exc)

    next_batch, open_loaders = offline._next_batch, offline._open_loaders

    def decode(*a):
        batches.append(decoding._value)  # the slot is held while the episode decodes
        return next_batch(*a)

    def opening(*a):
        opened.append(a[1].parquet)
        return open_loaders(*a)

    monkeypatch.setattr(offline, "EpisodeWriter", Writer)
    monkeypatch.setattr(offline, "_next_batch", decode)
    monkeypatch.setattr(offline, "_open_loaders", opening)
    job, link = _orders(LONG[0], None)
    stop = threading.Event()
    kwargs = dict(device="cpu", decoder="nvdec", batch_size=16)
    _convert_episodes(0, 0, long_data, 0, link, kwargs, stop, decoding)
    assert seen == [1] and batches == [0] * (LONG_FRAMES // 16) and decoding._value == 1
    assert episode_done(_out(long_data, LONG[0]), LONG[0], LONG_FRAMES, 4096)
    # no slot free: the thread waits for one, and stops at the stop, its episode untouched
    job.send(LONG[1])
    t = threading.Thread(target=_convert_episodes, daemon=True,
                         args=(0, 0, long_data, 0, link, kwargs, stop, threading.Semaphore(0)))
    t.start()
    time.sleep(0.5)
    assert t.is_alive()
    stop.set()
    t.join(timeout=30)
    assert not t.is_alive() and not os.path.exists(_out(long_data, LONG[1]))
    assert len(opened) == 1  # it never opened the episode's videos
    assert _leftovers(long_data) == []


def _terminated_while_writing(long_data, pool, episodes) -> None:
    """``pool.run(episodes)`` ended by a real SIGTERM, taken as the CLI takes it, once an episode's
    temporary file is there: it raises Interrupted."""
    import warp_obs.behavior.workers as workers

    folder, done = os.path.dirname(_out(long_data, episodes[0])), threading.Event()

    def terminate():
        deadline = time.time() + 240
        while time.time() < deadline and not done.is_set() and not (
                os.path.isdir(folder) and any(".tmp-" in f for f in os.listdir(folder))):
            time.sleep(0.02)
        if not done.is_set():
            os.kill(os.getpid(), signal.SIGTERM)

    old = signal.signal(signal.SIGTERM, workers.raise_interrupted)
    try:
        threading.Thread(target=terminate, daemon=True).start()
        with pytest.raises(workers.Interrupted):
            pool.run(episodes)
    finally:
        done.set()
        signal.signal(signal.SIGTERM, old)


def test_a_one_gpu_nodes_nvdec_episodes_run_in_the_jobs_own_process(long_data, monkeypatch):
    # the NVDEC worker of a one-GPU node is threads of the job's own process (no process start,
    # no second import and CUDA context): every episode converted, none in a spawned worker,
    # and an interrupt stops its threads with nothing left behind
    import warp_obs.behavior.workers as workers

    monkeypatch.setattr(workers, "nvdec_refusal", lambda device=None: None)  # a GPU node with PyNvVideoCodec
    spawn = workers.mp.get_context("spawn")

    class NoProcesses:
        Pipe = spawn.Pipe

        def Process(self, *a, **k):
            raise AssertionError("a worker process was started")

    monkeypatch.setattr(workers.mp, "get_context", lambda method: NoProcesses())
    pool = EpisodeWorkers(long_data, 0, 2, device="cpu", decoder="nvdec", batch_size=16)
    s = pool.run(LONG[:3])
    assert (s.done, s.failed) == (3, 0)
    assert all(episode_done(_out(long_data, ep), ep, LONG_FRAMES, 4096) for ep in LONG[:3])

    # SIGTERM to the job, as the CLI takes it, once episodes are being written
    pool = EpisodeWorkers(long_data, 0, 2, device="cpu", decoder="nvdec", batch_size=16)
    _terminated_while_writing(long_data, pool, LONG[3:])
    assert not [t for t in threading.enumerate() if t.name.startswith("warp-obs-episode")]
    assert _leftovers(long_data) == []
    assert not any(os.path.exists(_out(long_data, ep)) for ep in pool.in_flight.values())


def test_two_nvdec_processes_of_a_one_gpu_node_are_this_one_and_one_worker(long_data, monkeypatch):
    # nvdec_processes=2: the first NVDEC process is the job's own threads, the second a worker
    # process (a CUDA context of its own), both taking the job's episodes as it orders them
    import warp_obs.behavior.workers as workers

    monkeypatch.setattr(workers, "nvdec_refusal", lambda device=None: None)  # a GPU node with PyNvVideoCodec
    spawn, started = workers.mp.get_context("spawn"), []

    class Counted:
        Pipe = spawn.Pipe

        def Process(self, *a, **k):
            started.append(k["args"][4]["decoder"])
            return spawn.Process(*a, **k)

    monkeypatch.setattr(workers.mp, "get_context", lambda method: Counted())
    with pytest.raises(ValueError, match="nvdec_processes: expected an int >= 1 or 'auto', got 0"):
        EpisodeWorkers(long_data, 0, 4, device="cpu", decoder="nvdec", nvdec_processes=0)
    pool = EpisodeWorkers(long_data, 0, 4, device="cpu", decoder="nvdec", batch_size=16, nvdec_processes=2)
    s = pool.run(LONG[:4])
    assert (s.done, s.failed) == (4, 0) and started == ["nvdec"]
    assert all(episode_done(_out(long_data, ep), ep, LONG_FRAMES, 4096) for ep in LONG[:4])
    assert _leftovers(long_data) == []

    # SIGTERM to the job, as the CLI takes it, once episodes are being written: the threads here
    # and the worker process both stop and clean up
    pool = EpisodeWorkers(long_data, 0, 4, device="cpu", decoder="nvdec", batch_size=16, nvdec_processes=2)
    _terminated_while_writing(long_data, pool, LONG[4:])
    assert not [t for t in threading.enumerate() if t.name.startswith("warp-obs-episode")]
    assert not [p for p in workers.mp.active_children() if p.name.startswith("warp-obs-worker")]
    assert _leftovers(long_data) == []
    assert not any(os.path.exists(_out(long_data, ep)) for ep in pool.in_flight.values())


def test_a_job_that_cannot_decode_on_nvdec_gives_each_episode_a_process(long_data, capfd):
    # decoder nvdec on the CPU device: CPU decoding's layout (a process an episode), each worker
    # saying once why it decodes on the CPU
    pool = EpisodeWorkers(long_data, 0, 2, device="cpu", decoder="nvdec", batch_size=16)
    s = pool.run(LONG[:3])
    assert (s.done, s.failed) == (3, 0)
    assert capfd.readouterr().err.count("on the CPU (device cpu is not CUDA)") == 2


def test_mixed_puts_every_other_worker_on_nvdec(long_data, capfd):
    from warp_obs.behavior.workers import job_decoder, worker_decoder, worker_kwargs

    # the CLI's default, auto: CPU decoding where NVDEC cannot decode or the job fails corrupt
    # streams (NVDEC conceals damage inside a frame); a named decoder is kept
    assert [job_decoder(d) for d in ("auto", "cpu", "nvdec", "mixed")] == ["cpu", "cpu", "nvdec", "mixed"]
    assert job_decoder("auto", "warn", "cpu") == "cpu"  # no NVDEC on a CPU device
    assert job_decoder("nvdec", "warn", "cpu") == "nvdec"  # the CLI says why it decodes on the CPU
    import warp_obs.behavior.workers as workers

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(workers, "nvdec_refusal", lambda device=None: None)  # a GPU node with PyNvVideoCodec
        assert job_decoder("auto", "warn", "cuda") == "nvdec"
        assert job_decoder("auto", "raise", "cuda") == "cpu"
        assert job_decoder("auto", "warn", "cuda", at_once=1) == "cpu"  # one episode at a time (a Ray task)
    with pytest.raises(ValueError, match="decoder: expected one of cpu, nvdec, mixed, got 'gpu'"):
        job_decoder("gpu")
    assert [worker_decoder("mixed", i, 8) for i in range(4)] == ["nvdec", "cpu", "nvdec", "cpu"]
    assert worker_decoder("mixed", 0, 1) == "cpu"  # a lone worker: CPU decoding, the faster for one episode
    # each worker's (Ray: each episode's task's) options: its own decoder, the rest as given
    job = dict(decoder="mixed", seed=3)
    assert [worker_kwargs(job, i, 3) for i in range(3)] == [dict(decoder="nvdec", seed=3), dict(decoder="cpu", seed=3),
                                                           dict(decoder="nvdec", seed=3)]
    assert worker_kwargs(dict(seed=3), 1, 3) == dict(seed=3) and job == dict(decoder="mixed", seed=3)
    assert [worker_decoder(d, 0, 8) for d in ("cpu", "nvdec")] == ["cpu", "nvdec"]
    with pytest.raises(ValueError, match="decoder: expected one of cpu, nvdec, mixed, got 'gpu'"):
        EpisodeWorkers(long_data, 0, 2, decoder="gpu")
    # on the CPU device both workers decode on the CPU, each after its one-line notice, and every
    # episode is converted
    s = EpisodeWorkers(long_data, 0, 2, device="cpu", decoder="mixed", batch_size=16).run(LONG)
    assert (s.done, s.failed) == (len(LONG), 0)
    assert all(episode_done(_out(long_data, ep), ep, LONG_FRAMES, 4096) for ep in LONG)
    assert capfd.readouterr().err.count("on the CPU (device cpu is not CUDA)") == 2
