"""The benchmarks (installed as warp_obs.bench), their results records and the rendering of
those, and the tools of bench/tools/ (not installed: loaded from the checkout)."""

import importlib
import importlib.util
import json
import multiprocessing
import os
import pathlib
import subprocess
import sys
import time
import types

import numpy as np
import pytest
import torch
import warp as wp

ROOT = pathlib.Path(__file__).resolve().parents[2]


@pytest.fixture
def tool(monkeypatch):
    """A tool of bench/tools/ by name, imported from the checkout (on sys.path, so that the
    processes a tool spawns import it too)."""
    monkeypatch.syspath_prepend(str(ROOT / "bench" / "tools"))
    return importlib.import_module


@pytest.mark.skipif(not wp.is_cpu_available(), reason="needs Warp's CPU backend (the dump runs on the CPU)")
def test_parity_dump_finds_a_one_ulp_change(tmp_path, tool):
    parity_dump = tool("parity_dump")
    got = parity_dump.stages(torch.device("cpu"))
    assert got["fps_idx"].shape == (1, 4096) and got["step"].shape == (1, 4096, 6)
    assert all(": 0 of " in line for line in parity_dump.compare(got, got))
    theirs = {k: v.copy() for k, v in got.items()}
    kept = np.argwhere(np.abs(theirs["cloud"][0]).sum(-1) > 0)[0, 0]
    theirs["cloud"][0, kept, 4] = np.nextafter(theirs["cloud"][0, kept, 4], np.float32(np.inf))
    lines = {line.split(":")[0]: line for line in parity_dump.compare(got, theirs)}
    assert lines["cloud"].startswith(f"cloud: 1 of {got['cloud'].size} differ, max 1 ulp")
    assert f"points [{kept}]" in lines["cloud"]
    assert lines["step"].startswith("step: 0 of")


def test_back_to_back_time_is_the_time_a_call():
    import time

    from warp_obs.bench.common import back_to_back_time

    calls = []
    t = back_to_back_time(lambda: (calls.append(1), time.sleep(0.004)), torch.device("cpu"), calls=5, repeats=3)
    assert len(calls) == 1 + 5 * 3  # one warm-up call, then the timed runs
    assert 0.004 <= t < 0.04


def test_rounds_model_makes_the_greedy_picks_in_fewer_rounds(rng, tool):
    # bench/tools/rounds_model.py (the rounds kernel's rule, float64) against a plain float64
    # greedy loop (ties to the lowest index): the same sequence, in fewer exchanges than picks
    rounds = tool("rounds_model").rounds

    xyz = rng.normal(size=(2000, 3))
    seq, n = rounds(xyz, 200, blocks=8, picks=8, start=0)
    d = np.full(len(xyz), np.inf)
    want = [0]
    for _ in range(199):
        d = np.minimum(d, ((xyz - xyz[want[-1]]) ** 2).sum(1))
        d[want] = -1.0
        want.append(int(np.argmax(d)))
    assert np.array_equal(seq, want)
    assert 200 / 8 <= n < 150


def test_cuda_cache_lays_cubins_out_as_warps_cache(tmp_path, tool):
    # the node loads a prebuilt module only where the entry is named as its own cache names it
    import tarfile

    from warp_obs.kernels import geometry

    cuda_cache = tool("cuda_cache")
    saved = wp.config.kernel_cache_dir
    names = cuda_cache.build(tmp_path / "c.tar.xz", modules=("geometry",))
    assert wp.config.kernel_cache_dir == saved  # this process's cache untouched
    ident = wp.get_module(geometry.__name__).get_module_identifier()
    assert names == [ident]
    with tarfile.open(tmp_path / "c.tar.xz") as tar:
        members = {m.name: m.size for m in tar.getmembers() if m.isfile()}
    root = f"{wp.config.version}/{ident}/{ident}"
    assert set(members) == {f"{root}.sm90.cubin", f"{root}.meta"}
    assert members[f"{root}.sm90.cubin"] > 1000


