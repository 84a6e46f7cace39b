import os
import subprocess
import sys

import numpy as np
import pytest
import torch
import warp as wp

import warp_obs as wo
import oracle

CATEGORIES = ["apple", "coffee_table", "wine_bottle", "paper_towel_roll", "floors", "zz_unknown_thing"]


def random_scene(rng, n_objects=12, meshes=(1, 4)):
    """ins_id_mapping with several visual meshes per object, a robot, and unknown categories."""
    mapping = {0: "/World/scene_0/background", 1: "/World/scene_0/unlabelled"}
    next_id = int(rng.integers(2, 9))
    for j in range(n_objects):
        cat = CATEGORIES[int(rng.integers(len(CATEGORIES)))]
        obj = f"{cat}_{''.join(rng.choice(list('abcdefgh'), 6))}_{j}"
        for m in range(int(rng.integers(*meshes))):
            mapping[next_id] = f"/World/scene_0/{obj}/visual_mesh_{m}"
            next_id += int(rng.integers(1, 4))
    for m in range(3):
        mapping[next_id] = f"/World/scene_0/robot_r1/left_arm_link{m}/visual"
        next_id += 1
    return mapping


def random_ids(rng, ids, shape):
    """Blocky id images (runs of equal ids, like real segmentation) with stray pixels."""
    N, H, W = shape
    coarse = rng.choice(ids, size=(N, H // 4 + 1, W // 4 + 1))
    img = np.repeat(np.repeat(coarse, 4, 1), 4, 2)[:, :H, :W].copy()
    noise = rng.random(shape) < 0.02
    img[noise] = rng.choice(ids, size=int(noise.sum()))
    return img


@pytest.mark.parametrize("dtype", [torch.int32, torch.int64])
def test_instance_id_to_instance(device, rng, dtype):
    mapping = random_scene(rng)
    all_ids = list(mapping)
    unique = [i for i in all_ids if i in (0, 1) or rng.random() < 0.8]
    # pixels also hold ids the camera list lacks (-> -1) and ids beyond the table (-> -1)
    pool = all_ids + [max(all_ids) + 5]
    obs = random_ids(rng, pool, (3, 23, 31))
    got, got_map = wo.instance_id_to_instance(torch.tensor(obs, device=device).to(dtype), mapping, unique)
    want, want_map = oracle.instance_seg(obs, mapping, unique)
    assert got.dtype == torch.int64 and got.device.type == device.type
    assert got_map == want_map
    np.testing.assert_array_equal(got.cpu().numpy(), want)
    assert (want >= 2).any() and (want == -1).any()


@pytest.mark.skipif(not wp.is_cpu_available(), reason="needs Warp's CPU backend (the subprocess runs on the CPU)")
def test_instance_numbering_is_deterministic_across_processes():
    code = ("import torch, warp_obs as wo; m = {0:'/W/s/background', 1:'/W/s/u', 5:'/W/s/pear_a_0/m', "
            "6:'/W/s/apple_b_1/m', 7:'/W/s/fig_c_2/m', 9:'/W/s/apple_b_1/m2'}; "
            "print(wo.instance_id_to_instance(torch.zeros(1, 1, 1, dtype=torch.int64), m, [0, 1, 5, 6, 7, 9])[1])")
    outs = {subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                           env={**os.environ, "PYTHONHASHSEED": str(s)}).stdout for s in (1, 2, 3)}
    assert len(outs) == 1 and "apple_b_1" in outs.pop()


@pytest.mark.parametrize("is_instance_id", [True, False])
def test_instance_to_semantic(device, rng, is_instance_id):
    mapping = random_scene(rng)
    if not is_instance_id:
        mapping = {k: v.split("/")[3] for k, v in mapping.items()}
    # the robot's meshes are always listed, a random 85% of the rest
    unique = [i for i in mapping if "robot" in mapping[i] or rng.random() < 0.85] + [0, 1]
    obs = random_ids(rng, list(mapping) + [max(mapping) + 3], (4, 17, 19))
    got = wo.instance_to_semantic(torch.tensor(obs, device=device), mapping, unique, is_instance_id=is_instance_id)
    want = oracle.semantic_seg(obs, mapping, unique, is_instance_id)
    np.testing.assert_array_equal(got.cpu().numpy(), want)
    assert (want == oracle.md5_class_id("agent")).any()
    assert len(np.unique(want)) > 3


def test_semantic_class_ids_any_name():
    ids = wo.semantic_class_name_to_id()
    for name in ["apple", "never_seen_category_xyz", "agent", "background"]:
        assert ids[name] == oracle.md5_class_id(name)
        assert name in ids
    back = wo.semantic_class_id_to_name(["registered_name_abc"])
    assert back[oracle.md5_class_id("never_seen_category_xyz")] == "never_seen_category_xyz"
    assert back[oracle.md5_class_id("registered_name_abc")] == "registered_name_abc"


@pytest.mark.parametrize("dtype", [torch.int32, torch.int64])
def test_instance_to_bbox_matches_oracle(device, rng, dtype):
    mapping = {int(i): f"obj{i}" for i in rng.choice(60, size=25, replace=False)}
    unique = [k for k in mapping if rng.random() < 0.8] + [61]
    obs = random_ids(rng, np.arange(64), (5, 37, 45))
    obs[1] = 61  # a frame that only holds an id without a mapping entry
    got = wo.instance_to_bbox(torch.tensor(obs, device=device).to(dtype), mapping, unique)
    want = oracle.bboxes(obs, mapping, unique)
    assert got == [[tuple(int(v) for v in b) for b in frame] for frame in want]
    assert got[1] == [] and sum(map(len, got)) > 20
    t = wo.instance_to_bbox_tensor(torch.tensor(obs, device=device).to(dtype), mapping, unique)
    assert t.boxes.shape == (5, len([k for k in mapping if k in unique]), 4) and t.boxes.dtype == torch.int32
    assert t.boxes.device.type == device.type and t.valid.dtype == torch.bool


def test_instance_to_bbox_single_frame(device):
    obs = torch.zeros(6, 8, dtype=torch.int64, device=device)
    obs[2:4, 3:7] = 9
    assert wo.instance_to_bbox(obs, {9: "x", 4: "y"}, [9, 4]) == [[(3, 2, 6, 3, 9)]]


def test_generate_yuv_palette_is_seed_palette():
    for n in [1, 2, 7, 8, 9, 27, 64, 65, 120, 1000]:
        got = wo.generate_yuv_palette(n)
        assert got.dtype == np.uint8 and got.shape == (n, 3)
        np.testing.assert_array_equal(got, oracle.yuv_palette(n))


def test_palette_to_ids(device, rng):
    ids = rng.choice(5000, size=120, replace=False)
    pal = wo.generate_yuv_palette(120)
    truth = rng.integers(0, 120, size=(3, 20, 24))
    rgb = pal[truth].astype(np.int64) + rng.integers(-9, 10, size=(3, 20, 24, 3))  # lossy-video noise
    rgb = np.clip(rgb, 0, 255).astype(np.uint8)
    t = torch.tensor(rgb, device=device).movedim(-1, 1).contiguous().movedim(1, -1)
    got = wo.palette_to_ids(t, torch.tensor(ids))
    np.testing.assert_array_equal(got.cpu().numpy(), oracle.nearest_palette(rgb, pal, ids))
    assert (got.cpu().numpy() == ids[truth]).mean() > 0.5


def test_find_non_overlapping_text_position():
    f = wo.find_non_overlapping_text_position
    # room above: above
    assert f(50, 50, 90, 90, (20, 10), [], 200, 200) == (50, 35, (45, 20, 75, 40))
    # top edge: below
    assert f(50, 5, 90, 40, (20, 10), [], 200, 200)[:2] == (50, 55)
    # above taken by an occupied rect: below
    assert f(50, 50, 90, 90, (20, 10), [(40, 15, 80, 45)], 200, 200)[:2] == (50, 105)
    # nothing fits: the first candidate anyway
    assert f(0, 0, 10, 10, (500, 500), [], 20, 20)[:2] == (0, -505)


def test_get_consistent_color_stable_across_processes():
    code = "import warp_obs as wo; print([wo.get_consistent_color(i) for i in (3, 17, 'x')])"
    outs = {subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                           env={**os.environ, "PYTHONHASHSEED": str(s)}).stdout for s in (0, 1, 2)}
    assert len(outs) == 1
    colors = [wo.get_consistent_color(i) for i in range(200)]
    assert len(set(colors)) > 50 and all(0 <= c <= 255 for rgb in colors for c in rgb)


