"""The add-on package (``blender_addon/__init__.py``): it imports without torch."""

import subprocess
import sys

from tests.blender_addon.helpers import REPO


def test_addon_imports_without_torch():
    code = ("import sys; sys.modules['torch'] = None; sys.path.insert(0, %r); import blender_addon, "
            "blender_addon.rig.build, blender_addon.diffhead_formats.bundle, blender_addon.diffhead_formats.sequence; print('ok')") % str(REPO)
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0 and result.stdout.strip().endswith("ok"), result.stderr[-1500:]

