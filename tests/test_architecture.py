"""docs/architecture.md's arrows are the imports (issue 29: its arrows had gone stale).

Each ```arrows block of the document lists, per entry of the layout (``train``, ``cli``,
``diffhead_formats.bundle``, the add-on's ``export``...), every other entry it imports, a
function's own imports included. The imports are read from the source with ``ast``: an arrow
the code does not have and an import the document does not list both fail, naming them.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DOC = REPO / "docs" / "architecture.md"
SHARED = "diffhead_formats"


def _modules(folder: Path, package: str):
    """``(dotted name, path, is a package's __init__)`` of every module under ``folder``."""
    for path in sorted(folder.rglob("*.py")):
        parts = [package, *path.relative_to(folder).with_suffix("").parts]
        init = parts[-1] == "__init__"
        yield ".".join(parts[:-1] if init else parts), path, init


def _imported(name: str, path: Path, init: bool, known: set[str]) -> set[str]:
    """Every dotted name a module imports, relative imports resolved: ``from a import b`` is
    ``a.b`` when that is a module of ``known``, else ``a`` (a name defined in ``a``)."""
    here = name.split(".") if init else name.split(".")[:-1]
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = here[: len(here) - node.level + 1] if node.level else []
            module = ".".join(base + ([node.module] if node.module else []))
            for alias in node.names:
                found.add(f"{module}.{alias.name}" if f"{module}.{alias.name}" in known else module)
    return found


def _entry(module: str, package: str) -> str | None:
    """The layout entry of a dotted name: ``optimizer.train.loop`` -> ``train``; the shared layer's
    modules by their own names under either of its two names."""
    parts = module.split(".")
    if parts[0] == SHARED:
        return f"{SHARED}.{parts[1]}" if len(parts) > 1 else None
    if parts[0] == package and len(parts) > 2 and parts[1] == SHARED:
        return f"{SHARED}.{parts[2]}"
    if parts[0] == package:
        return parts[1] if len(parts) > 1 else package
    return None


def code_arrows(folder: Path, package: str, skip_shared: bool) -> dict[str, set[str]]:
    modules = list(_modules(folder, package))
    known = {name for name, _, _ in modules} | {
        f"{SHARED}.{p.stem}" for p in (REPO / "blender_addon" / SHARED).glob("*.py")
    }
    entries = {_entry(name, package) for name in known} - {None}
    arrows: dict[str, set[str]] = {}
    for name, path, init in modules:
        source = _entry(name, package)
        if source is None or skip_shared and source.startswith(SHARED + "."):
            continue
        targets = {_entry(t, package) for t in _imported(name, path, init, known)} & entries
        targets.discard(source)
        if targets:
            arrows.setdefault(source, set()).update(targets)
    return arrows


def _expand(item: str) -> set[str]:
    """``diffhead_formats.{a, b}`` -> {``diffhead_formats.a``, ``diffhead_formats.b``}."""
    match = re.fullmatch(r"(\S+)\.\{([^}]*)\}", item)
    if match:
        return {f"{match.group(1)}.{name.strip()}" for name in match.group(2).split(",")}
    return {item}


def doc_arrows() -> list[dict[str, set[str]]]:
    """The document's arrows blocks, in order: ``{entry: {entries it imports}}`` each."""
    blocks = re.findall(r"```arrows\n(.*?)```", DOC.read_text(encoding="utf-8"), flags=re.S)
    out = []
    for block in blocks:
        arrows: dict[str, set[str]] = {}
        for line in filter(str.strip, block.splitlines()):
            source, _, targets = line.partition("──>")
            items = re.findall(r"[\w.]+\.\{[^}]*\}|[\w.]+", targets)
            arrows[source.strip()] = set().union(*(_expand(i) for i in items))
        out.append(arrows)
    return out


def _differences(documented: dict[str, set[str]], actual: dict[str, set[str]]) -> list[str]:
    problems = []
    for source in sorted(set(documented) | set(actual)):
        listed, real = documented.get(source, set()), actual.get(source, set())
        problems += [
            f"{source} ──> {t}: in the document, not in the code" for t in sorted(listed - real)
        ]
        problems += [
            f"{source} ──> {t}: in the code, not in the document" for t in sorted(real - listed)
        ]
    return problems


def test_the_three_blocks_are_there():
    assert len(doc_arrows()) == 3  # the shared layer, the optimiser, the add-on


def test_the_shared_layers_arrows_are_its_imports():
    actual = code_arrows(REPO / "blender_addon" / SHARED, SHARED, skip_shared=False)
    assert _differences(doc_arrows()[0], actual) == []


def test_the_optimisers_arrows_are_its_imports():
    assert (
        _differences(
            doc_arrows()[1], code_arrows(REPO / "optimizer", "optimizer", skip_shared=False)
        )
        == []
    )


def test_the_add_ons_arrows_are_its_imports():
    actual = code_arrows(REPO / "blender_addon", "blender_addon", skip_shared=True)
    assert _differences(doc_arrows()[2], actual) == []


def test_a_stale_arrow_and_a_missing_one_are_both_named():
    documented = {"cli": {"train", "view"}}
    actual = {"cli": {"train", "export"}}
    assert _differences(documented, actual) == [
        "cli ──> view: in the document, not in the code",
        "cli ──> export: in the code, not in the document",
    ]


#: the most lines a class may span: a class past it holds more than one idea (the Trainer held
#: the recipe, the loop, checkpoints and signals in 861 lines before it was split)
MAX_CLASS_LINES = 260


def test_no_class_is_longer_than_one_idea():
    import ast

    long = []
    for root in ("optimizer", "blender_addon"):
        for path in sorted((REPO / root).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
                if isinstance(node, ast.ClassDef):
                    lines = node.end_lineno - node.lineno + 1
                    if lines > MAX_CLASS_LINES:
                        long.append(f"{path.relative_to(REPO)}: {node.name} {lines} lines")
    assert long == [], long
