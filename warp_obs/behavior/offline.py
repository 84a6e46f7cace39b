"""rgbd_vid_to_pcd: an episode's RGB-D videos -> fused, cropped, downsampled point clouds in HDF5.

Also the pieces a many-worker job needs around it: ``episode_done`` (an output is done only when
it opens and holds every frame), ``convert_episode`` (done-check, claim, convert, release), which
the CLI and the Ray job run for each episode, and the job's ``JobSummary``. The episode layout
is ``layout.EpisodePaths``.
"""

from __future__ import annotations

import atexit
import contextlib
import logging
import os
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Dict, List, Literal, Optional, Tuple, Union

import h5py
import numpy as np
import pandas as pd
import torch

from . import claims
from .. import _torch as tb
from .layout import VIDEO_KEYS, EpisodePaths
from ..constants import DEFAULT_PCD_RANGE, ROBOT_CAMERA_NAMES, camera_resolution, downsampled_size, scaled_intrinsics
from .h5writer import EpisodeWriter, signals_held
from ..downsample import check_num_points
from ..pointcloud import process_fused_point_cloud
from .video import OBS_LOADER_MAP, ON_CORRUPT
from .video.nvdec import FramesLost, decoders_in_turn

logger = logging.getLogger(__name__)


def dataset_name(episode_id: int) -> str:
    return f"data/demo_{int(episode_id)}/robot_r1::fused_pcd"


def points_per_frame(robot_camera_names: Dict[str, str], downsample_ratio: int, pcd_num_points: Optional[int]) -> int:
    if pcd_num_points is not None:
        return int(pcd_num_points)
    return sum(int(np.prod(downsampled_size(cam, downsample_ratio))) for cam in robot_camera_names)


def output_attrs(paths: EpisodePaths, task_id: int, demo_id: int, episode_id: int, robot_camera_names: Dict[str, str],
                 downsample_ratio: int, pcd_range, pcd_num_points: Optional[int], use_fps: bool, seed: Optional[int],
                 batch_size: int, frames: int) -> dict:
    """The attributes of an episode's dataset (README: "HDF5 attributes"): how the file was
    made. ``seed`` is absent when none was given (each run draws its own); the batch that starts
    at frame ``i`` samples with ``seed + i``, so ``batch_size`` is recorded with it. Paths are
    relative to the dataset root (``<data>/2025-challenge-demos``); the intrinsics are those the
    clouds were computed with (scaled to the downsampled images)."""
    from .. import __version__
    from .._torch import check_range

    cams = list(robot_camera_names)

    def rel(path: str) -> str:
        return os.path.relpath(path, paths.root)

    attrs = dict(
        warp_obs_version=__version__,
        columns=["r", "g", "b", "x", "y", "z"],
        pcd_range=np.array(check_range("pcd_range", pcd_range), dtype=np.float64),
        num_points=points_per_frame(robot_camera_names, downsample_ratio, pcd_num_points),
        sampling="none" if pcd_num_points is None else "fps" if use_fps else "random",
        downsample_ratio=int(downsample_ratio),
        batch_size=int(batch_size),
        frames=int(frames),
        task_id=int(task_id),
        demo_id=int(demo_id),
        episode_id=int(episode_id),
        parquet=rel(paths.parquet),
        camera_ids=cams,
        camera_names=[robot_camera_names[c] for c in cams],
        camera_intrinsics=np.stack([scaled_intrinsics(c, downsample_ratio) for c in cams]),
        camera_image_sizes=np.array([downsampled_size(c, downsample_ratio) for c in cams], dtype=np.int64),
        rgb_videos=[rel(paths.videos[(c, "rgb")]) for c in cams],
        depth_videos=[rel(paths.videos[(c, "depth_linear")]) for c in cams],
    )
    if seed is not None:
        attrs["seed"] = int(seed)
    return attrs


def parquet_rows(path: str) -> int:
    import pyarrow.parquet as pq

    try:
        return pq.ParquetFile(path).metadata.num_rows
    except Exception as exc:
        raise ValueError(f"{path}: not a readable parquet file ({exc})") from exc


