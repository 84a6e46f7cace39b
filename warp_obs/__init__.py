"""warp-obs: BEHAVIOR-1K observation utilities (OmniGibson ``obs_utils``) on NVIDIA Warp.

Swap ``from omnigibson.learning.utils.obs_utils import ...`` for ``from warp_obs import ...``:
same names, signatures and semantics, on CPU or CUDA torch tensors.
"""

import importlib
import types

# Public names load on first use (PEP 562): ``import warp_obs`` and the ``warp-obs`` command's
# argument parsing (its entry point imports this package first) stay free of torch, Warp and
# pandas, so --help, --version and argument errors answer at once. name -> its submodule.
_PUBLIC = {
    **dict.fromkeys(("CAMERA_INTRINSICS", "DEPTH_BITS", "DEPTH_SHIFT", "HEAD_RESOLUTION", "MAX_DEPTH", "MIN_DEPTH",
                     "ROBOT_CAMERA_NAMES", "WRIST_RESOLUTION"), "constants"),
    **dict.fromkeys(("dequantize_depth", "quantize_depth"), "depth"),
    **dict.fromkeys(("downsample_pcd", "farthest_point_sampling"), "downsample"),
    **dict.fromkeys(("depth_to_pcd", "process_fused_point_cloud"), "pointcloud"),
    **dict.fromkeys(("BBoxes", "generate_yuv_palette", "instance_id_to_instance", "instance_to_bbox",
                     "instance_to_bbox_tensor", "instance_to_semantic", "palette_to_ids"), "segmentation"),
    **dict.fromkeys(("register_semantic_class_names", "semantic_class_id_to_name", "semantic_class_name_to_id"),
                    "semantics"),
    "rgbd_vid_to_pcd": "behavior.offline",
    "rgbd_vid_to_pcd_ray": "behavior.ray_job",
    **dict.fromkeys(("OBS_LOADER_MAP", "CorruptVideoWarning", "DepthVideoLoader", "RGBVideoLoader", "SegVideoLoader",
                     "VideoLoader", "close_video_writer", "create_video_writer", "write_video"), "behavior.video"),
    **dict.fromkeys(("find_non_overlapping_text_position", "get_consistent_color", "overlay_bboxes_with_names"),
                    "viz"),
    **dict.fromkeys(("euler2mat", "quat2mat"), "transforms"),
    "warmup": "warmup",
    **dict.fromkeys(("patch", "unpatch"), "patch"),
}


def __getattr__(name: str):
    """A public name, imported from its submodule on first use and kept; a submodule
    (``warp_obs._torch``, ``warp_obs.kernels``, ...) imported on first attribute access."""
    where = _PUBLIC.get(name)
    if where is not None:
        value = getattr(importlib.import_module(f".{where}", __name__), name)
        globals()[name] = value
        return value
    if not name.startswith("__"):
        try:
            return importlib.import_module(f".{name}", __name__)
        except ModuleNotFoundError as exc:
            if exc.name != f"{__name__}.{name}":
                raise  # the submodule exists and one of its imports is missing: say that
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_PUBLIC))


class _Package(types.ModuleType):
    """The package module. Binding a submodule whose name is also a public function
    (``warp_obs.warmup``, ``warp_obs.patch``) as the import system does on its first import
    leaves the public function in place: ``warp_obs.warmup`` is always the function, as
    ``from .warmup import warmup`` made it."""

    def __setattr__(self, name, value):
        if (_PUBLIC.get(name) == name and isinstance(value, types.ModuleType)
                and value.__name__ == f"{__name__}.{name}"):
            return
        super().__setattr__(name, value)


__import__("sys").modules[__name__].__class__ = _Package

__version__ = "0.1.0"

__all__ = [
    "BBoxes",
    "CorruptVideoWarning",
    "DepthVideoLoader",
    "OBS_LOADER_MAP",
    "RGBVideoLoader",
    "SegVideoLoader",
    "VideoLoader",
    "close_video_writer",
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
    "patch",
    "unpatch",
]
