"""``warp_obs.patch()`` and ``python -m warp_obs.patch``: OmniGibson's obs_utils served by warp-obs
with no change to the caller's code. A stand-in ``omnigibson`` package of that module name is
written for each test (the seed's function names, with bodies that say they are the original's,
and names warp-obs lacks)."""

import subprocess
import sys
import textwrap

import pytest

import warp_obs

TARGET = "omnigibson.learning.utils.obs_utils"

OBS_UTILS = '''
"""Stand-in for OmniGibson's obs_utils: a few of its names, marked as the original's."""
ORIGINAL = True
MIN_DEPTH = 0.0


def depth_to_pcd(*args, **kwargs):
    return "original depth_to_pcd"


def process_fused_point_cloud(*args, **kwargs):
    return "original process_fused_point_cloud"


def quantize_depth(*args, **kwargs):
    return "original quantize_depth"


class VideoLoader:
    pass


def only_in_omnigibson():
    return "original only_in_omnigibson"


def semantic_class_name_to_id():
    # OmniGibson's is built from the dataset's category list: warp-obs leaves it alone
    return "original semantic_class_name_to_id"


def fused_through_the_module_global(*args):
    # an original function that calls a replaced one by its module-global name
    return process_fused_point_cloud(*args)
'''


def _write_standin(root):
    pkg = root / "omnigibson"
    (pkg / "learning" / "utils").mkdir(parents=True)
    for init in (pkg, pkg / "learning", pkg / "learning" / "utils"):
        (init / "__init__.py").write_text("")
    (pkg / "learning" / "utils" / "obs_utils.py").write_text(OBS_UTILS)
    (root / "uses_it.py").write_text(textwrap.dedent("""
        from omnigibson.learning.utils.obs_utils import process_fused_point_cloud, only_in_omnigibson
    """))


@pytest.fixture
def standin(tmp_path, monkeypatch):
    _write_standin(tmp_path)
    monkeypatch.syspath_prepend(str(tmp_path))
    yield tmp_path
    warp_obs.unpatch()
    for name in [m for m in sys.modules if m == "omnigibson" or m.startswith("omnigibson.") or m == "uses_it"]:
        del sys.modules[name]


def test_patch_before_import_serves_warp_obs_functions(standin, capfd):
    handle = warp_obs.patch()
    from omnigibson.learning.utils.obs_utils import (VideoLoader, depth_to_pcd, only_in_omnigibson,
                                                     process_fused_point_cloud)

    from warp_obs.behavior.video import VideoLoader as OurLoader
    assert process_fused_point_cloud is warp_obs.process_fused_point_cloud
    assert depth_to_pcd is warp_obs.depth_to_pcd and VideoLoader is OurLoader
    # names warp-obs lacks stay the original's; so do constants
    assert only_in_omnigibson() == "original only_in_omnigibson"
    ou = sys.modules[TARGET]
    assert ou.ORIGINAL is True and ou.MIN_DEPTH == 0.0
    assert ou.semantic_class_name_to_id() == "original semantic_class_name_to_id"
    assert ou.fused_through_the_module_global.__module__ == TARGET
    # a module imported after the patch sees the patched functions
    import uses_it
    assert uses_it.process_fused_point_cloud is warp_obs.process_fused_point_cloud
    assert uses_it.only_in_omnigibson is ou.only_in_omnigibson
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith(f"warp-obs: {TARGET} now serves 4 of its names from warp-obs (") and \
        "depth_to_pcd" in err[0] and "process_fused_point_cloud" in err[0] and "only_in" not in err[0], err
    handle.undo()
    assert ou.process_fused_point_cloud() == "original process_fused_point_cloud"
    assert ou.VideoLoader is not OurLoader and ou.quantize_depth() == "original quantize_depth"


def test_patch_after_import_patches_in_place_and_unpatch_restores(standin, capfd):
    import omnigibson.learning.utils.obs_utils as ou

    before = dict(vars(ou))
    warp_obs.patch()
    assert ou.quantize_depth is warp_obs.quantize_depth
    # the original's own functions call the replaced names through the module's globals
    assert ou.fused_through_the_module_global.__globals__["process_fused_point_cloud"] is \
        warp_obs.process_fused_point_cloud
    assert "now serves 4 of its names" in capfd.readouterr().err
    warp_obs.unpatch()
    assert {k: v for k, v in vars(ou).items()} == before
    assert not any(type(f).__name__ == "_ObsUtilsFinder" for f in sys.meta_path)
    # after unpatching, a fresh import is the original's again
    del sys.modules[TARGET]
    import omnigibson.learning.utils.obs_utils as again
    assert again.process_fused_point_cloud() == "original process_fused_point_cloud"
    assert capfd.readouterr().err == ""


def test_patch_twice_is_one_patch(standin, capfd):
    assert warp_obs.patch() is warp_obs.patch()
    import omnigibson.learning.utils.obs_utils as ou
    assert ou.depth_to_pcd is warp_obs.depth_to_pcd
    assert capfd.readouterr().err.count("now serves") == 1
    assert sum(type(f).__name__ == "_ObsUtilsFinder" for f in sys.meta_path) == 1
    warp_obs.unpatch()
    warp_obs.unpatch()  # a second undo is a no-op
    assert ou.depth_to_pcd() == "original depth_to_pcd"


def test_the_original_module_keeps_its_loader_details(standin):
    warp_obs.patch()
    import importlib

    import omnigibson.learning.utils.obs_utils as ou
    assert ou.__file__.endswith("obs_utils.py") and ou.__spec__.origin == ou.__file__
    assert "only_in_omnigibson" in ou.__loader__.get_source(TARGET)
    importlib.reload(ou)  # a reload runs the original again, and patches it again
    assert ou.depth_to_pcd is warp_obs.depth_to_pcd


SCRIPT = """
import sys
from omnigibson.learning.utils.obs_utils import process_fused_point_cloud, only_in_omnigibson
print(process_fused_point_cloud.__module__.split(".")[0], only_in_omnigibson(), sys.argv[1:], __name__)
"""


@pytest.mark.parametrize("as_module", [False, True])
def test_python_m_warp_obs_patch_runs_a_script_patched(standin, as_module):
    (standin / "script.py").write_text(SCRIPT)
    target = ["-m", "script"] if as_module else [str(standin / "script.py")]
    r = subprocess.run([sys.executable, "-m", "warp_obs.patch", *target, "--flag", "x"], cwd=standin,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.split() == ["warp_obs", "original", "only_in_omnigibson", "['--flag',", "'x']",
                                "__main__"], r.stdout
    assert f"warp-obs: {TARGET} now serves 4 of its names from warp-obs" in r.stderr
    assert "RuntimeWarning" not in r.stderr, r.stderr


def test_python_m_warp_obs_patch_usage_and_exit_status(standin):
    r = subprocess.run([sys.executable, "-m", "warp_obs.patch"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "usage" in r.stderr.lower(), r.stderr
    (standin / "fails.py").write_text("import sys; sys.exit(3)")
    r = subprocess.run([sys.executable, "-m", "warp_obs.patch", str(standin / "fails.py")], capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 3, r.stderr
    r = subprocess.run([sys.executable, "-m", "warp_obs.patch", str(standin / "nosuch.py")], capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 2 and "nosuch.py" in r.stderr and "Traceback" not in r.stderr, r.stderr