@pytest.mark.parametrize("clouds, points", [(1, 172800), (1, 61200), (8, 61200), (4, 61200), (16, 61200),
                                            (500, 61200)])
def test_online_plan_note_builds_every_variant_of_the_cuda_plans(monkeypatch, clouds, points):
    # bench/online.py weighs the planner's CUDA plan against its other forms: each must be a
    # plan FpsPlan accepts, on the plan's blocks, none of them the plan itself
    from warp_obs.bench import online
    from warp_obs.kernels.fps import plan as kplan

    plan = kplan.choose(132, clouds, points)
    ran = []
    monkeypatch.setattr(online, "fps_plan", lambda B, N, dev: plan)
    monkeypatch.setattr(online, "run_fps", lambda xyz, M, start, p: ran.append(p))
    monkeypatch.setattr(online, "timeit", lambda fn, dev, repeats, warmup=0: (fn(), 0.001)[1])
    note = online._plan_note(torch.zeros(clouds, points, 3), 4096, torch.device("cpu"), 1)
    assert note.startswith(f"; FPS kernel {plan.kernel}")
    if not plan.split:  # the one-block kernel: nothing to weigh it against
        assert ran == [] and note == f"; FPS kernel {plan.kernel}"
        return
    assert ran[-1] == kplan.CUDA_PLAN and plan not in ran[:-1] and len(set(ran)) == len(ran)
    assert "one block a cloud 1.00 ms" in note
    assert all(p.split and p.blocks == plan.blocks for p in ran[:-1])
    other = "rounds" if plan.kernel == "grid" else "grid"
    assert ran[0].kernel == other and f"the {other} kernel 1.00 ms" in note
    # the grid kernel's other form (slices in registers or memory) where it can run
    assert ("slices in" in note) == (len(ran) == 3)
    assert all(p.kernel == "grid" for p in ran[1:-1])


def test_h5_write_reads_back_what_it_timed(tmp_path):
    # bench/h5_write.py: the writer process's file holds the frames it was given (checked
    # inside run), split by call, and the line names every batch's write; its record the
    # round's two rates
    from warp_obs.bench import h5_write

    lines = h5_write.run(n=25, batch=10, points=64, rounds=1, record_to=tmp_path / "r.jsonl")
    assert len(lines) == 1 and "writes " in lines[0] and lines[0].count("/") >= 2
    (rec,) = [json.loads(line) for line in (tmp_path / "r.jsonl").read_text().splitlines()]
    assert rec["benchmark"] == "h5 write" and rec["parameters"] == dict(frames=25, batch=10, points=64, round=1)
    assert rec["unit"] == "frames/s" and rec["ratio"] == pytest.approx(rec["warp_obs"] / rec["reference"], rel=1e-3)
    data = h5_write.frames(3, 8)
    assert data.shape == (3, 8, 6) and data[..., 3:].max() <= 1.0 and data[..., 0].min() >= -0.2
    assert np.unique(data[..., 0]).size == 24  # random frames, not constants


def test_e2e_workers_counts_every_workers_frames(tmp_path, tool):
    # bench/tools/e2e_workers.py on the CPU: two worker processes convert the episode at once,
    # each into an output of its own holding every frame, and the node's line counts both
    from warp_obs.behavior.offline import dataset_name

    import h5py

    e2e_workers = tool("e2e_workers")
    lines = e2e_workers.main(["--frames", "3", "--workers", "2", "--decoders", "cpu", "nvdec", "--device", "cpu",
                              "--data", str(tmp_path), "--record", str(tmp_path / "r.jsonl")])
    assert len(lines) == 1 and lines[0].startswith("2 workers, decoder cpu: ") and "(6 frames in " in lines[0]
    (rec,) = [json.loads(line) for line in (tmp_path / "r.jsonl").read_text().splitlines()]
    assert rec["benchmark"] == "e2e workers" and rec["parameters"]["workers"] == 2 and rec["unit"] == "frames/s"
    assert rec["reference"] is None and rec["ratio"] is None and rec["warp_obs"] > 0
    for w in range(2):
        out = tmp_path / f"out-cpu-w{w}" / "task-0000" / "episode_00000010.hdf5"
        with h5py.File(out) as f:
            d = f[dataset_name(10)]
            assert d.shape == (3, 4096, 6) and np.abs(d[...]).sum() > 0


