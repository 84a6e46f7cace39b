"""Warp's compiled CUDA kernels (sm_90 cubins) for the GPU node, built here without a GPU.

A fresh device machine compiles every kernel module before its first launch (about a minute of
a 10-minute call). Warp names a module's cache entry by a hash of its source and options, not by
the machine, so cubins built here through Warp's bundled NVRTC are the node's own: unpacked into
its kernel cache they are loaded instead of compiled; a module whose hash differs (another Warp
build) is compiled there as before.

    python -m warp_obs.bench.cuda_cache [--out .gpu-extra/cuda-cache.tar.xz]

On the node ``bench/gpu_session.sh`` unpacks it into ``${WARP_CACHE_PATH:-~/.cache/warp}``.
"""

from __future__ import annotations

import argparse
import importlib
import pathlib
import tarfile
import tempfile


# module -> block sizes bench/fps_tune.py and bench/downsample.py launch it with besides its own
EXTRA_BLOCK_DIMS = {"fps_rounds": (128,), "fps_coop": (256,), "samplesort": (128, 256, 1024)}
# samplesort.profile_kernel's arguments of the kernels bench/sample_phases.py launches (each a
# module of its own)
PROFILE_KERNELS = [(upto,) for upto in range(1, 6)]


def build(out: pathlib.Path, arch: int = 90, modules=None, extra=None) -> list[str]:
    """Compile ``modules`` (names under warp_obs.kernels; all of them by default) and ``extra``
    (module -> other block sizes; EXTRA_BLOCK_DIMS by default) for ``arch`` into a scratch cache
    and pack their cubins and meta files into the tar.xz ``out``; returns the entries' names.
    Warp's own kernel cache setting is left as it was."""
    import warp as wp

    from warp_obs.warmup import KERNEL_MODULES

    modules = KERNEL_MODULES if modules is None else modules
    extra = EXTRA_BLOCK_DIMS if extra is None else extra
    saved = wp.config.kernel_cache_dir
    with tempfile.TemporaryDirectory() as cache:
        wp.config.kernel_cache_dir = cache
        try:
            wp.init()
            built = []
            for name in modules:
                module = importlib.import_module(f"warp_obs.kernels.{name}")
                built += wp.compile_aot_module(module, arch=arch, use_ptx=False)
            # the block sizes fps_tune sweeps besides a module's own (a module builds per size)
            for name, sizes in extra.items():
                module = importlib.import_module(f"warp_obs.kernels.{name}")
                options = wp.get_module(module.__name__).options
                own = options["block_dim"]
                try:
                    for size in sizes:
                        options["block_dim"] = size
                        built += wp.compile_aot_module(module, arch=arch, use_ptx=False)
                finally:
                    options["block_dim"] = own
            if modules is KERNEL_MODULES:
                from warp_obs.kernels import samplesort

                for args in PROFILE_KERNELS:
                    built += wp.compile_aot_module(samplesort.profile_kernel(*args).module, arch=arch, use_ptx=False)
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
    p.add_argument("--out", default=".gpu-extra/cuda-cache.tar.xz")
    a = p.parse_args(argv)
    names = build(pathlib.Path(a.out))
    print(f"{a.out}: {len(names)} modules ({pathlib.Path(a.out).stat().st_size / 1e6:.2f} MB): {' '.join(names)}")


if __name__ == "__main__":
    main()
