"""What a newcomer sees from the ``warp-obs`` command: no alarming Warp output on a CPU machine,
help and argument errors before any heavy import, numbers that agree between a progress bar and
its summary, and errors that say what would have worked."""

import json
import os
import re
import subprocess
import sys

import pytest
import torch

import warp_obs
from warp_obs.cli import main

PY = sys.executable
HEAVY = ("torch", "warp", "pandas")
DRIVER_WARNING = "Could not find or load the NVIDIA CUDA driver"


def _run(code, **kw):
    return subprocess.run([PY, "-c", code], capture_output=True, text=True, timeout=600, **kw)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A dataset folder holding one 2-frame episode (task 0, episode 10)."""
    from warp_obs.demo.synthetic import write_episode

    root = tmp_path_factory.mktemp("tiny")
    write_episode(str(root), frames=2)
    return str(root)


# 1. no Warp driver warning on a machine without CUDA ------------------------------------------

def test_import_and_a_cpu_call_print_nothing():
    code = ("import torch, warp_obs; "
            "pcd = warp_obs.depth_to_pcd(torch.ones(1, 4, 4), torch.tensor([[0., 0, 0, 0, 0, 0, 1]]), "
            "torch.tensor([[2., 0, 2], [0, 2, 2], [0, 0, 1]])); assert pcd.shape == (1, 4, 4, 3)")
    r = _run(code)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout == "" and r.stderr == "", (r.stdout, r.stderr)


@pytest.mark.skipif(torch.cuda.is_available(), reason="a machine without CUDA is the case tested")
def test_asking_for_cuda_without_it_is_one_clear_error(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path / "d"), "--frames", "2", "--device", "cuda"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--device cuda: torch sees no CUDA GPU here" in err[0], err


# 1 and 3. the demo: no driver warning; its bars count what its summary counts ------------------

def test_demo_output_is_calm_and_its_counts_agree(tmp_path):
    frames = 3
    r = subprocess.run([PY, "-m", "warp_obs.cli", "demo", "--out", str(tmp_path / "d"), "--frames", str(frames),
                        "--device", "cpu"], capture_output=True, text=True, timeout=600)
    both = r.stdout + r.stderr
    assert r.returncode == 0, both[-3000:]
    assert DRIVER_WARNING not in both and "Warp CUDA" not in both, both[-3000:]
    # every progress bar counts episode frames (the three cameras at one time step) up to the
    # episode's length, with its rate in the same unit
    readings = re.findall(r"(\d+)/(\d+) \[[^\]]*?(?:\?|[\d.]+) ?episode frames/s", r.stderr)
    assert readings, r.stderr[-3000:]
    assert {int(total) for _, total in readings} == {frames}, readings
    assert max(int(n) for n, _ in readings) == frames
    wrote = re.search(r"wrote a synthetic episode of (\d+) episode frames", r.stdout)
    conv = re.search(r"converted (\d+) episode frames in ([\d.]+) s wall, ([\d.]+) episode frames/s", r.stdout)
    assert wrote and conv, r.stdout
    assert int(wrote.group(1)) == int(conv.group(1)) == frames
    # the summary's rate is its count over its wall time, the time the line says it includes
    seconds, rate = float(conv.group(2)), float(conv.group(3))
    assert rate == pytest.approx(frames / seconds, rel=0.06, abs=0.06)
    assert "the wall time includes" in r.stdout


# 2. help, version and argument errors before any heavy import ----------------------------------

@pytest.mark.parametrize("argv", [["--help"], ["--version"], ["pcd", "--help"], ["demo", "--help"],
                                  ["bench", "--help"], ["pdc"], ["pcd", "--task", "x"], ["pcd", "--overwite"],
                                  ["bench", "--only", "nosuch"]])
def test_cli_parses_before_importing_torch_warp_or_pandas(argv):
    code = (f"import sys, json; import warp_obs.cli as c; code = c.main({argv!r}); "
            f"print(json.dumps([code, [m for m in {HEAVY!r} if m in sys.modules]]), file=sys.stderr)")
    r = _run(code)
    assert r.returncode == 0, r.stderr[-2000:]
    code, loaded = json.loads(r.stderr.strip().splitlines()[-1])
    assert loaded == [], f"{argv}: imported {loaded}"
    assert code == (0 if argv[-1] in ("--help", "--version") else 2)


def test_the_package_imports_its_public_names_on_first_use():
    code = ("import sys, warp_obs as wo; assert 'torch' not in sys.modules and 'warp' not in sys.modules; "
            "from warp_obs import depth_to_pcd; assert callable(depth_to_pcd) and 'torch' in sys.modules; "
            "import warp_obs.warmup; assert callable(wo.warmup), wo.warmup; "
            "assert set(wo.__all__) <= set(dir(wo)), set(wo.__all__) - set(dir(wo)); "
            "assert wo._torch.wp_device.__module__ == 'warp_obs._torch'; "
            "ns = {}; exec('from warp_obs import *', ns); assert set(wo.__all__) <= set(ns); "
            "print(wo.__version__)")
    r = _run(code)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.strip() == warp_obs.__version__
    with pytest.raises(AttributeError, match="no attribute 'nosuch'"):
        warp_obs.nosuch


# 4. messages that help ---------------------------------------------------------------------------

def _one_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


def test_bench_unknown_name_lists_the_valid_ones(capsys):
    from warp_obs.bench import BENCHMARKS

    assert main(["bench", "--only", "nosuch"]) == 2
    line = _one_line(capsys)
    assert "nosuch" in line and all(name in line for name in BENCHMARKS), line


def test_bench_help_lists_every_benchmark_and_the_true_default(capsys):
    from warp_obs.bench import BENCHMARKS, DEFAULT

    assert main(["bench", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    assert all(name in text for name in BENCHMARKS), text
    assert "default: all" not in text
    assert "default: " + " ".join(DEFAULT) in text, text


@pytest.mark.parametrize("argv,hint", [
    (["pcd", "--data", "d", "--task", "0", "--overwite"], "did you mean --overwrite?"),
    (["pcd", "--data", "d", "--task", "0", "--decoder", "nvdc"], "did you mean 'nvdec'?"),
    (["pdc"], "did you mean 'pcd'?"),
    (["demo", "--frame", "3", "--outt", "x"], "did you mean --out?"),
    (["bench", "--only", "fusd"], "did you mean 'fused'?"),
])
def test_typos_get_a_suggestion(capsys, argv, hint):
    assert main(argv) == 2
    line = _one_line(capsys)
    assert hint in line, line


def test_no_suggestion_for_an_option_of_another_command(capsys):
    # --overwrite is pcd's: demo has no option like it
    assert main(["demo", "--overwite"]) == 2
    line = _one_line(capsys)
    assert "unrecognized arguments: --overwite" in line and "did you mean" not in line, line


def test_data_may_name_the_demos_folder_itself(tiny, tmp_path, capsys):
    out = tmp_path / "out"
    demos = os.path.join(tiny, "2025-challenge-demos") + os.sep
    assert main(["pcd", "--data", demos, "--task", "0", "--device", "cpu", "--quiet", "--out", str(out)]) == 0
    assert "summary: 1 done" in capsys.readouterr().out
    assert (out / "task-0000" / "episode_00000010.hdf5").is_file()


@pytest.mark.parametrize("decoder", ["nvdec", "mixed"])
def test_a_gpu_decoder_without_one_says_why_and_decodes_on_the_cpu(tiny, tmp_path, capsys, decoder):
    out = tmp_path / "out"
    assert main(["pcd", "--data", tiny, "--task", "0", "--device", "cpu", "--quiet", "--out", str(out),
                 "--decoder", decoder]) == 0
    captured = capsys.readouterr()
    assert captured.err.strip().splitlines() == [f"warp-obs: --decoder {decoder}: decoding on the CPU (the device "
                                                 f"is not CUDA)"]
    assert "summary: 1 done" in captured.out and (out / "task-0000" / "episode_00000010.hdf5").is_file()


def test_data_that_is_no_dataset_says_what_was_expected(tiny, tmp_path, capsys):
    assert main(["pcd", "--data", str(tmp_path / "nowhere"), "--task", "0"]) == 2
    assert "no such folder" in _one_line(capsys)
    assert main(["pcd", "--data", str(tmp_path), "--task", "0"]) == 2
    assert "no 2025-challenge-demos/ folder in it" in _one_line(capsys)
    # the demos folder under another name: its layout is recognised and the fix named
    renamed = tmp_path / "my-demos"
    os.symlink(os.path.join(tiny, "2025-challenge-demos"), renamed)
    assert main(["pcd", "--data", str(renamed), "--task", "0"]) == 2
    line = _one_line(capsys)
    assert "looks like the 2025-challenge-demos folder itself" in line, line


def test_a_missing_task_lists_the_tasks_there(tiny, capsys):
    for extra in ([], ["--episodes", "10"]):
        assert main(["pcd", "--data", tiny, "--task", "5", "--quiet", *extra]) == 2
        line = _one_line(capsys)
        assert "--task 5: no folder" in line and "tasks here: 0" in line, line


def _option_help(text: str, option: str) -> str:
    """The help text argparse prints for ``option`` (its line, and the indented lines after it)."""
    lines = text.splitlines()
    i = next(i for i, ln in enumerate(lines) if ln.strip().startswith(option))
    first = lines[i].strip().split("  ", 1)
    words = [first[1]] if len(first) > 1 else []
    for ln in lines[i + 1:]:
        if not ln.startswith(" " * 8) or ln.strip().startswith("-"):
            break
        words.append(ln.strip())
    return " ".join(w.strip() for w in words)


@pytest.mark.parametrize("command,options", [
    ("pcd", ["--data", "--task", "--batch-size", "--episodes", "--out"]),
    ("demo", ["--frames", "--out", "--device"]),
    ("bench", ["--only", "--frames"]),
])
def test_every_option_has_help_and_pcd_a_description(capsys, command, options):
    assert main([command, "--help"]) == 0
    text = capsys.readouterr().out
    for option in options:
        assert len(_option_help(text, option)) > 10, (option, text)
    if command == "pcd":
        description = text.split("\n\n")[1]
        assert "point cloud" in description and "options" not in description, text


def test_cli_startup_benchmark_runs(capsys):
    from warp_obs.bench import cli_startup

    lines = cli_startup.run(runs=1)
    assert any(line.startswith("cli start-up: warp-obs --help: ") for line in lines), lines
    assert "cli start-up: warp-obs pdc (mistyped)" in capsys.readouterr().out


# the demo's shortest episode -----------------------------------------------------------------------

def test_a_decode_time_libx265_left_unset_is_replaced():
    from fractions import Fraction

    from warp_obs.demo.synthetic import _valid_dts

    class Packet:  # the timestamps libx265 gave a two-frame stream's packets, and a reordered stream's
        def __init__(self, pts, dts):
            self.pts, self.dts, self.time_base = pts, dts, Fraction(1, 30)

    for pts, dts, want in [(0, -62551903713508, 0), (1, -62551903713507, 1), (1, 7, 1),
                           (0, -2, -2), (2, -1, -1), (1, 0, 0)]:
        p = Packet(pts, dts)
        _valid_dts(p)
        assert p.dts == want, (pts, dts, p.dts)


def test_two_frame_episodes_write_and_convert(tmp_path):
    # libx265's unset decode times made about one two-frame episode in three fail to mux
    from warp_obs.behavior.offline import rgbd_vid_to_pcd
    from warp_obs.demo.synthetic import write_episode

    for i in range(3):
        ep = write_episode(str(tmp_path / str(i)), frames=2)
        res = rgbd_vid_to_pcd(str(tmp_path / str(i)), ep.task_id, ep.episode_id, ep.episode_id, device="cpu",
                              progress=False)
        assert res["frames"] == 2
