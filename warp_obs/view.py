"""``warp-obs view``: one frame of an episode's fused cloud as a self-contained interactive 3D
page (plotly, its JavaScript inlined: the file opens offline in any browser with WebGL).

The points are drawn in their own colours (the cloud's rgb, 0..1), zero rows (the points the
crop left out) are not drawn, and the crop box is drawn from the file's ``pcd_range`` attribute
(the cloud's bounds for a file written without attributes). Needs the ``view`` extra
(``pip install 'warp-obs[view]'``, plotly).
"""

from __future__ import annotations

import html
import os
import re
import secrets
from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np

INSTALL_HINT = "warp-obs view needs plotly: pip install 'warp-obs[view]'"
_DEMO = re.compile(r"^demo_(\d+)$")
_DATASET = "robot_r1::fused_pcd"
BACKGROUND = "#ffffff"
BOX_COLOUR = "#202020"


class ArgumentError(ValueError):
    """A bad value of the argument ``arg`` (frame, episode, out: the command's options of the
    same names)."""

    def __init__(self, arg: str, value, message: str):
        self.arg = arg
        super().__init__(f"{arg} {value}: {message}")


@dataclass
class Frame:
    """One frame of a cloud file, and what the file says about it."""

    path: str
    dataset: str
    frame: int
    frames: int
    cloud: np.ndarray  # (N, 6) float32: r, g, b, x, y, z
    attrs: dict

    @property
    def drawn(self) -> np.ndarray:
        """The rows drawn: finite and not all zero (a zero row is a point outside the crop box)."""
        finite = np.isfinite(self.cloud).all(axis=1)
        return finite & np.any(self.cloud != 0, axis=1)


def read_frame(path: str, frame: int = 0, episode: Optional[int] = None) -> Frame:
    """Frame ``frame`` of ``data/demo_<episode>/robot_r1::fused_pcd`` in the HDF5 file ``path``
    (the file's only episode when ``episode`` is None). FileNotFoundError or ValueError with one
    line naming the file and what was expected."""
    import h5py

    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: no such file")
    if isinstance(frame, bool) or not isinstance(frame, (int, np.integer)):
        raise TypeError(f"frame: expected an integer, got {type(frame).__name__}")
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise ValueError(f"{path}: not a readable HDF5 file ({exc})") from None
    with f:
        data = f.get("data")
        demos = sorted((int(m.group(1)) for m in map(_DEMO.match, data.keys() if isinstance(data, h5py.Group) else ())
                        if m and isinstance(data[m.group(0)], h5py.Group)
                        and isinstance(data[m.group(0)].get(_DATASET), h5py.Dataset)))
        if not demos:
            raise ValueError(f"{path}: no data/demo_<episode>/{_DATASET} dataset (not a point-cloud file of "
                             f"rgbd_vid_to_pcd)")
        if episode is None:
            if len(demos) > 1:
                raise ValueError(f"{path}: holds episodes {', '.join(map(str, demos))}: name one (--episode)")
            episode = demos[0]
        elif episode not in demos:
            raise ArgumentError("episode", episode, f"{path} holds only episode(s) {', '.join(map(str, demos))}")
        name = f"data/demo_{episode}/{_DATASET}"
        d = f[name]
        if d.ndim != 3 or d.shape[2] != 6:
            raise ValueError(f"{path}: {name} has shape {d.shape}, expected (frames, points, 6)")
        frames = d.shape[0]
        if not 0 <= frame < frames:
            span = f" (0..{frames - 1})" if frames else ""
            raise ArgumentError("frame", frame, f"{path} holds {frames} frames{span}")
        cloud = np.asarray(d[int(frame)], dtype=np.float32)
        attrs = {k: v for k, v in d.attrs.items()}
    out = Frame(path, name, int(frame), frames, cloud, attrs)
    rgb = cloud[out.drawn, :3]
    if rgb.size and (rgb.min() < -1e-3 or rgb.max() > 1 + 1e-3):
        raise ValueError(f"{path}: {name} frame {frame} has rgb values in [{rgb.min():g}, {rgb.max():g}], expected "
                         f"0..1 (columns r, g, b, x, y, z)")
    return out


BOX_SOURCES = {  # where the drawn box comes from: the legend's label, the command's words
    "pcd_range": ("crop box (pcd_range)", "the crop box from the file's pcd_range"),
    "bounds": ("cloud bounds", "the cloud's bounds as the box (the file has no pcd_range attribute)"),
    None: ("", "no box (the file has no pcd_range attribute, the frame no points)"),
}


def crop_box(fr: Frame) -> Tuple[Optional[np.ndarray], Optional[str]]:
    """(x_min, x_max, y_min, y_max, z_min, z_max) to draw and where it comes from (a key of
    ``BOX_SOURCES``): the file's ``pcd_range``, else the drawn points' bounds, else None."""
    box = fr.attrs.get("pcd_range")
    if box is not None and np.shape(box) == (6,) and np.isfinite(box).all():
        return np.asarray(box, dtype=np.float64), "pcd_range"
    xyz = fr.cloud[fr.drawn, 3:]
    if not len(xyz):
        return None, None
    lo, hi = xyz.min(0), xyz.max(0)
    return np.stack([lo, hi], 1).reshape(6).astype(np.float64), "bounds"


