"""The shared layer imports only numpy and the standard library, under one name for both halves."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
SHARED = REPO / "blender_addon" / "diffhead_formats"
MODULES = sorted(p.stem for p in SHARED.glob("*.py") if p.stem != "__init__")

#: modules that may use numpy; the others import the standard library only
USES_NUMPY = {"bundle", "engine_rig", "expression_presets", "npz", "sequence"}

# what importing ``module`` adds to sys.modules, by top-level name, besides the standard library,
# the package itself and (where allowed, imported first) numpy with everything numpy loads
PROBE = """
import importlib, json, sys, types
if {numpy}:
    import numpy
if {as_addon}:  # the add-on's package without running its __init__ (which needs bpy)
    addon = types.ModuleType("blender_addon")
    addon.__path__ = [{addon_dir!r}]
    sys.modules["blender_addon"] = addon
before = set(sys.modules)
importlib.import_module({module!r})
new = {{m.split(".")[0] for m in set(sys.modules) - before}}
print(json.dumps(sorted(new - set(sys.stdlib_module_names) - {{{module!r}.split(".")[0]}})))
"""


def _foreign_imports(module: str, numpy: bool, as_addon: bool = False) -> list[str]:
    code = PROBE.format(
        module=module, numpy=numpy, as_addon=as_addon, addon_dir=str(REPO / "blender_addon")
    )
    result = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True)
    assert result.returncode == 0, result.stderr[-2000:]
    return json.loads(result.stdout)


@pytest.mark.parametrize("name", MODULES)
def test_each_module_imports_only_numpy_and_the_standard_library(name):
    assert _foreign_imports(f"diffhead_formats.{name}", numpy=name in USES_NUMPY) == []


@pytest.mark.parametrize("name", MODULES)
def test_the_add_on_imports_the_same_files_as_its_subpackage(name):
    """Inside Blender the layer is ``<add-on>.diffhead_formats``: relative imports only, so it
    loads under that name too (here as ``blender_addon.diffhead_formats``; an absolute
    ``diffhead_formats`` import would show up as a foreign module)."""
    assert (
        _foreign_imports(
            f"blender_addon.diffhead_formats.{name}", numpy=name in USES_NUMPY, as_addon=True
        )
        == []
    )


def test_no_file_is_a_symlink_and_the_optimiser_imports_this_folder():
    """Blender's own extension build drops symlinked files: the layer is real files, installed
    (pyproject's package-dir) as the package the optimiser imports."""
    import diffhead_formats

    assert Path(diffhead_formats.__file__).resolve().parent == SHARED
    assert not [p for p in (REPO / "blender_addon").rglob("*") if p.is_symlink()]


def test_the_installed_packages_are_the_source_tree():
    """pyproject lists its packages by hand (the shared layer is mapped from inside the add-on):
    every package folder of the optimiser is in the list, and nothing else."""
    import tomllib

    config = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    found = {
        ".".join(p.parent.relative_to(REPO).parts)
        for p in (REPO / "optimizer").rglob("__init__.py")
    }
    assert set(config["packages"]) == found | {"diffhead_formats"}
    assert config["package-dir"] == {"diffhead_formats": "blender_addon/diffhead_formats"}
