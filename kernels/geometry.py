"""Per-frame camera-to-base transforms, folded with the inverse intrinsics.

A pixel (u, v) with depth d maps to ``d * M @ [u, v, 1] + t`` where
``M = quat2mat(q) @ diag(1, -1, -1) @ inv(K)``: the seed's
``[R_rel @ euler2mat(pi, 0, 0) | t_rel]`` applied to ``d * inv(K) [u, v, 1]``.
M is built once per frame in float64 so the per-pixel kernels do 9 FMAs, and K may live on
the device (no host round trip, capturable in a CUDA graph).
"""

from typing import Optional

import warp as wp

from . import replay

BLOCK_DIM = 256

# fuse_fp off: no FMA contraction, so a point is rounded the same on the CPU and on CUDA and
# the crop and FPS downstream make the same choices on both
wp.set_module_options({"enable_backward": False, "fuse_fp": False, "block_dim": BLOCK_DIM})

@wp.func
def quat_xyzw_to_mat(qx: wp.float64, qy: wp.float64, qz: wp.float64, qw: wp.float64) -> wp.mat33d:
    n2 = qx * qx + qy * qy + qz * qz + qw * qw
    one = wp.float64(1.0)
    two = wp.float64(2.0)
    # q / |q| as the seed: a zero quaternion (0 / 0) or a non-finite one gives NaN, never a
    # plausible rotation. Any nonzero float32 quaternion has n2 > 0 in float64. The callers
    # check poses on the host first (warp_obs/_pose_check.py); this holds where they cannot
    # (a CUDA graph being captured).
    s = one / wp.sqrt(n2)
    x = qx * s
    y = qy * s
    z = qz * s
    w = qw * s
    return wp.mat33d(
        one - two * (y * y + z * z), two * (x * y - z * w), two * (x * z + y * w),
        two * (x * y + z * w), one - two * (x * x + z * z), two * (y * z - x * w),
        two * (x * z - y * w), two * (y * z + x * w), one - two * (x * x + y * y),
    )


@wp.kernel
def camera_to_base_kernel(
    # inputs
    poses: wp.array2d(dtype=wp.float32),
    K: wp.array3d(dtype=wp.float32),
    # outputs
    rot: wp.array2d(dtype=wp.mat33),
    pos: wp.array2d(dtype=wp.vec3),
):
    # camera i's pose is poses[b, 7 i : 7 i + 7]: every camera of a call in one launch
    i, b = wp.tid()
    c = 7 * i
    R = quat_xyzw_to_mat(
        wp.float64(poses[b, c + 3]), wp.float64(poses[b, c + 4]),
        wp.float64(poses[b, c + 5]), wp.float64(poses[b, c + 6]),
    )
    Kd = wp.mat33d(
        wp.float64(K[i, 0, 0]), wp.float64(K[i, 0, 1]), wp.float64(K[i, 0, 2]),
        wp.float64(K[i, 1, 0]), wp.float64(K[i, 1, 1]), wp.float64(K[i, 1, 2]),
        wp.float64(K[i, 2, 0]), wp.float64(K[i, 2, 1]), wp.float64(K[i, 2, 2]),
    )
    flip = wp.mat33d(
        wp.float64(1.0), wp.float64(0.0), wp.float64(0.0),
        wp.float64(0.0), wp.float64(-1.0), wp.float64(0.0),
        wp.float64(0.0), wp.float64(0.0), wp.float64(-1.0),
    )
    M = R * flip * wp.inverse(Kd)
    rot[i, b] = wp.mat33(M)
    pos[i, b] = wp.vec3(poses[b, c + 0], poses[b, c + 1], poses[b, c + 2])


def launch_camera_to_base(poses: wp.array, K: wp.array, rot: wp.array, pos: wp.array,
                          device: wp.DeviceLike, stream: Optional[wp.Stream] = None) -> None:
    """poses (B, P) float32 holding camera i's [x, y, z, qx, qy, qz, qw] at columns 7 i .. 7 i + 6
    (P >= 7 C); K (C, 3, 3) float32, camera i's intrinsics. Writes rot (C, B) mat33 and pos
    (C, B) vec3."""
    C, B = rot.shape
    replay.launch(
        camera_to_base_kernel, dim=(C, B), inputs=[poses, K], outputs=[rot, pos],
        device=device, stream=stream, block_dim=BLOCK_DIM,
    )
