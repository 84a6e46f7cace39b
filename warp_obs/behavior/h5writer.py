"""An episode's HDF5 output, written by a child process (``_h5child.py``).

Why a process: after a failed write (disk full, quota, EFBIG) HDF5 2.0 leaves ids that crash the
interpreter when they are freed, whatever order they are closed in; the job must instead fail
that episode and go on with the next. The child reports the error and exits without freeing
anything; the parent raises a plain ``OSError`` naming the file. The child also compresses
(lzf) and writes one batch while the parent decodes and computes the next. One child a thread
serves that thread's episodes in turn and is started again after an error.

The child is reaped on every path: after an error, when aborted, and at the interpreter's exit
(``shutdown``, registered with atexit). A child whose parent is gone (its socket ends) removes
the file it was writing before it exits, so a parent killed outright leaves no temporary file
either.
"""

from __future__ import annotations

import atexit
import contextlib
import os
import signal
import socket
import subprocess
import sys
import threading
from multiprocessing.connection import Connection
from typing import Any, Mapping, Optional, Tuple

import numpy as np

_CHILD = os.path.join(os.path.dirname(os.path.abspath(__file__)), "_h5child.py")
_lock = threading.Lock()
# a child a thread: each thread converting episodes (a worker's NVDEC episodes are threads of
# one process) writes through its own, so their batches are compressed side by side and their
# messages never interleave
_children: dict = {}


class _Child:
    def __init__(self):
        parent, child = socket.socketpair()
        # errors come back through the socket; h5py's own noise after a failed write does not
        self.proc = subprocess.Popen([sys.executable, _CHILD, str(child.fileno())], pass_fds=[child.fileno()],
                                     stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                     close_fds=True)
        child.close()
        self.conn = Connection(parent.detach())

    def alive(self) -> bool:
        return self.proc.poll() is None

    def reap(self, timeout_s: float = 5.0) -> Optional[int]:
        """Wait for the child to end (killed after ``timeout_s``); its exit code."""
        try:
            return self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.wait()


@contextlib.contextmanager
def signals_held():
    """SIGINT and SIGTERM wait for the end of the block, then their Python handlers run: cleanup
    that must finish (stop the writer, remove its file) is not cut short by a second Ctrl-C or
    SIGTERM. Only where Python runs handlers (the main thread) and where one is installed."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    got, saved = [], {}
    for signum in (signal.SIGINT, signal.SIGTERM):
        handler = signal.getsignal(signum)
        if callable(handler):
            saved[signum] = signal.signal(signum, lambda n, frame: got.append((n, frame)))
    try:
        yield
    finally:
        for signum, handler in saved.items():
            signal.signal(signum, handler)
        for n, frame in got:
            saved[n](n, frame)


def shutdown() -> None:
    """Stop this process's writer children, if any, and reap them (atexit does this at exit)."""
    with _lock:
        children = list(_children.values())
        _children.clear()
    for c in children:
        with contextlib.suppress(OSError):
            c.conn.close()  # the child reads the end of its input and exits
    for c in children:
        c.reap()


atexit.register(shutdown)


def _child() -> _Child:
    key = threading.get_ident()
    with signals_held(), _lock:  # a signal between the lock's acquire and its block would keep it
        # the children of threads that have ended go: a pool of short-lived threads leaves none idle
        alive = {t.ident for t in threading.enumerate()}
        gone = [_children.pop(k) for k in [k for k in _children if k not in alive]]
        c = _children.get(key)
        if c is None or not c.alive():
            c = _children[key] = _Child()
    for old in gone:
        with contextlib.suppress(OSError):
            old.conn.close()  # the child reads the end of its input and exits
        old.reap()
    return c


