"""The ``warp-obs`` command's start-up: wall time of ``--help``, ``pcd --help``, ``--version`` and a
mistyped subcommand, each in a fresh process as a user types it (median of ``runs``), beside
``python -c pass`` (the interpreter's own start) and ``import torch, warp`` (what parsing is
kept free of).

    python -m warp_obs.bench.cli_startup [--runs N]
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import time

# each runs as `python -c` with the entry point's import, so the figure does not depend on
# where the console script was installed; the first element names the case
CASES = (
    ("python -c pass", "pass"),
    ("warp-obs --help", "import sys; from warp_obs.cli import main; sys.exit(main(['--help']))"),
    ("warp-obs pcd --help", "import sys; from warp_obs.cli import main; sys.exit(main(['pcd', '--help']))"),
    ("warp-obs --version", "import sys; from warp_obs.cli import main; sys.exit(main(['--version']))"),
    ("warp-obs pdc (mistyped)", "import sys; from warp_obs.cli import main; sys.exit(main(['pdc']))"),
    ("import torch, warp (for scale)", "import torch, warp"),
)


def _time(argv, runs: int) -> float:
    """Median wall seconds of running ``argv`` to its end."""
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        subprocess.run(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=False)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def run(frames: int | None = None, device: str | None = None, runs: int = 7) -> list[str]:
    # frames, device: unused (nothing here touches a device), accepted as every benchmark's run()
    if runs < 1:
        raise ValueError(f"runs: expected a positive integer, got {runs}")
    lines = []
    for label, code in CASES:
        t = _time([sys.executable, "-c", code], runs)
        lines.append(f"cli start-up: {label}: {t * 1e3:.0f} ms (median of {runs} runs)")
        print(lines[-1], flush=True)
    script = shutil.which("warp-obs")
    if script is not None:  # the console script itself, its wrapper's imports included
        t = _time([script, "--help"], runs)
        lines.append(f"cli start-up: {os.path.basename(script)} --help (console script): {t * 1e3:.0f} ms "
                     f"(median of {runs} runs)")
        print(lines[-1], flush=True)
    return lines


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", type=int, default=7, help="runs a case, the median printed (default 7)")
    a = p.parse_args(argv)
    run(runs=a.runs)


if __name__ == "__main__":
    main()