def test_overlay_bboxes_with_names():
    pytest.importorskip("cv2")
    img = np.full((120, 160, 3), 30, dtype=np.uint8)
    out = wo.overlay_bboxes_with_names(img, [(20, 40, 60, 90, 5), (80, 10, 150, 50, 6)],
                                       {5: "apple", 6: "table"}, ["apple"])
    assert out.shape == img.shape and (img == 30).all(), "input must not be modified"
    color = wo.get_consistent_color(5)
    assert tuple(out[65, 20]) == color and tuple(out[40, 40]) == color  # left and top edges
    assert (out[30, 100] == 30).all(), "a box not task-relevant is not drawn"
    # white text, antialiased: OpenCV builds differ in the exact peak (255 here, 252 on the GPU node)
    assert (out[20:40, 20:60].min(-1) >= 240).any(), "white label text above the box"


def test_bad_inputs():
    with pytest.raises(TypeError, match="obs"):
        wo.instance_to_semantic(torch.rand(2, 3, 3), {}, [0])
    with pytest.raises(ValueError, match="unique_ins_ids"):
        wo.instance_to_semantic(torch.zeros(2, 3, 3, dtype=torch.int64), {}, [])
    with pytest.raises(KeyError, match="instance id 7"):
        wo.instance_id_to_instance(torch.zeros(1, 2, 2, dtype=torch.int64), {0: "/a/b/c"}, [0, 7])
    with pytest.raises(ValueError, match="prim path"):
        wo.instance_id_to_instance(torch.zeros(1, 2, 2, dtype=torch.int64), {5: "apple"}, [5])
    with pytest.raises(ValueError, match="obs"):
        wo.instance_to_bbox(torch.zeros(2, 2, 2, 2, dtype=torch.int64), {1: "a"}, [1])
    with pytest.raises(TypeError, match="rgb"):
        wo.palette_to_ids(torch.zeros(1, 2, 2, 3), [1])


