"""How many exchanges the rounds FPS kernel (kernels/fps/rounds.py) needs: a float64 numpy model
of its rule on the online cloud (1 x 172,800 from three R1Pro cameras at 240 x 240) or one fused
frame at 1/4 (61,200 points), for a few block counts and most picks a round (the kernel's:
``rounds.MAX_PICKS``; it also makes one pick alone in a round with more entrants than a warp has
lanes, which the model leaves out). No GPU needed; checks the model's picks against
``farthest_point_sampling`` for the first ``--check`` picks.

    python bench/tools/rounds_model.py [--cloud online|frame] [--blocks 66 132] [--picks 8 32]
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

import warp_obs as wo
from warp_obs.demo.obs import PCD_RANGE, r1pro_intrinsics, synthetic_r1pro_obs
from warp_obs.kernels.fps.rounds import MAX_PICKS


def cloud(kind: str) -> np.ndarray:
    ratios = {"head": 3, "left_wrist": 2, "right_wrist": 2} if kind == "online" else 4
    obs = synthetic_r1pro_obs(1, torch.device("cpu"), downsample_ratio=ratios)
    fused = wo.process_fused_point_cloud(obs, r1pro_intrinsics(ratios), PCD_RANGE)
    return fused[0, :, 3:].double().numpy()


def rounds(xyz: np.ndarray, m: int, blocks: int, picks: int, start: int = 0) -> tuple[np.ndarray, int]:
    """(the picks, the rounds they took): each block offers its two best (distance, then lowest
    index), the best candidate is taken, then further candidates while, relaxed against the
    round's picks, they stay at or above the largest second offer."""
    n = len(xyz)
    per = -(-n // blocks)
    idx = np.arange(n)
    d = np.full(n, np.inf)
    chosen = np.zeros(n, bool)

    def take(c):
        nonlocal d
        chosen[c] = True
        d = np.minimum(d, ((xyz - xyz[c]) ** 2).sum(1))
        d[chosen] = -1.0

    seq = [start]
    take(start)
    count = 1
    while len(seq) < m:
        cand, bound = [], None
        for p in range(blocks):
            own = idx[p * per:(p + 1) * per]
            top = own[np.lexsort((own, -d[own]))[:2]]
            cand += list(top)
            if len(top) == 2:
                key = (d[top[1]], -top[1])
                bound = key if bound is None or key > bound else bound
        cand = np.array(cand)
        cd = d[cand].copy()
        for s in range(picks):
            if len(seq) == m:
                break
            j = np.lexsort((cand, -cd))[0]
            if s > 0 and (bound is None or (cd[j], -cand[j]) < bound or cd[j] <= 0):
                break
            c = cand[j]
            seq.append(c)
            take(c)
            cd = np.minimum(cd, ((xyz[cand] - xyz[c]) ** 2).sum(1))
            cd[chosen[cand]] = -1.0
        count += 1
    return np.array(seq), count


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--cloud", choices=("online", "frame"), default="online")
    p.add_argument("--points", type=int, default=4096, help="picks to make")
    p.add_argument("--blocks", type=int, nargs="+", default=[132])
    p.add_argument("--picks", type=int, nargs="+", default=[MAX_PICKS])
    p.add_argument("--check", type=int, default=300, help="picks compared with farthest_point_sampling")
    a = p.parse_args(argv)
    xyz = cloud(a.cloud)
    if a.check:
        want = wo.farthest_point_sampling(torch.tensor(xyz, dtype=torch.float32)[None], a.check,
                                          random_start=False)[0].numpy()
        got = rounds(xyz, a.check, a.blocks[0], a.picks[0])[0]
        print(f"first {a.check} picks equal farthest_point_sampling's: {np.array_equal(got, want)}")
    for blocks in a.blocks:
        for picks in a.picks:
            _, n = rounds(xyz, a.points, blocks, picks)
            print(f"{a.cloud} cloud, {len(xyz)} points, {blocks} blocks, up to {picks} picks a round: "
                  f"{a.points} picks in {n} rounds ({a.points / n:.1f} a round)", flush=True)


if __name__ == "__main__":
    main()
