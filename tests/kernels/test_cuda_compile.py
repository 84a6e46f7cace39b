"""Every kernel module compiles for CUDA (sm_90, the H100) through Warp's bundled NVRTC, with no
GPU: the CUDA tile code (block scans and reductions, shared-memory sort, atomics) is code the
CPU backend never builds."""

import importlib

import pytest
import warp as wp

from warp_obs.warmup import KERNEL_MODULES


MODULES = [f"warp_obs.kernels.{name}" for name in KERNEL_MODULES] + ["warp_obs.demo.render_kernels"]


@pytest.mark.parametrize("name", MODULES)
def test_kernel_module_compiles_for_sm90(name, tmp_path):
    wp.init()
    module = importlib.import_module(name)
    out = wp.compile_aot_module(module, arch=90, module_dir=str(tmp_path), use_ptx=False)
    assert out and all(p.exists() and p.stat().st_size > 1000 for p in out)


@pytest.mark.parametrize("name", MODULES)
def test_one_block_size_a_module(name):
    # warmup() and the AOT build above load a module for its options' block_dim; a launch with
    # another block size would build a second variant at first use (or inside a graph capture)
    import inspect
    import re

    module = importlib.import_module(name)
    assert wp.get_module(module.__name__).options["block_dim"] == module.BLOCK_DIM
    sizes = set(re.findall(r"block_dim=([A-Za-z_.0-9]+)", inspect.getsource(module)))
    assert sizes <= {"BLOCK_DIM", "block_dim"}, sizes


def test_every_kernel_module_is_warmed_and_compiled():
    # a new kernel module must join KERNEL_MODULES, or warmup and these compile checks miss it
    import pathlib
    import re

    import warp_obs.kernels

    here = pathlib.Path(warp_obs.kernels.__file__).parent
    # a kernel by the decorator (with or without arguments), or by wp.kernel(f, ...)
    # (subpackages' modules dotted: "fps.lane")
    with_kernels = {".".join(p.relative_to(here).with_suffix("").parts) for p in here.rglob("*.py")
                    if re.search(r"@wp\.kernel|\bwp\.kernel\(", p.read_text())}
    assert with_kernels == set(KERNEL_MODULES)
