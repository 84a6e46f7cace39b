"""What the benchmarks share: timing (CUDA events after a warm-up on GPU), the card's name, the
line each prints, and the results record (``--record``). The synthetic R1Pro inputs are the
package's (``warp_obs.demo.obs``), re-exported here."""

from __future__ import annotations

import contextlib
import datetime
import json
import os
import pathlib
import shlex
import statistics
import subprocess
import sys
import time
from typing import Optional

import torch

from warp_obs.demo.obs import PCD_RANGE, r1pro_intrinsics, synthetic_r1pro_obs  # noqa: F401 (the benchmarks')


@contextlib.contextmanager
def setting(owner, name: str, value):
    """``owner.name = value`` for the block, restored after it (a module's knob, a class default)."""
    saved = getattr(owner, name)
    setattr(owner, name, value)
    try:
        yield saved
    finally:
        setattr(owner, name, saved)


def run_together(procs, ready, go, results, timeout_s: float) -> list:
    """Started worker processes that each put one item on ``ready`` once set up, wait for ``go``,
    then put one result on ``results``: released together, their results collected (in arrival
    order), and every process joined (killed if it hangs)."""
    try:
        for _ in procs:
            ready.get(timeout=timeout_s)
        go.set()
        return [results.get(timeout=timeout_s) for _ in procs]
    finally:
        for p in procs:
            p.join(timeout=30)
            if p.is_alive():
                p.kill()


def best_device() -> torch.device:
    return torch.device("cuda") if torch.cuda.is_available() else torch.device("cpu")


def timeit(fn, device: torch.device, repeats: int = 10, warmup: int = 2) -> float:
    """Median seconds per call; CUDA calls are timed with events after a warm-up."""
    for _ in range(warmup):
        fn()
    times = []
    if device.type == "cuda":
        torch.cuda.synchronize(device)
        for _ in range(repeats):
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            start.record()
            fn()
            end.record()
            end.synchronize()
            times.append(start.elapsed_time(end) / 1e3)
    else:
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t0)
    return statistics.median(times)


def back_to_back_time(fn, device: torch.device, calls: int = 10, repeats: int = 3) -> float:
    """Median seconds a call over ``repeats`` runs of ``calls`` calls issued back to back and timed
    as one (CUDA events around the run): a batch job's rate, where a call's host work overlaps
    the previous call's kernels; ``timeit`` synchronises after every call (a call's latency)."""
    fn()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    times = []
    for _ in range(repeats):
        if device.type == "cuda":
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            start.record()
            for _ in range(calls):
                fn()
            end.record()
            end.synchronize()
            times.append(start.elapsed_time(end) / 1e3 / calls)
        else:
            t0 = time.perf_counter()
            for _ in range(calls):
                fn()
            times.append((time.perf_counter() - t0) / calls)
    return statistics.median(times)


def graph_time(fn, device: torch.device, repeats: int = 10) -> float:
    """Median seconds per replay of ``fn`` captured in a CUDA graph (after an eager warm-up,
    which fills warp-obs's caches as a capture needs): the GPU's time without the call's host
    work, what a policy loop that replays its step gets."""
    fn()
    torch.cuda.synchronize(device)
    g = torch.cuda.CUDAGraph()
    with torch.cuda.graph(g):
        fn()
    return timeit(g.replay, device, repeats, warmup=1)


def device_name(dev: torch.device) -> str:
    """The device and its card, for a benchmark's line: "cuda (NVIDIA H100 80GB HBM3)"."""
    return f"{dev} ({card(dev)})"


# ---- results records: one JSON line a figure, appended to bench/results.jsonl ----------------

# where ``--record`` without a path appends: the checkout's results file (a wheel has none: the
# working directory's then, never a file inside site-packages)
RESULTS = pathlib.Path(__file__).resolve().with_name("results.jsonl")
UNITS = ("s", "frames/s", "MiB")
HIGHER_IS_BETTER = ("frames/s",)


def default_results_path() -> pathlib.Path:
    return RESULTS if RESULTS.exists() else pathlib.Path.cwd() / "warp-obs-results.jsonl"


def add_record_arg(p) -> None:
    """``--record [PATH]``: append the run's headline figures to PATH (bench/results.jsonl by
    default). Off unless given: a benchmark writes nothing into the checkout unless asked."""
    p.add_argument("--record", nargs="?", const="", default=None, metavar="PATH",
                   help="append the headline figures as JSON lines to PATH (default: bench/results.jsonl)")


