"""CPU against CUDA, stage by stage, across machines: dump the online step's stages on one
device, compare them with the same stages computed on another.

    python bench/tools/parity_dump.py --device cuda --out cuda.npz     # on a GPU node
    python bench/tools/parity_dump.py --device cpu --compare cuda.npz  # on any machine

The stages: the folded camera transforms (rot, pos), the fused cropped cloud, FPS from a fixed
start on that cloud, and the whole sampled step. For each, the number of differing values and
the largest difference in units in the last place.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

import warp_obs as wo
from warp_obs._fusion import camera_to_base
from warp_obs.demo.obs import PCD_RANGE, r1pro_intrinsics, synthetic_r1pro_obs
from warp_obs.downsample import run_fps

RATIOS = {"head": 3, "left_wrist": 2, "right_wrist": 2}


def stages(device: torch.device) -> dict:
    # the inputs are made on the CPU and moved, so that both devices see the same bits
    obs = synthetic_r1pro_obs(1, torch.device("cpu"), downsample_ratio=RATIOS, seed=4)
    obs = {k: v.to(device) for k, v in obs.items()}
    K = r1pro_intrinsics(RATIOS)
    out = {}
    rot, pos = camera_to_base(obs["cam_rel_poses"].reshape(1, -1).float(),
                              torch.stack([torch.as_tensor(k, dtype=torch.float32) for k in K.values()]).to(device),
                              device)
    for i, cam in enumerate(K):
        out[f"rot.{cam}"], out[f"pos.{cam}"] = rot[i].cpu().numpy(), pos[i].cpu().numpy()
    cloud = wo.process_fused_point_cloud(obs, K, PCD_RANGE)
    out["cloud"] = cloud.cpu().numpy()
    # FPS on the CPU's cloud when comparing is the fair FPS check; here, on this device's own
    idx, dist = run_fps(cloud[..., 3:].contiguous(), 4096, torch.tensor([777], device=device))
    out["fps_idx"], out["fps_dist"] = idx.cpu().numpy(), dist.cpu().numpy()
    step = wo.process_fused_point_cloud(obs, K, PCD_RANGE, pcd_num_points=4096, use_fps=True, seed=1)
    out["step"] = step.cpu().numpy()
    return out


def _ulps(a: np.ndarray, b: np.ndarray) -> int:
    if a.dtype.kind != "f":
        return int(np.abs(a.astype(np.int64) - b.astype(np.int64)).max(initial=0))
    ia, ib = a.astype(np.float32).view(np.int32).astype(np.int64), b.astype(np.float32).view(np.int32).astype(np.int64)
    return int(np.abs(ia - ib).max(initial=0))


def compare(mine: dict, theirs: dict) -> list[str]:
    lines = []
    for k in mine:
        a, b = mine[k], theirs[k]
        if a.shape != b.shape:
            lines.append(f"{k}: shapes {a.shape} vs {b.shape}")
            continue
        diff = ~((a == b) | (np.isnan(a) & np.isnan(b))) if a.dtype.kind == "f" else a != b
        line = f"{k}: {int(diff.sum())} of {a.size} differ"
        if diff.any():
            line += f", max {_ulps(a[diff], b[diff])} ulp / |d| {np.abs(a[diff] - b[diff]).max():.3g}"
            if k == "cloud":
                pts = np.argwhere(diff.reshape(-1, 6).any(-1)).ravel()
                line += f", points {pts[:8].tolist()}{' ...' if len(pts) > 8 else ''}"
        lines.append(line)
    return lines


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--device", default="cpu")
    p.add_argument("--out", default=None)
    p.add_argument("--compare", default=None)
    a = p.parse_args(argv)
    got = stages(torch.device(a.device))
    if a.out:
        np.savez_compressed(a.out, **got)
    if a.compare:
        for line in compare(got, dict(np.load(a.compare))):
            print(line)


if __name__ == "__main__":
    main()
