"""warp-obs view: one frame's cloud as a self-contained interactive page, checked in a real
headless browser (Chromium with SwiftShader's software WebGL) by its screenshot."""

import os
import shutil
import struct
import subprocess
import sys
import zlib
from html.parser import HTMLParser

import h5py
import numpy as np
import pytest

import warp_obs as wo
from warp_obs import view
from warp_obs.cli import main

BOX = (-0.2, 1.0, -1.0, 1.0, -0.2, 1.5)


def _chromium():
    return next((p for p in map(shutil.which, ("chromium", "chromium-browser", "google-chrome")) if p), None)


def read_png(path):
    """An 8-bit RGB or RGBA PNG (Chromium's screenshots) -> (H, W, 3) uint8; no imaging library."""
    with open(path, "rb") as f:
        data = f.read()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", f"{path}: not a PNG"
    pos, idat = 8, []
    while pos < len(data):
        n, tag = struct.unpack(">I4s", data[pos:pos + 8])
        body = data[pos + 8:pos + 8 + n]
        pos += 12 + n
        if tag == b"IHDR":
            W, H, depth, ctype, _, _, interlace = struct.unpack(">IIBBBBB", body)
            assert depth == 8 and ctype in (2, 6) and interlace == 0, (depth, ctype, interlace)
        elif tag == b"IDAT":
            idat.append(body)
    ch = 3 if ctype == 2 else 4
    stride = W * ch
    raw = zlib.decompress(b"".join(idat))
    out = np.zeros((H, stride), np.uint8)
    prev = bytes(stride)
    for y in range(H):
        kind, line = raw[y * (stride + 1)], raw[y * (stride + 1) + 1:(y + 1) * (stride + 1)]
        if kind == 0:  # None
            cur = line
        elif kind == 1:  # Sub: a running sum along the row, per channel
            cur = (np.frombuffer(line, np.uint8).reshape(W, ch).astype(np.int64).cumsum(0) & 255).astype(np.uint8)
            cur = cur.tobytes()
        elif kind == 2:  # Up
            cur = ((np.frombuffer(line, np.uint8).astype(np.uint16) + np.frombuffer(prev, np.uint8)) & 255)
            cur = cur.astype(np.uint8).tobytes()
        else:  # Average, Paeth: each byte depends on the one decoded before it
            c = bytearray(line)
            for x in range(stride):
                a = c[x - ch] if x >= ch else 0
                b = prev[x]
                if kind == 3:
                    p = (a + b) >> 1
                else:
                    d = prev[x - ch] if x >= ch else 0
                    pa, pb, pc = abs(b - d), abs(a - d), abs(a + b - 2 * d)
                    p = a if pa <= pb and pa <= pc else b if pb <= pc else d
                c[x] = (c[x] + p) & 255
            cur = bytes(c)
        out[y] = np.frombuffer(cur, np.uint8)
        prev = cur
    return out.reshape(H, W, ch)[..., :3]


def _screenshot(html, png, tmp_path):
    # SwiftShader: WebGL in software, no GPU or display; a profile of its own, so parallel tests
    # do not share one
    cmd = [_chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--use-gl=angle", "--use-angle=swiftshader",
           "--enable-unsafe-swiftshader", "--no-first-run", "--hide-scrollbars", "--window-size=1000,800",
           f"--user-data-dir={tmp_path / 'chromium-profile'}", "--virtual-time-budget=10000",
           f"--screenshot={png}", f"file://{html}"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=120, stdin=subprocess.DEVNULL)
    assert r.returncode == 0 and os.path.isfile(png), (r.returncode, r.stderr[-3000:])
    return read_png(png).astype(np.int64)


def _write(path, frames, attrs=None, episode=3):
    with h5py.File(path, "w") as f:
        d = f.create_dataset(f"data/demo_{episode}/robot_r1::fused_pcd", data=np.asarray(frames, np.float32))
        for k, v in (attrs or {}).items():
            d.attrs[k] = v
    return str(path)


