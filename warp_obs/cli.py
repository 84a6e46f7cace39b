"""The ``warp-obs`` console command: demo, pcd, bench."""

from __future__ import annotations

import argparse
import glob
import os
import sys
import time


def _bench(args) -> int:
    from .bench import run_all

    run_all(device=args.device, frames=args.frames, only=args.only)
    return 0


def _demo(args) -> int:
    import h5py

    from .offline import DEFAULT_PCD_RANGE, rgbd_vid_to_pcd
    from .preview import render_preview
    from .synthetic import write_episode

    out = os.path.abspath(args.out)
    t0 = time.perf_counter()
    ep = write_episode(out, frames=args.frames)
    t1 = time.perf_counter()
    print(f"wrote a synthetic episode of {args.frames} frames under {ep.root} in {t1 - t0:.1f} s")
    res = rgbd_vid_to_pcd(out, ep.task_id, ep.episode_id, ep.episode_id, device=args.device,
                          use_fps=args.fps, progress=not args.quiet)
    t = res["timing"]
    print(f"converted to {res['path']}: {res['frames']} frames in {res['seconds']:.2f} s, "
          f"{res['frames_per_s']:.1f} frames/s on {res['device']} "
          f"(waiting for decode {t['decode_wait']:.2f} s, kernels {t['kernels']:.2f} s, "
          f"hdf5 {t['hdf5_write']:.2f} s)")
    with h5py.File(res["path"], "r") as f:
        cloud = f[f"data/demo_{ep.episode_id}/robot_r1::fused_pcd"][0]
    preview = os.path.join(out, "preview.png")
    render_preview(cloud, preview, DEFAULT_PCD_RANGE)
    print(f"preview of frame 0 (top, front, side views): {preview}")
    return 0


def _shard(spec: str):
    try:
        i, n = (int(x) for x in spec.split("/"))
    except ValueError:
        raise SystemExit(f"--shard: expected i/n (e.g. 0/4), got {spec!r}")
    if not 0 <= i < n:
        raise SystemExit(f"--shard: expected 0 <= i < n, got {spec!r}")
    return i, n


def _pcd(args) -> int:
    from .offline import episode_paths, rgbd_vid_to_pcd

    data_dir = os.path.join(args.data, "2025-challenge-demos", "data", f"task-{args.task:04d}")
    if args.episodes:
        episodes = [int(e) for e in args.episodes]
    else:
        episodes = sorted(int(os.path.basename(p)[8:16]) for p in glob.glob(os.path.join(data_dir, "episode_*.parquet")))
    if not episodes:
        print(f"no episodes found in {data_dir}", file=sys.stderr)
        return 1
    i, n = _shard(args.shard)
    episodes = episodes[i::n]
    failed = 0
    from .constants import ROBOT_CAMERA_NAMES

    for ep in episodes:
        out = episode_paths(args.data, args.task, ep, ROBOT_CAMERA_NAMES["R1Pro"])[3]
        if os.path.exists(out) and not args.overwrite:
            print(f"episode {ep:08d}: done already ({out})")
            continue
        try:
            res = rgbd_vid_to_pcd(args.data, args.task, ep, ep, device=args.device, use_fps=args.fps,
                                  batch_size=args.batch_size, progress=not args.quiet)
            print(f"episode {ep:08d}: {res['frames']} frames, {res['frames_per_s']:.1f} frames/s -> {res['path']}")
        except Exception as exc:  # keep going: report every episode, fail at the end
            failed += 1
            print(f"episode {ep:08d}: FAILED: {type(exc).__name__}: {exc}", file=sys.stderr)
    if failed:
        print(f"{failed} of {len(episodes)} episodes failed", file=sys.stderr)
    return 1 if failed else 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="warp-obs", description="BEHAVIOR-1K observation utilities on NVIDIA Warp")
    sub = parser.add_subparsers(dest="command", required=True)

    d = sub.add_parser("demo", help="write a synthetic episode, convert it to point clouds, draw a preview")
    d.add_argument("--out", default="warp-obs-demo", help="output folder (default ./warp-obs-demo)")
    d.add_argument("--frames", type=int, default=90)
    d.add_argument("--device", default=None, help="cpu or cuda[:N] (default: cuda when present)")
    d.add_argument("--fps", action="store_true", help="farthest point sampling instead of random sampling")
    d.add_argument("--quiet", action="store_true", help="no progress bar")
    d.set_defaults(func=_demo)

    p = sub.add_parser("pcd", help="convert a dataset's episodes to fused point clouds (HDF5)")
    p.add_argument("--data", required=True, help="folder holding 2025-challenge-demos/")
    p.add_argument("--task", type=int, required=True)
    p.add_argument("--episodes", nargs="*", default=None, help="episode ids (default: every parquet of the task)")
    p.add_argument("--fps", action="store_true", help="farthest point sampling instead of random sampling")
    p.add_argument("--device", default=None)
    p.add_argument("--shard", default="0/1", help="i/n: take every n-th episode starting at i")
    p.add_argument("--overwrite", action="store_true", help="redo episodes whose output exists")
    p.add_argument("--batch-size", type=int, default=500)
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_pcd)

    b = sub.add_parser("bench", help="time warp-obs against the seed's torch path on synthetic R1Pro data")
    b.add_argument("--device", default=None, help="cpu or cuda[:N] (default: cuda when present)")
    b.add_argument("--frames", type=int, default=None, help="batch size (default: per benchmark, by device)")
    b.add_argument("--only", nargs="*", default=None, help="benchmark names to run (default: all)")
    b.set_defaults(func=_bench)
    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
