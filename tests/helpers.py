import numpy as np
import torch


def random_quats(rng, n):
    q = rng.normal(size=(n, 4))
    # unnormalised on purpose: quat2mat normalises first
    return q * rng.uniform(0.5, 2.0, size=(n, 1))


def random_poses(rng, n):
    return np.concatenate([rng.uniform(-1, 1, size=(n, 3)), random_quats(rng, n)], -1)


def random_K(rng, H, W):
    f = rng.uniform(60.0, 400.0)
    return np.array([[f * rng.uniform(0.9, 1.1), rng.uniform(-0.5, 0.5), W / 2 + rng.uniform(-5, 5)],
                     [0.0, f, H / 2 + rng.uniform(-5, 5)],
                     [0.0, 0.0, 1.0]])


def random_depth(rng, shape, special=True):
    d = rng.uniform(0.05, 6.0, size=shape)
    if special:
        flat = d.reshape(-1)
        k = max(1, flat.size // 50)
        idx = rng.choice(flat.size, size=5 * k, replace=False)
        flat[idx[:k]] = 0.0
        flat[idx[k:2 * k]] = np.nan
        flat[idx[2 * k:3 * k]] = np.inf
        flat[idx[3 * k:4 * k]] = -rng.uniform(0.1, 2.0, size=k)
        flat[idx[4 * k:]] = -np.inf
    return d


def strided_copy(t: torch.Tensor) -> torch.Tensor:
    """Same values, non-contiguous memory (every other element of a bigger buffer)."""
    big = torch.empty((*t.shape[:-1], t.shape[-1] * 2), dtype=t.dtype, device=t.device)
    view = big[..., ::2]
    view.copy_(t)
    assert not view.is_contiguous()
    return view


def episode_out(data, ep, out_dir=None):
    """Where the offline job writes episode ``ep`` of task 0 under ``data`` (or ``out_dir``)."""
    from warp_obs.behavior.offline import EpisodePaths

    return EpisodePaths.of(data, 0, ep, out_dir=out_dir).out