def record_path(value: Optional[str]) -> Optional[pathlib.Path]:
    """``--record``'s value as a path: None (not recording), "" (the default file) or a path."""
    if value is None:
        return None
    return pathlib.Path(value) if value else default_results_path()


def cpu_model() -> str:
    """The CPU's model name (/proc/cpuinfo) and this machine's CPU count."""
    name = None
    with contextlib.suppress(OSError):
        for line in pathlib.Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                name = line.split(":", 1)[1].strip()
                break
    return f"{name or 'CPU'} ({os.cpu_count()} cores)"


def card(device: Optional[torch.device] = None) -> str:
    """What ran the figures: the GPU's name for a CUDA device, the CPU's model for a CPU device;
    with no device (a benchmark of host work, or of processes it starts), the first GPU where
    there is one, else the CPU."""
    if device is None:
        device = best_device()
    device = torch.device(device)
    return torch.cuda.get_device_name(device) if device.type == "cuda" else cpu_model()


def driver() -> Optional[str]:
    """The NVIDIA driver's version (nvidia-smi), None without one."""
    try:
        out = subprocess.run(["nvidia-smi", "--query-gpu=driver_version", "--format=csv,noheader"],
                             capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.SubprocessError):
        return None
    lines = out.stdout.strip().splitlines()
    return lines[0].strip() if out.returncode == 0 and lines else None


def commit() -> Optional[str]:
    """The checkout's commit (``git rev-parse --short HEAD``, "-dirty" after it where tracked
    files differ from it), else the installed package's version ("warp-obs 0.1.0"), else None."""
    root = pathlib.Path(__file__).resolve().parent.parent
    git = ["git", "-C", str(root)]
    try:
        # only a checkout's bench/ lies beside pyproject.toml (an installed copy lies in
        # site-packages/warp_obs, which some other repository may hold)
        out = subprocess.run([*git, "rev-parse", "--short", "HEAD"], capture_output=True, text=True, timeout=30) \
            if (root / "pyproject.toml").exists() else None
        if out is not None and out.returncode == 0 and out.stdout.strip():
            dirty = subprocess.run([*git, "diff", "--quiet", "HEAD"], capture_output=True, timeout=60).returncode
            return out.stdout.strip() + ("-dirty" if dirty == 1 else "")
    except (OSError, subprocess.SubprocessError):
        pass
    try:
        from importlib.metadata import version

        return f"warp-obs {version('warp-obs')}"
    except Exception:  # not installed: nothing names the code
        return None


def ratio(reference: Optional[float], warp_obs: float, unit: str = "s") -> Optional[float]:
    """How many times better warp-obs is: reference / warp-obs for a time or a size, warp-obs /
    reference for a rate; None without a reference."""
    if reference is None or not warp_obs or not reference:
        return None
    r = warp_obs / reference if unit in HIGHER_IS_BETTER else reference / warp_obs
    return float(f"{r:.4g}")


def command_line() -> str:
    """This process's command as typed: ``python -m warp_obs.bench.fused --device cuda``."""
    spec = getattr(sys.modules.get("__main__"), "__spec__", None)
    head = sys.argv[0] if sys.argv else ""
    if spec is not None and spec.name and spec.name != "__main__":
        words = ["python", "-m", spec.name.removesuffix(".__main__")]
    else:
        words = ["python", head] if head.endswith(".py") or head.startswith("-") else [os.path.basename(head)]
    return shlex.join(words + sys.argv[1:])


def _figure(v):
    return None if v is None else float(f"{v:.6g}")