def _box_edges(box: np.ndarray):
    """The 12 edges of the box as one polyline, edges separated by None."""
    x, y, z = box[0:2], box[2:4], box[4:6]
    corners = [(x[i], y[j], z[k]) for i in (0, 1) for j in (0, 1) for k in (0, 1)]
    xs, ys, zs = [], [], []
    for a in range(8):
        for b in range(a + 1, 8):
            if bin(a ^ b).count("1") == 1:  # corners that differ in one coordinate
                for p in (corners[a], corners[b], (None, None, None)):
                    xs.append(p[0]), ys.append(p[1]), zs.append(p[2])
    return xs, ys, zs


def _title(fr: Frame, n_drawn: int) -> str:
    a = fr.attrs
    what = os.path.basename(fr.path)
    if "task_id" in a and "episode_id" in a:
        what = f"task {int(a['task_id'])}, episode {int(a['episode_id'])}"
    how = ""
    if "sampling" in a:
        seed = f", seed {int(a['seed'])}" if "seed" in a else ""
        how = " (every point)" if a["sampling"] == "none" else f" ({a['sampling']} sampling{seed})"
    return f"{what}: frame {fr.frame} of {fr.frames}, {n_drawn} of {len(fr.cloud)} points{how}"


def figure(fr: Frame):
    """The plotly figure of a frame: its points in their colours and the crop box."""
    try:
        import plotly.graph_objects as go
    except ImportError:
        raise ImportError(INSTALL_HINT) from None
    pts = fr.cloud[fr.drawn]
    rgb = np.rint(np.clip(pts[:, :3], 0.0, 1.0) * 255).astype(np.int64)
    colours = [f"rgb({r},{g},{b})" for r, g, b in rgb.tolist()]
    traces = [go.Scatter3d(x=pts[:, 3], y=pts[:, 4], z=pts[:, 5], mode="markers", name="points",
                           marker=dict(size=1.5, color=colours, line=dict(width=0)),
                           hovertemplate="x %{x:.3f}, y %{y:.3f}, z %{z:.3f}<extra></extra>")]
    box, source = crop_box(fr)
    if box is not None:
        xs, ys, zs = _box_edges(box)
        traces.append(go.Scatter3d(x=xs, y=ys, z=zs, mode="lines", name=BOX_SOURCES[source][0], hoverinfo="skip",
                                   line=dict(color=BOX_COLOUR, width=3)))
    axis = dict(backgroundcolor=BACKGROUND, gridcolor="#e0e0e0", zerolinecolor="#c0c0c0", showbackground=True)
    fig = go.Figure(traces)
    fig.update_layout(
        title=dict(text=_title(fr, len(pts)), font=dict(size=14)), paper_bgcolor=BACKGROUND,
        margin=dict(l=0, r=0, t=40, b=0), legend=dict(x=0, y=1, yanchor="top"),
        scene=dict(aspectmode="data", xaxis=dict(title="x (m)", **axis), yaxis=dict(title="y (m)", **axis),
                   zaxis=dict(title="z (m)", **axis),
                   # from behind and above the robot (its base frame: x forward, z up)
                   camera=dict(eye=dict(x=-1.6, y=-0.7, z=1.1), up=dict(x=0, y=0, z=1))))
    return fig


def page(fig, name: str, frame: int) -> str:
    """The figure as a whole HTML page, plotly.js inlined, filling the browser's window."""
    body = fig.to_html(full_html=False, include_plotlyjs=True, default_width="100%", default_height="100vh",
                       config=dict(displaylogo=False, responsive=True))
    return ("<!DOCTYPE html>\n<html>\n<head>\n<meta charset=\"utf-8\">\n"
            f"<title>{html.escape(name)}, frame {int(frame)}</title>\n"
            "<style>html, body { margin: 0; height: 100%; overflow: hidden; }</style>\n"
            f"</head>\n<body>\n{body}\n</body>\n</html>\n")


def default_out(path: str, frame: int) -> str:
    """``<file name without .hdf5>.frame<N>.html`` in the current folder (the dataset may be
    read-only)."""
    stem = os.path.splitext(os.path.basename(path))[0]
    return f"{stem}.frame{int(frame)}.html"


def write_view(path: str, frame: int = 0, out: Optional[str] = None, episode: Optional[int] = None) -> dict:
    """Write the page of frame ``frame`` of ``path`` to ``out`` (default ``default_out``),
    whole or not at all (a temporary file renamed into place). Returns ``out`` (absolute),
    ``frame``, ``frames``, ``points``, ``drawn``, ``zero`` and ``non_finite`` (rows left out)
    and ``box`` (which box was drawn, in words)."""
    fr = read_frame(path, frame, episode)
    out = os.path.abspath(out if out is not None else default_out(path, frame))
    folder = os.path.dirname(out)
    if os.path.isdir(out):
        raise ArgumentError("out", out, "is a folder, expected an .html file name")
    if not os.path.isdir(folder):
        raise ArgumentError("out", out, f"no folder {folder}")
    fig = figure(fr)
    tmp = os.path.join(folder, f".{os.path.basename(out)}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
    try:
        # O_EXCL: a name of our own; the mode as the umask makes it, as for any new file
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    except OSError as exc:
        raise ArgumentError("out", out, f"cannot write in {folder} ({exc.strerror})") from None
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(page(fig, os.path.basename(path), frame))
        os.replace(tmp, out)
    except BaseException:
        try:
            os.remove(tmp)
        except FileNotFoundError:
            pass
        raise
    finite = np.isfinite(fr.cloud).all(axis=1)
    drawn = int(fr.drawn.sum())
    return dict(out=out, frame=fr.frame, frames=fr.frames, points=len(fr.cloud), drawn=drawn,
                zero=int((finite & ~np.any(fr.cloud != 0, axis=1)).sum()), non_finite=int((~finite).sum()),
                box=BOX_SOURCES[crop_box(fr)[1]][1])
