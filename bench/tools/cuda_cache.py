"""Warp's compiled CUDA kernels (cubins) for GPU nodes, built on a machine without a GPU.

Warp compiles each kernel module before its first launch on a node. It names a module's cache
entry by a hash of its source and options, not by the machine, so cubins built here through
Warp's bundled NVRTC are the node's own for the same Warp and warp-obs: unpacked into the node's
kernel cache they are loaded instead of compiled, and a module whose hash differs (another Warp
build) is compiled there as usual.

    python bench/tools/cuda_cache.py [--out warp-cuda-cache.tar.xz] [--arch 90]
    tar -xJf warp-cuda-cache.tar.xz -C "${WARP_CACHE_PATH:-$HOME/.cache/warp}"   # on the node
"""

from __future__ import annotations

import argparse
import importlib
import pathlib
import tarfile
import tempfile


def build(out: pathlib.Path, arch: int = 90, modules=None) -> list[str]:
    """Compile ``modules`` (names under warp_obs.kernels; by default those ``warp_obs.warmup``
    loads) for ``arch`` into a scratch cache and pack their cubins and meta files into the
    tar.xz ``out``; returns the entries' names. Warp's own kernel cache setting is left as it was."""
    import warp as wp

    from warp_obs.warmup import KERNEL_MODULES

    modules = KERNEL_MODULES if modules is None else modules
    saved = wp.config.kernel_cache_dir
    with tempfile.TemporaryDirectory() as cache:
        wp.config.kernel_cache_dir = cache
        try:
            wp.init()
            built = []
            for name in modules:
                module = importlib.import_module(f"warp_obs.kernels.{name}")
                built += wp.compile_aot_module(module, arch=arch, use_ptx=False)
        finally:
            wp.config.kernel_cache_dir = saved
        out.parent.mkdir(parents=True, exist_ok=True)
        with tarfile.open(out, "w:xz") as tar:
            for binary in built:
                entry = binary.parent
                # the cubin and its meta file are what a load reads (the generated source is not),
                # laid out as the node's cache: <version>/<module identifier>/<file>
                for f in (binary, entry / f"{entry.name}.meta"):
                    tar.add(f, arcname=f"{wp.config.version}/{entry.name}/{f.name}")
        return [p.parent.name for p in built]


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--out", default="warp-cuda-cache.tar.xz")
    p.add_argument("--arch", type=int, default=90, help="the nodes' compute capability (90: H100, H200)")
    a = p.parse_args(argv)
    names = build(pathlib.Path(a.out), a.arch)
    print(f"{a.out}: {len(names)} modules ({pathlib.Path(a.out).stat().st_size / 1e6:.2f} MB): {' '.join(names)}")


if __name__ == "__main__":
    main()
