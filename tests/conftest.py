import numpy as np
import pytest
import torch
import warp as wp

import warp_obs


def _devices():
    warp_obs._torch._init()  # Warp started as the library starts it (no driver warning on CPU machines)
    # a CUDA-only Warp install (no warp-clang) has no CPU backend to test
    devices = ["cpu"] if wp.is_cpu_available() else []
    if torch.cuda.is_available():
        devices.append("cuda")
    return devices


DEVICES = _devices()


@pytest.fixture(scope="session", autouse=True)
def _warm_kernels():
    # one kernel-cache warm-up per test run (per xdist worker), on every device under test
    warp_obs.warmup(tuple("cuda:0" if d == "cuda" else d for d in DEVICES))


@pytest.fixture(params=DEVICES)
def device(request):
    return torch.device(request.param)


@pytest.fixture
def rng():
    # fresh inputs every run; the seed is printed on failure through the test id's repr
    seed = np.random.SeedSequence().entropy % (2**32)
    print(f"numpy seed {seed}")
    return np.random.default_rng(seed)


@pytest.fixture(scope="session")
def episode(tmp_path_factory):
    """A synthetic 12-frame BEHAVIOR episode at full R1Pro resolution, written once."""
    from warp_obs.demo.synthetic import write_episode

    root = tmp_path_factory.mktemp("dataset")
    ep = write_episode(str(root), frames=12)
    return str(root), ep


@pytest.fixture(scope="session")
def task(tmp_path_factory):
    """A task with a 3-frame and two 8-frame episodes (ids 10, 20, 30), written once."""
    from warp_obs.demo.synthetic import write_episode

    root = tmp_path_factory.mktemp("task")
    for ep, frames in ((10, 3), (20, 8), (30, 8)):
        write_episode(str(root), frames=frames, episode_id=ep)
    return str(root)
