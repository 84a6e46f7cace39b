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
    "R1Pro": {
        "head": _intrinsics(306.0, 360.0),
        "left_wrist": _intrinsics(388.6639, 240.0),
        "right_wrist": _intrinsics(388.6639, 240.0),
    },
}

# 2025 challenge depth videos: 14-bit log quantization of [MIN_DEPTH, MAX_DEPTH] metres.
MIN_DEPTH = 0.0
MAX_DEPTH = 10.0
DEPTH_SHIFT = 3.5
DEPTH_BITS = 14
