import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]

INSTALL = """
import sys
import bpy
bpy.ops.wm.read_homefile(use_empty=True)
assert bpy.ops.extensions.package_install_files(filepath=sys.argv[1], repo="user_default",
                                                enable_on_install=True) == {"FINISHED"}
assert "bl_ext.user_default.diffhead" in bpy.context.preferences.addons
assert bpy.ops.diffhead.import_avatar(directory=sys.argv[2]) == {"FINISHED"}
print("installed and imported", sorted(o.type for o in bpy.data.objects))
"""


def test_build_writes_an_extension_zip(tmp_path):
    sys.path.insert(0, str(REPO))
    import build_addon

    path = build_addon.build(tmp_path)
    assert path.name == f"diffhead-{build_addon.addon_version()}.zip"
    names = zipfile.ZipFile(path).namelist()
    assert {"blender_manifest.toml", "__init__.py", "diffhead_formats/bundle.py", "rig/build.py", "operators.py"} <= set(names)
    assert not any("__pycache__" in n or n.startswith("tests") for n in names)
    # the shared layer is packaged as it is in the repository, the one copy the optimiser imports too
    import diffhead_formats.bundle

    shared = Path(diffhead_formats.bundle.__file__).resolve()
    assert shared == REPO / "blender_addon" / "diffhead_formats" / "bundle.py"
    assert zipfile.ZipFile(path).read("diffhead_formats/bundle.py") == shared.read_bytes()
    assert "bl_info" in zipfile.ZipFile(path).read("__init__.py").decode()


def test_zip_installs_into_blender_and_imports_a_bundle(tmp_path, smoke_bundle):
    pytest.importorskip("bpy")
    sys.path.insert(0, str(REPO))
    import build_addon

    path = build_addon.build(tmp_path / "dist")
    env = {**os.environ, "BLENDER_USER_RESOURCES": str(tmp_path / "blender_user")}  # keep ~ clean
    result = subprocess.run([sys.executable, "-c", INSTALL, str(path), str(smoke_bundle)], env=env,
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-2000:]
    assert "installed and imported ['ARMATURE', 'MESH']" in result.stdout
