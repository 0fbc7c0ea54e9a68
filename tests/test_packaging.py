"""What a wheel of diffhead holds: ``pyproject.toml``'s package list is every package of the
tree, and its package data covers every file a package reads at run time (the shipped world,
the sample clip, the viewer page, the gallery prompts). An editable install hides a package
missing from the list; a wheel would not have it."""

from __future__ import annotations

import fnmatch
import subprocess
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _config() -> dict:
    return tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]


def _matches(relative: str, glob: str) -> bool:
    """setuptools' package-data glob: ``*`` within one path segment (no ``**`` here)."""
    parts, pattern = relative.split("/"), glob.split("/")
    return len(parts) == len(pattern) and all(map(fnmatch.fnmatchcase, parts, pattern))


def _package_folder(name: str, package_dir: dict[str, str]) -> Path:
    head, _, rest = name.partition(".")
    root = REPO / package_dir.get(head, head)
    return root.joinpath(*rest.split(".")) if rest else root


def test_the_package_list_is_every_package_of_the_tree():
    config = _config()
    listed = set(config["packages"])
    found = {"diffhead_formats"} | {
        ".".join(init.parent.relative_to(REPO).parts)
        for init in (REPO / "optimizer").rglob("__init__.py")
        if "__pycache__" not in init.parts
    }
    assert listed == found, (sorted(found - listed), sorted(listed - found))


def test_package_data_covers_every_tracked_data_file():
    config = _config()
    package_dir, data = config["package-dir"], config["package-data"]
    tracked = subprocess.run(
        ["git", "ls-files", "optimizer", "blender_addon/diffhead_formats"],
        cwd=REPO,
        capture_output=True,
        text=True,
        check=True,
    ).stdout.split()
    uncovered = []
    for name in tracked:
        path = REPO / name
        if path.suffix in (".py", ".pyi"):
            continue
        owner = max(
            (p for p in config["packages"] if _package_folder(p, package_dir) in path.parents),
            key=len,
        )
        relative = path.relative_to(_package_folder(owner, package_dir)).as_posix()
        if not any(_matches(relative, glob) for glob in data.get(owner, [])):
            uncovered.append(name)
    assert uncovered == []