def _checked_attrs(attrs: Optional[Mapping[str, Any]]) -> dict:
    """``attrs`` as plain values the child can pickle and HDF5 can store (str, int, float,
    bool, a list of str, a numeric array); TypeError naming the attribute otherwise, raised
    here before any file exists rather than by the child."""
    if attrs is None:
        return {}
    if not isinstance(attrs, Mapping):
        raise TypeError(f"attrs: expected a mapping of attribute names to values, got {type(attrs).__name__}")
    out = {}
    for name, value in attrs.items():
        if not isinstance(name, str) or not name:
            raise TypeError(f"attrs: attribute names must be non-empty strings, got {name!r}")
        if isinstance(value, (str, bool, int, float, np.integer, np.floating)):
            out[name] = value
        elif isinstance(value, (list, tuple)) and value and all(isinstance(v, str) for v in value):
            out[name] = list(value)
        else:
            try:
                arr = np.asarray(value)
            except ValueError:  # ragged
                arr = np.empty(0, dtype=object)
            if arr.dtype.kind not in "biuf" or arr.size == 0:
                raise TypeError(f"attrs[{name!r}]: expected a str, a number, a list of str or a non-empty "
                                f"numeric array, got {type(value).__name__} {value!r:.60}")
            out[name] = arr
    return out


class EpisodeWriter:
    """Writes (T, N, 6) float32 frames to ``dataset`` of a new HDF5 file at ``path``, lzf in
    ``chunks``, with ``attrs`` (name -> str, number, sequence of str or numeric array) as the
    dataset's attributes, written with the dataset before any frame: a file renamed into place
    after ``close()`` always holds them. ``write(start, frames)`` sends a batch (returns once the
    child has it: one batch is written while the next is computed); ``close()`` waits for every
    write, closes and fsyncs the file. Errors of the child are raised as ``OSError`` naming the
    file. On an exception the context manager aborts; the caller removes the file.
    """

    def __init__(self, path: str, dataset: str, shape: Tuple[int, int, int], chunks: Tuple[int, int, int],
                 attrs: Optional[Mapping[str, Any]] = None):
        self.path = path
        self.shape = tuple(int(s) for s in shape)
        attrs = _checked_attrs(attrs)
        self._c = _child()
        try:
            self._call(("open", path, dataset, self.shape, tuple(int(c) for c in chunks), attrs), expect="ready")
        except BaseException:
            # an interrupt (or error) while the child creates the file: the child is stopped
            # before the caller removes the file, so the file cannot appear after its removal
            self.abort()
            raise

    def _fail(self, what: str):
        # the child reports its error before it exits: read it, else say how it ended
        msg = None
        try:
            if self._c.conn.poll(5):
                msg = self._c.conn.recv()
        except (EOFError, OSError):
            pass
        code = self._c.reap()
        if msg is not None and msg[0] == "error":
            raise OSError(f"{self.path}: {msg[1]}") from None
        raise OSError(f"{self.path}: the HDF5 writer process ended (exit code {code}) while {what}") from None

    def _call(self, msg, expect: Optional[str] = None, payload=None):
        try:
            self._c.conn.send(msg)
            if payload is not None:
                self._c.conn.send_bytes(payload)
            reply = self._c.conn.recv() if expect else None
        except (EOFError, OSError):
            self._fail(msg[0])
        if expect and reply[0] != expect:
            if reply[0] == "error":
                self._c.reap()
                raise OSError(f"{self.path}: {reply[1]}")
            raise OSError(f"{self.path}: HDF5 writer answered {reply[0]!r}, expected {expect!r}")

    def write(self, start: int, frames: np.ndarray) -> None:
        frames = np.ascontiguousarray(frames, dtype=np.float32)
        if frames.shape[1:] != self.shape[1:] or not 0 <= start <= self.shape[0] - frames.shape[0]:
            raise ValueError(f"frames {frames.shape} at {start} do not fit dataset {self.shape}")
        self._call(("write", int(start), int(frames.shape[0])), payload=memoryview(frames).cast("B"))

    def close(self) -> None:
        self._call(("close",), expect="closed")

    def abort(self) -> None:
        """Stop writing: the child is killed (a message cut short by an interrupt would leave
        the protocol out of step) and the next episode starts a fresh one."""
        with signals_held(), _lock:
            c = self._c
            if c.alive():
                c.proc.kill()
                c.proc.wait()
            c.conn.close()
            for key in [key for key, other in _children.items() if other is c]:
                del _children[key]

    def __enter__(self) -> "EpisodeWriter":
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            try:
                self.close()
            except BaseException:
                # an interrupt while the child closes the file: its reply would be read as the
                # answer to the next episode's "open" (a child is a thread's, reused)
                self.abort()
                raise
        else:
            self.abort()
        return None
