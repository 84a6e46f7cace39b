"""The offline job as a user runs it on a GPU node: ``warp-obs pcd`` over a task of many
episodes, one at a time (``--episodes-per-gpu 1``) against several at once (``auto``, K), beside
the seed's path on one of the same episodes.

The task is one synthetic episode copied under ``--episodes`` ids (``copy_episode``: writing
each would take a minute). Each run is the CLI in a fresh process into an empty output folder,
so its frames/s (the summary's: every frame over the run's wall time, the workers' start-up,
CUDA contexts and Warp's module loads included) is what a job of that many episodes gets. Warp's
kernels are compiled into its cache first, untimed: a node's first job pays that once, and the
first row alone would carry it. A failed run names its exit status, first failed episode and
summary, its output kept in ``<out>-<decoder>-<processes>.log``.

    python -m warp_obs.bench.cli_workers [--frames 1000] [--episodes 16] [--at-once 1 auto 8]
        [--decoder cpu mixed nvdec] [--nvdec-processes 1 2] [--device cuda] [--data DIR [--source-episode ID]]
        [--detail 0.3 --preset default] [--no-reference] [--record [PATH]]

``--detail``/``--preset``: the look of the episode it writes (bench/e2e.py); with
``--source-episode`` give those of the episode copied, which its records then name.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from typing import Union

import torch

from warp_obs.cli import _at_once  # the CLI's own --nvdec-processes check

from . import reference as ref
from .common import EngineLoad, add_episode_args, add_record_arg, best_device, card, episode_style, record, record_path

FIRST = 100
SUMMARY = re.compile(r"summary: (\d+) done.*?; (\d+) frames in ([\d.]+) s \(([\d.]+) frames/s")


def run_cli(folder: str, episodes, device: str, at_once: str, out: str, decoder: str = "cpu",
            nvdec_processes: Union[int, str] = "auto") -> dict:
    """One ``warp-obs pcd`` run; its summary's figures (or ``error``)."""
    shutil.rmtree(out, ignore_errors=True)
    cmd = [sys.executable, "-m", "warp_obs.cli", "pcd", "--data", folder, "--task", "0", "--out", out,
           "--episodes", *map(str, episodes), "--device", device, "--episodes-per-gpu", at_once,
           "--decoder", decoder, "--nvdec-processes", str(nvdec_processes), "--quiet"]
    t0 = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    text = p.stdout + p.stderr
    m = SUMMARY.search(text)
    if p.returncode or not m:
        # what failed, not the last line (a warning at exit): the exit status (a signal: the
        # process crashed), the first episode's failure, the summary; the whole output kept
        log = f"{out.rstrip(os.sep)}-{decoder}-{nvdec_processes}.log"
        with open(log, "w") as f:
            f.write(text)
        status = f"killed by signal {-p.returncode}" if p.returncode < 0 else f"exit {p.returncode}"
        first = next((line.strip() for line in text.splitlines() if ": FAILED: " in line), None)
        parts = [status, *([first] if first else []), *([m.group(0)] if m else []), f"output in {log}"]
        return dict(error=["; ".join(parts)])
    return dict(done=int(m.group(1)), frames=int(m.group(2)), seconds=float(m.group(3)),
                rate=float(m.group(4)), wall=wall)


