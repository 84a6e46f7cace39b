"""warp-obs: BEHAVIOR-1K observation utilities (OmniGibson ``obs_utils``) on NVIDIA Warp.

Swap ``from omnigibson.learning.utils.obs_utils import ...`` for ``from warp_obs import ...``:
same names, signatures and semantics, on CPU or CUDA torch tensors.
"""

from .constants import (
    CAMERA_INTRINSICS,
    DEPTH_BITS,
    DEPTH_SHIFT,
    HEAD_RESOLUTION,
    MAX_DEPTH,
    MIN_DEPTH,
    ROBOT_CAMERA_NAMES,
    WRIST_RESOLUTION,
)
from .depth import dequantize_depth, quantize_depth
from .downsample import downsample_pcd, farthest_point_sampling
from .pointcloud import depth_to_pcd, process_fused_point_cloud
from .segmentation import (
    BBoxes,
    generate_yuv_palette,
    instance_id_to_instance,
    instance_to_bbox,
    instance_to_bbox_tensor,
    instance_to_semantic,
    palette_to_ids,
)
from .semantics import (
    register_semantic_class_names,
    semantic_class_id_to_name,
    semantic_class_name_to_id,
)
from .behavior.offline import rgbd_vid_to_pcd
from .behavior.ray_job import rgbd_vid_to_pcd_ray
from .behavior.video import (
    OBS_LOADER_MAP,
    DepthVideoLoader,
    RGBVideoLoader,
    SegVideoLoader,
    VideoLoader,
    create_video_writer,
    write_video,
)
from .viz import find_non_overlapping_text_position, get_consistent_color, overlay_bboxes_with_names
from .transforms import euler2mat, quat2mat
from .warmup import warmup

__version__ = "0.1.0"

__all__ = [
    "BBoxes",
    "DepthVideoLoader",
    "OBS_LOADER_MAP",
    "RGBVideoLoader",
    "SegVideoLoader",
    "VideoLoader",
    "create_video_writer",
    "rgbd_vid_to_pcd",
    "rgbd_vid_to_pcd_ray",
    "write_video",
    "CAMERA_INTRINSICS",
    "DEPTH_BITS",
    "DEPTH_SHIFT",
    "HEAD_RESOLUTION",
    "MAX_DEPTH",
    "MIN_DEPTH",
    "ROBOT_CAMERA_NAMES",
    "WRIST_RESOLUTION",
    "depth_to_pcd",
    "downsample_pcd",
    "farthest_point_sampling",
    "dequantize_depth",
    "euler2mat",
    "find_non_overlapping_text_position",
    "generate_yuv_palette",
    "get_consistent_color",
    "instance_id_to_instance",
    "instance_to_bbox",
    "instance_to_bbox_tensor",
    "instance_to_semantic",
    "overlay_bboxes_with_names",
    "palette_to_ids",
    "process_fused_point_cloud",
    "quantize_depth",
    "quat2mat",
    "register_semantic_class_names",
    "semantic_class_id_to_name",
    "semantic_class_name_to_id",
    "warmup",
]
