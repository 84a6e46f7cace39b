"""CUDA only: the NVDEC path (PyNvVideoCodec's threaded decoders, frames kept in GPU memory,
converted by the plane kernels) gives the CPU path's batches bit for bit, for rgb and depth."""

import pytest
import torch

import warp_obs as wo

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")


@pytest.mark.parametrize("kind,cam,size", [("rgb", "head", (180, 180)), ("depth", "head", (180, 180)),
                                           ("rgb", "left_wrist", (120, 120)), ("depth", "right_wrist", (53, 53))])
def test_nvdec_equals_cpu_decoding(episode, kind, cam, size):
    # frames released on their kernel's event, the batch's stream waiting on it
    root, ep = episode
    cls = wo.RGBVideoLoader if kind == "rgb" else wo.DepthVideoLoader
    kw = dict(data_path="", task_id=0, camera_id=cam, demo_id="", path=ep.paths[f"{kind}.{cam}"], output_size=size,
              batch_size=5, stride=5, device="cuda")
    hw = cls(decoder="nvdec", **kw)
    assert hw.hw, "the hardware decoder did not open (see the notice above)"
    got = torch.cat(list(hw))
    want = torch.cat(list(cls(**kw)))
    assert got.shape == want.shape and got.device.type == "cuda"
    assert torch.equal(got, want)


def test_offline_job_with_nvdec_equals_cpu_decoding(episode, tmp_path):
    import h5py

    root, ep = episode
    data = root.rsplit("/2025-challenge-demos", 1)[0]
    outs = []
    for decoder in ("cpu", "nvdec"):
        res = wo.rgbd_vid_to_pcd(data, 0, ep.episode_id, ep.episode_id, device="cuda", progress=False, seed=0,
                                 out_dir=str(tmp_path / decoder), decoder=decoder)
        with h5py.File(res["path"]) as f:
            outs.append(f[f"data/demo_{ep.episode_id}/robot_r1::fused_pcd"][:])
    assert (outs[0] == outs[1]).all()


def test_nvdec_from_a_later_frame_twice(episode):
    # the loader's decoder is the one that checked the first frame: its seek back (a later
    # start here) and a second pass over the video give CPU decoding's frames
    root, ep = episode
    kw = dict(data_path="", task_id=0, camera_id="head", demo_id="", path=ep.paths["depth.head"],
              output_size=(180, 180), batch_size=4, stride=4, start_idx=7, device="cuda")
    hw = wo.DepthVideoLoader(decoder="nvdec", **kw)
    assert hw.hw
    want = torch.cat(list(wo.DepthVideoLoader(**kw)))
    assert want.shape[0] == ep.frames - 7
    for _ in range(2):
        assert torch.equal(torch.cat(list(hw)), want)



def test_episodes_opening_at_once_make_their_decoders_in_turn(episode, monkeypatch):
    # two threads each opening three videos at once: the decoders of one are all made (and each
    # has decoded its first frame) before the other's first, and every frame still comes, in order
    import threading

    from warp_obs.behavior.video import nvdec

    root, ep = episode
    real, made = nvdec._binding(), []

    class Binding:
        OutputColorType = real.OutputColorType

        @staticmethod
        def ThreadedDecoder(*a, **k):
            made.append(threading.current_thread().name)
            return real.ThreadedDecoder(*a, **k)

    monkeypatch.setattr(nvdec, "_binding", lambda: Binding)
    paths = [ep.paths[f"{k}.{c}"] for k, c in (("rgb", "head"), ("depth", "head"), ("rgb", "left_wrist"))]
    got, errors = {}, []

    def episode_opens(name):
        try:
            with nvdec.decoders_in_turn():
                videos = [nvdec.NvdecVideo(p, torch.device("cuda")) for p in paths]
            stamps = []
            for v in videos:
                n = []
                while True:
                    frames = v.take(nvdec.FRAMES_A_LAUNCH)
                    if not frames:
                        break
                    n.extend(nvdec.frame_pts(f) for f in frames)
                v.close()
                stamps.append(n)
            got[name] = stamps
        except Exception as exc:  # reported below
            errors.append(exc)

    threads = [threading.Thread(target=episode_opens, args=(n,), name=n) for n in ("a", "b")]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert not errors, errors
    assert set(got) == {"a", "b"}
    assert made in (["a"] * 3 + ["b"] * 3, ["b"] * 3 + ["a"] * 3)
    for stamps in got.values():
        assert [len(n) for n in stamps] == [ep.frames] * 3
        assert all(n == sorted(n) for n in stamps)


def test_a_one_gpu_nvdec_job_in_its_own_process_equals_cpu_decoding(data, tmp_path):
    # the CLI's NVDEC layout on a one-GPU node: the episodes as threads of this process, two
    # decoding at once, each cloud equal to CPU decoding's, the process's idle decoders ended
    import h5py

    from warp_obs.behavior.offline import dataset_name
    from warp_obs.behavior.video import nvdec
    from warp_obs.behavior.workers import EpisodeWorkers

    eps = [10, 20, 30]
    outs = {}
    for decoder in ("cpu", "nvdec"):
        pool = EpisodeWorkers(data, 0, 2, device="cuda", decoder=decoder, seed=0, out_dir=str(tmp_path / decoder))
        s = pool.run(eps)
        assert (s.done, s.failed) == (3, 0)
        outs[decoder] = {}
        for ep in eps:
            with h5py.File(tmp_path / decoder / "task-0000" / f"episode_{ep:08d}.hdf5") as f:
                outs[decoder][ep] = f[dataset_name(ep)][:]
    assert all((outs["cpu"][ep] == outs["nvdec"][ep]).all() for ep in eps)
    assert nvdec._IDLE == {}  # the job's decoders ended with it
