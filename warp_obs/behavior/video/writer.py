"""Video writers with BEHAVIOR's encodings (PyAV).

How BEHAVIOR encodes: rgb libx265 yuv420p; depth libx265 yuv420p10le lossless fed
log-quantized uint16 as gray16le; seg_instance_id libx265 yuv420p fed palette colours as rgb24.
A writer is ``create_video_writer``'s (container, stream), fed by ``write_video`` and ended by
``close_video_writer`` (the encoder's last packets, then the file's index).
"""

from __future__ import annotations

import os
from typing import Optional, Tuple, Union

import av
import numpy as np
import torch

from ...constants import DEPTH_BITS, DEPTH_SHIFT, MAX_DEPTH, MIN_DEPTH
from ...depth import quantize_depth
from ...segmentation import generate_yuv_palette


def create_video_writer(fpath: str, resolution: Tuple[int, int], codec_name: str = "libx264", rate: int = 30,
                        pix_fmt: str = "yuv420p", stream_options: Optional[dict] = None,
                        context_options: Optional[dict] = None) -> Tuple[av.container.OutputContainer, av.VideoStream]:
    """Open a PyAV container and video stream to write to.

    Parameters
    ----------
    fpath : str, ending in .mp4 or .mkv
    resolution : (height, width)
    codec_name, rate, pix_fmt : encoder, frame rate and pixel format
    stream_options, context_options : dict, optional
        Stream options (e.g. ``{"x265-params": "log-level=none"}``) and codec-context options.

    Returns
    -------
    (av.container.OutputContainer, av.video.stream.VideoStream)
    """
    fpath = os.fspath(fpath)
    if not (fpath.endswith(".mp4") or fpath.endswith(".mkv")):
        raise ValueError(f"fpath: video writer path must end with .mp4 or .mkv, got {fpath!r}")
    height, width = _check_resolution(resolution)
    # checked before the file is created: a writer that cannot encode leaves nothing on disk
    try:
        encoder = av.codec.Codec(codec_name, "w").name
    except Exception as exc:  # av's UnknownCodecError; a name that is no string
        raise ValueError(f"codec_name: no encoder {codec_name!r} in this FFmpeg ({exc})") from None
    try:
        fmt = av.VideoFormat(pix_fmt)
    except Exception as exc:
        raise ValueError(f"pix_fmt: unknown pixel format {pix_fmt!r} ({exc})") from None
    if encoder in _WHOLE_CHROMA_ENCODERS:
        # the encoder refuses a size its chroma planes do not divide (4:2:0: even sizes), with a
        # bare FFmpeg error at the first frame
        step = (_chroma_step(fmt.chroma_height), _chroma_step(fmt.chroma_width))
        if height % step[0] or width % step[1]:
            raise ValueError(f"resolution: {encoder} with {pix_fmt} needs a height divisible by {step[0]} and a width "
                             f"divisible by {step[1]}, got (height, width) = ({height}, {width})")
    container = av.open(fpath, mode="w")
    stream = container.add_stream(codec_name, rate=rate)
    stream.height, stream.width = height, width
    stream.pix_fmt = pix_fmt
    if stream_options is not None:
        stream.options = stream_options
    if context_options is not None:
        stream.codec_context.options = context_options
    return container, stream


# encoders whose frame sizes must be whole multiples of their pixel format's chroma subsampling
_WHOLE_CHROMA_ENCODERS = ("libx264", "libx264rgb", "libx265")


def _chroma_step(chroma_size) -> int:
    """How many luma samples a chroma sample covers along one axis (2 for 4:2:0's both axes):
    ``chroma_size`` is the format's ``chroma_width`` or ``chroma_height``."""
    chroma = chroma_size(64)
    return 64 // chroma if chroma else 1


def _check_resolution(resolution) -> Tuple[int, int]:
    try:
        height, width = (int(v) for v in resolution)
        valid = (height, width) == tuple(resolution) and height > 0 and width > 0
    except (TypeError, ValueError, OverflowError):
        valid = False
    if not valid:
        raise ValueError(f"resolution: expected (height, width), two positive integers, got {resolution!r}")
    return height, width


def close_video_writer(video_writer: tuple) -> None:
    """Finish a writer of ``create_video_writer``: encode the frames the encoder still holds,
    write them, and close the file (closed even when that fails).

    libx265 leaves the decode timestamps of a stream too short for its B-frame delay estimate
    (two frames) uninitialised, at random: MP4's muxer then refuses the packet ("Not yet
    implemented in FFmpeg") or writes a garbage edit list. Such a stream is not reordered, so a
    packet whose decode time is impossible is given its display time (``_valid_dts``)."""
    container, stream = video_writer
    try:
        for packet in stream.encode():
            _mux(container, packet)
    finally:
        container.close()


