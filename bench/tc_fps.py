"""torch_cluster.fps, the seed's FPS, built from the FPS sources of its sdist alone.

torch_cluster has no wheel for every torch, and its full sdist build (nine operators, CUDA)
takes many minutes. The benchmarks need only ``fps``: this JIT-builds
``csrc/fps.cpp``, ``csrc/cpu/fps_cpu.cpp`` and, with CUDA, ``csrc/cuda/fps_cuda.cu`` through
``torch.utils.cpp_extension`` (which registers ``torch.ops.torch_cluster.fps`` on load), and
calls the operator as ``torch_cluster.fps`` does for a batch vector.

    python -m warp_obs.bench.downsample --torch-cluster-src /path/to/torch_cluster-1.6.3
    python -m warp_obs.bench.online --torch-cluster-src /path/to/torch_cluster-1.6.3
    python -m warp_obs.bench.tc_fps /path/to/torch_cluster-1.6.3   # build (and cache) only
"""

from __future__ import annotations

import os
import sys
from typing import Callable, Optional

import torch


def load(src_dir: str, cuda: Optional[bool] = None, build_dir: Optional[str] = None) -> Callable:
    """Build (once; cached in ``build_dir``) and load the operator; returns ``fps(src, batch,
    ratio, random_start)`` with torch_cluster.fps's meaning."""
    from torch.utils.cpp_extension import load as jit_load

    cuda = torch.cuda.is_available() if cuda is None else cuda
    csrc = os.path.join(src_dir, "csrc")
    sources = [os.path.join(csrc, "fps.cpp"), os.path.join(csrc, "cpu", "fps_cpu.cpp")]
    flags = ["-O3"]
    if cuda:
        sources.append(os.path.join(csrc, "cuda", "fps_cuda.cu"))
        flags.append("-DWITH_CUDA")
    name = "torch_cluster_fps" + ("_cuda" if cuda else "_cpu")
    build_dir = build_dir or os.path.join(os.path.expanduser("~"), ".cache", "warp_obs", name)
    os.makedirs(build_dir, exist_ok=True)
    jit_load(name=name, sources=sources, extra_include_paths=[csrc], extra_cflags=flags,
             extra_cuda_cflags=flags, build_directory=build_dir, is_python_module=False, verbose=False)
    return fps


def fps(src: torch.Tensor, batch: torch.Tensor, ratio: float, random_start: bool = True) -> torch.Tensor:
    """torch_cluster.fps(src, batch, ratio, random_start) for a batch vector: the CSR pointer
    of the clouds, then the operator."""
    r = torch.tensor(ratio, dtype=src.dtype, device=src.device)
    batch_size = int(batch.max()) + 1
    deg = src.new_zeros(batch_size, dtype=torch.long)
    deg.scatter_add_(0, batch, torch.ones_like(batch))
    ptr = deg.new_zeros(batch_size + 1)
    torch.cumsum(deg, 0, out=ptr[1:])
    return torch.ops.torch_cluster.fps(src, ptr, r, random_start)


def torch_cluster_fps(src: Optional[str] = None) -> Optional[Callable]:
    """torch_cluster.fps where importable, else the JIT build from the sdist folder ``src``,
    else None."""
    try:
        from torch_cluster import fps as tc

        return tc
    except ImportError:
        pass
    if not src:
        return None
    try:
        return load(src)
    except Exception as exc:  # a benchmark goes on without the reference it cannot build
        print(f"torch_cluster FPS could not be built from {src}: {type(exc).__name__}: {exc}", file=sys.stderr)
        return None


if __name__ == "__main__":
    load(sys.argv[1])
    print("torch.ops.torch_cluster.fps loaded", flush=True)
