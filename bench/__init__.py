"""The user-facing benchmarks (bench/README.md): warp-obs against the seed's torch code paths
(``reference``), side by side in one process. Installed as ``warp_obs.bench``; run with
``warp-obs bench`` or ``python -m warp_obs.bench.<name>``. The tuning tools of bench/tools/ are
not installed."""

from __future__ import annotations

import importlib

BENCHMARKS = ("fused", "host_overhead", "segmentation", "downsample", "online", "e2e", "ray_job")
# e2e and ray_job write and convert synthetic episodes (minutes on a small CPU): only on request
DEFAULT = ("fused", "host_overhead", "segmentation", "downsample", "online")


def run_all(device=None, frames=None, only=None) -> list[str]:
    lines = []
    for name in only or DEFAULT:
        if name not in BENCHMARKS:
            raise SystemExit(f"unknown benchmark {name!r}; choose from {', '.join(BENCHMARKS)}")
        module = importlib.import_module(f"{__name__}.{name}")
        lines += module.run(frames=frames, device=device)
    return lines
