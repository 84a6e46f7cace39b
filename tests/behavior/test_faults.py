"""Faults around the offline job's temporary files, claims and writer process, all real: signals
sent to real process groups at chosen moments, frozen (SIGSTOP) workers whose claims time out,
temporary files of dead processes, a NaN pose in a real parquet file, and a Python caller run
with ResourceWarning as an error."""

import json
import os
import queue
import random
import signal
import socket
import subprocess
import sys
import threading
import time

import h5py
import numpy as np
import pandas as pd
import pytest

import warp_obs as wo
from warp_obs.behavior import claims
from warp_obs.behavior.offline import EpisodePaths, convert_episode, episode_done
from warp_obs.cli import main

from helpers import episode_out as _out

PY = sys.executable


def _temps(folder):
    return sorted(f for _, _, files in os.walk(folder) for f in files if ".tmp-" in f)


def _leftovers(folder):
    return sorted(f for _, _, files in os.walk(folder) for f in files
                  if ".tmp-" in f or f.endswith(".claim") or ".stale-" in f)


def _writer_children(pid):
    """The HDF5 writer processes (``_h5child.py``) whose parent is ``pid``."""
    kids = []
    try:
        tasks = os.listdir(f"/proc/{pid}/task")
    except FileNotFoundError:
        return kids
    for tid in tasks:
        try:
            with open(f"/proc/{pid}/task/{tid}/children") as f:
                kids += [int(k) for k in f.read().split()]
        except (FileNotFoundError, ProcessLookupError):
            pass
    out = []
    for k in kids:
        try:
            with open(f"/proc/{k}/cmdline", "rb") as f:
                if b"_h5child" in f.read():
                    out.append(k)
        except (FileNotFoundError, ProcessLookupError):
            pass
    return out


# 1. Ctrl-C and SIGTERM at any moment leave no temporary file ------------------------------

# rgbd_vid_to_pcd called again and again in one process (the way a Python caller or the CLI's
# one-at-a-time job runs it), with the CLI's SIGTERM handler; each call is interrupted by a signal
# sent from outside to the process group
DRIVER = r"""
import signal, sys
import warp_obs as wo
from warp_obs.behavior.workers import Interrupted, raise_interrupted

signal.signal(signal.SIGTERM, raise_interrupted)
data, out = sys.argv[1], sys.argv[2]
print("ready", flush=True)
while True:
    n = None
    try:
        n = sys.stdin.readline().strip()
        if not n:
            break
        wo.rgbd_vid_to_pcd(data, 0, 20, 20, device="cpu", progress=False, out_dir=out, batch_size=1)
        print(n, "done", flush=True)
    except (KeyboardInterrupt, Interrupted):
        print(n, "interrupted", flush=True)  # n None: the signal came between calls
"""


def _ignores_interrupts(pid):
    """Whether ``pid`` ignores SIGINT and SIGTERM (the writer does once its start-up is done)."""
    want = (1 << (signal.SIGINT - 1)) | (1 << (signal.SIGTERM - 1))
    try:
        with open(f"/proc/{pid}/status") as f:
            ign = next(int(ln.split()[1], 16) for ln in f if ln.startswith("SigIgn:"))
    except (FileNotFoundError, ProcessLookupError, StopIteration):
        return False
    return ign & want == want


