"""The user-facing benchmarks (bench/README.md): warp-obs against the seed's torch code paths
(``reference``), side by side in one process. Installed as ``warp_obs.bench``; run with
``warp-obs bench`` or ``python -m warp_obs.bench.<name>``. The tuning tools of bench/tools/ are
not installed."""

from __future__ import annotations

import importlib

BENCHMARKS = ("fused", "host_overhead", "segmentation", "downsample", "online", "e2e", "ray_job", "cli_startup")
# e2e and ray_job write and convert synthetic episodes (minutes on a small CPU), cli_startup times
# the command's start-up in subprocesses: only on request
DEFAULT = ("fused", "host_overhead", "segmentation", "downsample", "online")


def run_all(device=None, frames=None, only=None) -> list[str]:
    names = list(only or DEFAULT)
    unknown = [name for name in names if name not in BENCHMARKS]
    if unknown:  # every name checked before the first benchmark runs
        raise SystemExit(f"--only: unknown benchmark {unknown[0]!r}; choose from {', '.join(BENCHMARKS)}")
    lines = []
    for name in names:
        module = importlib.import_module(f"{__name__}.{name}")
        lines += module.run(frames=frames, device=device)
    return lines
