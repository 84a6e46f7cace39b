"""Drop-in with no code changes: OmniGibson's ``omnigibson.learning.utils.obs_utils`` served by
warp-obs, as ``cudf.pandas`` serves pandas.

    python -m warp_obs.patch script.py [args ...]
    python -m warp_obs.patch -m package.module [args ...]

run the script (or module) as ``__main__`` with the patch applied; in a program,
``warp_obs.patch()`` called before (or after) obs_utils is imported does the same. The names of
obs_utils that warp-obs reproduces (``SEED_NAMES``: the seed's functions and classes in
warp-obs's public API, same signatures and semantics, deliberate differences in README.md) are
replaced by warp-obs's; every other name stays the original's, and the original's own functions
call the replaced ones through the module's globals. An import hook patches the module when it
is first imported (so ``from omnigibson.learning.utils.obs_utils import depth_to_pcd`` anywhere,
later, gets warp-obs's); a module already imported is patched in place. ``warp_obs.unpatch()``
(or the handle's ``undo()``) puts the originals back and removes the hook; names that other
modules imported from obs_utils while patched stay bound to warp-obs's functions there.

Nothing here imports torch or Warp until obs_utils itself is imported.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.util
import os
import runpy
import sys
import threading
from typing import Dict, List, Optional

TARGET = "omnigibson.learning.utils.obs_utils"

# The seed's names whose semantics warp-obs reproduces (README's "What is in it", its
# deliberate differences documented there). Constants stay the original's (the same values,
# nothing to gain). semantic_class_name_to_id / _id_to_name stay too: OmniGibson's are built
# from the dataset's category list, which warp-obs does not ship (its ids follow the same md5
# rule, so instance_to_semantic agrees). OBS_LOADER_MAP goes with the loader classes it maps to.
SEED_NAMES = (
    "quat2mat", "euler2mat",
    "quantize_depth", "dequantize_depth",
    "depth_to_pcd", "process_fused_point_cloud",
    "downsample_pcd", "farthest_point_sampling",
    "generate_yuv_palette", "instance_id_to_instance", "instance_to_semantic", "instance_to_bbox",
    "find_non_overlapping_text_position", "overlay_bboxes_with_names", "get_consistent_color",
    "create_video_writer", "write_video",
    "VideoLoader", "RGBVideoLoader", "DepthVideoLoader", "SegVideoLoader", "OBS_LOADER_MAP",
    "rgbd_vid_to_pcd",
)

_lock = threading.RLock()


class Patch:
    """The applied patch: the import hook, and the originals of each module object patched.
    ``undo()`` restores them and removes the hook (a second call does nothing)."""

    def __init__(self, quiet: bool):
        self.quiet = quiet
        self.finder = _ObsUtilsFinder(self)
        self.originals: Dict[int, tuple] = {}  # id(module) -> (module, {name: original value})

    def apply(self, module) -> List[str]:
        """Replace ``module``'s names that warp-obs reproduces; returns them."""
        import warp_obs

        with _lock:
            names = [n for n in SEED_NAMES if n in vars(module)]
            saved = {n: vars(module)[n] for n in names}
            for n in names:
                setattr(module, n, getattr(warp_obs, n))
            if names:
                kept = self.originals.get(id(module), (module, {}))[1]
                # a reload re-runs the original: what it defined now is the original
                kept.update(saved)
                self.originals[id(module)] = (module, kept)
        if names and not self.quiet:
            print(f"warp-obs: {module.__name__} now serves {len(names)} of its names from warp-obs "
                  f"({', '.join(names)})", file=sys.stderr)
        return names

    def undo(self) -> None:
        global _current
        with _lock:
            if self.finder in sys.meta_path:
                sys.meta_path.remove(self.finder)
            for module, saved in self.originals.values():
                for name, value in saved.items():
                    setattr(module, name, value)
            self.originals.clear()
            if _current is self:
                _current = None


_current: Optional[Patch] = None


