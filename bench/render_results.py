"""The results records (bench/results.jsonl, one JSON line a figure, written by the benchmarks'
``--record``) rendered as docs/results.md (every benchmark, the newest record of each parameter
set and card) and as README.md's performance table (the headline benchmarks), between its
``<!-- results:begin -->`` and ``<!-- results:end -->`` lines. The same records give the same
files, byte for byte.

    python bench/render_results.py            # write docs/results.md and README.md's table
    python bench/render_results.py --check    # exit 1 where either is not what the records give
    python bench/render_results.py --table    # print README's table
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
from typing import Iterable, Optional

ROOT = pathlib.Path(__file__).resolve().parent.parent
BEGIN, END = "<!-- results:begin -->", "<!-- results:end -->"

# benchmark -> what it measures (docs/results.md's headings), in the order shown
BENCHMARKS = {
    "fuse+crop": "`process_fused_point_cloud` of R1Pro frames at 1/4 (three cameras, 61,200 points a frame)",
    "host overhead": "One call on one tiny frame: the host work a call costs (a policy step's fixed cost)",
    "random sampling": "`downsample_pcd(use_fps=False)`: seeded random sampling without replacement",
    "fps": "`farthest_point_sampling` of a batch of clouds (exact greedy FPS)",
    "online step": "One observation at 240 x 240 a camera fused, cropped and reduced by FPS: a policy's step",
    "fps small batch": "`farthest_point_sampling` of 1 or 8 fused frames",
    "instance_to_bbox": "`instance_to_bbox` of instance-id images",
    "instance_to_semantic": "`instance_to_semantic` of instance-id images",
    "e2e": "`rgbd_vid_to_pcd`: one synthetic episode's videos to fused clouds in HDF5",
    "cli workers": "`warp-obs pcd --episodes-per-gpu K` over a task of many episodes, start-up included",
    "e2e workers": "K worker processes converting an episode each at once on one GPU (bench/tools/e2e_workers.py)",
    "nvdec ceiling": "An episode's six videos decoded and dropped by K processes (PyAV's CUDA hwaccel, retired)",
    "decoders": "The job's decoders alone: many episodes at once, frames converted then dropped (bench/decoders.py)",
    "h5 write": "The offline job's HDF5 writer process alone (lzf chunks of 10 frames)",
    "gpu memory": "What one episode's conversion holds on the GPU (nvidia-smi: the process's share)",
    "ray job": "The offline job on a local Ray instance against the plain job",
}

# a headline's parameter that its records must not have
ABSENT = object()

# README's table, the headline benchmarks on GPUs: (label, benchmark, the parameters a record must have)
HEADLINE = [
    ("fuse + crop, 500 frames", "fuse+crop", {"frames": 500}),
    ("host work a call, 1 tiny frame", "host overhead", {"pcd_num_points": None}),
    ("random sampling, 500 x 61,200 -> 4,096", "random sampling", {"clouds": 500, "points": 61200}),
    ("FPS, 500 fused frames x 61,200 -> 4,096", "fps", {"clouds": 500, "cloud": "fused R1Pro frames"}),
    ("online step, 1 x 172,800 -> 4,096 by FPS", "online step", {"points": 172800}),
    ("one textured episode to HDF5", "e2e", {"detail": 0.3, "decoder": "cpu"}),
    # the job as `auto` runs it on a one-GPU node (NVDEC: two processes, workers.NVDEC_PROCESSES)
    # beside CPU decoding, recorded on one machine: an older row of one of them would compare hosts
    ("`warp-obs pcd`, 96 textured episodes, 8 at once", "cli workers", {"episodes": 96, "workers": 8,
                                                                        "decoder": "cpu"}),
    ("`warp-obs pcd`, 96 textured episodes, 8 at once", "cli workers", {"episodes": 96, "workers": 8,
                                                                        "decoder": "nvdec", "nvdec_processes": 2}),
    ("decoders alone, 8 textured episodes at once, one process", "decoders", {"at_once": 8, "processes": ABSENT}),
]

HIGHER_IS_BETTER = ("frames/s",)

# commits whose measured path was retired after (docs/design/): their records stay in
# docs/results.md and out of README's table, which shows what the kept code measured
RETIRED = {
    "981c6ae": "NVDEC plane addresses through the binding's GetPtrToPlane (docs/design/gpu-decoding.md)",
}


def load(path: pathlib.Path) -> list:
    """The records of a results file, in file order."""
    records = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError as exc:
            raise SystemExit(f"{path}:{n}: not a JSON record ({exc})") from exc
        missing = {"date", "card", "benchmark", "parameters", "unit", "warp_obs"} - set(rec)
        if missing:
            raise SystemExit(f"{path}:{n}: record without {', '.join(sorted(missing))}")
        records.append(rec)
    return records


def key(rec: dict) -> tuple:
    return rec["benchmark"], json.dumps(rec["parameters"], sort_keys=True), rec["card"]


def newest(records: Iterable[dict]) -> list:
    """The newest record of each (benchmark, parameters, card): the latest date, and of equal
    dates the later line."""
    best = {}
    for i, rec in enumerate(records):
        k = key(rec)
        if k not in best or (rec["date"], i) >= (best[k][0]["date"], best[k][1]):
            best[k] = (rec, i)
    return [rec for rec, _ in best.values()]


def _sortable(v) -> tuple:
    if v is None:
        return (0, 0, "")
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        return (1, v, "")
    return (2, 0, str(v))


def _order(rec: dict) -> tuple:
    names = list(BENCHMARKS)
    b = rec["benchmark"]
    where = names.index(b) if b in names else len(names)
    params = tuple((k, _sortable(v)) for k, v in sorted(rec["parameters"].items()))
    # GPUs before CPUs, then by name
    return where, b, not _gpu(rec), rec["card"], params


def figure(v: Optional[float], unit: str) -> str:
    """A figure as the tables print it: seconds as ms, rates and MiB with their unit."""
    if v is None:
        return "-"
    if unit == "s":
        ms = v * 1e3
        if ms >= 100:
            return f"{ms:,.1f} ms"
        text = f"{ms:.3f}".rstrip("0")
        return f"{text}0 ms" if text.endswith(".") else f"{text} ms"
    if unit == "frames/s":
        text = f"{v:,.1f}"
        return f"{text[:-2] if text.endswith('.0') else text} frames/s"
    return f"{v:,.0f} {unit}"


def ratio_text(r: Optional[float]) -> str:
    return "-" if r is None else f"{r:.{1 if r >= 1 else 2}f}x"


def params_text(params: dict) -> str:
    return ", ".join(f"{k}={'none' if v is None else v}" for k, v in params.items()) or "-"


def _cell(text: str) -> str:
    return text.replace("|", "\\|")


def _code(text: Optional[str]) -> str:
    return f"`{_cell(text)}`" if text else "-"


def _reference(rec: dict) -> str:
    if rec.get("reference") is None:
        return "-"
    name = rec.get("reference_name")
    value = figure(rec["reference"], rec["unit"])
    return f"{value} ({name})" if name else value


def _extra(rec: dict) -> str:
    extra = rec.get("extra") or {}
    return "; ".join(f"{k} {figure(v, rec['unit'])}" for k, v in extra.items()) or "-"


def render_docs(records: list) -> str:
    """docs/results.md: a table a benchmark, a row its newest record of each parameter set and card."""
    rows = sorted(newest(records), key=_order)
    out = ["# Results", "",
           "Generated by `python bench/render_results.py` from `bench/results.jsonl` (the newest record",
           "of each benchmark, parameter set and card); do not edit by hand. A record is what a",
           "benchmark's `--record` appends (bench/README.md): the reference and warp-obs run in the same",
           "process on the same inputs, checked to agree, then timed (on a GPU with CUDA events after a",
           "warm-up; a time is the median of a call). The ratio is how many times better warp-obs does:",
           "the reference's time (or memory) over warp-obs', warp-obs' rate over the reference's.",
           ""]
    current = None
    for rec in rows:
        if rec["benchmark"] != current:
            current = rec["benchmark"]
            what = BENCHMARKS.get(current)
            out += ["", f"## {current}", ""]
            if what:
                out += [what + ".", ""]
            out += ["| parameters | card | date | commit | reference | warp-obs | ratio | other figures | command |",
                    "|---|---|---|---|---|---|---|---|---|"]
        out.append("| " + " | ".join([
            _cell(params_text(rec["parameters"])), _cell(rec["card"]), rec["date"][:10],
            _code(rec.get("commit")), _cell(_reference(rec)), _cell(figure(rec["warp_obs"], rec["unit"])),
            ratio_text(rec.get("ratio")), _cell(_extra(rec)), _code(rec.get("command"))]) + " |")
    return "\n".join(out).replace("\n\n\n", "\n\n") + "\n"


def _matches(rec: dict, benchmark: str, params: dict) -> bool:
    have = rec["parameters"]
    return rec["benchmark"] == benchmark and all(k not in have if v is ABSENT else have.get(k, ABSENT) == v
                                                 for k, v in params.items())


def _kept(rec: dict) -> bool:
    commit = rec.get("commit") or ""
    return not any(commit.startswith(c) for c in RETIRED)


def _gpu(rec: dict) -> bool:
    return rec["card"].startswith("NVIDIA")


def render_table(records: list) -> str:
    """README.md's table: each headline benchmark's (and decoder's) newest record on a GPU of a
    commit not ``RETIRED``, one row each; docs/results.md has every card's."""
    rows = newest([r for r in records if _kept(r)])
    out = ["| benchmark | card | reference | warp-obs | ratio | command |", "|---|---|---|---|---|---|"]
    for label, benchmark, params in HEADLINE:
        latest = {}
        for rec in (r for r in rows if _matches(r, benchmark, params) and _gpu(r)):
            decoder = rec["parameters"].get("decoder")
            if decoder not in latest or rec["date"] > latest[decoder]["date"]:
                latest[decoder] = rec
        for rec in sorted(latest.values(), key=_order):
            decoder = rec["parameters"].get("decoder")
            name = f"{label}, decoder {decoder}" if decoder else label
            if rec["parameters"].get("nvdec_processes", 1) != 1:
                name += f", {rec['parameters']['nvdec_processes']} NVDEC processes"
            out.append("| " + " | ".join([
                name, _cell(rec["card"]), _cell(_reference(rec)), _cell(figure(rec["warp_obs"], rec["unit"])),
                ratio_text(rec.get("ratio")), _code(rec.get("command"))]) + " |")
    out += ["", "The newest GPU record of each (bench/results.jsonl); every benchmark, card and date: "
            "[docs/results.md](docs/results.md)."]
    return "\n".join(out) + "\n"


def with_table(readme: str, table: str) -> Optional[str]:
    """``readme`` with the text between its markers replaced by ``table``; None without markers."""
    start, end = readme.find(BEGIN), readme.find(END)
    if start < 0 or end < start:
        return None
    return readme[:start + len(BEGIN)] + "\n" + table + readme[end:]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--results", type=pathlib.Path, default=ROOT / "bench" / "results.jsonl")
    p.add_argument("--docs", type=pathlib.Path, default=ROOT / "docs" / "results.md")
    p.add_argument("--readme", type=pathlib.Path, default=ROOT / "README.md")
    p.add_argument("--check", action="store_true", help="write nothing; exit 1 where a file is stale")
    p.add_argument("--table", action="store_true", help="print README's table and write nothing")
    a = p.parse_args(argv)
    records = load(a.results)
    table = render_table(records)
    if a.table:
        sys.stdout.write(table)
        return 0
    docs = render_docs(records)
    readme = a.readme.read_text() if a.readme.exists() else ""
    new_readme = with_table(readme, table)
    if a.check:
        stale = []
        if not a.docs.exists() or a.docs.read_text() != docs:
            stale.append(f"{a.docs} is not what {a.results} gives")
        if new_readme is None:
            stale.append(f"{a.readme} has no {BEGIN} ... {END} lines")
        elif new_readme != readme:
            stale.append(f"{a.readme}'s table is not what {a.results} gives")
        for line in stale:
            print(line, file=sys.stderr)
        if stale:
            print("to render them: python bench/render_results.py", file=sys.stderr)
        return 1 if stale else 0
    a.docs.parent.mkdir(parents=True, exist_ok=True)
    a.docs.write_text(docs)
    print(f"wrote {a.docs}")
    if new_readme is None:
        print(f"{a.readme} has no {BEGIN} ... {END} lines: its table is not written", file=sys.stderr)
    elif new_readme != readme:
        a.readme.write_text(new_readme)
        print(f"wrote {a.readme}'s table")
    return 0


if __name__ == "__main__":
    sys.exit(main())