def main(argv=None) -> list:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--frames", type=int, default=1000, help="frames of the episode")
    p.add_argument("--episodes", type=int, default=16, help="episodes of the task (copies of one)")
    p.add_argument("--at-once", nargs="+", default=["1", "auto", "8"], help="--episodes-per-gpu values")
    p.add_argument("--decoder", nargs="+", default=["cpu"], choices=["cpu", "nvdec", "mixed"],
                   help="each --at-once value under each decoder (nvdec: a GPU's episodes in threads of "
                        "--nvdec-processes processes; "
                        "mixed: and CPU workers beside it)")
    p.add_argument("--nvdec-processes", nargs="+", default=["auto"], type=_at_once,
                   help="--nvdec-processes values, each under nvdec and mixed (a GPU's NVDEC episodes in N processes)")
    p.add_argument("--device", default=None)
    p.add_argument("--data", default=None, help="reuse (or create) the task in this folder")
    p.add_argument("--source-episode", type=int, default=None,
                   help="copy this episode of --data (e.g. 10, the episode bench/e2e.py writes) instead of writing one")
    p.add_argument("--no-reference", action="store_true", help="skip the seed's path")
    add_episode_args(p)
    add_record_arg(p)
    a = p.parse_args(argv)
    from warp_obs.behavior.layout import EpisodePaths
    from warp_obs.behavior.offline import parquet_rows
    from warp_obs.behavior.workers import episodes_at_once, nvdec_processes_for
    from warp_obs.demo.synthetic import copy_episode, write_episode

    dev = torch.device(a.device) if a.device else best_device()
    name = card(dev)
    folder = a.data or tempfile.mkdtemp(prefix="warp-obs-cli-")
    ids = list(range(FIRST, FIRST + a.episodes))
    if a.source_episode is not None:
        copy_episode(folder, a.source_episode, [FIRST])
    elif not os.path.exists(EpisodePaths.of(folder, 0, FIRST).parquet):
        t0 = time.perf_counter()
        write_episode(folder, frames=a.frames, episode_id=FIRST, device="cuda:0" if dev.type == "cuda" else "cpu",
                      **episode_style(a))
        print(f"wrote a {a.frames}-frame synthetic episode in {time.perf_counter() - t0:.1f} s", flush=True)
    copy_episode(folder, FIRST, ids[1:])
    frames = parquet_rows(EpisodePaths.of(folder, 0, FIRST).parquet)
    auto = episodes_at_once("auto", dev)
    print(f"device {dev} ({name}), {os.cpu_count()} CPUs; {a.episodes} episodes of {frames} frames; "
          f"auto = {auto} at once (CPU decoding)", flush=True)
    if dev.type == "cuda":
        # Warp's kernels compiled into its on-disk cache here, untimed: the node's first job would
        # otherwise pay it in the first row alone (every later job loads them from the cache)
        from warp_obs import warmup

        print(f"kernel modules loaded (compiled where the cache had none) in {warmup(str(dev)):.1f} s", flush=True)
    t_ref = None
    if not a.no_reference:
        t0 = time.perf_counter()
        ref.rgbd_vid_to_pcd(folder, 0, FIRST, FIRST, os.path.join(folder, "seed_reference.hdf5"), device=str(dev))
        t_ref = time.perf_counter() - t0
        print(f"seed path, one episode: {frames / t_ref:.1f} frames/s ({t_ref:.1f} s)", flush=True)
    lines, base = [], None
    runs = [(d, k, n) for d in a.decoder for k in a.at_once for n in (a.nvdec_processes if d != "cpu" else ["auto"])]
    for decoder, k, n in runs:
        with EngineLoad() as load:
            r = run_cli(folder, ids, str(dev), k, os.path.join(folder, f"out-{k}"), decoder, n)
        cores = load.cpus_busy
        if "error" in r:
            line = (f"warp-obs pcd --episodes-per-gpu {k}, decoder {decoder}, --nvdec-processes {n}: "
                    f"FAILED ({r['error'][0]})")
        else:
            base = base or r["rate"]
            vs_seed = f", {r['rate'] * t_ref / frames:.1f}x the seed path" if t_ref else ""
            auto_k = episodes_at_once("auto", dev, decoder=decoder)
            label = f"{k} (= {auto_k})" if k == "auto" else k
            # the processes the job ran: the CLI's --device puts it on one GPU, at most one episode each
            at_once = min(auto_k if k == "auto" else int(k), a.episodes)
            n = min(nvdec_processes_for(n, decoder, at_once), at_once)
            procs = f", {n} NVDEC processes" if decoder != "cpu" and n != 1 else ""
            line = (f"warp-obs pcd --episodes-per-gpu {label}, decoder {decoder}{procs}: {r['rate']:.1f} frames/s "
                    f"({r['done']} episodes, {r['frames']} frames in {r['seconds']:.1f} s; the command "
                    f"{r['wall']:.1f} s), {r['rate'] / base:.2f}x the first row{vs_seed}; {cores:.1f} CPUs busy"
                    f"{'; ' + load.text() if dev.type == 'cuda' else ''} | {dev} ({name})")
            if a.record is not None:
                # a copied episode's style is its own, not this command's --detail / --preset
                style = (dict(source_episode=a.source_episode) if a.source_episode is not None
                         else dict(detail=a.detail, preset=a.preset))
                params = dict(episodes=a.episodes, frames=frames, workers=auto_k if k == "auto" else int(k),
                              decoder=decoder, **style)
                if decoder != "cpu" and n != 1:
                    params["nvdec_processes"] = n
                record("cli workers", params, frames / t_ref if t_ref else None, r["rate"], unit="frames/s",
                       path=record_path(a.record), reference_name="the seed's path, one episode" if t_ref else None,
                       device=dev, extra=dict(cpus_busy=cores, **(load.summary() or {})))
        print(line, flush=True)
        lines.append(line)
    return lines


if __name__ == "__main__":
    main()