def patch(*, quiet: bool = False) -> Patch:
    """Make ``omnigibson.learning.utils.obs_utils`` serve warp-obs's functions: patch it in place
    if it is imported, and install an import hook that patches it when it is (again). One line
    on stderr says what was replaced (``quiet=True``: nothing). Calling it again returns the
    patch in force. Returns the handle; ``handle.undo()`` or ``unpatch()`` restores the
    originals."""
    global _current
    if not isinstance(quiet, bool):
        raise TypeError(f"quiet: expected a bool, got {type(quiet).__name__}")
    with _lock:
        if _current is not None:
            return _current
        handle = _current = Patch(quiet)
        sys.meta_path.insert(0, handle.finder)
        module = sys.modules.get(TARGET)
    if module is not None:
        handle.apply(module)
    return handle


def unpatch() -> None:
    """Undo ``patch()``: the originals back, the import hook removed (nothing when unpatched)."""
    with _lock:
        handle = _current
    if handle is not None:
        handle.undo()


class _ObsUtilsFinder(importlib.abc.MetaPathFinder):
    """Finds obs_utils through the other finders and wraps its loader, so that the module is
    patched right after the original has run."""

    def __init__(self, handle: Patch):
        self.handle = handle

    def find_spec(self, fullname, path=None, target=None):
        if fullname != TARGET:
            return None
        for finder in sys.meta_path:
            if finder is self or not hasattr(finder, "find_spec"):
                continue
            spec = finder.find_spec(fullname, path, target)
            if spec is not None:
                if spec.loader is not None and hasattr(spec.loader, "exec_module"):
                    spec.loader = _PatchingLoader(spec.loader, self.handle)
                return spec
        return None


class _PatchingLoader(importlib.abc.Loader):
    """The original loader (its source, file name and resources), patching after it executes."""

    def __init__(self, loader, handle: Patch):
        self._loader, self._handle = loader, handle

    def create_module(self, spec):
        return self._loader.create_module(spec)

    def exec_module(self, module):
        self._loader.exec_module(module)
        if self._handle.finder in sys.meta_path:  # not undone in the meantime
            self._handle.apply(module)

    def __getattr__(self, name):
        if name == "_loader":  # not set yet (a copy being made): no recursion
            raise AttributeError(name)
        return getattr(self._loader, name)


USAGE = """usage: python -m warp_obs.patch [-q] script.py [args ...]
       python -m warp_obs.patch [-q] -m module [args ...]

Run a Python script or module as __main__ with omnigibson.learning.utils.obs_utils served by
warp-obs (see warp_obs.patch). -q: no line saying what was replaced."""


def main(argv: Optional[List[str]] = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    quiet = False
    while args and args[0] in ("-q", "--quiet", "-h", "--help"):
        if args[0] in ("-h", "--help"):
            print(USAGE)
            return 0
        quiet = True
        args.pop(0)
    if not args or (args[0] == "-m" and len(args) < 2):
        print(USAGE, file=sys.stderr)
        return 2
    if args[0] == "-m":
        module, rest = args[1], args[2:]
        patch(quiet=quiet)  # first: finding the module imports its packages, which may import obs_utils
        try:
            found = importlib.util.find_spec(module)
        except (ImportError, ValueError):
            found = None
        if found is None:
            print(f"warp-obs: error: -m {module}: no module of that name", file=sys.stderr)
            return 2
        sys.argv = [module, *rest]  # runpy puts the module's file name in argv[0], as python -m does
        runpy.run_module(module, run_name="__main__", alter_sys=True)
        return 0
    script, rest = args[0], args[1:]
    if not os.path.isfile(script):
        print(f"warp-obs: error: {script}: no such file", file=sys.stderr)
        return 2
    patch(quiet=quiet)
    sys.argv = [script, *rest]
    sys.path[0] = os.path.dirname(os.path.abspath(script))  # as `python script.py` sets it
    runpy.run_path(script, run_name="__main__")
    return 0


if __name__ == "__main__":
    # run by the canonical module, so that the program's warp_obs.unpatch() finds this patch
    from warp_obs.patch import main as _main

    sys.exit(_main())