def record(benchmark: str, params: dict, reference: Optional[float], warp_obs: float, *,
           path: Optional[pathlib.Path], unit: str = "s", reference_name: Optional[str] = None,
           extra: Optional[dict] = None, device: Optional[torch.device] = None,
           command: Optional[str] = None) -> dict:
    """One results record: date (UTC), commit, card, driver, the benchmark, its parameters, the
    reference's and warp-obs' figures in ``unit`` (seconds, frames/s or MiB), their ratio
    (``ratio``), other figures of the run in the same unit (``extra``) and the command. Appended
    to ``path`` as one JSON line; ``path`` None: returned only."""
    if unit not in UNITS:
        raise ValueError(f"unit: expected one of {', '.join(UNITS)}, got {unit!r}")
    gpu = torch.device(device).type == "cuda" if device is not None else torch.cuda.is_available()
    rec = {
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "commit": commit(),
        "card": card(device),
        "driver": driver() if gpu else None,
        "cpus": os.cpu_count(),
        "benchmark": benchmark,
        "parameters": params,
        "unit": unit,
        "reference_name": reference_name,
        "reference": _figure(reference),
        "warp_obs": _figure(warp_obs),
        "ratio": ratio(reference, warp_obs, unit),
        "extra": {k: _figure(v) for k, v in (extra or {}).items() if v is not None},
        "command": command if command is not None else command_line(),
    }
    if path is not None:
        path = pathlib.Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "a") as f:
            f.write(json.dumps(rec) + "\n")
        print(f"recorded {benchmark} in {path}", flush=True)
    return rec


def report(name: str, ref_s: float, ours_s: float, extra: str = "") -> str:
    line = (f"{name}: reference {ref_s * 1e3:.3f} ms, warp-obs {ours_s * 1e3:.3f} ms, "
            f"speed-up {ref_s / ours_s:.1f}x{extra}")
    print(line, flush=True)
    return line


def add_episode_args(p) -> None:
    """The synthetic episode's look, for benchmarks that write one: ``--detail`` (its surfaces'
    texture, 0 flat) and ``--preset`` (x265's; "default" is x265's own, which BEHAVIOR's videos use)."""
    p.add_argument("--detail", type=float, default=0.0,
                   help="texture amplitude of the synthetic episode's surfaces (0: flat colours)")
    p.add_argument("--preset", default="ultrafast", help='x265 preset of its videos ("default": x265\'s own)')


def episode_style(a) -> dict:
    """write_episode's keywords from ``add_episode_args``' arguments."""
    return dict(detail=a.detail, preset=None if a.preset == "default" else a.preset)


def _cpu_ticks() -> tuple:
    """(busy, total) jiffies of all the node's CPUs (/proc/stat)."""
    with open("/proc/stat") as f:
        vals = [int(v) for v in f.readline().split()[1:]]
    return sum(vals) - vals[3] - vals[4], sum(vals)


class EngineLoad:
    """What the node's engines and CPUs did while the block ran: ``nvidia-smi dmon`` sampling the
    GPU's utilisation (SMs, memory, encoders, decoders; % busy, once a second), ``summary()``
    each one's mean and peak (None where nvidia-smi is missing or gave nothing), and
    ``cpus_busy``, the node's CPUs busy on average (/proc/stat)."""

    COLUMNS = ("sm", "mem", "enc", "dec")

    def __enter__(self) -> "EngineLoad":
        self.rows = []
        self._ticks = _cpu_ticks()
        try:
            self._p = subprocess.Popen(["nvidia-smi", "dmon", "-s", "u", "-d", "1", "-i", "0"],
                                       stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        except OSError:
            self._p = None
        return self

    def __exit__(self, *exc):
        busy, total = (b - a for a, b in zip(self._ticks, _cpu_ticks()))
        self.cpus_busy = busy / max(1, total) * (os.cpu_count() or 1)
        if self._p is None:
            return None
        self._p.terminate()
        out = self._p.communicate(timeout=30)[0]
        head = None
        for line in out.splitlines():
            words = line.replace("#", " ").split()
            if line.startswith("#") and "sm" in words and head is None:
                head = words
            elif not line.startswith("#") and head and len(words) == len(head):
                row = {}
                for name in self.COLUMNS:
                    with contextlib.suppress(ValueError):
                        row[name] = float(words[head.index(name)])
                self.rows.append(row)
        return None

    def summary(self) -> Optional[dict]:
        if not self.rows:
            return None
        out = {}
        for name in self.COLUMNS:
            vals = [r[name] for r in self.rows if name in r]
            if vals:
                out[f"{name}_mean"] = sum(vals) / len(vals)
                out[f"{name}_max"] = max(vals)
        return out

    def text(self) -> str:
        s = self.summary()
        if not s:
            return "engine load: no nvidia-smi dmon samples"
        return (f"dmon ({len(self.rows)} s): decoders {s.get('dec_mean', 0):.0f}% busy (peak "
                f"{s.get('dec_max', 0):.0f}), SMs {s.get('sm_mean', 0):.0f}% (peak {s.get('sm_max', 0):.0f}), "
                f"memory {s.get('mem_mean', 0):.0f}%")