def test_decoders_benchmark_counts_every_streams_frames(tmp_path):
    # bench/decoders.py on the CPU: two processes drain two copies of the episode through the
    # job's loaders, every frame of the six videos counted
    from warp_obs.bench import decoders
    from warp_obs.demo.synthetic import write_episode

    write_episode(str(tmp_path), frames=3, episode_id=10)
    lines = decoders.main(["--data", str(tmp_path), "--episodes", "2", "--stacks", "cpu", "--at-once", "2",
                           "--device", "cpu"])
    assert len(lines) == 1 and lines[0].startswith("decoders cpu, 2 episodes at once: ")
    assert "; 36 frames in " in lines[0] and "CPUs busy" in lines[0]
    # the nvdec stack's threads (here decoding on the CPU): a first round, then every episode's
    # frames counted once whichever thread drained it
    lines = decoders.main(["--data", str(tmp_path), "--episodes", "5", "--stacks", "nvdec", "--at-once", "3",
                           "--device", "cpu"])
    assert len(lines) == 1 and lines[0].startswith("decoders nvdec, 3 episodes at once: ")
    assert "; 90 frames in " in lines[0]
    assert decoders._share(list(range(7)), 3, 0) == [0, 1, 2] and decoders._share(list(range(7)), 3, 2) == [5, 6]
    assert [len(decoders._share(range(8), 3, i)) for i in range(3)] == [3, 3, 2]
    with pytest.raises(SystemExit):
        decoders.main(["--data", str(tmp_path), "--stacks", "nvdec", "--processes", "0", "--device", "cpu"])
    # a process that dies before its first round (a crash sends nothing) fails the run, named,
    # and the others are ended: no wait for its ten minutes
    ctx = multiprocessing.get_context("spawn")
    ready, results, go = ctx.Queue(), ctx.Queue(), ctx.Event()
    procs = [ctx.Process(target=time.sleep, args=(600,)), ctx.Process(target=os._exit, args=(3,))]
    t0 = time.monotonic()
    with pytest.raises(RuntimeError, match=r"^process 1 exited with code 3 before its first round$"):
        decoders._timed(procs, ready, go, results)
    assert time.monotonic() - t0 < 60 and not procs[0].is_alive()


def test_cli_workers_runs_each_decoder(tmp_path):
    # bench/cli_workers.py on the CPU: the CLI once a decoder, each run converting every episode
    from warp_obs.bench import cli_workers

    lines = cli_workers.main(["--frames", "3", "--episodes", "2", "--at-once", "2", "--decoder", "cpu", "mixed",
                              "--device", "cpu", "--data", str(tmp_path), "--no-reference"])
    assert len(lines) == 2, lines
    for line, decoder in zip(lines, ("cpu", "mixed")):
        assert line.startswith(f"warp-obs pcd --episodes-per-gpu 2, decoder {decoder}: ")
        assert "(2 episodes, 6 frames" in line


def test_cli_workers_names_what_failed(tmp_path):
    # a run that fails is reported by its exit status, its first failed episode and its summary
    # (not its last line, a warning at exit), the whole output kept beside the output folder
    from warp_obs.behavior.layout import EpisodePaths
    from warp_obs.bench import cli_workers
    from warp_obs.demo.synthetic import copy_episode, write_episode

    write_episode(str(tmp_path), frames=3, episode_id=100, device="cpu")
    copy_episode(str(tmp_path), 100, [101])
    video = next(iter(EpisodePaths.of(str(tmp_path), 0, 101).videos.values()))
    os.remove(video)
    out = str(tmp_path / "out-1")
    r = cli_workers.run_cli(str(tmp_path), [100, 101], "cpu", "1", out)
    error = r["error"][0]
    assert error.startswith("exit 1; episode 00000101: FAILED: ") and os.path.basename(video) in error, error
    assert "; summary: 1 done, 0 skipped (complete), 0 left to other workers, 1 failed; 3 frames in " in error
    log = f"{out}-cpu-auto.log"
    assert error.endswith(f"; output in {log}") and "episode 00000100: 3 frames" in open(log).read()