# x265 reorders at most 16 B-frames: at any frame rate above 1/s a decode time a minute before
# the display time is no reordering
_MAX_REORDER_S = 60.0


def _valid_dts(packet) -> None:
    """Give a packet with an impossible decode timestamp (after its display time, or further
    before it than any reordering) its display time."""
    pts, dts = packet.pts, packet.dts
    if pts is None or dts is None or packet.time_base is None:
        return
    if dts > pts or (pts - dts) * packet.time_base > _MAX_REORDER_S:
        packet.dts = pts


def _mux(container, packet) -> None:
    _valid_dts(packet)
    container.mux(packet)


def _numpy(obs) -> np.ndarray:
    return obs.detach().cpu().numpy() if isinstance(obs, torch.Tensor) else np.asarray(obs)


def _encode(container, stream, frames: np.ndarray, fmt: str):
    for frame in frames:
        for packet in stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format=fmt)):
            _mux(container, packet)


def write_video(obs: Union[np.ndarray, torch.Tensor], video_writer: tuple, mode: str = "rgb",
                batch_size: Optional[int] = None, **kwargs) -> None:
    """Encode frames into an open writer (``create_video_writer``); the caller ends it with
    ``close_video_writer``. Frames of another size than the writer's raise ValueError (PyAV
    would scale them to the writer's size).

    Parameters
    ----------
    obs : (T, H, W, C) uint8 rgb | (T, H, W) float depth in metres | (T, H, W) int instance ids
        numpy or torch.
    video_writer : (container, stream)
    mode : "rgb", "depth" / "depth_linear" (log-quantized with ``bits``, default 14, fed as
        gray16le), "seg" (``seg_ids=``: the ids whose palette colours are written as rgb24) or
        "bbox" (rgb with ``bbox=``, ``instance_mapping=``, ``task_relevant_objects=`` overlays).
    batch_size : int, optional; frames converted per chunk.
    """
    container, stream = video_writer
    T = len(obs)
    frame = tuple(np.shape(obs[0])) if T else None
    if T and frame[:2] != (stream.height, stream.width):
        raise ValueError(f"obs: expected frames of the writer's size (height, width) = ({stream.height}, "
                         f"{stream.width}), got frames of shape {frame}")
    batch_size = batch_size or max(T, 1)
    if mode == "rgb":
        for i in range(0, T, batch_size):
            _encode(container, stream, _numpy(obs[i:i + batch_size])[..., :3], "rgb24")
    elif mode in ("depth", "depth_linear"):
        bits = kwargs.get("bits", DEPTH_BITS)
        for i in range(0, T, batch_size):
            q = quantize_depth(_numpy(obs[i:i + batch_size]), kwargs.get("min_depth", MIN_DEPTH),
                               kwargs.get("max_depth", MAX_DEPTH), kwargs.get("shift", DEPTH_SHIFT), bits)
            _encode(container, stream, q, "gray16le")
    elif mode == "seg":
        if "seg_ids" not in kwargs:
            raise ValueError("write_video: mode 'seg' needs seg_ids= (the ids in palette order)")
        seg_ids = _numpy(kwargs["seg_ids"]).astype(np.int64).reshape(-1)
        palette = generate_yuv_palette(len(seg_ids))
        to_index = np.full(int(seg_ids.max()) + 1, -1, dtype=np.int64)
        to_index[seg_ids] = np.arange(len(seg_ids))
        for i in range(0, T, batch_size):
            ids = _numpy(obs[i:i + batch_size]).astype(np.int64)
            if ids.min() < 0 or ids.max() >= len(to_index) or (to_index[ids] < 0).any():
                raise ValueError("obs: seg frames hold ids that are not in seg_ids")
            _encode(container, stream, palette[to_index[ids]], "rgb24")
    elif mode == "bbox":
        from ...viz import overlay_bboxes_with_names

        for key in ("bbox", "instance_mapping", "task_relevant_objects"):
            if key not in kwargs:
                raise ValueError(f"write_video: mode 'bbox' needs {key}=")
        for i in range(0, T, batch_size):
            frames = _numpy(obs[i:i + batch_size])
            drawn = [overlay_bboxes_with_names(f, kwargs["bbox"][i + j], kwargs["instance_mapping"],
                                               kwargs["task_relevant_objects"]) for j, f in enumerate(frames)]
            _encode(container, stream, np.stack(drawn)[..., :3], "rgb24")
    else:
        raise ValueError(f"mode: unsupported video mode {mode!r} (rgb, depth, depth_linear, seg, bbox)")

