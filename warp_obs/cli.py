"""The ``warp-obs`` console command."""

from __future__ import annotations

import argparse
import sys


def _bench(args) -> int:
    from .bench import run_all

    run_all(device=args.device, frames=args.frames, only=args.only)
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="warp-obs", description="BEHAVIOR-1K observation utilities on NVIDIA Warp")
    sub = parser.add_subparsers(dest="command", required=True)
    b = sub.add_parser("bench", help="time warp-obs against the seed's torch path on synthetic R1Pro frames")
    b.add_argument("--device", default=None, help="cpu or cuda[:N] (default: cuda when present)")
    b.add_argument("--frames", type=int, default=None, help="frames per batch (default 20 on CPU, 500 on CUDA)")
    b.add_argument("--only", nargs="*", default=None, help="benchmark names to run (default: all)")
    b.set_defaults(func=_bench)
    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