def test_id_tables_are_copied_once_by_value(device):
    from warp_obs import _torch as tb

    a = np.array([-1, -1, 5, 7], dtype=np.int64)
    t1 = tb.device_copy(a, device)
    assert tb.device_copy(a.copy(), device) is t1, "equal tables: one device copy"
    a[3] = 8  # the caller changes its array: the kept copy does not follow, a new value gets its own
    t2 = tb.device_copy(a, device)
    assert t2 is not t1 and t2.cpu().tolist() == [-1, -1, 5, 8] and t1.cpu().tolist() == [-1, -1, 5, 7]
    assert tb.device_copy(a.astype(np.int32), device) is not t2, "the dtype is part of the value"
    # the same ids through instance_to_semantic twice: equal results, both right
    m = {2: "/W/s/apple_b_1/m", 3: "/W/s/robot_r1_0/m"}
    obs = torch.tensor([[[0, 2, 3, 9]]], device=device)
    first = wo.instance_to_semantic(obs, m, [0, 1, 2, 3])
    again = wo.instance_to_semantic(obs, m, [0, 1, 2, 3])
    ids = wo.semantic_class_name_to_id()
    assert first.cpu().tolist() == [[[-1, ids["apple"], ids["agent"], -1]]] and torch.equal(first, again)
    for i in range(tb._HOST_COPIES.size + 3):  # a bounded cache
        tb.device_copy(np.arange(i + 10, dtype=np.int64), device)
    assert len(tb._HOST_COPIES) == tb._HOST_COPIES.size


# ids of any int64 value: near 2**40, near 2e9 (int32's top), negative, int64's ends. The seed's
# table of max(id) + 1 entries would be 8 TiB for 2**40 (16 GB for 2e9): memory must follow the
# number of ids, not their size, with results equal to the numpy oracle's `obs == id` masks
LARGE_IDS = {torch.int64: [2**40 - 3, 2**40 + 11, 2_000_000_011, -7, -2**63 + 5, 2**63 - 2, 5],
             torch.int32: [2_000_000_011, 2_147_483_000, -7, -2_147_483_000, 5]}


def _large_scene(rng, dtype):
    ids = LARGE_IDS[dtype]
    objs = ["apple_abc_0", "robot_r1", "coffee_table_xy_1", "floors_q_2"]
    mapping = {0: "/World/scene_0/background", 1: "/World/scene_0/unlabelled"}
    for i in ids:
        mapping[i] = f"/World/scene_0/{objs[int(rng.integers(len(objs)))]}/visual_mesh_{i % 3}"
    unique = [0, 1] + [i for i in ids if i != ids[1]]  # one mapped id the camera did not list
    # pixels also hold ids nobody lists, beyond every table and below zero
    pool = list(mapping) + [ids[0] + 1, -8, 6, 2_000_000_012]
    return mapping, unique, pool


@pytest.mark.parametrize("dtype", [torch.int32, torch.int64])
def test_large_and_negative_ids_are_exact_in_little_memory(device, rng, dtype):
    import tracemalloc

    mapping, unique, pool = _large_scene(rng, dtype)
    obs = random_ids(rng, np.array(pool, dtype=np.int64), (3, 21, 26))
    t = torch.tensor(obs, device=device).to(dtype)
    tracemalloc.start()
    try:
        got, got_map = wo.instance_id_to_instance(t, mapping, unique)
        sem = wo.instance_to_semantic(t, mapping, unique)
        boxes = wo.instance_to_bbox(t, mapping, unique)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 8 * 2**20, f"{peak} bytes traced: a table sized by the ids' values?"
    want, want_map = oracle.instance_seg(obs, mapping, unique)
    assert got_map == want_map
    np.testing.assert_array_equal(got.cpu().numpy(), want)
    np.testing.assert_array_equal(sem.cpu().numpy(), oracle.semantic_seg(obs, mapping, unique))
    assert boxes == [[tuple(int(v) for v in b) for b in frame] for frame in oracle.bboxes(obs, mapping, unique)]
    assert (want >= 2).any() and (want == -1).any() and any(b[4] < 0 for f in boxes for b in f)


