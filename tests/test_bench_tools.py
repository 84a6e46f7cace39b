"""The benchmark tools that carry results between machines: parity_dump's stage-by-stage
comparison must report equal stages as equal and name a 1-ulp change."""

import dataclasses

import numpy as np
import pytest
import torch
import warp as wp

from warp_obs.bench import parity_dump


@pytest.mark.skipif(not wp.is_cpu_available(), reason="needs Warp's CPU backend (the dump runs on the CPU)")
def test_parity_dump_finds_a_one_ulp_change(tmp_path):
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


def test_rounds_model_makes_the_greedy_picks_in_fewer_rounds(rng):
    # bench/rounds_model.py (the rounds kernel's rule, float64) against a plain float64 greedy
    # loop (ties to the lowest index): the same sequence, in fewer exchanges than picks
    from warp_obs.bench.rounds_model import rounds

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


def test_cuda_cache_lays_cubins_out_as_warps_cache(tmp_path):
    # the node loads a prebuilt module only where the entry is named as its own cache names it
    import tarfile

    from warp_obs.bench import cuda_cache
    from warp_obs.kernels import geometry

    saved = wp.config.kernel_cache_dir
    names = cuda_cache.build(tmp_path / "c.tar.xz", modules=("geometry",), extra={})
    assert wp.config.kernel_cache_dir == saved  # this process's cache untouched
    ident = wp.get_module(geometry.__name__).get_module_identifier()
    assert names == [ident]
    with tarfile.open(tmp_path / "c.tar.xz") as tar:
        members = {m.name: m.size for m in tar.getmembers() if m.isfile()}
    root = f"{wp.config.version}/{ident}/{ident}"
    assert set(members) == {f"{root}.sm90.cubin", f"{root}.meta"}
    assert members[f"{root}.sm90.cubin"] > 1000


