"""The ``warp-obs`` console command: demo, pcd, bench, view."""

from __future__ import annotations

import argparse
import difflib
import os
import re
import signal
import sys
import time
from typing import NoReturn, Optional, Sequence

EPISODE_FILE = re.compile(r"^episode_(\d{8})\.parquet$")


class _Parser(argparse.ArgumentParser):
    """argparse, with an error as one line (no usage block), a suggestion for a mistyped option
    or choice, and exit status 2."""

    def parse_args(self, args=None, namespace=None):
        self._argv = list(sys.argv[1:] if args is None else args)  # for suggestions: the command given
        return super().parse_args(args, namespace)

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message}{self._suggestion(message)}\n")

    def _suggestion(self, message: str) -> str:
        """"; did you mean X?" for the closest valid option or choice, or ""."""
        if "did you mean" in message or "maybe you meant" in message:  # argparse's own (3.14's suggest_on_error)
            return ""
        choice = re.search(r"invalid choice: '([^']*)' \(choose from (.*)\)$", message)
        if choice:
            valid = [c.strip().strip("'\"") for c in choice.group(2).split(",")]
            close = difflib.get_close_matches(choice.group(1), valid, n=1)
            return f"; did you mean '{close[0]}'?" if close else ""
        prefix = "unrecognized arguments: "
        if not message.startswith(prefix):
            return ""
        # compared without their dashes, which every option shares
        options = {o[2:]: o for o in self._options_in_use()}
        hints = []
        for token in message[len(prefix):].split():
            word = token.split("=", 1)[0][2:] if token.startswith("--") else ""
            close = difflib.get_close_matches(word, options, n=1) if word else []
            if close:
                hints.append((token, options[close[0]]))
        if len(hints) == 1:
            return f"; did you mean {hints[0][1]}?"
        return "".join(f"; {token}: did you mean {option}?" for token, option in hints)

    def _options_in_use(self) -> list:
        """The long options of this parser and of the subcommand named in its arguments (an
        option of another subcommand is no suggestion)."""
        options = [o for a in self._actions for o in a.option_strings if o.startswith("--")]
        for action in self._actions:
            if isinstance(action, argparse._SubParsersAction):
                chosen = next((action.choices[t] for t in getattr(self, "_argv", ()) if t in action.choices), None)
                if chosen is not None:
                    options += [o for a in chosen._actions for o in a.option_strings if o.startswith("--")]
        return options


def _fail(msg: str) -> int:
    print(f"warp-obs: error: {msg}", file=sys.stderr)
    return 2


def _device(spec):
    """A torch.device the job can run on, or SystemExit with one line."""
    if spec is None:
        return None
    import torch

    try:
        dev = torch.device(spec)
    except (RuntimeError, ValueError):
        raise SystemExit(_fail(f"--device: expected cpu or cuda[:N], got {spec!r}")) from None
    if dev.type not in ("cpu", "cuda"):
        raise SystemExit(_fail(f"--device: expected cpu or cuda[:N], got {spec!r}"))
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise SystemExit(_fail(f"--device {spec}: torch sees no CUDA GPU here (use --device cpu)"))
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise SystemExit(_fail(f"--device {spec}: only {torch.cuda.device_count()} CUDA device(s) here"))
    return dev


def _int_at_least(lo: int, expected: str):
    def parse(text):
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}") from None
        if value < lo:
            raise argparse.ArgumentTypeError(f"expected {expected}, got {value}")
        return value

    return parse


_positive = _int_at_least(1, "a positive integer")
_non_negative = _int_at_least(0, "an integer >= 0")


def _at_once(spec: str):
    if spec == "auto":
        return spec
    try:
        return _positive(spec)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"expected a positive integer or auto, got {spec!r}") from None


