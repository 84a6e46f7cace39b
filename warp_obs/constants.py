"""Camera, intrinsics and depth-quantization constants of the BEHAVIOR-1K 2025 challenge data.

Same names and layout as OmniGibson (``omnigibson.learning.utils``), so code that indexes
``CAMERA_INTRINSICS["R1Pro"]["head"]`` keeps working after swapping the import.
"""

import numpy as np

ROBOT_CAMERA_NAMES = {
    "A1": {
        "external": "external::external_camera",
        "wrist": "external::wrist_camera",
    },
    # Dictionary order matters: it is the order of the 7-vectors in observation.cam_rel_poses.
    "R1Pro": {
        "left_wrist": "robot_r1::robot_r1:left_realsense_link:Camera:0",
        "right_wrist": "robot_r1::robot_r1:right_realsense_link:Camera:0",
        "head": "robot_r1::robot_r1:zed_link:Camera:0",
    },
}

HEAD_RESOLUTION = (720, 720)
WRIST_RESOLUTION = (480, 480)


def _intrinsics(f: float, c: float) -> np.ndarray:
    return np.array([[f, 0.0, c], [0.0, f, c], [0.0, 0.0, 1.0]], dtype=np.float32)


# Full-resolution intrinsics; point-cloud code divides by the downsample ratio and resets K[2, 2] = 1.
CAMERA_INTRINSICS = {
    "A1": {
        "external": _intrinsics(306.0, 360.0),
        "wrist": _intrinsics(388.6639, 240.0),
    },
    # in ROBOT_CAMERA_NAMES order, so a dict built by walking this one pairs each camera with
    # its cam_rel_poses slice
    "R1Pro": {
        "left_wrist": _intrinsics(388.6639, 240.0),
        "right_wrist": _intrinsics(388.6639, 240.0),
        "head": _intrinsics(306.0, 360.0),
    },
}


def camera_resolution(camera_id: str) -> tuple:
    """Full (height, width) of an R1Pro camera: the head camera is 720x720, the wrists 480x480."""
    return HEAD_RESOLUTION if camera_id == "head" else WRIST_RESOLUTION


def scaled_intrinsics(camera_id: str, downsample_ratio: int = 4, robot: str = "R1Pro") -> np.ndarray:
    """K of a camera at 1/downsample_ratio resolution, as the seed scales it: K / ratio in the
    constants' float32, with K[2, 2] reset to 1."""
    K = CAMERA_INTRINSICS[robot][camera_id] / np.float32(downsample_ratio)
    K[-1, -1] = 1.0
    return K


def downsampled_size(camera_id: str, downsample_ratio: int = 4) -> tuple:
    H, W = camera_resolution(camera_id)
    return H // downsample_ratio, W // downsample_ratio

# The seed's crop box in the robot base frame (x_min, x_max, y_min, y_max, z_min, z_max), metres.
DEFAULT_PCD_RANGE = (-0.2, 1.0, -1.0, 1.0, -0.2, 1.5)

# 2025 challenge depth videos: 14-bit log quantization of [MIN_DEPTH, MAX_DEPTH] metres.
MIN_DEPTH = 0.0
MAX_DEPTH = 10.0
DEPTH_SHIFT = 3.5
DEPTH_BITS = 14