def test_pynvc_probe_reads_p016_luma_as_ten_bit_codes(rng):
    # NVDEC's P016 holds a 10-bit code << 6 in 16 bits (torch may hand it over as int16 or as
    # bytes); the probe's equality must see through either and still catch one changed code
    from warp_obs.bench.pynvc_probe import same_luma

    cpu = [rng.integers(0, 1024, (6, 5)).astype(np.uint16) for _ in range(3)]
    p016 = [torch.from_numpy((c.astype(np.int32) << 6).astype(np.uint16).view(np.int16)) for c in cpu]
    as_bytes = [t.view(torch.uint8) for t in p016]
    assert same_luma(p016, cpu) and same_luma(as_bytes, cpu)
    wrong = [t.clone() for t in p016]
    wrong[1][2, 3] += 64  # the next code up
    assert not same_luma(wrong, cpu)
    assert not same_luma(p016[:2], cpu)  # a frame short
    # 8-bit NV12 luma as it is
    cpu8 = [rng.integers(0, 256, (4, 4)).astype(np.uint8) for _ in range(2)]
    assert same_luma([torch.from_numpy(c) for c in cpu8], cpu8)
    assert not same_luma([torch.from_numpy(c // 2) for c in cpu8], cpu8)


@pytest.mark.parametrize("clouds, points", [(1, 172800), (1, 61200), (8, 61200), (4, 61200), (16, 61200),
                                            (500, 61200)])
def test_online_plan_note_builds_every_variant_of_the_cuda_plans(monkeypatch, clouds, points):
    # bench/online.py weighs the planner's CUDA plan against its other forms: each must be a
    # plan FpsPlan accepts (the warp picker takes only some polls), none of them the plan itself
    from warp_obs.bench import online
    from warp_obs.kernels import fps_plan as kplan

    plan = kplan.choose(132, clouds, points)
    ran = []
    monkeypatch.setattr(online, "fps_plan", lambda B, N, dev: plan)
    monkeypatch.setattr(online, "run_fps", lambda xyz, M, start, p: ran.append(p))
    monkeypatch.setattr(online, "timeit", lambda fn, dev, repeats, warmup=0: (fn(), 0.001)[1])
    note = online._plan_note(torch.zeros(clouds, points, 3), 4096, torch.device("cpu"), 1)
    assert note.startswith(f"; FPS kernel {plan.kernel}")
    if plan.kernel != "grid":  # the one-block kernel: nothing to weigh it against
        assert ran == [] and note == "; FPS kernel block"
        return
    assert ran[-1] == kplan.CUDA_PLAN and plan not in ran[:-1] and len(set(ran)) == len(ran)
    assert "one block a cloud 1.00 ms" in note
    assert all(p.blocks == plan.blocks for p in ran[:-1])
    if plan.picker == "warp":
        assert "the warp picks" in note and ran[0] == dataclasses.replace(plan, picker="block")
        assert "the block picks 1.00 ms" in note
    assert "exchange key" in note or plan.exchange == "key"
    assert "exchange point 1.00 ms" in note and "exchange line 1.00 ms" in note


def test_sample_phases_builds_each_step_and_checks_the_whole():
    # the step-by-step profile: a kernel a step, the last one the library's sample (its rows
    # checked against torch's sort path), every step timed
    from warp_obs.bench import sample_phases

    lines = sample_phases.run("cpu", clouds=2, points=6000, num=700, repeats=1)
    assert len(lines) == 3 and not any("DIFFER" in line for line in lines), lines
    for phase in ("candidates +", "count +", "scatter +", "sort +", "gather +"):
        assert phase in lines[1]


def test_h5_write_reads_back_what_it_timed():
    # bench/h5_write.py: the writer process's file holds the frames it was given (checked
    # inside run), split by call, and the line names every batch's write
    from warp_obs.bench import h5_write

    lines = h5_write.run(n=25, batch=10, points=64, rounds=1)
    assert len(lines) == 1 and "writes " in lines[0] and lines[0].count("/") >= 2
    data = h5_write.frames(3, 8)
    assert data.shape == (3, 8, 6) and data[..., 3:].max() <= 1.0 and data[..., 0].min() >= -0.2
    assert np.unique(data[..., 0]).size == 24  # random frames, not constants


def test_e2e_workers_counts_every_workers_frames(tmp_path):
    # bench/e2e_workers.py on the CPU: two worker processes convert the episode at once, each
    # into an output of its own holding every frame, and the node's line counts both
    from warp_obs.bench import e2e_workers
    from warp_obs.behavior.offline import dataset_name

    import h5py

    lines = e2e_workers.main(["--frames", "3", "--workers", "2", "--decoders", "cpu", "nvdec", "--device", "cpu",
                              "--data", str(tmp_path)])
    assert len(lines) == 1 and lines[0].startswith("2 workers, decoder cpu: ") and "(6 frames in " in lines[0]
    for w in range(2):
        out = tmp_path / f"out-cpu-w{w}" / "task-0000" / "episode_00000010.hdf5"
        with h5py.File(out) as f:
            d = f[dataset_name(10)]
            assert d.shape == (3, 4096, 6) and np.abs(d[...]).sum() > 0


def test_nvdec_ceiling_counts_every_streams_frames(tmp_path):
    # bench/nvdec_ceiling.py on the CPU: two processes decode the episode's six videos each,
    # and the node's line counts every frame of both (2 x 6 streams x 3 frames)
    from warp_obs.bench import nvdec_ceiling
    from warp_obs.demo.synthetic import write_episode

    write_episode(str(tmp_path), frames=3, episode_id=nvdec_ceiling.EPISODE)
    lines = nvdec_ceiling.main(["--episode", str(tmp_path), "--procs", "2", "--decoders", "cpu"])
    assert len(lines) == 1 and lines[0].startswith("cpu, 2 at once, sched auto (no CUDA): ")
    assert "; 36 frames in " in lines[0] and "CPU ms an episode frame" in lines[0]


def test_cli_workers_runs_each_decoder(tmp_path):
    # bench/cli_workers.py on the CPU: the CLI once a decoder, each run converting every episode
    from warp_obs.bench import cli_workers

    lines = cli_workers.main(["--frames", "3", "--episodes", "2", "--at-once", "2", "--decoder", "cpu", "mixed",
                              "--device", "cpu", "--data", str(tmp_path), "--no-reference"])
    assert len(lines) == 2, lines
    for line, decoder in zip(lines, ("cpu", "mixed")):
        assert line.startswith(f"warp-obs pcd --episodes-per-gpu 2, decoder {decoder}: ")
        assert "(2 episodes, 6 frames" in line
