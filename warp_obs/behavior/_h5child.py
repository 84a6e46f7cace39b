"""The HDF5 writer process (see h5writer.py), run as a plain script so that it imports h5py and
numpy only. It writes one episode file at a time for its parent and, after any error, reports
it and leaves through os._exit without freeing HDF5's ids (freeing them after a failed write
crashes HDF5 2.0). On an error, and when its parent is gone (its input ends), it first removes
the file it was writing: the parent renames a finished file, so a file still under its
temporary name when the parent is gone is one nobody will publish."""

import os
import signal
import sys

sys.path.pop(0)  # this folder holds warp_obs' modules, not packages to import here

from multiprocessing.connection import Connection  # noqa: E402


def _discard(path) -> None:
    if path is not None:
        try:
            os.remove(path)
        except OSError:  # renamed into place already, or never created
            pass


def main(fd: int) -> None:
    # the parent handles Ctrl-C and SIGTERM and tells this process what to do
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    conn = Connection(fd)
    f = dset = path = None
    try:
        # imported here so that even a failed import reaches the parent (our stderr is
        # /dev/null: after a failed write h5py prints tracebacks as its temporaries are freed)
        import h5py
        import numpy as np

        while True:
            try:
                msg = conn.recv()
            except EOFError:  # the parent is gone (or done: then path was renamed away or is None)
                _discard(path)
                os._exit(2)
            op = msg[0]
            if op == "open":
                _, path, dataset, shape, chunks, attrs = msg
                f = h5py.File(path, "w")
                dset = f.create_dataset(dataset, shape=shape, dtype="float32", chunks=chunks, compression="lzf")
                # in the file before any frame: the parent renames only a closed file, so a
                # published file always describes itself
                for name, value in attrs.items():
                    dset.attrs[name] = value
                conn.send(("ready",))
            elif op == "write":
                _, start, rows = msg
                data = np.frombuffer(conn.recv_bytes(), dtype=np.float32).reshape(rows, *dset.shape[1:])
                dset[start:start + rows] = data
            elif op == "close":
                dset = None
                f.close()
                f = None
                fd_ = os.open(path, os.O_RDONLY)
                try:
                    os.fsync(fd_)  # on disk before the parent renames it
                finally:
                    os.close(fd_)
                conn.send(("closed",))
    except BaseException as exc:
        _discard(path)
        try:
            conn.send(("error", f"{type(exc).__name__}: {exc}"))
        except BaseException:
            pass
        os._exit(1)


if __name__ == "__main__":
    main(int(sys.argv[1]))