def test_instance_id_near_2e9_without_a_2e9_table(device):
    # one 2e9 id in a 1x1 image: the seed's lookup (2e9 + 1 int64) took 16 GB
    obs = torch.tensor([[[2_000_000_000, 0]]], device=device)
    m = {0: "/W/s/background", 2_000_000_000: "/W/s/apple_b_1/m"}
    seg, names = wo.instance_id_to_instance(obs, m, [0, 2_000_000_000])
    assert seg.cpu().tolist() == [[[2, 0]]] and names[2] == "apple_b_1"
    assert wo.instance_to_bbox(obs, {2**40: "x", 2_000_000_000: "y"}, [2**40, 2_000_000_000]) == [
        [(0, 0, 0, 0, 2_000_000_000)]]


@pytest.mark.parametrize("dtype", [torch.uint8, torch.int32, torch.int64])
def test_sorted_and_dense_lookups_agree_on_small_ids(device, rng, dtype, monkeypatch):
    from warp_obs import segmentation as seg

    mapping = random_scene(rng)
    unique = [i for i in mapping if i in (0, 1) or rng.random() < 0.8]
    obs = torch.tensor(random_ids(rng, list(mapping) + [max(mapping) + 5], (2, 6, 9)), device=device).to(dtype)
    dense = (wo.instance_id_to_instance(obs, mapping, unique)[0], wo.instance_to_semantic(obs, mapping, unique),
             wo.instance_to_bbox(obs, mapping, unique))
    monkeypatch.setattr(seg, "DENSE_MIN_ENTRIES", 0)  # obs.numel() // 8 < max id: the sorted form
    assert not seg._dense(unique, obs.numel())
    sorted_ = (wo.instance_id_to_instance(obs, mapping, unique)[0], wo.instance_to_semantic(obs, mapping, unique),
               wo.instance_to_bbox(obs, mapping, unique))
    assert torch.equal(dense[0], sorted_[0]) and torch.equal(dense[1], sorted_[1]) and dense[2] == sorted_[2]


def test_ids_outside_int64_are_refused():
    with pytest.raises(ValueError, match="unique_ins_ids.*int64"):
        wo.instance_to_semantic(torch.zeros(1, 2, 2, dtype=torch.int64), {}, [0, 2**63])


def test_palette_to_ids_large_and_negative_ids(device):
    ids = torch.tensor([2**40 + 1, -3, 2_000_000_000, 2**63 - 1])
    pal = wo.generate_yuv_palette(4)
    rgb = torch.tensor(pal[[[3, 0], [1, 2]]][None], device=device)  # (1, 2, 2, 3)
    assert wo.palette_to_ids(rgb, ids).cpu().tolist() == [[[2**63 - 1, 2**40 + 1], [-3, 2_000_000_000]]]


def test_register_semantic_class_names_takes_a_string_as_one_name():
    from warp_obs import semantics

    wo.register_semantic_class_names("kitchen_island_test")
    back = wo.semantic_class_id_to_name()
    assert back[oracle.md5_class_id("kitchen_island_test")] == "kitchen_island_test"
    assert "k" not in semantics._REGISTERED and "kitchen_island_test" in semantics._REGISTERED
    assert wo.semantic_class_id_to_name("sink_test")[oracle.md5_class_id("sink_test")] == "sink_test"
    with pytest.raises(TypeError, match=r"names\[1\]"):
        wo.register_semantic_class_names(["ok_name", 7])
    with pytest.raises(TypeError, match="names"):
        wo.register_semantic_class_names(5)


def test_strict_semantic_class_lookup_raises_like_omnigibson():
    strict = wo.semantic_class_name_to_id(strict=True)
    assert strict["agent"] == oracle.md5_class_id("agent")  # special classes are always known
    wo.semantic_class_name_to_id()["looked_up_only_test"]  # the md5 default answers and remembers...
    with pytest.raises(KeyError, match="looked_up_only_test.*not registered"):
        strict["looked_up_only_test"]  # ...but only registered names pass the strict lookup
    wo.register_semantic_class_names(["registered_test"])
    assert strict["registered_test"] == oracle.md5_class_id("registered_test") and "registered_test" in strict
    assert "never_test" not in strict and strict.get("never_test") is None
    with pytest.raises(TypeError, match="strict"):
        wo.semantic_class_name_to_id(strict="yes")