def test_interrupts_at_any_moment_leave_no_temp_file(data, tmp_path):
    out = str(tmp_path / "out")
    folder = os.path.dirname(_out(data, 20, out))
    p = subprocess.Popen([PY, "-c", DRIVER, data, out], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, start_new_session=True)
    rng = random.Random()
    lines = queue.Queue()  # the driver's output lines, read with a deadline (a stuck driver fails, not hangs)
    threading.Thread(target=lambda: [lines.put(ln.split()) for ln in p.stdout], daemon=True).start()

    def next_line():
        try:
            return lines.get(timeout=60)
        except queue.Empty:
            raise AssertionError("the driver said nothing for 60 s") from None

    try:
        assert next_line() == ["ready"], p.stderr.read()
        # "writer": once a new writer process has started (it ignores the signals: they are for
        # its parent) and before it has created the file (it is importing h5py, the widest
        # window); "temp": once the file exists, plus a delay, while batches are written
        plan = [(sig, when) for sig in (signal.SIGINT, signal.SIGTERM) for when in ("writer", "temp", "writer", "temp")]
        seen_writers, outcomes = set(), []
        t_end = time.monotonic() + 30
        for n, (sig, when) in enumerate(plan):
            if time.monotonic() > t_end:
                break
            p.stdin.write(f"{n}\n")
            p.stdin.flush()
            deadline = time.monotonic() + 30
            while time.monotonic() < deadline:
                new = [w for w in set(_writer_children(p.pid)) - seen_writers if _ignores_interrupts(w)]
                has_temp = os.path.isdir(folder) and _temps(folder)
                if (when == "writer" and (new or has_temp)) or (when == "temp" and has_temp):
                    break
                time.sleep(0.002)
            if when == "temp":
                time.sleep(rng.choice([0.0, 0.02, 0.05, 0.1]))
            seen_writers |= set(_writer_children(p.pid))
            os.killpg(p.pid, sig)
            while True:  # this call's outcome (a signal that came after the call ended is reported as None)
                line = next_line()
                if line[0] == str(n):
                    outcomes.append(line[1])
                    break
            time.sleep(0.3)  # a writer left running would create its file by now
            assert _temps(out) == [], (n, sig.name, when, outcomes)
            if os.path.exists(_out(data, 20, out)):
                os.remove(_out(data, 20, out))
        p.stdin.close()
        assert p.wait(timeout=60) == 0, p.stderr.read()[-2000:]
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    assert "interrupted" in outcomes and len(outcomes) >= 4, outcomes
    assert _temps(out) == [], outcomes