def episode_done(out_path: str, episode_id: int, frames: int, points: int) -> bool:
    """An output counts as done when it opens and holds ``dataset_name(episode_id)`` of shape
    (frames, points, 6) float32: a 0-byte, truncated or foreign file does not."""
    if not os.path.isfile(out_path):
        return False
    try:
        with h5py.File(out_path, "r") as f:
            d = f.get(dataset_name(episode_id))
            return isinstance(d, h5py.Dataset) and d.shape == (frames, points, 6) and d.dtype == np.float32
    except (OSError, ValueError, KeyError):
        return False


def _default_device() -> torch.device:
    return torch.device("cuda") if torch.cuda.is_available() else torch.device("cpu")


def _check_args(downsample_ratio, batch_size, pcd_num_points):
    if int(downsample_ratio) != downsample_ratio or downsample_ratio < 1:
        raise ValueError(f"downsample_ratio: expected a positive integer, got {downsample_ratio}")
    if int(batch_size) != batch_size or batch_size < 1:
        raise ValueError(f"batch_size: expected a positive integer, got {batch_size}")
    if pcd_num_points is not None:
        check_num_points(pcd_num_points, "pcd_num_points")


def _read_poses(parquet: str, n_cams: int, camera_names: Optional[List[str]] = None) -> np.ndarray:
    try:
        frame = pd.read_parquet(parquet, columns=["observation.cam_rel_poses"])
        poses = np.stack(frame["observation.cam_rel_poses"].to_numpy()).astype(np.float32)
    except Exception as exc:
        raise ValueError(f"{parquet}: cannot read observation.cam_rel_poses ({exc})") from exc
    if poses.ndim != 2 or poses.shape[1] < 7 * n_cams:
        raise ValueError(f"{parquet}: observation.cam_rel_poses must be (T, {7 * n_cams}), got {poses.shape}")
    # checked here, where the file and the episode's frame number are known (a batch's check
    # names neither), before any output is started
    bad = ~np.isfinite(poses[:, :7 * n_cams].reshape(len(poses), n_cams, 7)).all(axis=2)
    if bad.any():
        t, k = (int(v) for v in np.argwhere(bad)[0])
        cam = f"camera {camera_names[k]!r}, " if camera_names else ""
        raise ValueError(f"{parquet}: observation.cam_rel_poses is not finite in frame {t} "
                         f"({cam}columns {7 * k}:{7 * k + 7})")
    return poses


def _open_loaders(stack: contextlib.ExitStack, paths: EpisodePaths, robot_camera_names, downsample_ratio,
                  batch_size, frames: int, dev: torch.device, decoder: str = "cpu", on_corrupt: str = "raise"):
    """Every camera's rgb and depth loader (closed by ``stack`` on every path), checked against
    the parquet's frame count and the camera's resolution; and the scaled intrinsics. NVDEC
    decoders the episode makes are made in the process's turn (``decoders_in_turn``)."""
    loaders, intrinsics = {}, {}
    with decoders_in_turn() if decoder == "nvdec" else contextlib.nullcontext():
        for cam_id, cam_name in robot_camera_names.items():
            res, size = camera_resolution(cam_id), downsampled_size(cam_id, downsample_ratio)
            intrinsics[cam_name] = torch.from_numpy(scaled_intrinsics(cam_id, downsample_ratio)).to(dev)
            for key in VIDEO_KEYS:
                path = paths.videos[(cam_id, key)]
                loader = stack.enter_context(OBS_LOADER_MAP[key](
                    data_path=paths.root, task_id=0, demo_id="", camera_id=cam_id, path=path, output_size=size,
                    batch_size=batch_size, stride=batch_size, device=dev, decoder=decoder, on_corrupt=on_corrupt))
                if (loader.stream.height, loader.stream.width) != tuple(res):
                    raise ValueError(f"{path}: expected {res[0]}x{res[1]} frames for camera {cam_id}, "
                                     f"got {loader.stream.height}x{loader.stream.width}")
                if loader.stream.frames != frames:
                    raise ValueError(f"{path}: {loader.stream.frames} video frames, but {paths.parquet} has "
                                     f"{frames} rows")
                # NVDEC losing frames has the episode converted again on the CPU (rgbd_vid_to_pcd)
                loader.redo_on_loss = decoder == "nvdec"
                loaders[(cam_name, key)] = iter(loader)
    return loaders, intrinsics


