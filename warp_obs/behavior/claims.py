"""Claims and the done-check that let many workers share one output folder (NFS, Lustre) with
no HDF5 file locking and no scheduler: a worker claims an episode by creating
``<output>.claim`` exclusively before it converts it, and removes the claim when it is done.

A claim holds the holder's host, pid, start time and a token, and is refreshed (its mtime) by
a thread of the holder while the episode converts (``Claim.kept_fresh``). It is stale, and
taken over, when its holder is on this host and no longer runs, or when it has not been
refreshed for ``timeout_s``. A holder that finds its claim taken over (it was frozen, or its
host lost the file system, for longer than the timeout) leaves the episode to the new holder:
``Claim.check`` raises ``ClaimLost`` after every batch and before the finished file is renamed
into place, so no worker fails, and none publishes over another's output, because another
took its claim.

Temporary files ``<output>.tmp-<host>-<pid>-<random>`` are named (and held, ``hold_temp``)
before anything creates them. Whoever claims an output removes the temporary files whose
writer is gone (``remove_orphans``): on this host a pid that no longer runs (or this process,
for a name it does not hold), on another host a file not written to for the timeout; a live
writer's file is never removed.
"""

from __future__ import annotations

import contextlib
import glob
import json
import math
import os
import re
import socket
import threading
import time
import uuid
from dataclasses import dataclass, field
from typing import List, Optional

DEFAULT_TIMEOUT_S = 900.0
# A holder refreshes its claim every refresh_interval_s(timeout): four times a timeout, at least
# a second and at most a minute apart. A timeout must hold two refresh intervals, each with a
# second to spare for file systems that keep mtimes to the second and for a busy node's
# scheduling of the refreshing thread: 2 * (1 + 1) s at least. Below that a live holder would
# look stale. Across hosts keep the timeout well above their clock skew and NFS attribute
# caching (acregmax, 60 s by default): hence the 900 s default.
REFRESH_MIN_S, REFRESH_MAX_S = 1.0, 60.0
MIN_TIMEOUT_S = 2 * (REFRESH_MIN_S + 1.0)


def refresh_interval_s(timeout_s: float) -> float:
    return min(REFRESH_MAX_S, max(REFRESH_MIN_S, timeout_s / 4))


def check_timeout(timeout_s, name: str = "claim_timeout_s") -> float:
    """``timeout_s`` as a float if it is a number of seconds >= MIN_TIMEOUT_S, else ValueError
    naming ``name``: a shorter timeout lets workers take live workers' claims."""
    ok = isinstance(timeout_s, (int, float)) and not isinstance(timeout_s, bool)
    if not ok or math.isnan(timeout_s) or timeout_s < MIN_TIMEOUT_S:
        raise ValueError(f"{name}: expected seconds >= {MIN_TIMEOUT_S:g} (twice the shortest claim refresh "
                         f"interval with a second to spare each), got {timeout_s!r}")
    return float(timeout_s)


class ClaimLost(Exception):
    """Another worker took this process's claim over (it judged the holder gone): the episode is
    left to it."""


def worker_tag() -> str:
    """host-pid-random: unique across hosts and containers (two containers can both be pid 1)."""
    return f"{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:8]}"


def claim_path(out_path: str) -> str:
    return f"{out_path}.claim"


def temp_path(out_path: str) -> str:
    return f"{out_path}.tmp-{worker_tag()}"


# the temporary files this process may be writing: named here before anything creates them,
# dropped once published or removed; remove_orphans leaves these alone and takes this process's
# other ones (an interrupted call's, say)
_HELD: set = set()
_HELD_LOCK = threading.Lock()


def hold_temp(out_path: str) -> str:
    """A new temporary name for ``out_path``, held by this process until ``drop_temp``."""
    path = temp_path(out_path)
    with _HELD_LOCK:
        _HELD.add(path)
    return path


def drop_temp(path: str) -> None:
    with _HELD_LOCK:
        _HELD.discard(path)


def held_temps() -> List[str]:
    with _HELD_LOCK:
        return sorted(_HELD)


_TAG = re.compile(r"^(?P<host>.+)-(?P<pid>\d+)-[0-9a-f]{8}$")


def _temp_orphaned(path: str, tag: str, timeout_s: float) -> bool:
    m = _TAG.match(tag)
    if m and m["host"] == socket.gethostname():
        pid = int(m["pid"])
        if pid == os.getpid():
            with _HELD_LOCK:
                return path not in _HELD
        return not _pid_alive(pid)
    try:  # another host's writer (or a name not ours): gone once it has not written for the timeout
        return time.time() - os.stat(path).st_mtime > timeout_s
    except FileNotFoundError:
        return False


