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
print("installed and imported", sorted(o.type for o in bpy.data.objects if not o.name.startswith("WGT-")))
"""


def test_build_writes_an_extension_zip(tmp_path):
    sys.path.insert(0, str(REPO))
    import build_addon

    path = build_addon.build(tmp_path)
    assert path.name == f"diffhead-{build_addon.addon_version()}.zip"
    names = zipfile.ZipFile(path).namelist()
    assert {
        "blender_manifest.toml",
        "__init__.py",
        "diffhead_formats/bundle.py",
        "rig/build.py",
        "operators.py",
    } <= set(names)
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
    result = subprocess.run(
        [sys.executable, "-c", INSTALL, str(path), str(smoke_bundle)],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    assert "installed and imported ['ARMATURE', 'MESH']" in result.stdout


def _blender_ext_cli() -> Path:
    """Blender's own extension command line (``blender --command extension``), shipped in the bpy wheel."""
    import importlib.util

    spec = importlib.util.find_spec("bpy")
    if spec is None or spec.origin is None:
        pytest.skip("bpy is not installed")
    found = sorted(Path(spec.origin).parent.glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
    assert found, f"no blender_ext.py under {Path(spec.origin).parent}"
    return found[-1]


def _blender_build(out: Path) -> Path:
    """The add-on packaged by ``blender_ext.py build`` into ``out``: the zip's path."""
    out.mkdir()
    result = subprocess.run(
        [
            sys.executable,
            str(_blender_ext_cli()),
            "build",
            "--source-dir",
            str(REPO / "blender_addon"),
            "--output-dir",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    (path,) = out.glob("diffhead-*.zip")
    return path


def test_blenders_validator_accepts_the_manifest():
    """What extensions.blender.org and ``blender --command extension validate`` check: the lengths
    of tagline and permissions, the tags, the platforms."""
    result = subprocess.run(
        [sys.executable, str(_blender_ext_cli()), "validate", str(REPO / "blender_addon")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    print(result.stdout.strip())
    assert result.returncode == 0 and "Success" in result.stdout, result.stdout + result.stderr


def test_the_manifest_installs_on_every_platform():
    """Issue 27 #11: a pure-Python extension names no ``platforms`` (Blender then offers it on all,
    ARM Linux and Windows on ARM included); a list refuses the installs it leaves out."""
    import tomllib

    manifest = tomllib.loads((REPO / "blender_addon" / "blender_manifest.toml").read_text())
    assert "platforms" not in manifest, manifest.get("platforms")
    assert not [
        p
        for p in (REPO / "blender_addon").rglob("*")
        if p.suffix in (".so", ".pyd", ".dll", ".whl")
    ]


def test_blenders_own_build_installs_enables_and_imports(tmp_path, smoke_bundle):
    """``blender_ext.py build`` (Blender's packaging, which follows no links and packs only the
    add-on folder) gives a zip that installs, enables and imports a bundle."""
    path = _blender_build(tmp_path / "dist")
    names = set(zipfile.ZipFile(path).namelist())
    assert {
        "blender_manifest.toml",
        "__init__.py",
        "diffhead_formats/bundle.py",
        "diffhead_formats/sequence.py",
        "rig/build.py",
        "batch.py",
    } <= names
    assert not any(
        "__pycache__" in n or n.endswith(".pyc") or n.startswith("tests/") for n in names
    )
    env = {**os.environ, "BLENDER_USER_RESOURCES": str(tmp_path / "blender_user")}
    result = subprocess.run(
        [sys.executable, "-c", INSTALL, str(path), str(smoke_bundle)],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    assert "installed and imported ['ARMATURE', 'MESH']" in result.stdout


BATCH_FROM_EXTENSION = """
import sys
import bpy
bpy.ops.wm.read_homefile(use_empty=True)
assert bpy.ops.extensions.package_install_files(filepath=sys.argv[1], repo="user_default",
                                                enable_on_install=True) == {"FINISHED"}
from bl_ext.user_default.diffhead import batch, registration
assert registration._Registered.cli is not None  # `blender --command diffhead ...` is registered
bundle, out = sys.argv[2], sys.argv[3]
code = batch.main(["import", bundle, "--out", out + "/head.blend"])
code += batch.main(["export", bundle, "--format", "glb", "--out", out + "/head.glb"])
print("batch codes", code)
sys.exit(code)
"""


def test_batch_runs_from_inside_the_installed_extension(tmp_path, smoke_bundle):
    """The installed package (Blender's own build) runs its batch commands by their package
    name, as ``blender --command diffhead`` calls them, and the process exits (4.5 too)."""
    pytest.importorskip("bpy")
    path = _blender_build(tmp_path / "dist")
    env = {**os.environ, "BLENDER_USER_RESOURCES": str(tmp_path / "blender_user")}
    result = subprocess.run(
        [sys.executable, "-c", BATCH_FROM_EXTENSION, str(path), str(smoke_bundle), str(tmp_path)],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
    assert "batch codes 0" in result.stdout
    assert (tmp_path / "head.blend").stat().st_size > 0 and (tmp_path / "head.glb").read_bytes()[
        :4
    ] == b"glTF"