@pytest.mark.skipif(_chromium() is None, reason="no chromium binary (apt-get install chromium)")
def test_view_shows_the_cloud_in_a_browser(task, tmp_path, capsys):
    res = wo.rgbd_vid_to_pcd(task, 0, 10, 10, device="cpu", out_dir=str(tmp_path / "out"), progress=False, seed=0)
    html = str(tmp_path / "frame1.html")
    assert main(["view", res["path"], "--frame", "1", "--out", html]) == 0
    line = capsys.readouterr().out.strip()
    with h5py.File(res["path"], "r") as f:
        cloud = f["data/demo_10/robot_r1::fused_pcd"][1]
    drawn = cloud[np.any(cloud != 0, axis=1)]
    assert line == (f"wrote {html}: frame 1 of 3, {len(drawn)} of 4096 points drawn, {4096 - len(drawn)} zero rows "
                    f"(outside the crop box) not drawn; the crop box from the file's pcd_range")
    # plotly.js inlined: no script, style or image comes from elsewhere, the page opens offline
    outside = []

    class Tags(HTMLParser):
        def handle_starttag(self, tag, attrs):
            outside.extend((tag, k, v) for k, v in attrs if k in ("src", "href"))

    tags = Tags()
    tags.feed(open(html, encoding="utf-8").read())
    assert outside == [], outside

    img = _screenshot(html, str(tmp_path / "shot.png"), tmp_path)
    flat = img.reshape(-1, 3)
    background = np.all(flat == 255, axis=1)
    assert (~background).mean() > 0.02, "a blank page"
    # the points: coloured pixels (the page's own are white, greys and the text's dark blue)
    # in the cloud's colours
    coloured = flat[(flat.max(1) - flat.min(1) > 40) & (flat.min(1) < 235)]
    colours = np.unique(np.rint(drawn[:, :3] * 255).astype(np.int64), axis=0)
    near = np.array([np.abs(colours - p).max(1).min() <= 12 for p in coloured[::7]])
    assert len(coloured) > 3000 and near.mean() > 0.75, (len(coloured), near.mean())
    # the table's brown (most of the cloud) and the apple's red among them
    brown = np.abs(coloured - np.median(colours[colours[:, 0] > colours[:, 2] + 40], axis=0)).max(1) < 40
    red = (coloured[:, 0] > 110) & (coloured[:, 1] < 50) & (coloured[:, 2] < 50)
    assert brown.sum() > 1000 and red.sum() > 20, (brown.sum(), red.sum())


def test_figure_leaves_out_zero_rows_and_draws_the_box(tmp_path):
    pts = np.array([[1, 0, 0, 0.1, 0.2, 0.3], [0, 1, 0, 0.4, -0.5, 0.6], [0, 0, 1, 0.9, 0.0, 1.2]], np.float32)
    frame = np.concatenate([pts[:1], np.zeros((4, 6)), pts[1:], np.zeros((2, 6))])
    path = _write(tmp_path / "c.hdf5", [np.zeros_like(frame), frame], {"pcd_range": np.array(BOX)})
    fig = view.figure(view.read_frame(path, 1))
    points, box = fig.data
    assert np.allclose(points.x, pts[:, 3]) and np.allclose(points.y, pts[:, 4]) and np.allclose(points.z, pts[:, 5])
    assert list(points.marker.color) == ["rgb(255,0,0)", "rgb(0,255,0)", "rgb(0,0,255)"]
    assert box.name == "crop box (pcd_range)"
    xs = [v for v in box.x if v is not None]
    assert len(xs) == 24, "12 edges"
    assert (min(xs), max(xs), min(v for v in box.y if v is not None), max(v for v in box.y if v is not None),
            min(v for v in box.z if v is not None), max(v for v in box.z if v is not None)) == BOX
    # no attribute: the cloud's bounds
    path = _write(tmp_path / "b.hdf5", [frame])
    points, box = view.figure(view.read_frame(path, 0)).data
    assert box.name == "cloud bounds"
    assert (min(v for v in box.x if v is not None), max(v for v in box.x if v is not None)) == pytest.approx((0.1, 0.9))
    # a frame of zero rows only: nothing drawn, no box to draw
    path = _write(tmp_path / "z.hdf5", [np.zeros((5, 6))])
    (points,) = view.figure(view.read_frame(path, 0)).data
    assert len(points.x) == 0


def test_non_finite_rows_are_counted(tmp_path, capsys):
    frame = np.array([[0.5, 0.5, 0.5, 0, 0, 0.1], [np.nan, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0]], np.float32)
    path = _write(tmp_path / "n.hdf5", [frame])
    out = str(tmp_path / "n.html")
    assert main(["view", path, "--out", out]) == 0
    assert capsys.readouterr().out.strip() == (
        f"wrote {out}: frame 0 of 1, 1 of 3 points drawn, 1 zero rows (outside the crop box) and 1 non-finite rows "
        f"not drawn; the cloud's bounds as the box (the file has no pcd_range attribute)")