def test_sigkill_of_the_command_alone_its_writer_removes_the_temp(data):
    # the writer process outlives its parent: it sees its input end and removes its file
    p = subprocess.Popen([PY, "-c", "import sys; from warp_obs.cli import main; sys.exit(main(sys.argv[1:]))",
                          "pcd", "--data", data, "--task", "0", "--episodes", "20", "--device", "cpu", "--quiet",
                          "--batch-size", "1"], stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    folder = os.path.dirname(_out(data, 20))
    deadline = time.monotonic() + 120
    while not (os.path.isdir(folder) and _temps(folder)) and time.monotonic() < deadline:
        assert p.poll() is None, p.communicate()
        time.sleep(0.01)
    p.kill()
    p.communicate()
    deadline = time.monotonic() + 10
    while _temps(data) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert _temps(data) == [] and _leftovers(data) == ["episode_00000020.hdf5.claim"]


def _dead_pid():
    p = subprocess.Popen(["true"])
    p.wait()
    return p.pid


def test_temp_files_of_gone_writers_are_removed_by_the_next_run(data):
    host = socket.gethostname()
    out = _out(data, 10)
    os.makedirs(os.path.dirname(out))
    old = time.time() - 3600
    gone = [f"{out}.tmp-{host}-{_dead_pid()}-deadbeef",  # this host, its pid no longer runs
            f"{out}.tmp-other-node-7-0123abcd"]  # another host, not written to for an hour
    alive = [f"{out}.tmp-{host}-{os.getppid()}-cafe0123",  # this host, a live process (this test's parent)
             f"{out}.tmp-other-node-8-4567abcd"]  # another host, written to just now
    for path in gone + alive:
        with open(path, "wb") as f:
            f.write(b"\x89HDF\r\n\x1a\n" + bytes(88))  # an interrupted writer's 96 bytes
    os.utime(gone[1], (old, old))
    assert main(["pcd", "--data", data, "--task", "0", "--episodes", "10", "--device", "cpu", "--quiet"]) == 0
    assert [os.path.exists(p) for p in gone + alive] == [False, False, True, True]
    assert episode_done(out, 10, 3, 4096)
    # and from Python, without a claim: a gone writer's file goes, a live one's stays
    gone2 = f"{out}.tmp-{host}-{_dead_pid()}-89abcdef"
    open(gone2, "wb").close()
    wo.rgbd_vid_to_pcd(data, 0, 10, 10, device="cpu", progress=False)
    assert not os.path.exists(gone2) and all(os.path.exists(p) for p in alive)


# 2. claim timeouts: refused below the minimum, and a takeover fails nobody -----------------------

@pytest.mark.parametrize("value", ["0", "-1", "3", "nan", "soon"])
def test_cli_refuses_a_claim_timeout_below_the_minimum(data, capsys, value):
    assert main(["pcd", "--data", data, "--task", "0", "--quiet", "--claim-timeout", value]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--claim-timeout: expected seconds >= 4" in err[0], err
    assert not os.path.exists(os.path.join(data, "pcd_vid"))


def test_python_api_refuses_a_claim_timeout_below_the_minimum(data, tmp_path):
    for bad in (0, -5.0, 1, float("nan"), True, "900"):
        with pytest.raises(ValueError, match="claim_timeout"):
            convert_episode(data, 0, 10, claim_timeout_s=bad, device="cpu", progress=False)
        with pytest.raises(ValueError, match="timeout_s"):
            claims.try_claim(str(tmp_path / "o.hdf5"), timeout_s=bad)
    assert _leftovers(data) == [] and not os.path.exists(os.path.join(data, "pcd_vid"))
    with pytest.raises(TypeError, match="claim"):
        wo.rgbd_vid_to_pcd(data, 0, 10, 10, device="cpu", progress=False, claim="mine")


def test_a_takeover_puts_back_a_live_claim_it_moved_by_mistake(tmp_path):
    # two workers judged the same stale claim; the first took it over and claimed anew before
    # the second's rename: the second moves the first's live claim aside, sees it is not the one
    # it judged (another file) and puts it back
    out = str(tmp_path / "o.hdf5")
    path = claims.claim_path(out)
    with open(path, "w") as f:
        json.dump({"host": "other-node", "pid": 1, "started": 0, "token": "old"}, f)
    old = time.time() - 120
    os.utime(path, (old, old))
    judged = claims.read_claim(path)
    assert claims.is_stale(judged, 60)
    first = claims.try_claim(out, 60)  # takes it over
    assert first is not None and first.owned()
    claims._take_over(path, judged, 60)  # the second worker, late
    assert first.owned() and claims.try_claim(out, 60) is None
    assert [f for f in os.listdir(tmp_path) if ".stale-" in f] == []
    first.release()


def _pcd(data, *extra):
    return subprocess.Popen([PY, "-c", "import sys; from warp_obs.cli import main; sys.exit(main(sys.argv[1:]))",
                             "pcd", "--data", data, "--task", "0", "--device", "cpu", "--quiet", "--batch-size", "1",
                             "--episodes-per-gpu", "1", *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)


def test_a_frozen_worker_whose_claim_is_taken_leaves_the_episode_quietly(data):
    # worker A is frozen (SIGSTOP, as a long stall or a lost NFS mount would) in the middle of an
    # episode for longer than the claim timeout; worker B takes the claim over and converts
    # every episode; A, thawed, finds its claim taken, leaves that episode to B and fails nothing
    timeout = "4"
    a = _pcd(data, "--claim-timeout", timeout)
    b = None
    try:
        deadline = time.monotonic() + 120
        while not _temps(data) and time.monotonic() < deadline:
            assert a.poll() is None, a.communicate()
            time.sleep(0.01)
        os.killpg(a.pid, signal.SIGSTOP)
        held = [ep for ep in (10, 20, 30) if os.path.exists(_out(data, ep) + ".claim")]
        assert len(held) == 1, _leftovers(data)
        time.sleep(float(timeout) + 1.5)  # A's claim is stale now
        b = _pcd(data, "--claim-timeout", timeout)
        b_out, b_err = b.communicate(timeout=300)
        os.killpg(a.pid, signal.SIGCONT)
        a_out, a_err = a.communicate(timeout=300)
    finally:
        for p in (a, b):
            if p is not None and p.poll() is None:
                os.killpg(p.pid, signal.SIGCONT)
                os.killpg(p.pid, signal.SIGKILL)
    assert b.returncode == 0 and "FAILED" not in b_err, b_err[-2000:]
    assert a.returncode == 0 and "FAILED" not in a_err, a_err[-2000:]
    assert f"episode {held[0]:08d}: being converted by" in a_out, a_out  # left to B
    assert "3 done" in b_out, b_out  # B converted every episode, the taken-over one included
    for ep in (10, 20, 30):
        assert episode_done(_out(data, ep), ep, 3 if ep == 10 else 8, 4096)
    assert _leftovers(data) == []


# 3. smaller ones ------------------------------------------------------------------------------

def test_a_nan_pose_fails_the_episode_naming_the_parquet_and_frame(data, capsys):
    parquet = EpisodePaths.of(data, 0, 20).parquet
    df = pd.read_parquet(parquet)
    poses = [np.array(v, dtype=np.float32) for v in df["observation.cam_rel_poses"]]
    poses[5][16] = np.nan  # frame 5, the third camera's (head's) columns 14:21
    df["observation.cam_rel_poses"] = poses
    df.to_parquet(parquet, index=False)
    assert main(["pcd", "--data", data, "--task", "0", "--episodes", "20", "--device", "cpu", "--quiet",
                 "--batch-size", "2"]) == 1
    line = next(ln for ln in capsys.readouterr().err.splitlines() if "episode 00000020: FAILED" in ln)
    assert parquet in line and "frame 5" in line and "columns 14:21" in line, line
    assert _leftovers(data) == [] and not os.path.exists(_out(data, 20))


REAP = r"""
import os, sys, warnings
warnings.simplefilter("error", ResourceWarning)
import warp_obs as wo
from warp_obs.behavior.offline import EpisodePaths

data, out = sys.argv[1], sys.argv[2]
wo.rgbd_vid_to_pcd(data, 0, 10, 10, device="cpu", progress=False, out_dir=out)
try:  # an episode that fails while the writer runs
    wo.rgbd_vid_to_pcd(data, 0, 20, 20, device="cpu", progress=False, out_dir=out, on_batch=lambda n: 1 / 0)
except ZeroDivisionError:
    pass
wo.rgbd_vid_to_pcd(data, 0, 30, 30, device="cpu", progress=False, out_dir=out)
def read(path):
    with open(path) as f:
        return f.read()


zombies = []
for tid in os.listdir(f"/proc/{os.getpid()}/task"):
    for k in read(f"/proc/{os.getpid()}/task/{tid}/children").split():
        try:
            if read(f"/proc/{k}/stat").rsplit(")", 1)[1].split()[0] == "Z":
                zombies.append(k)
        except FileNotFoundError:  # ended and reaped meanwhile
            pass
print("zombies", zombies, flush=True)
"""


def test_python_caller_leaves_no_unreaped_writer(data, tmp_path):
    out = str(tmp_path / "out")
    p = subprocess.run([PY, "-X", "dev", "-W", "error::ResourceWarning", "-c", REAP, data, out],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    assert "zombies []" in p.stdout
    assert "ResourceWarning" not in p.stderr and "still running" not in p.stderr, p.stderr[-2000:]
    assert _temps(out) == []


def test_an_interrupt_while_the_writer_closes_leaves_it_in_step(tmp_path):
    # an interrupt between the writer's "close" and the child's reply: the next episode's writer
    # in this thread must not read that reply as the answer to its "open"
    from warp_obs.behavior.h5writer import EpisodeWriter

    frames = np.arange(2 * 4 * 6, dtype=np.float32).reshape(2, 4, 6)
    w = EpisodeWriter(str(tmp_path / "a.hdf5"), "d", (2, 4, 6), (1, 4, 6))
    w.write(0, frames)
    conn = w._c.conn

    class Interrupted:  # the reply to "close" never read: the signal came first
        cut = False

        def __getattr__(self, name):
            return getattr(conn, name)

        def recv(self):
            if not self.cut:
                self.cut = True
                raise KeyboardInterrupt
            return conn.recv()

    with pytest.raises(KeyboardInterrupt):
        with w:
            w._c.conn = Interrupted()
    b = str(tmp_path / "b.hdf5")
    with EpisodeWriter(b, "d", (2, 4, 6), (1, 4, 6)) as w2:
        w2.write(0, frames)
    with h5py.File(b, "r") as f:
        assert np.array_equal(f["d"][:], frames)
