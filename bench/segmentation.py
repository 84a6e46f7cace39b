"""instance_to_bbox (the seed's per-id loops vs one Warp pass) and instance_to_semantic (the
seed's whole function vs the Warp lookup kernel, with GB/s against a device copy), after
checking both give the same result.

    python -m warp_obs.bench.segmentation [--device D] [--frames 500] [--record [PATH]]
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

import warp_obs as wo

from . import reference as ref
from .common import add_record_arg, best_device, device_name, record, record_path, report, timeit


def _ids(frames, H, W, n_ids, device, seed=0):
    g = np.random.default_rng(seed)
    coarse = g.integers(0, n_ids + 2, size=(frames, H // 12 + 1, W // 12 + 1))
    img = np.repeat(np.repeat(coarse, 12, 1), 12, 2)[:, :H, :W]
    return torch.tensor(img, dtype=torch.int64, device=device)


def run(frames: int | None = None, device: str | None = None, repeats: int = 5, record_to=None) -> list[str]:
    """The benchmark's lines; ``record_to``: a results file to append its figures to (None: none)."""
    dev = torch.device(device) if device else best_device()
    wo.warmup((wo._torch.wp_device(dev),))
    lines = []
    # bboxes: 100 frames of 180x180, 40 ids
    obs = _ids(100, 180, 180, 40, dev)
    mapping = {i: f"obj_{i}" for i in range(2, 42)}
    unique = list(range(0, 42))
    assert ref.instance_to_bbox(obs, mapping, unique) == wo.instance_to_bbox(obs, mapping, unique)
    t_ref = timeit(lambda: ref.instance_to_bbox(obs, mapping, unique), dev, repeats=3, warmup=1)
    t_list = timeit(lambda: wo.instance_to_bbox(obs, mapping, unique), dev, repeats)
    t_tensor = timeit(lambda: wo.instance_to_bbox_tensor(obs, mapping, unique), dev, repeats)
    lines.append(report("instance_to_bbox 100x180x180, 40 ids", t_ref, t_list,
                        f" | tensor variant {t_tensor * 1e3:.3f} ms ({t_ref / t_tensor:.0f}x), on {device_name(dev)}"))
    if record_to is not None:
        record("instance_to_bbox", dict(frames=100, size="180x180", ids=40), t_ref, t_list, path=record_to,
               reference_name="the seed's per-id loops", extra={"tensor variant": t_tensor}, device=dev)
    # semantic lookup: 500x180x180 ids
    n = frames or (500 if dev.type == "cuda" else 50)
    obs = _ids(n, 180, 180, 40, dev)
    mapping = {i: f"/World/scene_0/cat{i % 7}_model_{i}/visual_mesh_0" for i in range(2, 42)}
    got = wo.instance_to_semantic(obs, mapping, unique)
    lookup = torch.full((42,), -1, dtype=torch.long, device=dev)
    ids = wo.semantic_class_name_to_id()
    for k, v in mapping.items():
        lookup[k] = ids[v.split("/")[3].rsplit("_", 2)[0]]
    assert torch.equal(ref.lookup_semantic(obs, lookup), got)
    assert torch.equal(ref.instance_to_semantic(obs, mapping, unique), got)
    t_ref = timeit(lambda: ref.instance_to_semantic(obs, mapping, unique), dev, repeats)
    t_ours = timeit(lambda: wo.instance_to_semantic(obs, mapping, unique), dev, repeats)
    # the seed's last step alone (a prebuilt table, indexed by torch) against our whole call
    t_index = timeit(lambda: ref.lookup_semantic(obs, lookup), dev, repeats)
    moved = 2 * obs.numel() * 8
    copy_s = timeit(lambda: obs.clone(), dev, repeats)
    lines.append(report(f"instance_to_semantic {n}x180x180, 40 ids (the seed's whole function)", t_ref, t_ours,
                        f" | torch indexing a prebuilt table alone {t_index * 1e3:.3f} ms "
                        f"(ours {t_index / t_ours:.2f}x faster than it); {moved / t_ours / 1e9:.0f} GB/s "
                        f"vs device copy {moved / copy_s / 1e9:.0f} GB/s, on {device_name(dev)}"))
    if record_to is not None:
        record("instance_to_semantic", dict(frames=n, size="180x180", ids=40), t_ref, t_ours, path=record_to,
               reference_name="the seed's whole function", extra={"torch indexing a prebuilt table": t_index},
               device=dev)
    return lines


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--device", default=None)
    p.add_argument("--frames", type=int, default=None)
    add_record_arg(p)
    a = p.parse_args(argv)
    run(a.frames, a.device, record_to=record_path(a.record))


if __name__ == "__main__":
    main()