# ---- results records and their rendering -----------------------------------------------------

def test_record_appends_one_line_a_figure(tmp_path, monkeypatch):
    # a record names the run (date, commit, card, driver) and its figures; a time's ratio is
    # the reference's over warp-obs', a rate's warp-obs' over the reference's
    from warp_obs.bench import common

    monkeypatch.setattr(sys, "argv", ["bench/fused.py", "--device", "cpu"])
    monkeypatch.setitem(sys.modules, "__main__", types.SimpleNamespace(__spec__=None))
    path = tmp_path / "sub" / "r.jsonl"
    a = common.record("fuse+crop", {"frames": 2}, 0.010, 0.002, path=path, device=torch.device("cpu"),
                      reference_name="the seed's torch path", extra={"CUDA graph": None, "back to back": 0.0015})
    b = common.record("e2e", {"frames": 3}, 40.0, 500.0, unit="frames/s", path=path, device=torch.device("cpu"))
    lines = path.read_text().splitlines()
    assert [json.loads(line) for line in lines] == [a, b]
    assert a["ratio"] == 5.0 and b["ratio"] == 12.5
    assert a["extra"] == {"back to back": 0.0015}  # figures a run did not take are left out
    assert a["date"].endswith("+00:00") and a["date"][:4].isdigit()
    assert a["card"].endswith(f"({__import__('os').cpu_count()} cores)") and a["driver"] is None
    assert a["command"] == "python bench/fused.py --device cpu" and a["commit"]
    run_as_module = types.SimpleNamespace(__spec__=types.SimpleNamespace(name="warp_obs.bench.fused"))
    monkeypatch.setitem(sys.modules, "__main__", run_as_module)
    assert common.command_line() == "python -m warp_obs.bench.fused --device cpu"
    assert common.record("x", {}, None, 1.0, path=None)["ratio"] is None  # no reference, no ratio
    with pytest.raises(ValueError, match="unit"):
        common.record("x", {}, 1.0, 1.0, unit="ms", path=None)
    assert common.record_path(None) is None and common.record_path(str(path)) == path
    assert common.record_path("") == common.default_results_path()


def test_benchmark_record_flag_is_off_by_default(tmp_path, monkeypatch):
    # a benchmark run by a user writes nothing unless asked; --record PATH appends its figures
    from warp_obs.bench import segmentation

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(segmentation, "timeit", lambda fn, dev, repeats=1, warmup=0: (fn(), 0.001)[1])
    segmentation.main(["--device", "cpu", "--frames", "2"])
    assert not list(tmp_path.iterdir())
    segmentation.main(["--device", "cpu", "--frames", "2", "--record", str(tmp_path / "r.jsonl")])
    recs = [json.loads(line) for line in (tmp_path / "r.jsonl").read_text().splitlines()]
    assert [r["benchmark"] for r in recs] == ["instance_to_bbox", "instance_to_semantic"]
    assert recs[1]["parameters"] == dict(frames=2, size="180x180", ids=40) and recs[1]["ratio"] == 1.0


