"""Claims and the done-check that let many workers share one output folder (NFS, Lustre) with
no HDF5 file locking and no scheduler: a worker claims an episode by creating
``<output>.claim`` exclusively before it converts it, and removes the claim when it is done.

A claim holds the holder's host, pid and start time and is refreshed (its mtime) while the
episode converts. It is stale, and taken over, when its holder is on this host and no longer
runs, or when it has not been refreshed for ``timeout_s``. Taking over also removes the
temporary files the dead holder left (``<output>.tmp-*``).
"""

from __future__ import annotations

import glob
import json
import os
import socket
import time
import uuid
from dataclasses import dataclass
from typing import Optional

DEFAULT_TIMEOUT_S = 900.0


def worker_tag() -> str:
    """host-pid-random: unique across hosts and containers (two containers can both be pid 1)."""
    return f"{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:8]}"


def claim_path(out_path: str) -> str:
    return f"{out_path}.claim"


def temp_path(out_path: str) -> str:
    return f"{out_path}.tmp-{worker_tag()}"


@dataclass
class Claim:
    path: str
    host: str
    pid: int
    started: float
    token: str

    def refresh(self) -> None:
        """Mark the claim alive (its mtime): call while working, well within the timeout."""
        try:
            os.utime(self.path)
        except FileNotFoundError:  # taken over after all (we were too slow): keep going, rename is atomic
            pass

    def release(self) -> None:
        """Remove the claim if it is still ours."""
        try:
            with open(self.path) as f:
                if json.load(f).get("token") != self.token:
                    return
            os.remove(self.path)
        except (FileNotFoundError, ValueError):
            pass


def read_claim(path: str) -> Optional[dict]:
    try:
        with open(path) as f:
            info = json.load(f)
        info["age_s"] = time.time() - os.stat(path).st_mtime
        return info
    except FileNotFoundError:
        return None
    except (ValueError, OSError):
        # half-written or unreadable: judge it by its age alone
        try:
            return {"host": None, "pid": None, "age_s": time.time() - os.stat(path).st_mtime}
        except FileNotFoundError:
            return None


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def is_stale(info: dict, timeout_s: float = DEFAULT_TIMEOUT_S) -> bool:
    if info.get("age_s", 0.0) > timeout_s:
        return True
    if info.get("host") == socket.gethostname() and isinstance(info.get("pid"), int):
        return info["pid"] != os.getpid() and not _pid_alive(info["pid"])
    return False


def try_claim(out_path: str, timeout_s: float = DEFAULT_TIMEOUT_S) -> Optional[Claim]:
    """Claim ``out_path`` for this process, or return None when a live worker holds it."""
    path = claim_path(out_path)
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    took_over = False
    for _ in range(3):
        token = uuid.uuid4().hex
        info = {"host": socket.gethostname(), "pid": os.getpid(), "started": time.time(), "token": token}
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            held = read_claim(path)
            if held is None:
                continue  # released meanwhile: try again
            if not is_stale(held, timeout_s):
                return None
            # take over: only one worker's rename of the stale claim succeeds
            try:
                os.rename(path, f"{path}.stale-{uuid.uuid4().hex[:8]}")
                took_over = True
            except FileNotFoundError:
                pass
            continue
        with os.fdopen(fd, "w") as f:
            json.dump(info, f)
        if took_over:
            # ours now: what the dead holder left can go (nobody else writes temps for this output)
            for leftover in glob.glob(f"{glob.escape(path)}.stale-*") + glob.glob(f"{glob.escape(out_path)}.tmp-*"):
                try:
                    os.remove(leftover)
                except FileNotFoundError:
                    pass
        return Claim(path, info["host"], info["pid"], info["started"], token)
    return None


def describe(info: Optional[dict]) -> str:
    if not info:
        return "another worker"
    age = info.get("age_s", 0.0)
    return f"{info.get('host')}:{info.get('pid')} (refreshed {age:.0f} s ago)"
