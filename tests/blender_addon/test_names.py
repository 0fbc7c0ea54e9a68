"""Every name the add-on spells in more than one place is spelled once, in ``blender_addon/names.py``."""

import ast

import pytest

from tests.blender_addon.helpers import REPO

ADDON = REPO / "blender_addon"
SHARED = ADDON / "diffhead_formats"  # the shared layer has its own constants

# (the name, how a string literal holds it: "in" a longer string too, or "is" the whole literal)
NAMES = [
    ("diffhead_expression", "in"),
    ("diffhead_prompt", "in"),
    ("diffhead_format_version", "in"),
    ("diffhead_generator", "in"),
    ("diffhead_bundle", "in"),
    ("diffhead_dJ", "in"),
    ("diffhead_preview", "in"),
    ("diffhead_rig", "in"),
    ("MCH-", "in"),
    ("DEF-", "in"),
    (".offset", "in"),
    ("Exp", "is"),
    ("Pose", "is"),
    *(
        (f"diffhead.{op}", "in")
        for op in (
            "import_avatar",
            "import_sequence",
            "reset_pose",
            "random_pose",
            "export_avatar",
            "check_python",
            "generate",
            "cancel",
        )
    ),
]


def _string_literals(path):
    """``(line, text)`` of every string constant of a module but its docstrings (f-string parts included)."""
    tree = ast.parse(path.read_text(), str(path))
    docstrings = {
        id(node.value)
        for node in ast.walk(tree)
        if isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant)
    }
    return [
        (node.lineno, node.value)
        for node in ast.walk(tree)
        if isinstance(node, ast.Constant)
        and isinstance(node.value, str)
        and id(node) not in docstrings
    ]


def _sources():
    return [p for p in sorted(ADDON.rglob("*.py")) if SHARED not in p.parents]


@pytest.mark.parametrize("name, how", NAMES, ids=[n for n, _ in NAMES])
def test_a_name_is_spelled_once_in_names_py(name, how):
    found = [
        f"{path.relative_to(ADDON)}:{line}"
        for path in _sources()
        for line, text in _string_literals(path)
        if (name in text if how == "in" else name == text)
    ]
    assert found and all(place.startswith("names.py:") for place in found), found
    assert len(found) == 1, found


def test_the_check_reads_every_module_and_f_string_parts(tmp_path):
    sources = {str(p.relative_to(ADDON)) for p in _sources()}
    assert {
        "names.py",
        "operators.py",
        "panels.py",
        "rig/build.py",
        "export.py",
        "batch.py",
    } <= sources
    probe = tmp_path / "probe.py"
    probe.write_text(
        '"""a docstring: diffhead_expression"""\nkey = f"Exp{k:03d}"\npath = f\'["diffhead_expression"][{k}]\'\n'
    )
    literals = {text for _, text in _string_literals(probe)}
    assert {
        "Exp",
        '["diffhead_expression"][',
    } <= literals and "a docstring: diffhead_expression" not in literals