def _render():
    spec = importlib.util.spec_from_file_location("render_results", ROOT / "bench" / "render_results.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _rec(date, card, bench, params, ref, ours, unit="s", **kw):
    return dict(date=date, commit=kw.get("commit"), card=card, driver=None, cpus=16, benchmark=bench,
                parameters=params, unit=unit, reference_name=kw.get("name", "the seed's torch path"),
                reference=ref, warp_obs=ours, ratio=kw.get("ratio"), extra=kw.get("extra", {}),
                command=kw.get("command", f"python -m warp_obs.bench.{bench}"))


def test_render_takes_the_newest_record_and_replaces_readmes_table(tmp_path):
    render = _render()
    H100 = "NVIDIA H100 80GB HBM3"
    fuse = {"frames": 500, "points_per_frame": 61200}
    recs = [
        _rec("2026-12-20", H100, "fuse+crop", fuse, 0.0136, 0.0009, ratio=15.1),
        _rec("2026-12-22T10:00:00+00:00", H100, "fuse+crop", fuse, 0.0133, 0.000477, ratio=27.88, commit="abc1234",
             extra={"CUDA graph": 0.000433}),
        _rec("2026-12-21", "NVIDIA H200", "fuse+crop", fuse, 0.010669, 0.000392, ratio=27.2),
        _rec("2026-12-21", "CPU (2 cores)", "fuse+crop", {"frames": 20, "points_per_frame": 61200}, 0.049, 0.0078,
             ratio=6.2),
        _rec("2026-12-22", H100, "cli workers", {"episodes": 96, "workers": 8, "decoder": "nvdec"}, None, 1026.8,
             unit="frames/s", name=None, command="python -m warp_obs.bench.cli_workers --episodes 96 | tee x"),
        _rec("2026-12-22", H100, "cli workers", {"episodes": 96, "workers": 8, "decoder": "mixed"}, None, 779.8,
             unit="frames/s", name=None),
        _rec("2026-12-22", H100, "gpu memory", {"decoder": "cpu"}, 3930, 1036, unit="MiB", ratio=3.793),
        # newer: of a retired commit's path (left out of README's table), and newer still, two
        # NVDEC processes (named in its row)
        _rec("2026-12-23", H100, "cli workers", dict(episodes=96, workers=8, decoder="nvdec", source_episode=10),
             None, 2030.4, unit="frames/s", name=None, commit=next(iter(render.RETIRED)) + "0a"),
        _rec("2026-12-24", H100, "cli workers", dict(episodes=96, workers=8, decoder="nvdec", nvdec_processes=2),
             None, 2379.4, unit="frames/s", name=None),
        # newer still, but not how `auto` runs the job: four NVDEC processes; and the decoders
        # alone in one process, then (newer, left out) in two
        _rec("2026-12-25", H100, "cli workers", dict(episodes=96, workers=8, decoder="nvdec", nvdec_processes=4),
             None, 2413.2, unit="frames/s", name=None),
        _rec("2026-12-24", H100, "decoders", dict(at_once=8, episodes=64), None, 23619.5, unit="frames/s", name=None),
        _rec("2026-12-25", H100, "decoders", dict(at_once=8, episodes=64, processes=2), None, 26861.1,
             unit="frames/s", name=None),
    ]
    results = tmp_path / "results.jsonl"
    results.write_text("".join(json.dumps(r) + "\n" for r in recs) + "\n")
    newest = render.newest(render.load(results))
    assert len(newest) == 11 and {r["date"][:10] for r in newest if r["card"] == H100} == {
        "2026-12-22", "2026-12-23", "2026-12-24", "2026-12-25"}
    docs = render.render_docs(render.load(results))
    assert docs.count("## fuse+crop") == 1 and "0.9 ms" not in docs  # the older H100 record is replaced
    row = next(line for line in docs.splitlines() if line.startswith("| frames=500") and H100 in line)
    assert row == ("| frames=500, points_per_frame=61200 | NVIDIA H100 80GB HBM3 | 2026-12-22 | `abc1234` | "
                   "13.3 ms (the seed's torch path) | 0.477 ms | 27.9x | CUDA graph 0.433 ms | "
                   "`python -m warp_obs.bench.fuse+crop` |")
    # GPUs before the CPU; a rate and a size in their units; a pipe in a command escaped
    assert docs.index(H100) < docs.index("NVIDIA H200") < docs.index("CPU (2 cores)")
    assert "1,026.8 frames/s" in docs and "3,930 MiB (the seed's torch path) | 1,036 MiB | 3.8x" in docs
    assert "--episodes 96 \\| tee x`" in docs
    table = render.render_table(render.load(results))
    # one row a headline: its newest GPU record (the H100's of 2026-12-22, not the H200's of the 21st)
    assert "fuse + crop, 500 frames | NVIDIA H100 80GB HBM3 | 13.3 ms" in table and "CPU (2 cores)" not in table
    assert table.count("fuse + crop, 500 frames") == 1 and "10.669 ms" not in table
    assert ("96 textured episodes, 8 at once, decoder nvdec, 2 NVDEC processes | NVIDIA H100 80GB HBM3 | - | "
            "2,379.4 frames/s | -") in table
    assert "2,413.2" not in table and "2,413.2 frames/s" in docs
    assert "decoders alone, 8 textured episodes at once, one process | NVIDIA H100 80GB HBM3 | - | 23,619.5" in table
    assert "26,861.1" not in table and "26,861.1 frames/s" in docs
    assert "2,030.4" not in table and "2,030.4 frames/s" in docs and "1,026.8" not in table
    assert "779.8" not in table  # the job's headline rows: CPU decoding and NVDEC only
    assert "gpu memory" not in table  # not a headline benchmark

    docs_md, readme = tmp_path / "docs" / "results.md", tmp_path / "README.md"
    readme.write_text("# x\n\nintro\n\n<!-- results:begin -->\nold table\n<!-- results:end -->\n\nmore\n")
    args = ["--results", str(results), "--docs", str(docs_md), "--readme", str(readme)]
    assert render.main(args + ["--check"]) == 1  # nothing rendered yet
    assert render.main(args) == 0
    first = (docs_md.read_text(), readme.read_text())
    assert first[0] == docs and "old table" not in first[1]
    assert first[1].startswith("# x\n\nintro\n\n<!-- results:begin -->\n| benchmark |")
    assert first[1].endswith(table + "<!-- results:end -->\n\nmore\n")
    assert render.main(args + ["--check"]) == 0
    assert render.main(args) == 0 and (docs_md.read_text(), readme.read_text()) == first  # the same files again
    # a new record makes both stale until rendered
    with open(results, "a") as f:
        f.write(json.dumps(_rec("2026-12-23", "NVIDIA H200", "fuse+crop", fuse, 0.0107, 0.00039, ratio=27.4)) + "\n")
    r = subprocess.run([sys.executable, str(ROOT / "bench" / "render_results.py"), *args, "--check"],
                       capture_output=True, text=True)
    assert r.returncode == 1 and "docs/results.md is not what" in r.stderr and "README.md's table" in r.stderr
    # a README without the markers: nothing written there, and --check says so
    readme.write_text("# x\n")
    assert render.main(args) == 0 and readme.read_text() == "# x\n"
    assert render.main(args + ["--check"]) == 1


def test_docs_results_is_rendered_from_the_results_file():
    # docs/results.md is what bench/results.jsonl gives (python bench/render_results.py)
    render = _render()
    records = render.load(ROOT / "bench" / "results.jsonl")
    assert (ROOT / "docs" / "results.md").read_text() == render.render_docs(records)
    for rec in records:  # every record names its run and its unit
        assert rec["unit"] in ("s", "frames/s", "MiB") and rec["card"] and rec["command"], rec
        assert rec["reference"] is None or rec["ratio"] is not None, rec


def test_bench_tools_are_not_installed():
    # bench/ installs as warp_obs.bench (the CLI's `warp-obs bench`); bench/tools/ stays in the checkout
    import tomllib

    setup = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert "warp_obs.bench" in setup["packages"] and setup["package-dir"]["warp_obs.bench"] == "bench"
    assert not [p for p in setup["packages"] if p.startswith("warp_obs.bench.")]
    assert not (ROOT / "bench" / "tools" / "__init__.py").exists()