def remove_orphans(out_path: str, timeout_s: float = DEFAULT_TIMEOUT_S) -> List[str]:
    """Remove ``out_path``'s temporary files whose writer is gone (see the module's notes);
    returns the paths removed."""
    prefix = f"{out_path}.tmp-"
    removed = []
    for path in glob.glob(f"{glob.escape(prefix)}*"):
        if _temp_orphaned(path, path[len(prefix):], timeout_s):
            try:
                os.remove(path)
                removed.append(path)
            except FileNotFoundError:
                pass
    return removed


@dataclass
class Claim:
    path: str
    host: str
    pid: int
    started: float
    token: str
    timeout_s: float = DEFAULT_TIMEOUT_S
    lost: bool = field(default=False, repr=False)  # set once another worker is seen to hold it

    def owned(self) -> bool:
        """Whether the claim file is still this claim (its token); an unreadable one (an I/O
        error) counts as ours, a missing, foreign or half-written one does not."""
        try:
            with open(self.path) as f:
                return json.load(f).get("token") == self.token
        except (FileNotFoundError, ValueError, AttributeError):
            return False
        except OSError:
            return True

    def refresh(self) -> bool:
        """Mark the claim alive (its mtime) while it is ours; False once another worker holds it."""
        if self.lost or not self.owned():
            self.lost = True
            return False
        try:
            os.utime(self.path)
        except FileNotFoundError:
            self.lost = True
            return False
        except OSError:  # a file system hiccup: the next refresh tries again
            pass
        return True

    def check(self) -> None:
        """Raise ``ClaimLost`` when another worker has taken this claim over."""
        if self.lost or not self.owned():
            self.lost = True
            raise ClaimLost(f"{self.path}: taken over by {describe(read_claim(self.path))}")

    @contextlib.contextmanager
    def kept_fresh(self):
        """Refresh the claim from a thread every ``refresh_interval_s(timeout_s)`` for the
        block: the claim stays alive exactly as long as this process runs, however long a
        batch takes; the thread stops when it finds the claim taken over (``lost``)."""
        stop = threading.Event()
        interval = refresh_interval_s(self.timeout_s)

        def beat():
            while not stop.wait(interval):
                if not self.refresh():
                    return

        thread = threading.Thread(target=beat, name="warp-obs-claim", daemon=True)
        thread.start()
        try:
            yield self
        finally:
            stop.set()
            thread.join(timeout=10)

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
    # token and ino: which claim this is (a rename keeps both), so a taker can tell the one it judged
    try:
        with open(path) as f:
            info = json.load(f)
            st = os.fstat(f.fileno())
        if not isinstance(info, dict):
            raise ValueError("not a claim")
        info["age_s"], info["ino"] = time.time() - st.st_mtime, st.st_ino
        return info
    except FileNotFoundError:
        return None
    except (ValueError, OSError):
        # half-written or unreadable: judge it by its age alone
        try:
            st = os.stat(path)
            return {"host": None, "pid": None, "age_s": time.time() - st.st_mtime, "ino": st.st_ino}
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
    """Claim ``out_path`` for this process, or return None when a live worker holds it. Once it
    is ours, the temporary files of gone writers are removed (``remove_orphans``). ``timeout_s``
    below ``MIN_TIMEOUT_S`` raises ValueError."""
    timeout_s = check_timeout(timeout_s, "timeout_s")
    path = claim_path(out_path)
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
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
            _take_over(path, held, timeout_s)
            continue
        with os.fdopen(fd, "w") as f:
            json.dump(info, f)
        remove_orphans(out_path, timeout_s)
        return Claim(path, info["host"], info["pid"], info["started"], token, timeout_s)
    return None


def _take_over(path: str, held: dict, timeout_s: float) -> None:
    """Move the stale claim ``held`` aside (only one worker's rename of it succeeds), and delete it.
    Between judging it and the rename another worker may have taken it over and claimed anew:
    what was moved is then that live claim (another token, or no longer stale), put back unless a
    third claimed meanwhile (its holder then finds it lost and leaves the episode)."""
    aside = f"{path}.stale-{uuid.uuid4().hex[:8]}"
    try:
        os.rename(path, aside)
    except FileNotFoundError:
        return
    moved = read_claim(aside)
    if moved is not None and (moved.get("token") != held.get("token") or moved.get("ino") != held.get("ino")
                              or not is_stale(moved, timeout_s)):
        try:
            os.link(aside, path)
        except FileExistsError:
            pass
        except OSError:  # a file system without hard links
            if not os.path.exists(path):
                os.rename(aside, path)
    with contextlib.suppress(FileNotFoundError):
        os.remove(aside)


def describe(info: Optional[dict]) -> str:
    if not info:
        return "another worker"
    age = info.get("age_s", 0.0)
    return f"{info.get('host')}:{info.get('pid')} (refreshed {age:.0f} s ago)"