class Stopped(BaseException):
    """The episode's thread was told to stop (``stop_on``): raised at its next batch or NVDEC
    step, or while it waits for a decoding slot, so it cleans up as after an interrupt (temp
    file removed, claim released)."""


_THREAD = threading.local()
# Warp's CPU backend gives tile kernels one shared arena: episodes converted in threads of one
# process on a CPU device (a worker's episode threads) take turns for their batches' kernels
_CPU_KERNELS = threading.Lock()


@contextlib.contextmanager
def stop_on(event: threading.Event, decoding: Optional[threading.Semaphore] = None):
    """Episodes converted in this thread stop with ``Stopped`` once ``event`` is set: a worker
    converting several episodes in threads stops them this way (signals reach only the main
    thread). ``decoding``: a slot of it is held from the opening of an episode's videos until
    its last batch is converted, so the worker's threads decode that many episodes at once while
    the others' last batches are compressed, written and renamed into place."""
    _THREAD.stop, _THREAD.decoding = event, decoding
    try:
        yield
    finally:
        _THREAD.stop = _THREAD.decoding = None


def _check_stop() -> None:
    event = getattr(_THREAD, "stop", None)
    if event is not None and event.is_set():
        raise Stopped("stopped")


def _take_decoding_slot(stack: contextlib.ExitStack) -> None:
    """Wait for a decoding slot of this thread's worker (``stop_on``), given back by ``stack``."""
    slots = getattr(_THREAD, "decoding", None)
    if slots is None:
        return
    while not slots.acquire(timeout=0.2):
        _check_stop()
    stack.callback(slots.release)


def _next_batch(loaders, start: int, n: int, frames: int) -> dict:
    # NVDEC loaders convert a launch's worth of frames a step: a step of each in turn, so all
    # their decoders decode at once (a CPU loader's thread decodes ahead on its own)
    steppers = [it for it in loaders.values() if getattr(it, "hw", False)]
    while steppers:
        _check_stop()
        steppers = [it for it in steppers if not it._hw_step()]
    _check_stop()
    obs = {}
    for (cam_name, key), it in loaders.items():
        try:
            batch = next(it)
        except StopIteration:
            raise ValueError(f"{it.path}: ended before frame {start} of {frames}") from None
        if batch.shape[0] != n:
            raise ValueError(f"{it.path}: decoded {batch.shape[0]} frames for rows {start}..{start + n - 1}")
        obs[f"{cam_name}::{key}"] = batch.movedim(-3, -1) if key == "rgb" else batch
    return obs