def _shard(spec: str):
    try:
        i, n = (int(x) for x in spec.split("/"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected i/n (e.g. 0/4), got {spec!r}") from None
    if not 0 <= i < n:
        raise argparse.ArgumentTypeError(f"expected 0 <= i < n, got {spec!r}")
    return i, n


def _claim_timeout(text: str) -> float:
    from .behavior.claims import MIN_TIMEOUT_S

    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not value >= MIN_TIMEOUT_S:  # NaN too; shorter lets workers take live workers' claims
        raise argparse.ArgumentTypeError(f"expected seconds >= {MIN_TIMEOUT_S:g} (twice the shortest claim "
                                         f"refresh interval with a second to spare each), got {text!r}")
    return value


def _output_folder_problem(folder: str) -> str:
    """Why ``--out`` cannot be written to ("" when it can), creating it if need be."""
    if os.path.exists(folder) and not os.path.isdir(folder):
        return f"--out {folder}: exists and is not a folder"
    try:
        os.makedirs(folder, exist_ok=True)
    except OSError as exc:
        return f"--out {folder}: cannot create it ({exc.strerror})"
    if not os.access(folder, os.W_OK):
        return f"--out {folder}: not writable"
    return ""


def _bench(args) -> int:
    from .bench import run_all

    run_all(device=args.device, frames=args.frames, only=args.only)
    return 0


def _demo(args) -> int:
    import h5py

    from .constants import DEFAULT_PCD_RANGE, ROBOT_CAMERA_NAMES
    from .behavior.offline import dataset_name, rgbd_vid_to_pcd
    from .demo.preview import render_preview
    from .demo.synthetic import write_episode

    dev = _device(args.device)
    if args.frames < 2:
        return _fail(f"--frames {args.frames}: the demo episode needs at least 2 frames (FFmpeg's MP4 muxer "
                     f"refuses a one-frame HEVC stream)")
    out = os.path.abspath(args.out)
    problem = _output_folder_problem(args.out)
    if problem:
        return _fail(problem)
    # an episode frame is the three cameras' images at one time step: the bars and the lines
    # below all count those, and each rate is that count over the wall time its line names
    t0 = time.perf_counter()
    ep = write_episode(out, frames=args.frames, progress=not args.quiet)
    t1 = time.perf_counter()
    cams = len(ROBOT_CAMERA_NAMES["R1Pro"])
    print(f"wrote a synthetic episode of {ep.frames} episode frames ({cams} camera images each, ray-cast and "
          f"encoded) under {ep.root} in {t1 - t0:.1f} s, {ep.frames / (t1 - t0):.1f} episode frames/s")
    bar = None
    if not args.quiet:
        from tqdm import tqdm

        # smoothing=0: the bar's rate is its count over the time since it started, as the summary's
        bar = tqdm(total=ep.frames, unit=" episode frames", desc=f"converting episode {ep.episode_id:08d}",
                   smoothing=0, leave=False, dynamic_ncols=True)
    t0 = time.perf_counter()
    try:
        res = rgbd_vid_to_pcd(out, ep.task_id, ep.episode_id, ep.episode_id, device=dev,
                              use_fps=args.farthest_point_sampling, progress=False, timing=True,
                              on_batch=None if bar is None else bar.update)
        if bar is not None:
            bar.refresh()
    finally:
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - t0
    t = res["timing"]
    rest = max(0.0, wall - sum(t.values()))
    print(f"converted {res['frames']} episode frames in {wall:.2f} s wall, {res['frames'] / wall:.1f} episode "
          f"frames/s on {res['device']}: {res['path']}")
    print(f"  the wall time includes opening the {2 * cams} videos {t['open']:.2f} s, waiting for decoded frames "
          f"{t['decode_wait']:.2f} s, kernels {t['kernels']:.2f} s, host-device copies "
          f"{t['transfer'] + t['download']:.2f} s, HDF5 writing {t['hdf5_write']:.2f} s, the rest (reading the "
          f"poses, starting the HDF5 writer process, publishing the file) {rest:.2f} s")
    frame = res["frames"] // 2
    with h5py.File(res["path"], "r") as f:
        cloud = f[dataset_name(ep.episode_id)][frame]
    preview = os.path.join(out, "preview.png")
    render_preview(cloud, preview, DEFAULT_PCD_RANGE, title=f"episode {ep.episode_id:08d}, frame {frame}")
    print(f"preview of frame {frame} (top, front and side views, crop box, axes in metres): {preview}")
    return 0


def _task_episodes(data_dir: str):
    """Episode ids of a task folder, and the names of stray parquet files left out."""
    episodes, stray = [], []
    for name in sorted(os.listdir(data_dir)):
        if not name.endswith(".parquet"):
            continue
        m = EPISODE_FILE.match(name)
        (episodes.append(int(m.group(1))) if m else stray.append(name))
    return episodes, stray


def _dataset_folder(data: str) -> str:
    """The folder holding 2025-challenge-demos/ that ``--data`` names: itself, or its parent
    when it is the 2025-challenge-demos folder; SystemExit with one line otherwise."""
    from .behavior.layout import DATASET_DIR

    if not os.path.isdir(data):
        raise SystemExit(_fail(f"--data {data}: no such folder"))
    if os.path.isdir(os.path.join(data, DATASET_DIR)):
        return data
    here = os.path.abspath(data)
    if os.path.basename(here) == DATASET_DIR:
        return os.path.dirname(here)
    if os.path.isdir(os.path.join(data, "data")) and os.path.isdir(os.path.join(data, "videos")):
        raise SystemExit(_fail(f"--data {data}: no {DATASET_DIR}/ folder in it, and it looks like the {DATASET_DIR} "
                               f"folder itself (data/, videos/) under another name: name it (or a link to it) "
                               f"{DATASET_DIR} and pass the folder holding it"))
    raise SystemExit(_fail(f"--data {data}: no {DATASET_DIR}/ folder in it (expected "
                           f"<data>/{DATASET_DIR}/data/task-TTTT/episode_EEEEEEEE.parquet)"))


def _tasks_here(data: str) -> str:
    """Which tasks the dataset holds, for an error about one it lacks."""
    from .behavior.layout import DATASET_DIR

    folder = os.path.join(data, DATASET_DIR, "data")
    names = os.listdir(folder) if os.path.isdir(folder) else []
    ids = sorted(int(n[5:]) for n in names if re.fullmatch(r"task-\d+", n) and os.path.isdir(os.path.join(folder, n)))
    return f"tasks here: {', '.join(map(str, ids))}" if ids else f"no task-TTTT folders in {folder}"


def _pcd(args) -> int:
    from .behavior.layout import task_data_folder

    dev = _device(args.device)
    args.data = _dataset_folder(args.data)
    data_dir = task_data_folder(args.data, args.task)
    if not os.path.isdir(data_dir):
        return _fail(f"--task {args.task}: no folder {data_dir} ({_tasks_here(args.data)})")
    if args.episodes:
        episodes = sorted(set(args.episodes))
    else:
        episodes, stray = _task_episodes(data_dir)
        for name in stray:
            print(f"warp-obs: warning: skipping {os.path.join(data_dir, name)} (not episode_<8 digits>.parquet)",
                  file=sys.stderr)
        if not episodes:
            return _fail(f"no episodes in {data_dir}")
    i, n = args.shard
    total = len(episodes)
    episodes = episodes[i::n]
    if not episodes:
        return _fail(f"--shard {i}/{n}: no episodes for this shard (the task has {total})")
    out_dir = args.out
    problem = out_dir is not None and _output_folder_problem(out_dir)
    if problem:
        return _fail(problem)

    from .behavior.workers import episodes_at_once, job_decoder, nvdec_refusal, stacks_on_crash, visible_gpus

    stacks_on_crash()  # the job's own process decodes too (its workers do the same)

    # no --device on a node of several GPUs: the workers spread over all of them
    cuda = _cuda_count()
    gpus = visible_gpus()[:cuda] if dev is None and cuda > 1 else []
    on_cuda = dev.type == "cuda" if dev is not None else cuda > 0

    def workers_for(decoder: str) -> int:
        per_gpu = episodes_at_once(args.episodes_per_gpu, dev, batch_size=args.batch_size, decoder=decoder)
        return max(1, min(per_gpu * max(1, len(gpus)), len(episodes)))

    # auto's NVDEC job runs a GPU's episodes at once in threads (a Ray task converts one)
    nvdec_at_once = 1
    if args.decoder == "auto" and on_cuda and args.ray is None:
        nvdec_at_once = -(-workers_for("nvdec") // max(1, len(gpus)))
    decoder = job_decoder(args.decoder, args.on_corrupt, (dev if dev is not None else "cuda") if on_cuda else "cpu",
                          nvdec_at_once)
    # a GPU decoder asked for where there is none: CPU decoding's workers, after one line saying why
    if decoder in ("nvdec", "mixed") and args.ray is None:
        refusal = nvdec_refusal(dev if dev is not None else "cuda") if on_cuda else "the device is not CUDA"
        if refusal is not None:
            print(f"warp-obs: --decoder {decoder}: decoding on the CPU ({refusal})", file=sys.stderr)
            decoder = "cpu"
    job = dict(out_dir=out_dir, overwrite=args.overwrite, claim_timeout_s=args.claim_timeout, device=dev,
               use_fps=args.farthest_point_sampling, batch_size=args.batch_size, seed=args.seed,
               decoder=decoder, on_corrupt=args.on_corrupt)
    if args.ray is not None:
        return _pcd_ray(args, episodes, job)
    workers = workers_for(decoder)
    return _pcd_workers(args, episodes, job, workers, gpus)


def _cuda_count() -> int:
    import torch

    return torch.cuda.device_count() if torch.cuda.is_available() else 0


def _pcd_workers(args, episodes, job, workers: int, gpus) -> int:
    """The plain job: one episode after another in this process (``workers`` 1), or in
    ``workers`` processes on this node, on the job's device or spread over ``gpus``."""
    from .behavior.offline import result_line
    from .behavior.workers import EpisodeWorkers, Interrupted, raise_interrupted

    pool = EpisodeWorkers(args.data, args.task, workers, gpus=gpus or None, nvdec_processes=args.nvdec_processes,
                          **job)
    bar = None
    if not args.quiet:
        from tqdm import tqdm

        where = f" on {len(gpus)} GPUs" if gpus else ""
        at_once = f", {workers} at once{where}" if workers > 1 else ""
        bar = tqdm(total=len(episodes), unit="episode", desc=f"task {args.task:04d}{at_once}", dynamic_ncols=True)
    t_start = time.perf_counter()

    def on_result(r):
        _say(result_line(r))
        if bar is not None:
            wall = time.perf_counter() - t_start
            bar.set_postfix_str(f"{pool.summary.frames / wall:.0f} frames/s, {pool.summary.failed} failed",
                                refresh=False)
            bar.update(1)

    old = {s: signal.signal(s, raise_interrupted) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        summary = pool.run(episodes, on_result=on_result, on_notice=lambda line: _say((line, True)))
    except Interrupted as exc:
        if bar is not None:
            bar.close()
        held = sorted(pool.in_flight.values())
        names = ", ".join(f"{e:08d}" for e in held)
        where = ("between episodes" if not held else
                 f"during episode {names} (its temporary file and claim were removed)" if len(held) == 1 else
                 f"during episodes {names} (their temporary files and claims were removed)")
        print(f"warp-obs: interrupted by {exc} {where}; rerun the same command to resume", file=sys.stderr)
        return 128 + exc.signum
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    if bar is not None:
        bar.close()
    print(summary.line(), file=sys.stderr if summary.failed else sys.stdout)
    return 1 if summary.failed else 0


def _say(line: tuple) -> None:
    """Print a result line above any progress bar (ours, or the Ray driver's), never through it."""
    from tqdm import tqdm

    text, to_stderr = line
    out = sys.stderr if to_stderr else sys.stdout
    tqdm.write(text, file=out)
    out.flush()  # one line an episode reaches a job's log as it happens


def _pcd_ray(args, episodes, job) -> int:
    from .behavior.offline import result_line

    try:
        from .behavior.ray_job import rgbd_vid_to_pcd_ray

        import ray  # noqa: F401
    except ImportError:
        from .behavior.ray_job import INSTALL_HINT

        return _fail(f"--ray: {INSTALL_HINT}")
    address = None if args.ray == "local" else args.ray
    try:
        summary = rgbd_vid_to_pcd_ray(args.data, args.task, episodes, address=address, progress=not args.quiet,
                                      episodes_per_gpu=args.episodes_per_gpu,
                                      on_result=lambda r: _say(result_line(r)), **job)
    except KeyboardInterrupt:
        print("warp-obs: interrupted; the Ray tasks were cancelled, rerun the same command to resume",
              file=sys.stderr)
        return 130
    except ConnectionError as exc:
        return _fail(f"--ray {args.ray}: cannot reach the Ray cluster ({exc})")
    print(summary.line(), file=sys.stderr if summary.failed else sys.stdout)
    return 1 if summary.failed else 0


def _view(args) -> int:
    from .view import INSTALL_HINT, ArgumentError, write_view

    try:
        r = write_view(args.file, frame=args.frame, out=args.out, episode=args.episode)
    except ImportError as exc:
        return _fail(str(exc) if str(exc) == INSTALL_HINT else f"{INSTALL_HINT} ({exc})")
    except ArgumentError as exc:  # named as the option of the same name
        return _fail(f"--{exc}")
    except (OSError, ValueError) as exc:
        return _fail(str(exc))
    left = " and ".join(f"{n} {what}" for n, what in ((r["zero"], "zero rows (outside the crop box)"),
                                                        (r["non_finite"], "non-finite rows")) if n)
    left = f", {left} not drawn" if left else ""
    print(f"wrote {r['out']}: frame {r['frame']} of {r['frames']}, {r['drawn']} of {r['points']} points drawn"
          f"{left}; {r['box']}")
    return 0


def main(argv: Optional[Sequence[str]] = None) -> int:
    # parsing imports nothing heavy (torch, Warp, pandas): a command imports what it needs
    from . import __version__
    from .bench import BENCHMARKS, DEFAULT

    parser = _Parser(prog="warp-obs", description="BEHAVIOR-1K observation utilities on NVIDIA Warp")
    parser.add_argument("--version", action="version", version=f"warp-obs {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    d = sub.add_parser("demo", help="write a synthetic episode, convert it to point clouds, draw a preview")
    d.add_argument("--out", default="warp-obs-demo", help="output folder (default ./warp-obs-demo)")
    d.add_argument("--frames", type=_positive, default=90,
                   help="episode frames to write and convert (an episode frame: the three cameras' images at "
                        "one time step; default 90, at least 2)")
    d.add_argument("--device", default=None, help="cpu or cuda[:N] (default: cuda when present)")
    d.add_argument("--farthest-point-sampling", "--fps", dest="farthest_point_sampling", action="store_true",
                   help="farthest point sampling instead of random sampling (--fps is an alias)")
    d.add_argument("--quiet", action="store_true", help="no progress bars, no Warp start-up output")
    d.set_defaults(func=_demo)

    p = sub.add_parser("pcd", help="convert a dataset's episodes to fused point clouds (HDF5)",
                       description="Convert a task's episodes of a BEHAVIOR-1K dataset (the 2025-challenge-demos "
                                   "layout: the R1Pro cameras' rgb and depth videos, their poses in the parquet) "
                                   "to fused point clouds, one HDF5 file an episode "
                                   "(<out>/task-TTTT/episode_EEEEEEEE.hdf5), as OmniGibson's rgbd_vid_to_pcd does. "
                                   "Complete outputs are skipped, several episodes convert at once, and workers on "
                                   "other nodes may share the output folder.")
    p.add_argument("--data", required=True,
                   help="the folder holding 2025-challenge-demos/ (or that folder itself)")
    p.add_argument("--task", type=_non_negative, required=True,
                   help="task id: the TTTT of <data>/2025-challenge-demos/data/task-TTTT/ (e.g. 0)")
    p.add_argument("--episodes", nargs="*", type=_non_negative, default=None,
                   help="episode ids (default: every episode_<8 digits>.parquet of the task)")
    p.add_argument("--out", default=None, help="output folder (default: <data>/pcd_vid); the dataset may be read-only")
    p.add_argument("--farthest-point-sampling", "--fps", dest="farthest_point_sampling", action="store_true",
                   help="farthest point sampling instead of random sampling (--fps is an alias)")
    p.add_argument("--device", default=None, help="cpu or cuda[:N] (default: cuda when present)")
    p.add_argument("--shard", type=_shard, default=(0, 1), help="i/n: take every n-th episode starting at i")
    p.add_argument("--overwrite", action="store_true", help="redo episodes whose output is complete")
    p.add_argument("--batch-size", type=_positive, default=500,
                   help="episode frames converted at once (default 500); each 500 holds about 0.5 GiB more "
                        "memory a worker")
    p.add_argument("--claim-timeout", type=_claim_timeout, default=900.0,
                   help="seconds after which another worker's unrefreshed claim is taken over (default 900, "
                        "at least 4)")
    p.add_argument("--decoder", choices=("auto", "cpu", "nvdec", "mixed"), default="auto",
                   help="nvdec: decode on the GPU's video engines (needs warp-obs[nvdec], PyNvVideoCodec): "
                        "a GPU's episodes in threads of --nvdec-processes processes, K at once; mixed: that, "
                        "and CPU-decoding workers beside it for the CPUs it leaves (Ray: every other episode "
                        "on NVDEC); either one "
                        "decodes on the CPU, with a notice, where the device is not CUDA or PyNvVideoCodec "
                        "is missing; default auto: nvdec on CUDA with PyNvVideoCodec, for --on-corrupt warn "
                        "and several episodes at once (the faster job end to end on the GPU nodes measured), "
                        "else cpu (only CPU decoding detects damage inside a frame, which --on-corrupt raise "
                        "fails the episode for)")
    p.add_argument("--seed", type=_non_negative, default=None,
                   help="random sampling seed (default: drawn per run); the same seed gives the same clouds")
    p.add_argument("--on-corrupt", choices=("raise", "warn"), default="raise",
                   help="a corrupt video (decoding errors, frames the decoder flags corrupt or drops): raise "
                        "(default) fails the episode naming the file and frame; warn converts it with the "
                        "decoder's error concealment and prints a warning naming them (NVDEC catches dropped "
                        "frames only: it conceals damage inside a frame)")
    p.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS",
                   help="run one Ray task an episode: join the cluster at ADDRESS (e.g. auto, ray://head:10001), "
                        "or start a local Ray instance when no ADDRESS is given (needs warp-obs[ray])")
    p.add_argument("--episodes-per-gpu", type=_at_once, default="auto", metavar="K",
                   help="convert K episodes at once on each GPU (without --device: on every GPU of the node; "
                        "with --ray: 1/K GPU a task); CPU decoding: each in a process of its own, default "
                        "auto one every 2 CPUs per GPU, 1 to 8; --decoder nvdec: K in threads of the GPU's "
                        "NVDEC processes, auto 8; mixed: K in all, CPU workers for the CPUs NVDEC "
                        "leaves; within the GPU's memory")
    p.add_argument("--nvdec-processes", type=_at_once, default="auto", metavar="N",
                   help="--decoder nvdec or mixed: a GPU's NVDEC episodes in N processes (a CUDA context each; "
                        "2 share the decoders' hand-over between two interpreters); default auto: 2 for "
                        "nvdec on one GPU (a one-GPU node, or --device) of 8 or more episodes at once, where "
                        "it measured faster, else 1 (docs/design/gpu-decoding.md)")
    p.add_argument("--quiet", action="store_true", help="no progress bars, no Warp start-up output")
    p.set_defaults(func=_pcd)

    b = sub.add_parser("bench", help="time warp-obs against the seed's torch path on synthetic R1Pro data",
                       description="Time warp-obs against the seed's torch code paths on synthetic R1Pro data. "
                                   f"Benchmarks: {', '.join(BENCHMARKS)}.")
    b.add_argument("--device", default=None, help="cpu or cuda[:N] (default: cuda when present)")
    b.add_argument("--frames", type=_positive, default=None,
                   help="batch size (default: per benchmark, by device)")
    others = [n for n in BENCHMARKS if n not in DEFAULT]
    b.add_argument("--only", nargs="*", default=None, choices=BENCHMARKS, metavar="NAME",
                   help=f"benchmarks to run, of {', '.join(BENCHMARKS)} (default: {' '.join(DEFAULT)}; "
                        f"{', '.join(others[:-1])} and {others[-1]} only when named: they write and convert "
                        f"synthetic episodes or time subprocesses, minutes on a small CPU)")
    b.set_defaults(func=_bench)
    v = sub.add_parser("view", help="write an interactive 3D view of one frame's cloud (a self-contained HTML file)",
                       description="Write one frame of an episode's fused cloud (an HDF5 file of warp-obs pcd) as "
                                   "an interactive 3D page that opens offline in a browser: the points in their "
                                   "colours, the crop box drawn. Needs warp-obs[view] (plotly).")
    v.add_argument("file", help="an episode's HDF5 file (<out>/task-TTTT/episode_EEEEEEEE.hdf5)")
    v.add_argument("--frame", type=_non_negative, default=0, help="frame to draw (default 0)")
    v.add_argument("--out", default=None,
                   help="HTML file to write (default: <file name>.frame<N>.html in the current folder)")
    v.add_argument("--episode", type=_non_negative, default=None,
                   help="the episode of a file holding several (data/demo_<episode>; default: the file's only one)")
    v.set_defaults(func=_view)
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, --version, or a bad argument (one line already printed)
        return exc.code if isinstance(exc.code, int) else 2
    if getattr(args, "quiet", False):
        from . import _torch

        _torch.set_quiet(True)
    try:
        return args.func(args)
    except SystemExit as exc:
        if isinstance(exc.code, str):  # a message, not yet printed
            return _fail(exc.code)
        return exc.code if isinstance(exc.code, int) else 2


if __name__ == "__main__":
    sys.exit(main())
