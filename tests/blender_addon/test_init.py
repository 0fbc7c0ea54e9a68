"""The add-on package (``blender_addon/__init__.py``): it imports without torch, and Blender's
add-on reload brings every one of its modules back afresh."""

import subprocess
import sys

import pytest

from tests.blender_addon.helpers import ENV, REPO


def test_addon_imports_without_torch():
    code = (
        f"import sys; sys.modules['torch'] = None; sys.path.insert(0, {str(REPO)!r}); import blender_addon, "
        "blender_addon.rig.build, blender_addon.diffhead_formats.bundle, "
        "blender_addon.diffhead_formats.sequence; print('ok')"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0 and result.stdout.strip().endswith("ok"), result.stderr[-1500:]


RELOAD = """
import importlib, pkgutil, sys
import bpy
import blender_addon
bpy.ops.wm.read_homefile(use_empty=True)
blender_addon.register()
for info in pkgutil.walk_packages(blender_addon.__path__, "blender_addon."):  # every module of the add-on
    importlib.import_module(info.name)
before = {n: m for n, m in sys.modules.items() if n.startswith("blender_addon.")}
blender_addon.unregister()
importlib.reload(blender_addon)  # what Blender's add-on reload does between unregister and register
blender_addon.register()
for info in pkgutil.walk_packages(blender_addon.__path__, "blender_addon."):
    importlib.import_module(info.name)
after = {n: m for n, m in sys.modules.items() if n.startswith("blender_addon.")}
stale = sorted(n for n in before if after[n] is before[n])
assert not stale and set(after) == set(before), (stale, set(after) ^ set(before))
assert bpy.types.DIFFHEAD_OT_generate is sys.modules["blender_addon.operators"].DIFFHEAD_OT_generate
assert bpy.ops.diffhead.import_avatar.poll() and bpy.context.scene.diffhead.prompt == "a zombie"
blender_addon.unregister()
print("reloaded", len(before), "modules")
"""


def test_reload_brings_back_every_module():
    """Blender reloads the package on re-registration: every add-on module (the shared layer's
    too) must come back as a new module, none kept from before (a stale ``from .x import y``)."""
    pytest.importorskip("bpy")
    result = subprocess.run(
        [sys.executable, "-c", RELOAD], env=ENV, capture_output=True, text=True, timeout=300
    )
    assert result.returncode == 0, result.stderr[-2000:]
    assert "reloaded" in result.stdout


def test_unregistering_twice_at_exit_is_quiet(blender):
    """Issue 27 #10: at the end of a session Python's ``atexit`` hook unregisters the add-on,
    then Blender disables it: the second ``unregister`` does nothing (it raised
    ``AttributeError: 'PoseBone' has no attribute 'diffhead_rotation'`` at every exit)."""
    from blender_addon import registration

    registration._at_exit()  # Python's atexit hook
    registration.unregister()  # Blender's own disable; the fixture unregisters a third time
    assert not hasattr(blender.types.Scene, "diffhead") and not hasattr(
        blender.types, "DIFFHEAD_OT_generate"
    )