def _publish(tmp_path: str, out_path: str) -> None:
    """Rename the finished (fsynced) file into place and make the rename durable."""
    os.replace(tmp_path, out_path)
    try:
        fd = os.open(os.path.dirname(out_path) or ".", os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:  # some file systems refuse fsync on folders
        pass
    finally:
        os.close(fd)


class _StepClock:
    """The opt-in time split of ``rgbd_vid_to_pcd``: seconds a step, summed over batches."""

    # open: a worker's decoding slot waited for, the six loaders opened and checked (on NVDEC
    # the episode's new decoders made in the process's turn, each to its first frame)
    STEPS = ("open", "decode_wait", "transfer", "kernels", "download", "hdf5_write")
    # steps that end with device work in flight: timed to its end
    SYNCED = ("transfer", "kernels")

    def __init__(self, dev: torch.device):
        self.dev = dev
        self.totals = dict.fromkeys(self.STEPS, 0.0)
        self.last = time.perf_counter()


def _lap(clock: Optional[_StepClock], step: Optional[str]) -> None:
    """Charge the time since the last lap to ``step`` (None: just restart)."""
    if clock is None:
        return
    if step in clock.SYNCED:
        _sync(clock.dev)
    now = time.perf_counter()
    if step is not None:
        clock.totals[step] += now - clock.last
    clock.last = now


def rgbd_vid_to_pcd(
    data_folder: str,
    task_id: int,
    demo_id: int,
    episode_id: int,
    robot_camera_names: Dict[str, str] = ROBOT_CAMERA_NAMES["R1Pro"],
    downsample_ratio: int = 4,
    pcd_range: Tuple[float, float, float, float, float, float] = DEFAULT_PCD_RANGE,
    pcd_num_points: Optional[int] = 4096,
    batch_size: int = 500,
    use_fps: bool = False,
    *,
    device: Union[str, torch.device, None] = None,
    out_dir: Optional[str] = None,
    overwrite: bool = True,
    progress: bool = True,
    seed: Optional[int] = None,
    chunk_frames: int = 10,
    on_batch: Optional[Callable[[int], None]] = None,
    decoder: str = "cpu",
    timing: bool = False,
    claim: Optional[claims.Claim] = None,
    on_corrupt: Literal["raise", "warn"] = "raise",
) -> dict:
    """Convert one episode's RGB-D videos into fused point clouds, as the seed does, faster.

    Reads ``{data_folder}/2025-challenge-demos/data/task-{task_id:04d}/episode_{demo_id:08d}.parquet``
    (``observation.cam_rel_poses``) and the rgb and depth videos of every camera, and writes
    ``{out_dir}/task-{task_id:04d}/episode_{demo_id:08d}.hdf5`` (``out_dir`` defaults to
    ``{data_folder}/pcd_vid``, as the seed; set it when the dataset is read-only) with dataset
    ``data/demo_{episode_id}/robot_r1::fused_pcd`` of shape (T, pcd_num_points or N, 6) float32,
    lzf-compressed in chunks of ``chunk_frames`` frames, with attributes that say how it was made
    (``output_attrs``: crop box, points, sampling and seed, inputs, cameras, version).

    Differences from the seed: the six video streams decode in background threads while the
    kernels run on ``device`` (default CUDA when present, else CPU), and a writer process
    compresses and writes one batch while the next is computed; the file is written under a
    temporary name unique across hosts and containers, fsynced and renamed on success, so an
    interrupted or failed run (a full disk included) leaves no partial output and holds no
    open file or thread; ``overwrite=False`` refuses to replace an existing output; every input
    is checked first (missing files, frame counts that differ from the parquet's rows, wrong
    depth sizes or pixel formats), each error naming its file. ``on_batch(frames)`` is called
    after each written batch (progress, claim refresh). ``decoder="nvdec"`` decodes the rgb and
    depth videos on the GPU's video engines (PyNvVideoCodec, the ``[nvdec]`` extra) when
    ``device`` is CUDA and the hardware opens the stream (frames stay in GPU memory; Warp kernels
    convert them exactly as the CPU path does), and on the CPU otherwise, with a one-line notice;
    for one episode at a time the slower of the two on the GPU nodes measured, and blind to
    damage inside a frame, so CPU decoding is the default here (many episodes at once in one
    process, the CLI's NVDEC job, is the faster: docs/design/gpu-decoding.md). ``timing=True`` splits the time by step;
    on CUDA that synchronises the episode's stream twice a batch, which costs some overlap, so it is off
    by default. ``claim`` (``claims.try_claim(output)``, held by the caller as
    ``convert_episode`` does) is checked after every batch and before the rename: when another
    worker has taken it over, the episode stops with ``claims.ClaimLost``, its temporary file
    removed and the other worker's output left as it is. Without one, the temporary files of
    gone writers of this output (an interrupted earlier run's) are removed first.
    ``on_corrupt``: a corrupt video stream (a decoding error, frames the decoder flags corrupt or
    drops) fails the episode naming the file and the frame (``"raise"``, the default), or is
    converted with the decoder's error concealment under a ``CorruptVideoWarning`` naming them
    (``"warn"``); see ``VideoLoader``. With ``decoder="nvdec"`` only dropped frames and short
    streams are caught, and either has the episode converted again with CPU decoding (one line
    on stderr), whose detection and ``on_corrupt`` then apply: an episode's clouds are CPU
    decoding's whichever decoder made them. NVDEC conceals damage inside a frame and reports
    nothing.

    Returns
    -------
    dict with ``path``, ``frames``, ``seconds``, ``frames_per_s``, ``device`` and ``timing``:
    None, or with ``timing=True`` the seconds spent waiting for decoded frames, in host->device
    transfer, in kernels, in device->host copies and waiting for the HDF5 writer, and opening
    the loaders.
    """
    t_start = time.perf_counter()
    dev = torch.device(device) if device is not None else _default_device()
    _check_args(downsample_ratio, batch_size, pcd_num_points)
    if not isinstance(on_corrupt, str) or on_corrupt not in ON_CORRUPT:
        raise ValueError(f"on_corrupt: expected one of {', '.join(map(repr, ON_CORRUPT))}, got {on_corrupt!r}")
    if claim is not None and not isinstance(claim, claims.Claim):
        raise TypeError(f"claim: expected a claims.Claim (claims.try_claim) or None, got {type(claim).__name__}")
    paths = EpisodePaths.of(data_folder, task_id, demo_id, robot_camera_names, out_dir)
    if claim is not None and claim.path != claims.claim_path(paths.out):
        raise ValueError(f"claim: {claim.path} is not the claim of this episode's output {paths.out}")
    for path in [paths.parquet, *paths.videos.values()]:
        if not os.path.isfile(path):
            raise FileNotFoundError(f"missing input: {path}")
    if os.path.exists(paths.out) and not overwrite:
        raise FileExistsError(f"{paths.out} exists (pass overwrite=True to replace it)")
    logger.info("Generating point cloud data from RGBD for %s in %s", demo_id, data_folder)
    poses = torch.from_numpy(_read_poses(paths.parquet, len(robot_camera_names), list(robot_camera_names.values())))
    T = poses.shape[0]
    n_out = points_per_frame(robot_camera_names, downsample_ratio, pcd_num_points)
    attrs = output_attrs(paths, task_id, demo_id, episode_id, robot_camera_names, downsample_ratio, pcd_range,
                         pcd_num_points, use_fps, seed, batch_size, T)
    clock = _StepClock(dev) if timing else None
    reported = [0]  # frames passed to on_batch

    def convert_with(decoder: str) -> None:
        with contextlib.ExitStack() as stack:
            # the episode's work on a CUDA stream of its own: episodes converted in threads of one
            # process (a worker's NVDEC episodes) then never queue behind each other's kernels,
            # copies and waits for their decoders, as on the device's one default stream
            stack.enter_context(tb.stream_of_its_own(dev))
            # the videos (and a worker's decoding slot) are given up after the last batch
            decoding = stack.enter_context(contextlib.ExitStack())
            _take_decoding_slot(decoding)
            loaders, intrinsics = _open_loaders(decoding, paths, robot_camera_names, downsample_ratio, batch_size, T,
                                                dev, decoder, on_corrupt)
            _lap(clock, "open")
            os.makedirs(os.path.dirname(paths.out), exist_ok=True)
            if claim is None:  # a claim's holder swept them when it claimed
                claims.remove_orphans(paths.out)
            bar = None
            if progress:
                from tqdm import tqdm

                bar = stack.enter_context(tqdm(total=T, unit="frame", desc=f"episode {int(demo_id):08d}",
                                               leave=False))

            def convert(i: int, n: int) -> np.ndarray:
                # only threads other than the main one take turns: signals reach the main thread,
                # and one landing between a lock's acquire and its block would leave it held for good
                turns = dev.type == "cpu" and threading.current_thread() is not threading.main_thread()
                with _CPU_KERNELS if turns else contextlib.nullcontext():
                    return _convert(i, n)

            def _convert(i: int, n: int) -> np.ndarray:
                obs = _next_batch(loaders, i, n, T)
                _lap(clock, "decode_wait")
                obs["cam_rel_poses"] = poses[i:i + n].to(dev, non_blocking=True)
                _lap(clock, "transfer")
                pcd = process_fused_point_cloud(obs, intrinsics, pcd_range, pcd_num_points=pcd_num_points,
                                                use_fps=use_fps, seed=None if seed is None else seed + i)
                _lap(clock, "kernels")
                host = pcd.cpu().numpy()
                _lap(clock, "download")
                return host

            # the name is held before the writer process can create the file: a later sweep in
            # this process leaves it alone, and the exit handler removes it if the cleanup below
            # never ran
            tmp_path = claims.hold_temp(paths.out)
            try:
                with EpisodeWriter(tmp_path, dataset_name(episode_id), (T, n_out, 6),
                                   (max(1, min(chunk_frames, T)), n_out, 6), attrs=attrs) as writer:
                    for i in range(0, T, batch_size):
                        n = min(batch_size, T - i)
                        _lap(clock, None)
                        writer.write(i, convert(i, n))
                        _lap(clock, "hdf5_write")
                        if bar is not None:
                            bar.update(n)
                        if claim is not None:
                            claim.check()
                        if on_batch is not None and i + n > reported[0]:  # a redo's frames once
                            on_batch(i + n - reported[0])
                            reported[0] = i + n
                        _check_stop()
                    decoding.close()  # another episode decodes while the writer finishes this one
                    _lap(clock, None)
                _lap(clock, "hdf5_write")  # the writer's last batch and close
                if claim is not None:  # never rename over the output of a worker that took the episode over
                    claim.check()
                _publish(tmp_path, paths.out)
            except BaseException:
                # the writer is done with the file by now (it closed it, or was stopped:
                # EpisodeWriter aborts on any exception, its set-up's included), so the file cannot
                # reappear after its removal; a second Ctrl-C or SIGTERM waits until it is removed
                with signals_held():
                    with contextlib.suppress(FileNotFoundError):
                        os.remove(tmp_path)
                    claims.drop_temp(tmp_path)
                raise
            claims.drop_temp(tmp_path)

    try:
        convert_with(decoder)
    except FramesLost as exc:  # the episode again, decoded on the CPU: its clouds are CPU decoding's
        print(f"warp-obs: {exc}; converting episode {int(demo_id):08d} again with CPU decoding", file=sys.stderr,
              flush=True)
        if clock is not None:  # the split is the CPU pass's (``seconds`` holds both)
            clock = _StepClock(dev)
        convert_with("cpu")
    seconds = time.perf_counter() - t_start
    logger.info("Point cloud data saved!")
    return dict(path=paths.out, frames=T, seconds=seconds, frames_per_s=T / seconds if seconds else float("inf"),
                timing=None if clock is None else clock.totals, device=str(dev))


@dataclass
class EpisodeResult:
    episode: int
    status: str  # "done", "skipped" (output complete), "claimed" (another worker has it), "failed"
    frames: int = 0
    seconds: float = 0.0
    path: str = ""
    error: str = ""
    holder: str = ""


@dataclass
class JobSummary:
    done: int = 0
    skipped: int = 0
    claimed: int = 0
    failed: int = 0
    frames: int = 0
    seconds: float = 0.0
    gpus: int = 0
    results: List[EpisodeResult] = field(default_factory=list)

    @property
    def frames_per_s(self) -> float:
        return self.frames / self.seconds if self.seconds else 0.0

    def line(self) -> str:
        per_gpu = f", {self.frames_per_s / self.gpus:.1f} frames/s per GPU on {self.gpus} GPUs" if self.gpus else ""
        return (f"summary: {self.done} done, {self.skipped} skipped (complete), {self.claimed} left to other workers, "
                f"{self.failed} failed; {self.frames} frames in {self.seconds:.1f} s "
                f"({self.frames_per_s:.1f} frames/s{per_gpu})")

    def add(self, r: EpisodeResult) -> None:
        self.results.append(r)
        setattr(self, r.status, getattr(self, r.status) + 1)
        if r.status == "done":
            self.frames += r.frames


def result_line(r: EpisodeResult) -> Tuple[str, bool]:
    """The job's line for an episode result, and whether it goes to stderr (failures)."""
    if r.status == "done":
        rate = r.frames / max(r.seconds, 1e-9)
        return f"episode {r.episode:08d}: {r.frames} frames, {rate:.1f} frames/s -> {r.path}", False
    if r.status == "skipped":
        return f"episode {r.episode:08d}: done already ({r.path})", False
    if r.status == "claimed":
        return f"episode {r.episode:08d}: being converted by {r.holder}, left to it", False
    return f"episode {r.episode:08d}: FAILED: {r.error}", True


def completed(data_folder: str, task_id: int, episode: int, *, out_dir: Optional[str] = None,
              robot_camera_names: Dict[str, str] = ROBOT_CAMERA_NAMES["R1Pro"], downsample_ratio: int = 4,
              pcd_num_points: Optional[int] = 4096, **_) -> Optional[EpisodeResult]:
    """The episode's "skipped" result when its output is complete (every frame of its parquet at
    the expected point count), else None. Raises OSError / ValueError for an unreadable parquet.
    Other ``convert_episode`` options are accepted and ignored."""
    paths = EpisodePaths.of(data_folder, task_id, episode, robot_camera_names, out_dir)
    if not os.path.isfile(paths.parquet):
        return None
    frames = parquet_rows(paths.parquet)
    points = points_per_frame(robot_camera_names, downsample_ratio, pcd_num_points)
    if episode_done(paths.out, episode, frames, points):
        return EpisodeResult(episode, "skipped", frames=frames, path=paths.out)
    return None


def convert_episode(data_folder: str, task_id: int, episode: int, *, out_dir: Optional[str] = None,
                    overwrite: bool = False, claim_timeout_s: float = claims.DEFAULT_TIMEOUT_S,
                    robot_camera_names: Dict[str, str] = ROBOT_CAMERA_NAMES["R1Pro"], downsample_ratio: int = 4,
                    pcd_num_points: Optional[int] = 4096, **kwargs) -> EpisodeResult:
    """One episode as a worker of a shared job does it: skip it when its output is complete,
    claim it (or leave it to the live worker that holds it), convert it, release the claim.
    Errors of the episode are returned as status "failed"; interrupts propagate, after the temp
    file and claim are removed. The claim is refreshed by a thread while the episode converts;
    an episode whose claim another worker took over (this process was frozen, or cut off from
    the file system, for ``claim_timeout_s``) stops and is returned as "claimed", left to that
    worker, never "failed". ``claim_timeout_s`` below ``claims.MIN_TIMEOUT_S`` raises
    ValueError. ``kwargs`` go to ``rgbd_vid_to_pcd``."""
    claim_timeout_s = claims.check_timeout(claim_timeout_s)
    paths = EpisodePaths.of(data_folder, task_id, episode, robot_camera_names, out_dir)
    try:
        done = None if overwrite else completed(data_folder, task_id, episode, out_dir=out_dir,
                                                robot_camera_names=robot_camera_names,
                                                downsample_ratio=downsample_ratio, pcd_num_points=pcd_num_points)
        if done is not None:
            return done
        claim = claims.try_claim(paths.out, claim_timeout_s)
        if claim is None:
            return EpisodeResult(episode, "claimed", path=paths.out,
                                 holder=claims.describe(claims.read_claim(claims.claim_path(paths.out))))
    except (OSError, ValueError) as exc:
        return EpisodeResult(episode, "failed", path=paths.out, error=f"{type(exc).__name__}: {exc}")

    def left_to_other():
        return EpisodeResult(episode, "claimed", path=paths.out,
                             holder=claims.describe(claims.read_claim(claim.path)))

    try:
        with claim.kept_fresh():
            res = rgbd_vid_to_pcd(data_folder, task_id, episode, episode, robot_camera_names, downsample_ratio,
                                  pcd_num_points=pcd_num_points, out_dir=out_dir, claim=claim, **kwargs)
        return EpisodeResult(episode, "done", frames=res["frames"], seconds=res["seconds"], path=res["path"])
    except claims.ClaimLost:
        return left_to_other()
    except Exception as exc:  # this episode failed; the job goes on with the others
        if not claim.owned():  # a consequence of the takeover (its holder's sweep, say): not a failure
            return left_to_other()
        return EpisodeResult(episode, "failed", path=paths.out, error=f"{type(exc).__name__}: {exc}")
    finally:
        claim.release()


@atexit.register
def _remove_held_temps() -> None:
    # the temporary files whose removal an interrupt cut short (a third signal during cleanup):
    # nothing converts any more at exit (non-daemon threads are joined first)
    for path in claims.held_temps():
        with contextlib.suppress(OSError):
            os.remove(path)


def _sync(dev: torch.device):
    if dev.type == "cuda":
        torch.cuda.current_stream(dev).synchronize()