def test_default_out_is_in_the_current_folder(tmp_path, capsys, monkeypatch):
    path = _write(tmp_path / "episode_00000003.hdf5", [np.ones((2, 6)) * 0.5] * 3)
    run = tmp_path / "run"
    run.mkdir()
    monkeypatch.chdir(run)
    assert main(["view", path, "--frame", "2"]) == 0
    assert os.listdir(run) == ["episode_00000003.frame2.html"]
    assert capsys.readouterr().out.startswith(f"wrote {run / 'episode_00000003.frame2.html'}: frame 2 of 3,")


@pytest.mark.parametrize("case", ["missing", "not hdf5", "no dataset", "frame", "episode", "out folder", "rgb 0..255",
                                  "several"])
def test_errors_are_one_line_exit_2(tmp_path, capsys, case):
    good = _write(tmp_path / "g.hdf5", [np.full((4, 6), 0.5)] * 3)
    out = tmp_path / "o.html"
    t = str(tmp_path)
    argv, expected = {
        "missing": ([f"{t}/nope.hdf5"], f"{t}/nope.hdf5: no such file"),
        "not hdf5": ([f"{t}/g.txt"], f"{t}/g.txt: not a readable HDF5 file"),
        "no dataset": ([f"{t}/e.hdf5"], f"{t}/e.hdf5: no data/demo_<episode>/robot_r1::fused_pcd dataset"),
        "frame": ([good, "--frame", "3"], f"--frame 3: {good} holds 3 frames (0..2)"),
        "episode": ([good, "--episode", "4"], f"--episode 4: {good} holds only episode(s) 3"),
        "out folder": ([good, "--out", f"{t}/no/o.html"], f"--out {t}/no/o.html: no folder {t}/no"),
        "rgb 0..255": ([f"{t}/255.hdf5"], f"{t}/255.hdf5: data/demo_3/robot_r1::fused_pcd frame 0 has rgb values "
                                          f"in [0, 200], expected 0..1"),
        "several": ([f"{t}/two.hdf5"], f"{t}/two.hdf5: holds episodes 1, 2: name one (--episode)"),
    }[case]
    (tmp_path / "g.txt").write_text("not HDF5")
    with h5py.File(tmp_path / "e.hdf5", "w") as f:
        f.create_dataset("data/demo_3/other", data=np.zeros((1, 2, 6)))
    _write(tmp_path / "255.hdf5", [[[200, 0, 0, 0.1, 0.1, 0.1]]])
    with h5py.File(tmp_path / "two.hdf5", "w") as f:
        for e in (1, 2):
            f.create_dataset(f"data/demo_{e}/robot_r1::fused_pcd", data=np.zeros((1, 2, 6), np.float32))
    before = sorted(os.listdir(tmp_path))
    if "--out" not in argv:
        argv += ["--out", str(out)]
    assert main(["view", *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"warp-obs: error: {expected}") and err.count("\n") == 1, err
    assert sorted(os.listdir(tmp_path)) == before, "nothing written"


def test_view_needs_neither_torch_nor_warp(tmp_path):
    path = _write(tmp_path / "c.hdf5", [np.full((4, 6), 0.5)])
    code = (f"import sys, warp_obs.cli as c; assert c.main(['view', {path!r}, '--out', {str(tmp_path / 'c.html')!r}]) "
            f"== 0; print([m for m in ('torch', 'warp', 'pandas') if m in sys.modules])")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip().splitlines()[-1] == "[]"


def test_without_plotly_one_line_says_what_to_install(tmp_path):
    path = _write(tmp_path / "c.hdf5", [np.full((4, 6), 0.5)])
    code = (f"import sys; sys.modules['plotly'] = None; import warp_obs.cli as c; "
            f"sys.exit(c.main(['view', {path!r}, '--out', {str(tmp_path / 'c.html')!r}]))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 2 and r.stderr == "warp-obs: error: warp-obs view needs plotly: pip install " \
                                             "'warp-obs[view]'\n", r.stderr[-2000:]
    assert not (tmp_path / "c.html").exists()
