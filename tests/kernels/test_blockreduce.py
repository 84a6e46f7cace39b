"""The block reductions of kernels/fps/common.py: the one-barrier block max (with its payload)
and scan against numpy, a fresh input every round so that a race between consecutive reductions
(the double-buffered partials) shows. On CUDA a block is 256 lanes; on the CPU one lane (the
functions return their input; the CPU's cooperative blocks take Warp's tile reductions,
tests/kernels/test_cpu_blocks.py)."""

import numpy as np
import pytest
import warp as wp

from warp_obs import _torch as wo_torch
from warp_obs.kernels.fps import common as br

ROUNDS = 6
BLOCKS = 5


@wp.kernel
def rounds_kernel(
    # inputs
    keys: wp.array3d(dtype=wp.int64),
    xyz: wp.array3d(dtype=wp.vec3),
    counts: wp.array3d(dtype=wp.int32),
    # outputs
    top: wp.array3d(dtype=wp.int64),
    point: wp.array3d(dtype=wp.vec3),
    prefix: wp.array3d(dtype=wp.vec2i),
):
    blk, lane = wp.tid()
    for r in range(keys.shape[0]):
        # a max, then a scan, alternating parities as the FPS kernels do
        v = br.max_point(br.point_value(keys[r, blk, lane], xyz[r, blk, lane]), r % 2)
        top[r, blk, lane] = v[0]
        point[r, blk, lane] = br.value_point(v)
        if br.native_reduce():
            prefix[r, blk, lane] = br.block_scan(counts[r, blk, lane], (r + 1) % 2)


def _lanes(device):
    return 256 if device.type == "cuda" else 1


def test_block_max_and_scan_equal_numpy(device, rng):
    lanes = _lanes(device)
    wdev = wo_torch.wp_device(device)  # torch.device('cuda') has no index
    shape = (ROUNDS, BLOCKS, lanes)
    # distinct keys (as the FPS keys, which carry a point's index), negative ones too, and
    # points with any float bits (negative zero, huge, tiny)
    n = int(np.prod(shape))
    keys = (rng.permutation(np.arange(n) - n // 2) * 7919 * (1 << 20)).reshape(shape).astype(np.int64)
    xyz = (rng.normal(size=shape + (3,)) * 10.0 ** rng.integers(-20, 20, shape + (3,))).astype(np.float32)
    xyz[0, 0, 0] = [-0.0, np.float32(3.4e38), np.float32(-1e-40)]
    counts = rng.integers(0, 9, shape).astype(np.int32)
    top = wp.zeros(shape, dtype=wp.int64, device=wdev)
    point = wp.zeros(shape, dtype=wp.vec3, device=wdev)
    prefix = wp.zeros(shape, dtype=wp.vec2i, device=wdev)
    wp.launch_tiled(rounds_kernel, dim=[BLOCKS],
                    inputs=[wp.array(keys, device=wdev), wp.array(xyz, dtype=wp.vec3, device=wdev),
                            wp.array(counts, device=wdev)],
                    outputs=[top, point, prefix], device=wdev, block_dim=256)
    top, point, prefix = top.numpy(), point.numpy(), prefix.numpy()
    win = keys.argmax(axis=2)
    for r in range(ROUNDS):
        for b in range(BLOCKS):
            assert (top[r, b] == keys[r, b].max()).all(), (r, b)
            want = xyz[r, b, win[r, b]]
            assert (point[r, b].view(np.uint32) == want.view(np.uint32)).all(), (r, b)
            c = counts[r, b].astype(np.int64)
            assert (prefix[r, b, :, 0] == np.cumsum(c) - c).all(), (r, b)
            assert (prefix[r, b, :, 1] == c.sum()).all(), (r, b)


def test_block_max_tie_keeps_the_lowest_lane(device):
    if device.type != "cuda":
        pytest.skip("a block of one lane has no ties")
    wdev = wo_torch.wp_device(device)  # torch.device('cuda') has no index
    shape = (2, 1, 256)
    keys = np.zeros(shape, np.int64)
    keys[:, 0, [37, 70, 200]] = 99  # three lanes, three warps, one key
    xyz = np.arange(np.prod(shape) * 3, dtype=np.float32).reshape(shape + (3,))
    out = [wp.zeros(shape, dtype=t, device=wdev) for t in (wp.int64, wp.vec3, wp.vec2i)]
    wp.launch_tiled(rounds_kernel, dim=[1], inputs=[wp.array(keys, device=wdev),
                                                     wp.array(xyz, dtype=wp.vec3, device=wdev),
                                                     wp.zeros(shape, dtype=wp.int32, device=wdev)],
                    outputs=out, device=wdev, block_dim=256)
    assert (out[0].numpy() == 99).all()
    assert (out[1].numpy()[:, 0] == xyz[:, 0, 37][:, None]).all()
